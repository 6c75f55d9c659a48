"""``teleop slave``: the robot-side daemon.

    teleop slave --config slave.toml [--listen udp/0.0.0.0:7447] [--duration S]

The flags and config of the slave role (slave.daemon) run by the daemon skeleton (app.daemon): the
clock, the Zenoh transport, the embedded UDP echo responder (for the master's prober) and the MCAP log
wired to the sans-I/O :class:`slave.core.SlaveCore`.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from app.commands import run_role
from app.daemon import add_common_arguments, load_daemon_config
from slave.daemon import SlaveConfig, SlaveRole


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, "slave")
    p.add_argument("--echo-bind", help="UDP echo responder host:port ('' = off; default auto: the "
                   "--listen address, port 7450)")
    p.add_argument("--task", choices=("wall", "free", "cycle"),
                   help="the simulated environment of this task (common.science.tasks: the wall, or free space)")


def config_from_args(args: argparse.Namespace) -> SlaveConfig:
    cfg = load_daemon_config(SlaveConfig, args, {"echo.bind": args.echo_bind})
    if getattr(args, "task", None):
        from common.science.tasks import task

        cfg = replace(cfg, control=replace(cfg.control, wall=task(args.task).wall))
    return cfg


def run(args: argparse.Namespace) -> int:
    return run_role(SlaveRole, config_from_args(args), args)
