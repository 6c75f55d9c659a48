"""The daemon skeleton both roles run, parametrised by a :class:`Role`: the key, the link and core, the
in-process delay emulator, the MCAP log with its run metadata, the Zenoh session, the fixed-rate loop and
the clean close. It wires the monotonic clock, the transport, the emulator and the log to a sans-I/O core
(master.core / slave.core); no control logic lives here. Also the flags both daemons take and the
status lines they print."""

from __future__ import annotations

import errno
import gc
import hashlib
import json
import os
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Protocol

from common.errors import NoSpaceError, UserError
from common.io import logschema
from common.io.config import load_config, to_dict
from common.io.logproc import LogProcess
from common.io.mcaplog import McapLog
from common.io.rtloop import Ticker, try_realtime
from common.io.runconfig import (
    RunConfig,
    check_bounds,
    check_finite,
    default_log_path,
    emulator,
    packet_key,
)
from common.io.sdnotify import notify
from common.proto.clocksync import ClockSync
from common.proto.peer import PeerPort, TickOut
from common.science.channel import DelayLine
from common.science.device import Device
from common.units import duration_arg


def attach_run_files(log: McapLog, role: str, cfg, table: Path | None = None) -> None:
    """Store what the run used inside its log: the effective config (JSON) and the σ table file as MCAP
    attachments, and a ``run`` metadata record (role, version, session, table digest)."""
    from app.cli import version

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


def _lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT): no page of the loop's process is swapped out, and
    pages are locked as they are touched (ONFAULT), so reserved but unused memory (thread stacks) is not
    committed. Needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK; refused means unlocked, said so."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(1 | 2 | 4) != 0:
            return f"mlockall refused: {os.strerror(ctypes.get_errno())}"
    except (OSError, AttributeError) as e:
        return f"mlockall unavailable: {e}"
    return "locked (on fault)"


def _rss_kb() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)
    except (OSError, ValueError, IndexError):
        return -1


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
        notify(("READY=1\n" if ready else "") + f"STATUS={text}")


SECURITY_EVENTS = ("peer_epoch", "second_peer", "foreign_session", "auth_fail", "replay", "stall", "dof_mismatch")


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
    if kind == "dof_mismatch":
        return (f"{f.get('total', 0)} packets refused{since}: the peer's number of axes differs from our "
                f"control.dof = {f.get('ours')} (both daemons must have the same)")
    if kind == "stall":
        return (f"own loop stalled {f.get('gap_ms', 0):.0f} ms (> timeout {f.get('timeout_ms', 0):g} ms): safe, "
                "then only packets sent after the peer heard us again")
    return kind


class Core(Protocol):
    """What the loop needs from a role's sans-I/O core (master.core.MasterCore, slave.core.SlaveCore)."""

    port: PeerPort
    dev: Device  # the plant interface (common.science.device): closed when the daemon exits
    dof: int

    def receive(self, datagram: bytes, now_ns: int): ...

    def tick(self, k: int, now_ns: int) -> TickOut: ...

    def bye(self, now_ns: int) -> bytes: ...


class Side(Protocol):
    """What runs beside a role's loop (the master's prober, the slave's echo responder).

    ``topics``: the extra channels it and its core log on; ``before_tick(now_ns)``: called each tick after
    the network is drained, returns ``(topic, row)`` pairs to log; ``summary()``: added to the final JSON."""

    topics: tuple[str, ...]

    def start(self) -> None: ...

    def before_tick(self, now_ns: int) -> list[tuple[str, tuple]]: ...

    def close(self) -> None: ...

    def summary(self) -> dict: ...


