"""What the two daemons share: config sections, the session id, and the fixed-rate run loop that wires
the monotonic clock, the Zenoh transport, the optional in-process delay emulation and the MCAP log to a
sans-I/O core (master.core / slave.core). No control logic lives here."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import UserError
from common.io import logschema
from common.io.mcaplog import McapLog
from common.io.rtloop import Ticker, try_realtime
from common.proto.clocksync import ClockSync
from common.science.channel import ChannelSpec, DelayLine, DelayModel
from common.units import duration_arg


@dataclass(frozen=True)
class LinkConfig:
    """Packet security and test knobs. key_file: HMAC key (hex); else $TELEOP_KEY; insecure: no HMAC
    (loopback only). emulate_delay: in-process one-way delay applied to *received* packets (a delay spec
    as for `teleop sim --delay`), for trying the system without root / netem; emulate_loss likewise."""

    key_file: Path | None = None
    insecure: bool = False
    emulate_delay: str | None = None
    emulate_loss: float = 0.0
    emulate_seed: int = 0


@dataclass(frozen=True)
class RunConfig:
    """log: MCAP path (default runs/<role>-<time>.mcap); duration_s: stop after (None: until signalled);
    realtime: SCHED_FIFO at rt_priority (root); cpu: pin to this CPU; spin_us: busy-wait before a tick;
    switch_interval_us: the interpreter's GIL switch interval while the loop runs; max_catch_up: missed
    deadlines run back to back (up to this many) so the simulated plants keep wall-clock time."""

    log: Path | None = None
    duration_s: float | None = field(default=None, metadata={"min": 0.001})
    realtime: bool = False
    rt_priority: int = field(default=50, metadata={"min": 1, "max": 99})  # SCHED_FIFO's range on Linux
    cpu: int | None = field(default=None, metadata={"min": 0})  # and < os.cpu_count(): check_bounds
    spin_us: int = field(default=250, metadata={"min": 0, "max": 100_000})  # and < one tick: check_bounds
    stats_every: int = field(default=100, metadata={"min": 1})
    switch_interval_us: float = field(default=100.0, metadata={"min": 10.0})
    max_catch_up: int = field(default=50, metadata={"min": 0})


def check_finite(cfg, prefix: str = "") -> None:
    """Refuse a config holding NaN or an infinity anywhere (TOML allows ``nan`` and ``inf``), naming the
    dotted key: measured before this check, ``control.b = nan`` ran the whole loop on NaN and
    ``control.timeout_ms = nan`` died with a traceback."""
    import dataclasses
    import math

    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            check_finite(v, key + ".")
        elif isinstance(v, float) and not math.isfinite(v):
            raise UserError(f"{key}: {v} is not a finite number")
        elif isinstance(v, (tuple, list)):
            for i, x in enumerate(v):
                if isinstance(x, float) and not math.isfinite(x):
                    raise UserError(f"{key}[{i}]: {x} is not a finite number")
                if isinstance(x, (tuple, list)):
                    for j, y in enumerate(x):
                        if isinstance(y, float) and not math.isfinite(y):
                            raise UserError(f"{key}[{i}][{j}]: {y} is not a finite number")


# The longest watchdog timeout accepted (ms): the watchdog is what stops a plant when its peer is gone;
# control.timeout_ms = 1e300 used to switch it off.
MAX_TIMEOUT_MS = 10_000.0


def check_bounds(cfg) -> None:
    """Cross-field and host-dependent bounds on the values that affect safety or timing (issue 8), each
    refused with one line naming the dotted key. Per-field ranges live in the dataclasses' metadata."""
    ctl, run = getattr(cfg, "control", None), getattr(cfg, "run", None)
    if ctl is not None:
        t = getattr(ctl, "timeout_ms", None)
        if t is not None and t > MAX_TIMEOUT_MS:
            raise UserError(f"control.timeout_ms: {t:g} is above the maximum {MAX_TIMEOUT_MS:g} (the watchdog "
                            "that puts the plant safe when the peer is gone)")
    if run is not None:
        n = os.cpu_count() or 1
        try:
            allowed = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            allowed = list(range(n))
        if run.cpu is not None and run.cpu not in allowed:
            raise UserError(f"run.cpu: {run.cpu} is not a CPU this process may use (allowed: "
                            f"{', '.join(map(str, allowed))}; os.cpu_count() = {n})")
        rate = getattr(ctl, "rate_hz", None) if ctl is not None else None
        if rate and run.spin_us * 1e-6 >= 1.0 / rate:
            raise UserError(f"run.spin_us: {run.spin_us} us is not shorter than one tick ({1e6 / rate:g} us at "
                            f"control.rate_hz = {rate:g})")


