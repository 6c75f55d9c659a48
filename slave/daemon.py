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
from dataclasses import dataclass, field, replace
from pathlib import Path

from common.cli import UserError
from common.config import load_config, to_dict
from common.daemon import LinkConfig, Loop, RunConfig, check_finite, default_log_path, emulator, packet_key, session_id
from common.link import Link
from common.mcaplog import McapLog
from common.transport import TransportConfig
from slave.core import SlaveCore, SlaveParams


@dataclass(frozen=True)
class EchoConfig:
    """The embedded UDP echo responder the master's prober talks to. bind: host:port ("" = off)."""

    bind: str = "0.0.0.0:7450"
    key_file: Path | None = None
    rate_limit: float = 2000.0


@dataclass(frozen=True)
class SlaveConfig:
    session: str = "default"
    control: SlaveParams = field(default_factory=SlaveParams)
    echo: EchoConfig = field(default_factory=EchoConfig)
    transport: TransportConfig = field(default_factory=lambda: TransportConfig(connect=("udp/127.0.0.1:7447",)))
    link: LinkConfig = field(default_factory=LinkConfig)
    run: RunConfig = field(default_factory=RunConfig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="TOML", help="slave config (see deploy/slave.toml)")
    p.add_argument("--session", help="session name (must match the master's)")
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on")
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the master")
    p.add_argument("--echo-bind", help="UDP echo responder host:port ('' = off)")
    p.add_argument("--key-file", help="HMAC key file (hex); else $TELEOP_KEY")
    p.add_argument("--insecure", action="store_true", default=None, help="no packet authentication (loopback)")
    p.add_argument("--emulate-delay", help="in-process delay on received packets")
    p.add_argument("--timeout-ms", type=float, help="watchdog: safe state after this long without a valid packet")
    p.add_argument("--log", help="MCAP log path")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--realtime", action="store_true", default=None, help="SCHED_FIFO (root)")
    p.add_argument("--spin-us", type=int, help="busy-wait this long before each tick (default 250)")
    p.add_argument("--print-config", action="store_true", help="print the effective config as JSON and exit")


def config_from_args(args: argparse.Namespace) -> SlaveConfig:
    ov = {"session": args.session, "echo.bind": args.echo_bind, "link.key_file": args.key_file,
          "link.insecure": args.insecure, "link.emulate_delay": args.emulate_delay,
          "control.timeout_ms": args.timeout_ms, "run.log": args.log, "run.duration_s": args.duration,
          "run.realtime": args.realtime, "run.spin_us": args.spin_us, "transport.listen": args.listen,
          "transport.connect": args.connect}
    cfg = load_config(SlaveConfig, args.config, ov)
    check_finite(cfg)
    if cfg.session != cfg.transport.session:
        try:
            cfg = replace(cfg, transport=replace(cfg.transport, session=cfg.session))
        except ValueError as e:  # measured: session = "a/b" escaped as a traceback
            raise UserError(f"session: {e}") from None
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
            from common.packet import load_key

            ekey = load_key(cfg.echo.key_file)
        try:
            echo = EchoServer(cfg.echo.bind, ekey, cfg.echo.rate_limit)
        except Exception as e:  # noqa: BLE001 -- ProberError: cannot bind
            raise UserError(f"echo: {e}") from None
        echo.start_thread(stop)
    from common.transport import ZenohTransport

    log = McapLog(log_path, profile="waveteleop-slave")
    log.metadata("config", {k: json.dumps(v, default=str) for k, v in to_dict(cfg).items()})
    try:
        with ZenohTransport(cfg.transport, "slave") as tr:
            res = Loop("slave", core, tr, log, cfg.run, cfg.control.rate_hz, emu).run()
    finally:
        stop.set()
        if echo is not None:
            echo.close()
        log.close()
    if echo is not None:
        res["echo"] = echo.stats.as_dict() if hasattr(echo.stats, "as_dict") else str(echo.stats)
    print(json.dumps({"role": "slave", "log": str(log_path), **res}, default=str), file=sys.stderr)
    return 0