class Loop:
    """Run ``core`` at ``rate_hz`` until the duration, a signal, or ``stop()``.

    ``side.before_tick(now_ns)`` runs each tick after the network is drained (the master feeds probe
    results there). Logs every tick's state row on ``/<role>/state``, the core's extra rows and events,
    and every ``stats_every`` ticks the loop timing, the link counters and the clock estimate.
    """

    def __init__(self, role: str, core: Core, transport, log: McapLog | LogProcess, run: RunConfig, rate_hz: float,
                 emu: DelayLine | None = None, side: Side | None = None, reporter: Reporter | None = None):
        self.role, self.core, self.transport, self.log, self.run_cfg = role, core, transport, log, run
        self.say = reporter or Reporter(role)
        self.emu = emu
        self.side = side
        self.link = core.port.link
        self.ticker = Ticker(rate_hz, spin_ns=run.spin_us * 1000, max_catch_up=run.max_catch_up)
        topics = [f"/{role}/state", logschema.LOOP_TIMING, logschema.NET_COUNTERS, logschema.NET_CLOCK]
        self.ch = logschema.open_channels(log, topics + [t for t in (side.topics if side else ()) if t not in topics],
                                          dof=core.dof)
        # the peer's monotonic clock, from the echoed stamps (logged on /net/clock): the link's own estimate,
        # the one its packet-age gate uses
        self.clock: ClockSync = self.link.clock
        self.state_ch = self.ch[f"/{role}/state"]
        self.notices = getattr(log, "notices", None)  # the MCAP writer's disk-full / rotation notices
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
        if isinstance(self.log, LogProcess):
            # its own process at SCHED_OTHER: it cannot take the loop's CPU, and the ring (log_ring_mb)
            # rides out being starved; a SIGKILLed daemon's writer still drains it and finishes the file
            rt["logger"] = f"process {self.log.pid}"
        elif rt.get("policy") == "SCHED_FIFO":
            rt["logger"] = _realtime_thread(getattr(self.log, "_thread", None), max(1, rt["priority"] - 10))
        elif self.run_cfg.realtime:  # asked for and not granted: say so now, not only in the final summary
            self.say.say("realtime_refused", f"SCHED_FIFO refused ({rt.get('error', 'no permission')}): running "
                         "SCHED_OTHER; give the process CAP_SYS_NICE or run it as root", level=4, realtime=rt)
        # The logger and prober threads share the GIL with this loop. With the default 5 ms switch interval
        # a woken loop can wait up to 5 ms for a thread that holds the GIL: measured 600+ missed ticks in
        # 6 s with SCHED_FIFO. 100 us bounds that wait below the spin margin.
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(self.run_cfg.switch_interval_us * 1e-6)
        if self.run_cfg.realtime:
            rt["memory"] = _lock_memory()
        # The loop makes no reference cycles (rows, floats, datagrams are freed by refcounting), so the
        # cyclic collector only costs it pauses: everything allocated so far is frozen out of its reach and
        # it is off while the loop runs; rss_kb in the stop event measures the budget this leaves.
        gc_was = gc.isenabled()
        if self.run_cfg.gc_off:
            gc.freeze()
            gc.disable()
        self.memory = {"rss_start_kb": _rss_kb()}
        old = {s: signal.signal(s, self._signal) for s in (signal.SIGINT, signal.SIGTERM)}
        core, tr, log, emu = self.core, self.transport, self.log, self.emu
        every = max(1, self.run_cfg.stats_every)
        # stop on the clock, not on a tick count, so missed deadlines show up as missing ticks
        end_ns = None if self.run_cfg.duration_s is None else time.monotonic_ns() + int(self.run_cfg.duration_s * 1e9)
        log.event(time.monotonic_ns(), "start", role=self.role, realtime=rt, pid=os.getpid())
        self.say.say("start", f"running at {1e9 / self.ticker.period_ns:g} Hz, logging to {getattr(log, 'path', '?')}"
                     + (f", {rt['policy']}" if rt.get('policy') else ""), log=str(getattr(log, "path", "")))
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
                if self.side is not None:
                    for topic, row in self.side.before_tick(now):
                        log.write(self.ch[topic], now, row)
                out = core.tick(k, now)
                tr.send(out.datagram)
                log.write(self.state_ch, now, out.state)
                for topic, row in out.rows:
                    log.write(self.ch[topic], now, row)
                for ev in out.events:
                    kind, fields = ev.kind, ev.fields()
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
                                     f"{core.port.timeout_ns / 1e6:g} ms", level=4, t_ns=now)
                        self.say.status(f"{self.role}: safe state (no valid packet)")
                if self.notices:
                    self._log_notices(now)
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
            self.memory.update(rss_end_kb=_rss_kb(), gc_off=bool(self.run_cfg.gc_off))
            log.event(now, "stop", role=self.role, reason=self.reason, loop=st, counters=self.link.counters.as_dict(),
                      cpu=self.cpu, memory=self.memory)
            notify("STOPPING=1")
            if not self.say.as_json:
                late = 100 * st.get("late", 0) / max(st.get("ticks", 0), 1)
                self.say.say("stop", f"stopped ({self.reason}): {st.get('ticks', 0)} ticks, {late:.2f} % a period "
                             f"late, p99 {st.get('p99_us', 0):.0f} us, {self.cpu['cpu_fraction']:.0%} of a core")
            for s, h in old.items():
                signal.signal(s, h)
            sys.setswitchinterval(old_switch)
            if gc_was:
                gc.enable()
        return {"reason": self.reason, "loop": self.ticker.stats().as_dict(), "counters": self.link.counters.as_dict(),
                "realtime": rt, "cpu": self.cpu, "memory": self.memory}

    def _log_notices(self, now: int) -> None:
        """One stderr line per happening of the log writer (disk full, resumed, piece rotated); the writer
        itself puts the matching events into the log once it can write."""
        while self.notices:
            kind, fields = self.notices.popleft()
            text, level = log_notice_line(kind, fields)
            self.say.say(kind, text, level=level, t_ns=now, **fields)
            if kind == "log_full":
                self.say.status(f"{self.role}: LOG NOT WRITTEN (disk full?); control continues")
            elif kind == "log_resumed":
                self.say.status(f"{self.role}: log resumed")

    def _stats(self, now: int) -> None:
        self.log.write(self.ch[logschema.NET_CLOCK], now,
                       logschema.clock_row(now, now + self.log.wall_offset_ns, self.clock))
        self.log.write(self.ch[logschema.LOOP_TIMING], now, logschema.timing_row(now, self.ticker.stats()))
        self.log.write(self.ch[logschema.NET_COUNTERS], now,
                       logschema.counters_row(now, self.link.counters.as_dict(), self.log.dropped))