def session_id(name: str) -> int:
    """The packet session id (u64) both daemons derive from the session name."""
    return int.from_bytes(hashlib.sha256(b"waveteleop:" + name.encode()).digest()[:8], "little")


def packet_key(link: LinkConfig) -> bytes | None:
    if link.insecure:
        return None
    from common.wire.packet import load_key

    return load_key(link.key_file)


def attach_run_files(log: McapLog, role: str, cfg, table: Path | None = None) -> None:
    """Store what the run used inside its log: the effective config (JSON) and the σ table file as MCAP
    attachments, and a ``run`` metadata record (role, version, session, table digest)."""
    from app.cli import version
    from common.io.config import to_dict

    log.attach("config.json", json.dumps(to_dict(cfg), indent=1, default=str).encode(), "application/json")
    meta = {"role": role, "version": version(), "session": getattr(cfg, "session", "")}
    if table is not None:
        try:
            blob = Path(table).read_bytes()
        except OSError as e:
            raise UserError(f"table {table}: {e.strerror}") from None
        log.attach("sigma_table.json", blob, "application/json")
        meta.update(table=str(table), table_sha256=hashlib.sha256(blob).hexdigest())
    log.metadata("run", meta)


def default_log_path(role: str) -> Path:
    return Path("runs") / f"{role}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.mcap"


def emulator(link: LinkConfig) -> DelayLine | None:
    if not link.emulate_delay:
        return None
    try:
        model = DelayModel.parse(link.emulate_delay)
        return DelayLine(ChannelSpec(model, link.emulate_loss), seed=link.emulate_seed, start_ns=time.monotonic_ns())
    except ValueError as e:
        raise UserError(f"link.emulate_delay: {e}") from None


def _realtime_thread(thread, priority: int) -> str:
    """Put an already running thread (the MCAP writer) under SCHED_FIFO below the loop's priority.

    Why: a SCHED_FIFO loop only lifts its own thread. With the writer left at SCHED_OTHER on 2 loaded
    cores (load average 7.5, both daemons' loops and the NFQUEUE workers real-time), a SIGKILLed slave's
    log ended 1.5 s before the kill: the writer had not been scheduled, so "bounded by flush_s" did not
    hold. The writer sleeps when its queue is empty, so this costs the loop nothing."""
    tid = getattr(thread, "native_id", None)
    if tid is None:
        return "no thread"
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        return f"SCHED_FIFO: {e}"
    return f"SCHED_FIFO {priority}"


class Reporter:
    """What a daemon tells its supervisor on stderr: one human-readable line per happening (journald shows
    them; under systemd with the syslog priority prefix ``<N>``), or with ``--json`` one JSON object per line
    (``{"event": "link_up", ...}``, and the final ``{"role": ...}`` summary) for programs such as app.pair.
    Also the sd_notify(3) readiness and status (``Type=notify`` units)."""

    def __init__(self, role: str, as_json: bool = False):
        self.role, self.as_json = role, as_json
        self.journal = bool(os.environ.get("JOURNAL_STREAM"))

    def say(self, event: str, text: str, level: int = 6, **data) -> None:
        if self.as_json:
            line = json.dumps({"event": event, "role": self.role, **data}, default=str)
        else:
            line = (f"<{level}>" if self.journal else "") + f"{self.role}: {text}"
        print(line, file=sys.stderr, flush=True)

    def status(self, text: str, ready: bool = False) -> None:
        from common.io.sdnotify import notify

        notify(("READY=1\n" if ready else "") + f"STATUS={text}")


