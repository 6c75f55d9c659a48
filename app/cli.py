"""The single ``teleop`` command.

Each subcommand lives in its own module, imported only when that subcommand runs, so a
slow or optional import (matplotlib, zenoh) never taxes the others. A subcommand module
exposes ``add_arguments(parser)`` and ``run(args) -> int``.

Errors: every user error is one line on stderr, ``teleop CMD: error: ...``, and exit 2 (usage errors
too: argparse's usage block is replaced by a pointer to ``--help``); a probe that got no answer exits
1 like ``ping``. A file the OS refuses (permissions, missing directory, disk full) is a user error too;
a daemon whose log's filesystem is full at start exits 73 (``common.errors.EXIT_NO_SPACE``; the systemd
units do not restart on it).
A missing optional package names the extra that provides it. Anything else is a bug: one line saying
so (exit 70), and ``TELEOP_DEBUG=1`` shows the traceback. Values may start with a minus
(``--delay -5ms``) so that the unit grammar (``common.units``), not argparse, says what is wrong.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import re
import sys

from common.errors import UserError

# name -> (module in app.commands, one-line help). Every command module sits in this package: the
# dispatcher imports only ``app.commands.<module>``, never a lower package by name.
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("sim", "run one simulated teleoperation scenario"),
    "table": ("table", "sweep delay x b x sigma over the task suite and write the gain table (Fig. 5)"),
    "sweep-b": ("sweep_b", "sweep the wave impedance b against force/velocity error (Fig. 4)"),
    "predict": ("predict", "evaluate delay predictors causally on RTT traces (Figs. 2, 3)"),
    "synth": ("synth", "write a synthetic volatile RTT trace (cellular, handover, satellite, steady)"),
    "probe": ("probe", "measure the RTT to a host by ICMP or UDP echo"),
    "echo-server": ("echo", "run the UDP echo responder"),
    "netem": ("netem", "inject delay/jitter/loss on an interface (netem or NFQUEUE)"),
    "master": ("master", "run the master (operator side) daemon"),
    "slave": ("slave", "run the slave (robot side) daemon"),
    "log": ("log", "inspect MCAP logs: info, export, plot, metrics"),
    "router": ("router", "run the Zenoh router between sites, with per-pair access control"),
    "certs": ("certs", "make a CA and per-host TLS certificates (v3, subjectAltName) for mutual TLS"),
    "demo": ("demo", "run master + slave locally with a changing delay"),
    "experiment": ("experiment", "compare gain schedules with plain, best fixed and oracle on delay traces"),
    "device": ("device", "run a reference device process (a simulated plant over Zenoh) for a daemon's external plant"),
}


def load_command(name: str):
    """The module behind subcommand ``name`` (imported now: only the chosen one is, so a slow or optional
    import such as matplotlib or zenoh never taxes the others)."""
    return importlib.import_module(f"app.commands.{COMMANDS[name][0]}")


# optional module -> the extra that installs it
EXTRAS = {"matplotlib": "plot", "netfilterqueue": "netem", "mcap_ros2": "dev"}


def version() -> str:
    """The installed distribution's version (the source tree's pyproject version as a fallback)."""
    try:
        from importlib.metadata import version as _v

        return _v("waveteleop")
    except Exception:  # noqa: BLE001 -- not installed (run from a checkout)
        try:
            import tomllib
            from pathlib import Path

            with open(Path(__file__).resolve().parents[1] / "pyproject.toml", "rb") as fh:
                return tomllib.load(fh)["project"]["version"]
        except Exception:  # noqa: BLE001
            return "unknown"


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors and values that may start with '-' followed by a digit or '.'."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        # argparse takes "-5ms" for an unknown option and says "expected one argument"; treat anything
        # that starts like a negative number as a value so the type converter names the real problem
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message: str):  # noqa: D102 -- argparse API
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, dict]:
    parser = Parser(prog="teleop", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"teleop (waveteleop) {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    cmds = COMMANDS
    # Only the chosen subcommand's module is imported; the rest appear in --help by name.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (_mod, hlp) in cmds.items():
        p = sub.add_parser(name, help=hlp, description=hlp)
        if name == chosen:
            module = load_command(name)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser, cmds


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, _ = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # usage errors, --help, --version: a return code, as for every other outcome
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    prefix = f"teleop {args.command}"
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into head & co.
        sys.stderr.close()
        return 0
    except UserError as e:
        print(f"{prefix}: error: {_one_line(str(e))}", file=sys.stderr)
        return getattr(e, "exit_code", 2)
    except OSError as e:
        print(f"{prefix}: error: {_os_error(e)}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        top = (e.name or "").split(".")[0]
        if top in EXTRAS:
            print(f"{prefix}: error: this needs {top}: pip install 'waveteleop[{EXTRAS[top]}]'", file=sys.stderr)
            return 2
        return _bug(prefix, e)
    except Exception as e:  # noqa: BLE001 -- a bug: one line, the traceback on request
        return _bug(prefix, e)


def _one_line(msg: str) -> str:
    lines = [ln.strip() for ln in msg.strip().splitlines() if ln.strip()]
    return "; ".join(lines) if len(lines) <= 3 else "; ".join(lines[:3]) + " ..."


def _os_error(e: OSError) -> str:
    """'cannot write /proc/x.png: Permission denied' rather than '[Errno 13] Permission denied: ...'."""
    what = {errno.EACCES: "permission denied", errno.EPERM: "not permitted", errno.ENOENT: "no such file or directory",
            errno.ENOSPC: "no space left on device", errno.EROFS: "read-only file system",
            errno.EISDIR: "is a directory", errno.ENOTDIR: "not a directory", errno.EEXIST: "already exists"}
    reason = what.get(e.errno, e.strerror or str(e))
    name = e.filename if e.filename is not None else ""
    return f"{name}: {reason}" if name else reason


def _bug(prefix: str, e: BaseException) -> int:
    if os.environ.get("TELEOP_DEBUG"):
        raise e
    print(f"{prefix}: internal error: {type(e).__name__}: {_one_line(str(e))} "
          "(a bug; TELEOP_DEBUG=1 shows the traceback)", file=sys.stderr)
    return 70


def check_output(path, what: str = "output") -> None:
    """Refuse, before any long work, an output path that cannot be written: its directory missing or not
    writable, or the path a directory. (Why: `teleop table` used to sweep for minutes, then die.)"""
    from pathlib import Path

    p = Path(path)
    if p.is_dir():
        raise UserError(f"{what} {p}: is a directory")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"{what} {p}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise UserError(f"{what} {p}: not writable")
    if str(parent.resolve()).startswith(("/proc", "/sys")):
        raise UserError(f"{what} {p}: not a place for files")


def console() -> None:
    sys.exit(main())


if __name__ == "__main__":
    console()
