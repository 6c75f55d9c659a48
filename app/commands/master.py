"""``teleop master``: the operator-side daemon.

    teleop master --config master.toml [--connect udp/10.0.0.2:7447] [--table table.json] [--duration S]

The flags and config of the master role (master.daemon) run by the daemon skeleton (app.daemon): the
monotonic clock, the Zenoh transport, the RTT prober + predictor and the MCAP log wired to the sans-I/O
:class:`master.core.MasterCore`. SIGINT/SIGTERM stop it cleanly: the slave is told (BYE) and the log
is closed.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from app.commands import run_role
from app.daemon import add_common_arguments, load_daemon_config
from common.errors import UserError
from master.daemon import MasterConfig, MasterRole


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, "master")
    p.add_argument("--table", help="gain table JSON from `teleop table`, or `default`: the table shipped with the "
                   "package (built for the default task suite)")
    p.add_argument("--policy", choices=("schedule", "sigma_path", "fixed"),
                   help="gain policy: schedule (b, sigma) from the table (default), sigma_path (the seed's "
                        "sigma-only schedule, b fixed), fixed (policy.b and policy.sigma)")
    p.add_argument("--gains-fixed", metavar="B,SIGMA", help="fixed gains, e.g. 14,1 (b N s/m, sigma 1/s); "
                   "implies --policy fixed")
    p.add_argument("--sigma-fixed", type=float, help="fixed sigma (1/s) at policy.b; implies --policy fixed")
    p.add_argument("--task", choices=("wall", "free", "cycle"),
                   help="the simulated operator of this task (common.science.tasks) and the table's path tuned for it")
    p.add_argument("--probe", choices=("udp", "icmp", "inband", "none"), help="RTT source for the predictor")
    p.add_argument("--probe-target", help="slave host for udp/icmp probes")
    p.add_argument("--predictor", help="predictor name (default jump-ar; ar24 = the seed's)")


def config_from_args(args: argparse.Namespace) -> MasterConfig:
    over = {"table": args.table, "policy.mode": args.policy, "probe.kind": args.probe,
            "probe.target": args.probe_target, "probe.predictor": args.predictor}
    if args.sigma_fixed is not None:
        over.update({"policy.mode": "fixed", "policy.sigma": args.sigma_fixed})
    if args.gains_fixed is not None:
        try:
            b, sg = (float(x) for x in args.gains_fixed.split(","))
        except ValueError:
            raise UserError(f"--gains-fixed: expected B,SIGMA (e.g. 14,1), got {args.gains_fixed!r}") from None
        over.update({"policy.mode": "fixed", "policy.b": b, "policy.sigma": sg})
    cfg = load_daemon_config(MasterConfig, args, over)
    if getattr(args, "task", None):
        from common.science.tasks import task

        cfg = replace(cfg, control=replace(cfg.control, operator=task(args.task).operator),
                      policy=replace(cfg.policy, task=args.task))
    if cfg.table is not None and str(cfg.table) == "default":  # the table shipped with the package
        from master import DEFAULT_TABLE

        cfg = replace(cfg, table=DEFAULT_TABLE)
    return cfg



def run(args: argparse.Namespace) -> int:
    return run_role(MasterRole, config_from_args(args), args)