SECURITY_EVENTS = ("peer_epoch", "second_peer", "foreign_session", "auth_fail", "replay", "stall")


def security_line(kind: str, f: dict) -> str:
    """The one stderr line for a link event (``common.proto.link``; the events are rate-limited there)."""
    counts = ", ".join(f"{k} {v}" for k, v in sorted(f.get("counts", {}).items()))
    since = f" in {f['since_ms'] / 1e3:.1f} s" if f.get("since_ms") else ""
    if kind == "peer_epoch":
        return (f"peer incarnation {f.get('epoch')} proved fresh (echoed our epoch {f.get('ours')})"
                + (f", replacing {f['previous']} (retired)" if f.get("previous") else ""))
    if kind == "second_peer":
        return (f"refused a second peer on the session ({f.get('total', 0)} packets{since}: another master or "
                "slave with the key, proving a different incarnation while ours is live)")
    if kind == "foreign_session":
        return (f"the peer {f.get('peer_epoch')} answers another incarnation ({f.get('echoes')}), not us: a second "
                "daemon of our role holds the session, or a replay")
    if kind == "auth_fail":
        return (f"{f.get('total', 0)} unauthenticated datagrams refused{since} ({counts}): a wrong key, or a "
                "foreign publisher on the session's key")
    if kind == "replay":
        return f"{f.get('total', 0)} replayed packets refused{since} ({counts})"
    if kind == "stall":
        return (f"own loop stalled {f.get('gap_ms', 0):.0f} ms (> timeout {f.get('timeout_ms', 0):g} ms): safe, "
                "then only packets sent after the peer heard us again")
    return kind