def add_common_arguments(p, role: str) -> None:
    """The flags both daemons take (each overrides its config key only when given)."""
    peer = "slave" if role == "master" else "master"
    p.add_argument("--config", metavar="TOML", help=f"{role} config (see deploy/{role}.toml)")
    p.add_argument("--session", help=f"session name (must match the {peer}'s)")
    p.add_argument("--listen", action="append",
                   help="Zenoh endpoint to listen on (the slave's role), e.g. udp/0.0.0.0:7447")
    p.add_argument("--connect", action="append",
                   help=f"Zenoh endpoint of the {peer} (the master's role), e.g. udp/10.0.0.2:7447")
    p.add_argument("--zenoh-mode", choices=("peer", "client"),
                   help="peer: reach the peer directly (default); client: through a Zenoh router at --connect "
                        "(`teleop router`), e.g. --zenoh-mode client --connect tls/ROUTER:7447")
    p.add_argument("--key-file", help="HMAC key file (hex); else $TELEOP_KEY")
    p.add_argument("--insecure", action="store_true", default=None, help="no packet authentication (loopback)")
    p.add_argument("--emulate-delay", help="in-process delay on received packets, e.g. normal:50ms,5ms")
    p.add_argument("--timeout-ms", "--timeout", dest="timeout_ms", type=duration_arg("ms", unit="ms", allow_zero=False),
                   help="watchdog: safe state after this long without a valid packet, e.g. 100ms")
    p.add_argument("--dof", type=int, help="number of axes of the wave channel and the device (control.dof; "
                   "both daemons the same)")
    p.add_argument("--device", choices=("sim", "zenoh", "replay", "arm"),
                   help="the plant the core drives (device.kind): the built-in simulation, an external process over "
                        "Zenoh (`teleop device`, a driver, ROS 2 via the Zenoh bridge), a recorded operator (master), "
                        "an arm model (slave)")
    p.add_argument("--log", help="MCAP log path")
    p.add_argument("--log-max-s", type=duration_arg(allow_zero=False),
                   help="start a new log piece after this long, e.g. 10min (run.log_max_s; default 600 s)")
    p.add_argument("--log-max-mb", type=float, help="start a new log piece at this size, MB (run.log_max_mb)")
    p.add_argument("--log-keep", type=int, help="keep only the newest N finished pieces (run.log_keep; 0: all)")
    p.add_argument("--duration", type=duration_arg(allow_zero=False), help="stop after this long, e.g. 60s or 10min")
    p.add_argument("--realtime", action="store_true", default=None, help="SCHED_FIFO (root)")
    p.add_argument("--spin-us", type=lambda t: int(round(duration_arg("us", unit="us")(t))),
                   help="busy-wait at most this long before each tick (the margin adapts to the wake-up "
                        "lateness below it), e.g. 250us (default 250us)")
    p.add_argument("--print-config", action="store_true", help="print the effective config as JSON and exit")
    p.add_argument("--json", action="store_true",
                   help="status lines on stderr as JSON objects (link_up, safe, ..., the final summary)")


def load_daemon_config(cls, args, overrides: dict):
    """``cls`` from defaults, ``--config`` and the common flags plus ``overrides``; refuses non-finite
    numbers and gives the transport the session name."""
    ov = {"session": args.session, "link.key_file": args.key_file, "link.insecure": args.insecure,
          "link.emulate_delay": args.emulate_delay, "control.timeout_ms": args.timeout_ms, "run.log": args.log,
          "control.dof": getattr(args, "dof", None), "device.kind": getattr(args, "device", None),
          "run.log_max_s": args.log_max_s, "run.log_max_mb": args.log_max_mb, "run.log_keep": args.log_keep,
          "run.duration_s": args.duration, "run.realtime": args.realtime, "run.spin_us": args.spin_us,
          "transport.listen": args.listen, "transport.connect": args.connect,
          "transport.mode": getattr(args, "zenoh_mode", None), **overrides}
    cfg = load_config(cls, args.config, ov)
    check_finite(cfg)
    check_bounds(cfg)
    if cfg.session != cfg.transport.session:
        try:
            cfg = replace(cfg, transport=replace(cfg.transport, session=cfg.session))
        except ValueError as e:  # measured: session = "a/b" escaped as a traceback
            raise UserError(f"session: {e}") from None
    return cfg


