"""``teleop master``: the operator-side daemon.

    teleop master --config master.toml [--connect udp/10.0.0.2:7447] [--table table.json] [--duration S]

Wires the monotonic clock, the Zenoh transport, the RTT prober thread + predictor and the MCAP log to
the sans-I/O :class:`master.core.MasterCore`. SIGINT/SIGTERM stop it cleanly: the slave is told (BYE)
and the log is closed.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field, replace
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
from common.io import logschema
from common.io.config import to_dict
from common.io.mcaplog import McapLog
from common.io.transport import TransportConfig
from common.proto.link import Link
from master.core import MasterCore, MasterParams
from master.policy import GainPolicy, PolicyParams


@dataclass(frozen=True)
class ProbeConfig:
    """kind: "udp" (our echo, embedded in the slave), "icmp", "inband" (the RTT the packets measure
    themselves) or "none"; target: slave host for udp/icmp; rate_hz: probes per second; predictor:
    name from probe.predictors ("jump-ar" default, "ar24" the seed's, "adaptive" the old default, ...)."""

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

    def __init__(self, cfg: ProbeConfig):
        self.cfg = cfg
        self.samples: collections.deque = collections.deque(maxlen=10_000)
        self.stop_event = threading.Event()
        key = None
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
        self.thread.join(timeout=2)
        try:
            self.prober.close()
        except Exception:  # noqa: BLE001
            pass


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
    import time as _t

    link = Link(session_id(cfg.session), key, "master", insecure=key is None,
                first_seq=_t.monotonic_ns() // 1000)
    try:
        policy = GainPolicy(table, cfg.policy)
    except ValueError as e:
        raise UserError(f"policy: {e}") from None
    return MasterCore(cfg.control, link, policy, predictor)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.print_config:
        print(json.dumps(to_dict(cfg), indent=1, default=str))
        return 0
    key = packet_key(cfg.link)
    core = build_core(cfg, key)
    emu = emulator(cfg.link)
    log_path = Path(cfg.run.log) if cfg.run.log else default_log_path("master")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    prober = ProbeThread(cfg.probe) if cfg.probe.kind in ("udp", "icmp") else None
    from common.io.transport import ZenohTransport

    log = McapLog(log_path, profile="waveteleop-master")
    log.metadata("config", {k: json.dumps(v, default=str) for k, v in to_dict(cfg).items()})
    attach_run_files(log, "master", cfg, table=cfg.table)
    delay_ch = logschema.open_channels(log, ["/master/delay", "/probe/rtt"])
    last_inband = [None]
    inband_every = max(1, int(cfg.control.rate_hz / cfg.probe.rate_hz))

    def before_tick(now: int) -> None:
        fresh = False
        if prober is not None:
            while prober.samples:
                t, seq, rtt = prober.samples.popleft()
                core.rtt(rtt, now)
                log.write(delay_ch["/probe/rtt"], now, (now, seq, rtt))
                fresh = True
        elif cfg.probe.kind == "inband" and (now // 1_000_000) % inband_every == 0:
            r = core.link.last_rtt_ns
            if r is not None and r != last_inband[0]:
                last_inband[0] = r
                core.rtt(r / 1e6, now)
                fresh = True
        if fresh:
            ib = core.link.last_rtt_ns
            log.write(delay_ch["/master/delay"], now,
                      (now, core.last_rtt_ms, ib / 1e6 if ib is not None else math.nan, core.forecast_oneway_s * 1e3,
                       core.policy.sigma_target, core.sigma, core.b_target, core.b, int(core.policy.stale)))

    try:
        with ZenohTransport(cfg.transport, "master") as tr:
            if prober is not None:
                prober.start()
            loop = Loop("master", core, tr, log, cfg.run, cfg.control.rate_hz, emu, before_tick,
                        Reporter("master", args.json))
            res = loop.run()
    except UserError:
        raise
    finally:
        if prober is not None:
            prober.close()
        log.close()
    if args.json:
        print(json.dumps({"role": "master", "log": str(log_path), **res}), file=sys.stderr)
    return 0