class Loop:
    """Run ``core`` at ``rate_hz`` until the duration, a signal, or ``stop()``.

    ``before_tick(now_ns)`` runs each tick after the network is drained (the master feeds probe results
    there). Logs every tick's state row on ``state_topic``, events, and every ``stats_every`` ticks the
    loop timing and the link counters.
    """

    def __init__(self, role: str, core, transport, log: McapLog, run: RunConfig, rate_hz: float,
                 emu: DelayLine | None = None, before_tick=None, reporter: Reporter | None = None):
        self.role, self.core, self.transport, self.log, self.run_cfg = role, core, transport, log, run
        self.say = reporter or Reporter(role)
        self.emu = emu
        self.before_tick = before_tick
        self.ticker = Ticker(rate_hz, spin_ns=run.spin_us * 1000, max_catch_up=run.max_catch_up)
        self.ch = logschema.open_channels(log, [f"/{role}/state", logschema.LOOP_TIMING, logschema.NET_COUNTERS,
                                                logschema.NET_CLOCK])
        # the peer's monotonic clock, from the echoed stamps (logged on /net/clock): the link's own estimate,
        # the one its packet-age gate uses
        link = getattr(core, "link", None)
        self.clock = link.clock if link is not None and hasattr(link, "clock") else ClockSync()
        self.state_ch = self.ch[f"/{role}/state"]
        self.announced = False
        self.reason = "running"

    def stop(self, reason: str = "stopped") -> None:
        self.reason = reason
        self.ticker.stop()

    def _signal(self, signum, _frame) -> None:
        self.stop(signal.Signals(signum).name)

    def run(self) -> dict:
        rt = {}
        if self.run_cfg.realtime or self.run_cfg.cpu is not None:
            rt = try_realtime(self.run_cfg.rt_priority if self.run_cfg.realtime else 0,
                              {self.run_cfg.cpu} if self.run_cfg.cpu is not None else None)
        if rt.get("policy") == "SCHED_FIFO":
            rt["logger"] = _realtime_thread(getattr(self.log, "_thread", None), max(1, rt["priority"] - 10))
        elif self.run_cfg.realtime:  # asked for and not granted: say so now, not only in the final summary
            self.say.say("realtime_refused", f"SCHED_FIFO refused ({rt.get('error', 'no permission')}): running "
                         "SCHED_OTHER; give the process CAP_SYS_NICE or run it as root", level=4, realtime=rt)
        # The logger and prober threads share the GIL with this loop. With the default 5 ms switch interval
        # a woken loop can wait up to 5 ms for a thread that holds the GIL: measured 600+ missed ticks in
        # 6 s with SCHED_FIFO. 100 us bounds that wait below the spin margin.
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(self.run_cfg.switch_interval_us * 1e-6)
        old = {s: signal.signal(s, self._signal) for s in (signal.SIGINT, signal.SIGTERM)}
        core, tr, log, emu = self.core, self.transport, self.log, self.emu
        every = max(1, self.run_cfg.stats_every)
        # stop on the clock, not on a tick count, so missed deadlines show up as missing ticks
        end_ns = None if self.run_cfg.duration_s is None else time.monotonic_ns() + int(self.run_cfg.duration_s * 1e9)
        log.event(time.monotonic_ns(), "start", role=self.role, realtime=rt, pid=os.getpid())
        self.say.say("start", f"running at {1e9 / self.ticker.period_ns:g} Hz, logging to {getattr(log, 'path', '?')}"
                     + (f", {rt['policy']}" if rt else ""), log=str(getattr(log, "path", "")))
        self.say.status(f"{self.role}: waiting for the peer", ready=True)
        now = time.monotonic_ns()
        try:
            for k, now in self.ticker.ticks():
                if end_ns is not None and now >= end_ns:
                    break
                # liveliness is a hint only (anyone on the Zenoh session can hold a token): it is logged, and
                # changes nothing. A restarted peer proves its new epoch through the authenticated echo
                # (common.proto.link); its death is the watchdog's business.
                for ev in tr.poll_liveliness(now):
                    log.event(now, "peer_alive" if ev.alive else "peer_gone", key=ev.key)
                    self.say.say("peer_alive" if ev.alive else "peer_gone",
                                 "peer session appeared" if ev.alive else "peer session gone", key=ev.key,
                                 level=6 if ev.alive else 4)
                for d in tr.poll():
                    if emu is None:
                        core.receive(d, now)
                    else:
                        emu.push(d, now)
                if emu is not None:
                    for d in emu.pop(now):
                        core.receive(d, now)
                if self.before_tick is not None:
                    self.before_tick(now)
                out = core.tick(k, now)
                tr.send(out.datagram)
                log.write(self.state_ch, now, out.state)
                for kind, fields in out.events:
                    log.event(now, kind, **fields)
                    if kind == "resume" and not self.announced:
                        # one line for supervisors (and app.pair, with --json) that teleoperation is up
                        self.say.say("link_up", "link up: teleoperating", t_ns=now)
                        self.say.status(f"{self.role}: teleoperating")
                        self.announced = True
                    elif kind == "resume":
                        self.say.say("resume", "peer packets again: resumed", t_ns=now)
                        self.say.status(f"{self.role}: teleoperating")
                    elif kind in SECURITY_EVENTS:
                        self.say.say(kind, security_line(kind, fields), level=6 if kind == "peer_epoch" else 4,
                                     t_ns=now, **fields)
                    elif kind == "safe":
                        self.say.say("safe", "safe state: no valid packet younger than "
                                     f"{self.core.rx.timeout_ns / 1e6:g} ms"
                                     if hasattr(self.core, "rx") and hasattr(self.core.rx, "timeout_ns")
                                     else "safe state: no valid packet", level=4, t_ns=now)
                        self.say.status(f"{self.role}: safe state (no valid packet)")
                if k % every == every - 1:
                    self._stats(now)
            if self.reason == "running":
                self.reason = "duration reached"
        finally:
            now = time.monotonic_ns()
            try:
                tr.send(core.bye(now))
            except Exception as e:  # noqa: BLE001 -- shutting down; the log must still close
                print(f"{self.role}: could not send bye: {e}", file=sys.stderr)
            self._stats(now)
            st = self.ticker.stats().as_dict()
            cpu = os.times()
            self.cpu = {"user_s": cpu.user, "system_s": cpu.system,
                        "cpu_fraction": (cpu.user + cpu.system) / max(st["elapsed_s"], 1e-9)}
            log.event(now, "stop", role=self.role, reason=self.reason, loop=st, counters=core.link.counters.as_dict(),
                      cpu=self.cpu)
            from common.io.sdnotify import notify

            notify("STOPPING=1")
            if not self.say.as_json:
                late = 100 * st.get("late", 0) / max(st.get("ticks", 0), 1)
                self.say.say("stop", f"stopped ({self.reason}): {st.get('ticks', 0)} ticks, {late:.2f} % a period "
                             f"late, p99 {st.get('p99_us', 0):.0f} us, {self.cpu['cpu_fraction']:.0%} of a core")
            for s, h in old.items():
                signal.signal(s, h)
            sys.setswitchinterval(old_switch)
        return {"reason": self.reason, "loop": self.ticker.stats().as_dict(), "counters": core.link.counters.as_dict(),
                "realtime": rt, "cpu": self.cpu}

    def _stats(self, now: int) -> None:
        self.log.write(self.ch[logschema.NET_CLOCK], now,
                       logschema.clock_row(now, now + self.log.wall_offset_ns, self.clock))
        self.log.write(self.ch[logschema.LOOP_TIMING], now, logschema.timing_row(now, self.ticker.stats()))
        self.log.write(self.ch[logschema.NET_COUNTERS], now,
                       logschema.counters_row(now, self.core.link.counters.as_dict(), self.log.dropped))


