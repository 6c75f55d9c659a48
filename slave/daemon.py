"""The slave role of the daemon: its config (``SlaveConfig``), how its core is built, and what runs
beside its loop (the UDP echo responder for the master's prober, in its own process). ``teleop slave``
(app.commands.slave) parses the flags; app.daemon.run_daemon wires the clock, Zenoh, the log and the
loop to the sans-I/O :class:`slave.core.SlaveCore`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import UserError
from common.io.runconfig import LinkConfig, RunConfig, session_id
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


class SlaveSide:
    """What runs beside the slave's loop: the UDP echo responder the master's prober talks to, in its own
    process (``probe.sidecars``, issue 10: a flood at the echo port must not stall the loop). A port that
    cannot be bound or a bad key file is a one-line UserError before the daemon opens its log."""

    topics = ()

    def __init__(self, cfg: SlaveConfig):
        self.echo = None
        self.address: tuple[str, int] | None = None
        self.final: dict = {}
        if cfg.echo.bind:
            from common.io.sidecar import Sidecar, SidecarError

            args = {"role": "echo", "bind": cfg.echo.bind, "rate_limit": cfg.echo.rate_limit,
                    "key_file": str(cfg.echo.key_file) if cfg.echo.key_file is not None else None}
            try:
                self.echo = Sidecar("probe.sidecars", args)
            except SidecarError as e:
                raise UserError(str(e)) from None
            host, port = self.echo.ready["address"]
            self.address = (host, int(port))

    def start(self) -> None:
        pass

    def before_tick(self, now_ns: int) -> list[tuple[str, tuple]]:
        return []

    def close(self) -> None:
        if self.echo is not None and not self.final:
            self.final = self.echo.close()

    def summary(self) -> dict:
        return {"echo": self.final.get("stats", self.final)} if self.echo is not None else {}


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
