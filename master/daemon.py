"""The master role of the daemon: its config (``MasterConfig``), how its core is built (gain table,
policy, predictor, link) and what runs beside its loop (the RTT prober process). ``teleop master``
(app.commands.master) parses the flags; the skeleton every daemon shares (app.daemon.run_daemon) wires
the clock, Zenoh, the log and the loop to the sans-I/O :class:`master.core.MasterCore`.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import UserError
from common.io.devices import DeviceConfig, open_device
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
    with ``link.insecure``), which is also the slave's echo default; compiled_ar: refit the predictor's AR
    through numba (probe.arjit). Off by default: at rate_hz fits a second the numpy path costs ~0.02 % of a
    core, and numba would add ~110 MB (locked, under mlockall) and ~0.3 s start-up to the loop process."""

    kind: str = field(default="inband", metadata={"choices": ("udp", "icmp", "inband", "none")})
    target: str = ""
    port: int = field(default=7450, metadata={"min": 1, "max": 65535})
    rate_hz: float = field(default=20.0, metadata={"min": 0.1, "max": 1000.0})
    timeout_s: float = 1.0
    predictor: str = "jump-ar"
    key_file: Path | None = None
    compiled_ar: bool = False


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
    device: DeviceConfig = field(default_factory=DeviceConfig)


class ProbeProcess:
    """The prober (udp/icmp) in its own process (``probe.sidecars``, issue 10: off the loop's GIL) at
    ``rate_hz``; :meth:`poll` moves its results into ``samples`` as (t_ns, seq, rtt_ms). A prober that
    cannot start (no route, no permission for ICMP, a bad key file) is a one-line UserError before the
    daemon opens its log."""

    def __init__(self, cfg: ProbeConfig, link_key: bytes | None = None):
        """``link_key``: the key to use when ``cfg.key_file`` is not given (the daemon passes the link's);
        it reaches the prober process through its environment, never its argv (world-readable)."""
        from common.io.sidecar import KEY_ENV, Sidecar, SidecarError

        self.samples: collections.deque = collections.deque(maxlen=10_000)
        args = {"role": "prober", "kind": cfg.kind, "target": cfg.target, "port": cfg.port,
                "rate_hz": cfg.rate_hz, "timeout_s": cfg.timeout_s,
                "key_file": str(cfg.key_file) if cfg.key_file is not None else None}
        env = {}
        if cfg.key_file is None and link_key is not None:
            args["key_env"] = KEY_ENV
            env[KEY_ENV] = link_key.hex()
        try:
            self.proc = Sidecar("probe.sidecars", args, env=env)
        except SidecarError as e:
            raise UserError(str(e)) from None
        self.final: dict = {}

    def start(self) -> None:
        pass  # probing starts with the process: the first samples prime the predictor before the link is up

    def poll(self) -> None:
        for d in self.proc.lines():
            if "rtt_ms" in d:
                self.samples.append((int(d["t"]), int(d["seq"]), float(d["rtt_ms"])))

    def close(self) -> None:
        self.final = self.proc.close()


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
            predictor = make_predictor(cfg.probe.predictor, compiled=cfg.probe.compiled_ar)
        except ValueError as e:
            raise UserError(f"probe.predictor: {e}") from None
    link = Link(session_id(cfg.session), key, "master", insecure=key is None, dof=cfg.control.dof,
                first_seq=time.monotonic_ns() // 1000)
    try:
        policy = GainPolicy(table, cfg.policy)
    except ValueError as e:
        raise UserError(f"policy: {e}") from None
    inband = max(1, int(cfg.control.rate_hz / cfg.probe.rate_hz)) if cfg.probe.kind == "inband" else None
    device = open_device(cfg.device, "master", cfg.session, cfg.control)
    return MasterCore(cfg.control, link, policy, predictor, inband_every=inband, device=device)


class MasterSide:
    """What runs beside the master's loop: the prober thread (udp/icmp), whose samples feed the core."""

    topics = ("/master/delay", "/probe/rtt")

    def __init__(self, cfg: MasterConfig, core: MasterCore):
        self.core = core
        self.prober = None
        if cfg.probe.kind in ("udp", "icmp"):
            self.prober = ProbeProcess(cfg.probe, packet_key(cfg.link) if cfg.probe.kind == "udp" else None)

    def start(self) -> None:
        if self.prober is not None:
            self.prober.start()

    def before_tick(self, now_ns: int) -> list[tuple[str, tuple]]:
        rows = []
        if self.prober is not None:
            self.prober.poll()
            while self.prober.samples:
                _t, seq, rtt = self.prober.samples.popleft()
                self.core.rtt(rtt, now_ns)
                rows.append(("/probe/rtt", ProbeRttRow(t_ns=now_ns, seq=seq, rtt_ms=rtt)))
        return rows

    def close(self) -> None:
        if self.prober is not None:
            self.prober.close()

    def summary(self) -> dict:
        return {"prober": self.prober.final} if self.prober is not None else {}


class MasterRole:
    """The master for the daemon skeleton (``app.daemon.run_daemon``)."""

    name = "master"

    def build_core(self, cfg: MasterConfig, key: bytes | None) -> MasterCore:
        return build_core(cfg, key)

    def open_side(self, cfg: MasterConfig, core: MasterCore) -> MasterSide:
        return MasterSide(cfg, core)

    def table(self, cfg: MasterConfig) -> Path | None:
        return cfg.table
