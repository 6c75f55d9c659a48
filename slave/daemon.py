"""The slave role of the daemon: its config (``SlaveConfig``), how its core is built, and what runs
beside its loop (the embedded UDP echo responder for the master's prober). ``teleop slave``
(app.commands.slave) parses the flags; app.daemon.run_daemon wires the clock, Zenoh, the log and the
loop to the sans-I/O :class:`slave.core.SlaveCore`.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import UserError
from common.io.runconfig import LinkConfig, RunConfig, session_id
from common.io.transport import TransportConfig
from common.proto.link import Link
from common.wire.packet import load_key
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


class SlaveSide:
    """What runs beside the slave's loop: the embedded UDP echo responder the master's prober talks to."""

    topics = ()

    def __init__(self, cfg: SlaveConfig):
        self.stop = threading.Event()
        self.echo = None
        if cfg.echo.bind:
            from probe.udpecho import EchoServer

            ekey = load_key(cfg.echo.key_file) if cfg.echo.key_file is not None else None
            try:
                self.echo = EchoServer(cfg.echo.bind, ekey, cfg.echo.rate_limit)
            except Exception as e:  # noqa: BLE001 -- ProberError: cannot bind
                raise UserError(f"echo: {e}") from None
            self.echo.start_thread(self.stop)

    def start(self) -> None:
        pass

    def before_tick(self, now_ns: int) -> list[tuple[str, tuple]]:
        return []

    def close(self) -> None:
        self.stop.set()
        if self.echo is not None:
            self.echo.close()

    def summary(self) -> dict:
        if self.echo is None:
            return {}
        st = self.echo.stats
        return {"echo": st.as_dict() if hasattr(st, "as_dict") else str(st)}


class SlaveRole:
    """The slave for the daemon skeleton (``app.daemon.run_daemon``)."""

    name = "slave"

    def build_core(self, cfg: SlaveConfig, key: bytes | None) -> SlaveCore:
        link = Link(session_id(cfg.session), key, "slave", insecure=key is None,
                    first_seq=time.monotonic_ns() // 1000)
        return SlaveCore(cfg.control, link)

    def open_side(self, cfg: SlaveConfig, core: SlaveCore) -> SlaveSide:
        return SlaveSide(cfg)

    def table(self, cfg: SlaveConfig) -> None:
        return None