def add_common_arguments(p, role: str) -> None:
    """The flags both daemons take (each overrides its config key only when given)."""
    peer = "slave" if role == "master" else "master"
    p.add_argument("--config", metavar="TOML", help=f"{role} config (see deploy/{role}.toml)")
    p.add_argument("--session", help=f"session name (must match the {peer}'s)")
    p.add_argument("--listen", action="append",
                   help="Zenoh endpoint to listen on (the slave's role), e.g. udp/0.0.0.0:7447")
    p.add_argument("--connect", action="append",
                   help=f"Zenoh endpoint of the {peer} (the master's role), e.g. udp/10.0.0.2:7447")
    p.add_argument("--key-file", help="HMAC key file (hex); else $TELEOP_KEY")
    p.add_argument("--insecure", action="store_true", default=None, help="no packet authentication (loopback)")
    p.add_argument("--emulate-delay", help="in-process delay on received packets, e.g. normal:50ms,5ms")
    p.add_argument("--timeout-ms", "--timeout", dest="timeout_ms", type=duration_arg("ms", unit="ms", allow_zero=False),
                   help="watchdog: safe state after this long without a valid packet, e.g. 100ms")
    p.add_argument("--log", help="MCAP log path")
    p.add_argument("--duration", type=duration_arg(allow_zero=False), help="stop after this long, e.g. 60s or 10min")
    p.add_argument("--realtime", action="store_true", default=None, help="SCHED_FIFO (root)")
    p.add_argument("--spin-us", type=lambda t: int(round(duration_arg("us", unit="us")(t))),
                   help="busy-wait this long before each tick, e.g. 250us (default 250us)")
    p.add_argument("--print-config", action="store_true", help="print the effective config as JSON and exit")
    p.add_argument("--json", action="store_true",
                   help="status lines on stderr as JSON objects (link_up, safe, ..., the final summary)")


def load_daemon_config(cls, args, overrides: dict):
    """``cls`` from defaults, ``--config`` and the common flags plus ``overrides``; refuses non-finite
    numbers and gives the transport the session name."""
    from dataclasses import replace

    from common.io.config import load_config

    ov = {"session": args.session, "link.key_file": args.key_file, "link.insecure": args.insecure,
          "link.emulate_delay": args.emulate_delay, "control.timeout_ms": args.timeout_ms, "run.log": args.log,
          "run.duration_s": args.duration, "run.realtime": args.realtime, "run.spin_us": args.spin_us,
          "transport.listen": args.listen, "transport.connect": args.connect, **overrides}
    cfg = load_config(cls, args.config, ov)
    check_finite(cfg)
    check_bounds(cfg)
    if cfg.session != cfg.transport.session:
        try:
            cfg = replace(cfg, transport=replace(cfg.transport, session=cfg.session))
        except ValueError as e:  # measured: session = "a/b" escaped as a traceback
            raise UserError(f"session: {e}") from None
    return cfg
