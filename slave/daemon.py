"""``teleop slave``: the robot-side daemon.

    teleop slave --config slave.toml [--listen udp/0.0.0.0:7447] [--duration S]

Wires the clock, the Zenoh transport, the embedded UDP echo responder (for the master's prober) and
the MCAP log to the sans-I/O :class:`slave.core.SlaveCore`.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.daemon import (
    LinkConfig,
    Loop,
    Reporter,
    RunConfig,
    add_common_arguments,
    attach_run_files,
    default_log_path,
    emulator,
    load_daemon_config,
    packet_key,
    session_id,
)
from common.errors import UserError
from common.io.config import to_dict
from common.io.mcaplog import McapLog
from common.io.transport import TransportConfig
from common.proto.link import Link
from slave.core import SlaveCore, SlaveParams


@dataclass(frozen=True)
class EchoConfig:
    """The embedded UDP echo responder the master's prober talks to. bind: host:port ("" = off);
    rate_limit: requests/s per source address (0 = unlimited)."""

    bind: str = "0.0.0.0:7450"
    key_file: Path | None = None
    rate_limit: float = field(default=2000.0, metadata={"min": 0.0})


@dataclass(frozen=True)
class SlaveConfig:
    session: str = "default"
    control: SlaveParams = field(default_factory=SlaveParams)
    echo: EchoConfig = field(default_factory=EchoConfig)
    # roles everywhere: the slave (robot host) listens, the master (operator) connects
    transport: TransportConfig = field(default_factory=lambda: TransportConfig(listen=("udp/127.0.0.1:7447",)))
    link: LinkConfig = field(default_factory=LinkConfig)
    run: RunConfig = field(default_factory=RunConfig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, "slave")
    p.add_argument("--echo-bind", help="UDP echo responder host:port ('' = off)")
    p.add_argument("--task", choices=("wall", "free", "cycle"),
                   help="the simulated environment of this task (common.science.tasks: the wall, or free space)")


def config_from_args(args: argparse.Namespace) -> SlaveConfig:
    cfg = load_daemon_config(SlaveConfig, args, {"echo.bind": args.echo_bind})
    if getattr(args, "task", None):
        from dataclasses import replace

        from common.science.tasks import task

        cfg = replace(cfg, control=replace(cfg.control, wall=task(args.task).wall))
    return cfg


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.print_config:
        print(json.dumps(to_dict(cfg), indent=1, default=str))
        return 0
    key = packet_key(cfg.link)
    link = Link(session_id(cfg.session), key, "slave", insecure=key is None, first_seq=time.monotonic_ns() // 1000)
    core = SlaveCore(cfg.control, link)
    emu = emulator(cfg.link)
    log_path = Path(cfg.run.log) if cfg.run.log else default_log_path("slave")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    echo = None
    if cfg.echo.bind:
        from probe.udpecho import EchoServer

        ekey = None
        if cfg.echo.key_file is not None:
            from common.wire.packet import load_key

            ekey = load_key(cfg.echo.key_file)
        try:
            echo = EchoServer(cfg.echo.bind, ekey, cfg.echo.rate_limit)
        except Exception as e:  # noqa: BLE001 -- ProberError: cannot bind
            raise UserError(f"echo: {e}") from None
        echo.start_thread(stop)
    from common.io.transport import ZenohTransport

    log = McapLog(log_path, profile="waveteleop-slave")
    log.metadata("config", {k: json.dumps(v, default=str) for k, v in to_dict(cfg).items()})
    attach_run_files(log, "slave", cfg, table=None)
    try:
        with ZenohTransport(cfg.transport, "slave") as tr:
            res = Loop("slave", core, tr, log, cfg.run, cfg.control.rate_hz, emu,
                       reporter=Reporter("slave", args.json)).run()
    finally:
        stop.set()
        if echo is not None:
            echo.close()
        log.close()
    if echo is not None:
        res["echo"] = echo.stats.as_dict() if hasattr(echo.stats, "as_dict") else str(echo.stats)
    if args.json:
        print(json.dumps({"role": "slave", "log": str(log_path), **res}, default=str), file=sys.stderr)
    return 0
