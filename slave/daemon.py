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
from common.io.devices import DeviceConfig, open_device
from common.io.runconfig import LinkConfig, RunConfig, packet_key, session_id
from common.io.transport import TransportConfig
from common.proto.link import Link
from common.wire.packet import load_key
from slave.core import SlaveCore, SlaveParams

ECHO_BIND_WAIT_S = 5.0  # how long a start waits for the echo port to come free (s; then the one-line error)


@dataclass(frozen=True)
class EchoConfig:
    """The embedded UDP echo responder the master's prober talks to. bind: host:port ("" = off; "auto", the
    default: the host of the first ``transport.listen`` endpoint, port 7450, so the responder answers only
    on the link's address, not on every interface; off when the slave listens nowhere); key_file: HMAC key
    (hex) of the echo packets, default the link's key (``link.key_file``/$TELEOP_KEY; none with
    ``link.insecure``), so a keyed link has an authenticated echo; rate_limit: requests/s per source
    address (0 = unlimited); process: run the responder in a child process of its own (the default; a
    flood it reads then cannot hold the loop's interpreter lock) rather than in a thread of the daemon."""

    bind: str = "auto"
    key_file: Path | None = None
    rate_limit: float = field(default=2000.0, metadata={"min": 0.0})
    process: bool = True


def endpoint_host(endpoint: str) -> str | None:
    """The host of a Zenoh endpoint (``udp/10.0.0.2:7447``, ``tls/[::1]:7447?rel=1``, ``tcp/robot:7447#iface=x``);
    None if it has none."""
    from probe.udpecho import parse_hostport

    addr = endpoint.split("/", 1)[1] if "/" in endpoint else endpoint
    for sep in ("?", "#"):
        addr = addr.split(sep, 1)[0]
    try:
        host, _ = parse_hostport(addr, 0)
    except ValueError:
        return None
    return host or None


def echo_bind(cfg: SlaveConfig) -> str:
    """The echo responder's ``host:port`` (``""``: off) for ``cfg.echo.bind`` (see :class:`EchoConfig`)."""
    from probe.udpecho import DEFAULT_PORT

    if cfg.echo.bind != "auto":
        return cfg.echo.bind
    for ep in cfg.transport.listen:
        host = endpoint_host(ep)
        if host:
            return f"[{host}]:{DEFAULT_PORT}" if ":" in host else f"{host}:{DEFAULT_PORT}"
    return ""


def echo_key(cfg: SlaveConfig) -> bytes | None:
    """The echo responder's key: ``echo.key_file``, else the link's (None when the link is insecure)."""
    if cfg.echo.key_file is not None:
        return load_key(cfg.echo.key_file)
    return packet_key(cfg.link)


@dataclass(frozen=True)
class SlaveConfig:
    session: str = "default"
    control: SlaveParams = field(default_factory=SlaveParams)
    echo: EchoConfig = field(default_factory=EchoConfig)
    # roles everywhere: the slave (robot host) listens, the master (operator) connects
    transport: TransportConfig = field(default_factory=lambda: TransportConfig(listen=("udp/127.0.0.1:7447",)))
    link: LinkConfig = field(default_factory=LinkConfig)
    run: RunConfig = field(default_factory=RunConfig)
    device: DeviceConfig = field(default_factory=DeviceConfig)


class SlaveSide:
    """What runs beside the slave's loop: the embedded UDP echo responder the master's prober talks to."""

    topics = ()

    def __init__(self, cfg: SlaveConfig):
        self.stop = threading.Event()
        self.echo = None
        self.thread: threading.Thread | None = None
        self.bind = echo_bind(cfg)
        self.keyed = False
        if self.bind:
            from probe.udpecho import EchoProcess, EchoServer, bind_udp

            ekey = echo_key(cfg)
            self.keyed = ekey is not None
            try:
                # a killed predecessor's echo process dies with it (PR_SET_PDEATHSIG), 0.13 s later on a quiet
                # machine, but once took > 2 s under load while systemd (or a test) already restarted us
                sock = bind_udp(self.bind, wait_s=ECHO_BIND_WAIT_S)
                if cfg.echo.process:
                    self.echo = EchoProcess(sock, ekey, cfg.echo.rate_limit)
                else:
                    self.echo = EchoServer(key=ekey, rate_limit=cfg.echo.rate_limit, sock=sock)
                    self.thread = self.echo.start_thread(self.stop)
            except Exception as e:  # noqa: BLE001 -- ProberError: cannot bind
                raise UserError(f"echo: {e}") from None

    def start(self) -> None:
        pass

    def before_tick(self, now_ns: int) -> list[tuple[str, tuple]]:
        return []

    def close(self) -> None:
        self.stop.set()
        if self.thread is not None:  # it polls the stop event every 50 ms; closing its socket first raced
            self.thread.join(timeout=2)
        if self.echo is not None:
            self.echo.close()

    def summary(self) -> dict:
        if self.echo is None:
            return {}
        st = self.echo.stats
        return {"echo": {**(st.as_dict() if hasattr(st, "as_dict") else {"stats": str(st)}),
                         "bind": f"{self.echo.address[0]}:{self.echo.address[1]}", "keyed": self.keyed,
                         "process": hasattr(self.echo, "proc")}}


class SlaveRole:
    """The slave for the daemon skeleton (``app.daemon.run_daemon``)."""

    name = "slave"

    def build_core(self, cfg: SlaveConfig, key: bytes | None) -> SlaveCore:
        link = Link(session_id(cfg.session), key, "slave", insecure=key is None, dof=cfg.control.dof,
                    first_seq=time.monotonic_ns() // 1000)
        return SlaveCore(cfg.control, link, device=open_device(cfg.device, "slave", cfg.session, cfg.control))

    def open_side(self, cfg: SlaveConfig, core: SlaveCore) -> SlaveSide:
        return SlaveSide(cfg)

    def table(self, cfg: SlaveConfig) -> None:
        return None
