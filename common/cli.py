"""The single ``teleop`` command.

Each subcommand lives in its own module, imported only when that subcommand runs, so a
slow or optional import (matplotlib, zenoh) never taxes the others. A subcommand module
exposes ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

# name -> (module, one-line help). Modules that do not exist yet are simply not listed.
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("master.cli_sim", "run one simulated teleoperation scenario"),
    "table": ("master.cli_table", "sweep delay x sigma and write the sigma lookup table (Fig. 5)"),
    "sweep-b": ("master.cli_sweep_b", "sweep the wave impedance b against force/velocity error (Fig. 4)"),
    "predict": ("probe.cli_predict", "evaluate delay predictors causally on RTT traces (Figs. 2, 3)"),
    "synth": ("probe.cli_synth", "write a synthetic volatile RTT trace (cellular, handover, satellite, steady)"),
    "probe": ("probe.cli_probe", "measure the RTT to a host by ICMP or UDP echo"),
    "echo-server": ("probe.cli_echo", "run the UDP echo responder"),
    "netem": ("probe.cli_netem", "inject delay/jitter/loss on an interface (netem or NFQUEUE)"),
    "master": ("master.daemon", "run the master (operator side) daemon"),
    "slave": ("slave.daemon", "run the slave (robot side) daemon"),
    "log": ("common.cli_log", "inspect MCAP logs: summary, export, plot, metrics"),
    "demo": ("common.cli_demo", "run master + slave locally with a changing delay"),
    "experiment": ("master.cli_experiment", "compare sigma policies on real delay traces"),
}


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (mod, hlp) in COMMANDS.items():
        try:
            if importlib.util.find_spec(mod) is not None:
                out[name] = (mod, hlp)
        except ModuleNotFoundError:
            pass
    return out


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, dict]:
    parser = argparse.ArgumentParser(prog="teleop", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    cmds = _available()
    # Only the chosen subcommand's module is imported; the rest appear in --help by name.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (mod, hlp) in cmds.items():
        p = sub.add_parser(name, help=hlp, description=hlp)
        if name == chosen:
            module = importlib.import_module(mod)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser, cmds


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, _ = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into head & co.
        sys.stderr.close()
        return 0
    except UserError as e:
        print(f"teleop {args.command}: error: {e}", file=sys.stderr)
        return 2


class UserError(Exception):
    """Bad input a user can fix (config, file, flag). Printed without a traceback; exit code 2."""


def console() -> None:
    sys.exit(main())


if __name__ == "__main__":
    # `python -m common.cli` runs this file as __main__, a second copy of the module: delegate to the
    # imported one so subcommands raise the same UserError class this entry point catches.
    from common.cli import console as _console

    _console()
