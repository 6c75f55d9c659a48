"""The master role of the daemon: its config (``MasterConfig``), how its core is built (gain table,
policy, predictor, link) and what runs beside its loop (the RTT prober thread). ``teleop master``
(app.commands.master) parses the flags; the skeleton every daemon shares (app.daemon.run_daemon) wires
the clock, Zenoh, the log and the loop to the sans-I/O :class:`master.core.MasterCore`.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import UserError
from common.io.logschema import ProbeRttRow
from common.io.runconfig import LinkConfig, RunConfig, packet_key, session_id
from common.io.transport import TransportConfig
from common.proto.link import Link
from master.core import MasterCore, MasterParams
from master.policy import GainPolicy, PolicyParams


@dataclass(frozen=True)
class ProbeConfig:
    """kind: "udp" (our echo, embedded in the slave), "icmp", "inband" (the RTT the packets measure
    themselves) or "none"; target: slave host for udp/icmp; rate_hz: probes per second; predictor:
    name from probe.predictors ("jump-ar" default, "ar24" the seed's, "adaptive" the old default, ...);
    key_file: HMAC key (hex) of the UDP echo probes, default the link's key (``link.key_file``/$TELEOP_KEY; none
    with ``link.insecure``), which is also the slave's echo default."""

    kind: str = field(default="inband", metadata={"choices": ("udp", "icmp", "inband", "none")})
    target: str = ""
    port: int = field(default=7450, metadata={"min": 1, "max": 65535})
    rate_hz: float = field(default=20.0, metadata={"min": 0.1, "max": 1000.0})
    timeout_s: float = 1.0
    predictor: str = "jump-ar"
    key_file: Path | None = None


@dataclass(frozen=True)
class MasterConfig:
    session: str = "default"
    table: Path | None = None
    control: MasterParams = field(default_factory=MasterParams)
    policy: PolicyParams = field(default_factory=PolicyParams)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    # roles everywhere: the slave (robot host) listens, the master (operator) connects. The master also
    # listens on loopback only (as it always did, then on 7447): measured in network namespaces, a
    # connect-only master sat in zenoh.open for > 8 s after a restart (and sometimes at start under load)
    transport: TransportConfig = field(default_factory=lambda: TransportConfig(
        connect=("udp/127.0.0.1:7447",), listen=("udp/127.0.0.1:7448",)))
    link: LinkConfig = field(default_factory=LinkConfig)
    run: RunConfig = field(default_factory=RunConfig)


class ProbeThread:
    """Runs a prober at ``rate_hz`` in a thread; results land in ``samples`` (t_ns, seq, rtt_ms)."""

    def __init__(self, cfg: ProbeConfig, link_key: bytes | None = None):
        """``link_key``: the key to use when ``cfg.key_file`` is not given (the daemon passes the link's)."""
        self.cfg = cfg
        self.samples: collections.deque = collections.deque(maxlen=10_000)
        self.stop_event = threading.Event()
        key = link_key
        if cfg.key_file is not None:
            from common.wire.packet import load_key

            key = load_key(cfg.key_file)
        try:
            if cfg.kind == "udp":
                from probe.udpecho import UdpEchoProber

                self.prober = UdpEchoProber(cfg.target, cfg.port, cfg.timeout_s, key)
            else:
                from probe.icmp import IcmpProber

                self.prober = IcmpProber(cfg.target, cfg.timeout_s)
        except Exception as e:  # noqa: BLE001 -- ProberError and socket errors: a user problem
            raise UserError(f"probe: {e}") from None
        self.thread = threading.Thread(target=self._run, name="prober", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        nxt = time.monotonic()
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now >= nxt:
                self.prober.send()
                nxt += period
                if nxt < now:
                    nxt = now + period
            for s in self.prober.poll():
                self.samples.append((s.sent_ns, s.seq, s.rtt_ms))
            self.stop_event.wait(min(max(nxt - time.monotonic(), 0.0), 0.005))

    def close(self) -> None:
        self.stop_event.set()
        if self.thread.is_alive():  # never started when the daemon failed before its loop (e.g. Zenoh)
            self.thread.join(timeout=2)
        try:
            self.prober.close()
        except Exception:  # noqa: BLE001
            pass


def build_core(cfg: MasterConfig, key: bytes | None) -> MasterCore:
    table = None
    if cfg.table is not None:
        from master.table import GainTable, TableError

        try:
            table = GainTable.load(cfg.table)
        except TableError as e:
            raise UserError(f"gain table refused: {e}") from None
    if table is None and cfg.policy.mode != "fixed":
        raise UserError("give a gain table (--table, `teleop table` makes one; `default` is shipped) or "
                        "--gains-fixed B,SIGMA")
    predictor = None
    if cfg.probe.kind != "none":
        from probe.predictors import make_predictor

        try:
            predictor = make_predictor(cfg.probe.predictor)
        except ValueError as e:
            raise UserError(f"probe.predictor: {e}") from None
    link = Link(session_id(cfg.session), key, "master", insecure=key is None,
                first_seq=time.monotonic_ns() // 1000)
    try:
        policy = GainPolicy(table, cfg.policy)
    except ValueError as e:
        raise UserError(f"policy: {e}") from None
    inband = max(1, int(cfg.control.rate_hz / cfg.probe.rate_hz)) if cfg.probe.kind == "inband" else None
    return MasterCore(cfg.control, link, policy, predictor, inband_every=inband)


class MasterSide:
    """What runs beside the master's loop: the prober thread (udp/icmp), whose samples feed the core."""

    topics = ("/master/delay", "/probe/rtt")

    def __init__(self, cfg: MasterConfig, core: MasterCore):
        self.core = core
        self.prober = None
        if cfg.probe.kind in ("udp", "icmp"):
            self.prober = ProbeThread(cfg.probe, packet_key(cfg.link) if cfg.probe.kind == "udp" else None)

    def start(self) -> None:
        if self.prober is not None:
            self.prober.start()

    def before_tick(self, now_ns: int) -> list[tuple[str, tuple]]:
        rows = []
        if self.prober is not None:
            while self.prober.samples:
                _t, seq, rtt = self.prober.samples.popleft()
                self.core.rtt(rtt, now_ns)
                rows.append(("/probe/rtt", ProbeRttRow(t_ns=now_ns, seq=seq, rtt_ms=rtt)))
        return rows

    def close(self) -> None:
        if self.prober is not None:
            self.prober.close()

    def summary(self) -> dict:
        return {}


class MasterRole:
    """The master for the daemon skeleton (``app.daemon.run_daemon``)."""

    name = "master"

    def build_core(self, cfg: MasterConfig, key: bytes | None) -> MasterCore:
        return build_core(cfg, key)

    def open_side(self, cfg: MasterConfig, core: MasterCore) -> MasterSide:
        return MasterSide(cfg, core)

    def table(self, cfg: MasterConfig) -> Path | None:
        return cfg.table