class Role(Protocol):
    """A daemon role for :func:`run_daemon`: its name (``master``/``slave``), how to build its core from
    its config and key, what runs beside its loop, and the gain table file it uses (None)."""

    name: str

    def build_core(self, cfg, key: bytes | None) -> Core: ...

    def open_side(self, cfg, core: Core) -> Side: ...

    def table(self, cfg) -> Path | None: ...


def open_log(path: Path, role: str, run: RunConfig) -> McapLog | LogProcess:
    """The daemon's MCAP log with the run's piece, retention and free-space settings (``RunConfig``): the
    writer in its own process (``run.log_process``, the default) or a thread of this one."""
    mb = 1_000_000
    kw = {"max_bytes": int(run.log_max_mb * mb) if run.log_max_mb else None, "max_s": run.log_max_s,
          "keep": run.log_keep, "min_free_bytes": int(run.log_min_free_mb * mb)}
    if run.log_process:
        return LogProcess(path, profile=f"waveteleop-{role}", ring_mb=run.log_ring_mb, **kw)
    return McapLog(path, profile=f"waveteleop-{role}", **kw)


def log_notice_line(kind: str, f: dict) -> tuple[str, int]:
    """The stderr line (and syslog level) for a notice of the MCAP writer (``McapLog.notices``)."""
    if kind == "log_full":
        free = f.get("free_bytes")
        return (f"log write failed ({f.get('error')}; {free if free is not None else '?'} bytes free) on "
                f"{f.get('path')}: control continues, log records are dropped and counted until it can be written "
                f"again (retrying every {f.get('retry_s', 1):g} s)", 3)
    if kind == "log_resumed":
        return (f"log resumed on {f.get('path')} after {f.get('full_s', 0):.1f} s: {f.get('dropped', 0)} records "
                "dropped meanwhile", 5)
    if kind == "log_rotated":
        gone = f.get("deleted") or []
        return (f"log piece {f.get('previous')} finished, continuing in {f.get('path')}"
                + (f"; deleted {', '.join(gone)} (run.log_keep)" if gone else ""), 6)
    return f"log: {f.get('error', kind)}", 3


def run_daemon(role: Role, cfg, as_json: bool = False) -> int:
    """The one daemon skeleton: key -> core -> emulator -> side (prober/echo; refused before any log
    exists) -> log with its run files -> Zenoh session -> loop -> close (the side, then the log, then the
    device), and with ``as_json`` the final summary on stderr."""
    from common.io.transport import ZenohTransport  # zenoh is imported only by a daemon that runs

    key = packet_key(cfg.link)
    core = role.build_core(cfg, key)
    try:
        emu = emulator(cfg.link)
        log_path = Path(cfg.run.log) if cfg.run.log else default_log_path(role.name)
        try:
            log_path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            if e.errno in (errno.ENOSPC, errno.EDQUOT):
                raise NoSpaceError(f"log {log_path}: cannot create {log_path.parent}: {e.strerror}") from None
            raise
        side = role.open_side(cfg, core)
        try:
            log = open_log(log_path, role.name, cfg.run)
        except BaseException:
            side.close()
            raise
        try:
            log.metadata("config", {k: json.dumps(v, default=str) for k, v in to_dict(cfg).items()})
            attach_run_files(log, role.name, cfg, table=role.table(cfg))
            with ZenohTransport(cfg.transport, role.name) as tr:
                side.start()
                res = Loop(role.name, core, tr, log, cfg.run, cfg.control.rate_hz, emu, side,
                           Reporter(role.name, as_json)).run()
        finally:
            side.close()
            log.close()
            say = Reporter(role.name, as_json)
            while log.notices:  # what the writer said while finishing (a disk still full at close)
                kind, fields = log.notices.popleft()
                say.say(kind, log_notice_line(kind, fields)[0], level=3, **fields)
        res.update(side.summary())
        res["log_pieces"] = [str(p) for p in log.pieces]
        res["log_dropped"] = log.dropped
        res["log_drop_causes"] = log.drop_causes
        if as_json:
            print(json.dumps({"role": role.name, "log": str(log_path), **res}, default=str), file=sys.stderr)
        return 0
    finally:
        core.dev.close()  # the device (a Zenoh session, a file) is released whatever happened


def print_config(cfg) -> int:
    """``--print-config``: the effective config as JSON on stdout."""
    print(json.dumps(to_dict(cfg), indent=1, default=str))
    return 0
