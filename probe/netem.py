"""Delay injector for one direction of one interface: ``tc netem`` where the kernel has it, else NFQUEUE.

``with Injector(ns, dev, NetemSpec(delay_ms=50, jitter_ms=10, loss=0.01)) as inj: ...; inj.set(spec)``

Backends:

* ``netem``: ``tc qdisc ... netem`` on the device (egress) or on an IFB device fed by an ingress
  mirred redirect (ingress). Command building is pure (:func:`tc_commands`) and unit-tested.
* ``nfqueue``: an iptables ``mangle`` rule sends every IPv4 packet of the device and direction
  (``POSTROUTING -o dev`` for egress, ``PREROUTING -i dev`` for ingress) to an NFQUEUE; a worker
  subprocess inside the namespace (``netfilterqueue``) holds each packet for its drawn delay and
  then accepts it, drops it (loss) or also re-sends a copy through a raw socket (duplicate, the
  copy is marked so it skips the queue). By default packets are not accepted late but dropped
  at once and their bytes re-sent through the (marked) raw socket at the due time:
  - ingress: the kernel timestamps a received packet at the device, before PREROUTING, so an
    accepted-late packet would look on time to every receiver that reads kernel timestamps
    (iputils ping, our probers). Re-sent ingress packets arrive via ``lo`` (addresses unchanged).
  - egress: a packet held inside the sender's stack still counts against TCP Small Queues, which
    throttles a TCP sender to a few packets per RTT (measured: 1.1 MB/s at 10 ms RTT, the same
    trap as netem on the sending host); re-sent, the original is freed at once, as on a real path.
  ``Injector(..., reinject=False)`` accepts egress packets late instead. The worker runs at the
  lowest real-time priority (SCHED_FIFO 1) when allowed. Packets are released FIFO by default (a packet
  is never released before the one queued ahead of it, as on a real path); ``reorder=True`` releases
  in due-time order, so i.i.d. jitter reorders them as bare netem does. The worker is driven over a
  JSON-lines control pipe: ``set`` changes the delay law while running, ``stats`` reads the counters.

Delay law (:class:`DelayModel`, pure): constant ``delay_ms`` plus jitter of standard deviation
``jitter_ms`` truncated at 0 -- by default the simulator's correlated process
(``common.science.channel.SmoothJitter``, time constant ``jitter_tau_ms``), FIFO; ``reorder=True`` draws it
i.i.d. per packet (netem's own law); or trace replay -- the one-way delay is RTT/2 of the trace
interpolated at the elapsed wall time since the spec was set (looping; a lost sample drops the
packets of its interval), plus the jitter if given. Bernoulli loss and duplication on top. Real netem
gets a ``pfifo`` child qdisc when FIFO is asked for, which stops its jitter from reordering.

Removal is clean: the jump rule goes first (no new packets queued), then the worker drains the
queue, accepts everything it still holds, unbinds and exits, then the chain is deleted.
:func:`clear` removes leftovers of a crashed run. :class:`Partition` cuts a device both ways.
"""

from __future__ import annotations

import atexit
import heapq
import json
import math
import os
import random
import re
import secrets
import select
import shlex
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass

import numpy as np

CHAIN_PREFIX = "WTQ"
PART_PREFIX = "WTPART"
DUP_MARK = 0x5754  # packets re-sent by the worker carry this fwmark and skip the queue
DIRECTIONS = ("egress", "ingress")


class InjectorError(RuntimeError):
    """The injector could not be installed or controlled; the message says which command failed."""


# ---------------------------------------------------------------- spec and parsing


def parse_ms(text: str) -> float:
    """'50ms', '0.05s', '500us', '50' (ms) -> milliseconds (``common.units``: one grammar for every command)."""
    from common.units import parse_duration

    return parse_duration(text, default_unit="ms") * 1e3


def parse_fraction(text: str) -> float:
    """'1%' or '0.01' -> 0.01 (``common.units.parse_loss``: a bare number is a fraction, as everywhere)."""
    from common.units import parse_loss

    return parse_loss(text)


@dataclass(frozen=True)
class NetemSpec:
    """One direction's impairment. Fractions in [0, 1]; times in ms; ``trace`` a canonical CSV path."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    duplicate: float = 0.0
    trace: str | None = None
    reorder: bool = False
    jitter_tau_ms: float = 500.0
    trace_hold: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.jitter_tau_ms) and 0 < self.jitter_tau_ms <= 600_000):
            raise ValueError(f"jitter_tau_ms must be within 0..600000 ms, got {self.jitter_tau_ms}")
        for k in ("delay_ms", "jitter_ms"):
            v = getattr(self, k)
            if not (math.isfinite(v) and 0 <= v <= 60_000):
                raise ValueError(f"{k} must be within 0..60000 ms, got {v}")
        for k in ("loss", "duplicate"):
            v = getattr(self, k)
            if not 0 <= v <= 1:
                raise ValueError(f"{k} must be a fraction in [0, 1], got {v}")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> NetemSpec:
        unknown = set(d) - {"delay_ms", "jitter_ms", "loss", "duplicate", "trace", "reorder", "jitter_tau_ms",
                            "trace_hold"}
        if unknown:
            raise ValueError(f"unknown spec keys: {sorted(unknown)}")
        return cls(**d)


class DelayModel:
    """Pure delay law. ``decide(now_ns)`` -> list of delays in ns, one per copy to release:
    ``[]`` drop, ``[d]`` deliver after d, ``[d, d2]`` deliver and duplicate."""

    def __init__(self, spec: NetemSpec, t0_ns: int, rng: random.Random | None = None,
                 trace: tuple[np.ndarray, np.ndarray] | None = None):
        self.spec = spec
        self.t0_ns = t0_ns
        self.rng = rng or random.Random()
        self.trace = trace
        self._last_due_ns = 0
        self._jitter = None
        if spec.jitter_ms > 0 and not spec.reorder:
            from common.science.channel import SmoothJitter

            self._jitter = SmoothJitter(spec.jitter_tau_ms / 1e3,
                                        np.random.default_rng(self.rng.getrandbits(64)))
        if spec.trace and trace is None:
            from common.wire.trace import load_trace

            tr = load_trace(spec.trace)
            self.trace = (np.asarray(tr.t_s, float), np.asarray(tr.rtt_ms, float))
        if self.trace is not None:
            t, r = self.trace
            if len(t) == 0:
                raise ValueError("empty trace")
            # The loop period: last time plus one median step, so the last sample gets its interval.
            step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
            self._period = float(t[-1] - t[0]) + step
            self._t = t - t[0]

    def base_ms(self, now_ns: int) -> float:
        """The mean one-way delay at ``now_ns`` (NaN: this interval of the trace is a loss)."""
        if self.trace is None:
            return self.spec.delay_ms
        tau = ((now_ns - self.t0_ns) / 1e9) % self._period
        i = int(np.searchsorted(self._t, tau, side="right")) - 1
        i = max(i, 0)
        r = self.trace[1]
        if self.spec.trace_hold or math.isnan(r[i]) or i + 1 >= len(r) or math.isnan(r[i + 1]):
            return float(r[i]) / 2  # a lost sample drops its interval; the last one is held
        f = (tau - self._t[i]) / max(self._t[i + 1] - self._t[i], 1e-9)
        return float(r[i] + (r[i + 1] - r[i]) * min(max(f, 0.0), 1.0)) / 2  # interpolated, as the simulator

    def one(self, now_ns: int) -> float | None:
        base = self.base_ms(now_ns)
        if math.isnan(base):
            return None
        j = self.spec.jitter_ms
        if j > 0:
            d = base + j * self._jitter.next(now_ns / 1e9) if self._jitter is not None else self.rng.gauss(base, j)
        else:
            d = base
        d_ns = max(d, 0.0) * 1e6
        if not self.spec.reorder:
            # FIFO: never due before the packet queued ahead of this one
            d_ns = max(d_ns, self._last_due_ns - now_ns)
            self._last_due_ns = now_ns + int(d_ns)
        return d_ns

    def decide(self, now_ns: int) -> list[float]:
        s = self.spec
        if s.loss > 0 and self.rng.random() < s.loss:
            return []
        d = self.one(now_ns)
        if d is None:
            return []
        if s.duplicate > 0 and self.rng.random() < s.duplicate:
            d2 = self.one(now_ns)
            return [d] if d2 is None else [d, d2]
        return [d]


# ---------------------------------------------------------------- tc netem backend (command building)


def netem_args(spec: NetemSpec) -> list[str]:
    """The ``netem ...`` option list for a constant/jitter spec (trace replay is NFQUEUE-only)."""
    if spec.trace:
        raise InjectorError("trace replay needs the nfqueue backend")
    args = ["netem", "limit", "100000", "delay", f"{spec.delay_ms:g}ms"]
    if spec.jitter_ms > 0:
        args += [f"{spec.jitter_ms:g}ms", "distribution", "normal"]
    if spec.loss > 0:
        args += ["loss", f"{spec.loss * 100:g}%"]
    if spec.duplicate > 0:
        args += ["duplicate", f"{spec.duplicate * 100:g}%"]
    return args


def ifb_name(dev: str) -> str:
    return ("ifb" + re.sub(r"[^A-Za-z0-9]", "", dev))[:15]


def tc_commands(dev: str, direction: str, spec: NetemSpec, action: str = "add") -> list[list[str]]:
    """The commands that install (``add``), retune (``change``) or remove (``del``) netem."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be egress or ingress, not {direction!r}")
    if action not in ("add", "change", "del"):
        raise ValueError(action)
    # netem's own queue (tfifo) sorts by send time, so its jitter reorders; a pfifo child keeps FIFO
    # order (netem documentation, "reordering"), which is what a real path does
    fifo = [] if spec.reorder or spec.jitter_ms == 0 else None
    if direction == "egress":
        if action == "del":
            return [["tc", "qdisc", "del", "dev", dev, "root"]]
        cmds = [["tc", "qdisc", action, "dev", dev, "root", "handle", "1:", *netem_args(spec)]]
        if fifo is None and action == "add":
            cmds.append(["tc", "qdisc", "add", "dev", dev, "parent", "1:1", "pfifo", "limit", "100000"])
        return cmds
    ifb = ifb_name(dev)
    if action == "del":
        return [["tc", "qdisc", "del", "dev", dev, "ingress"], ["ip", "link", "del", ifb]]
    if action == "change":
        return [["tc", "qdisc", "change", "dev", ifb, "root", "handle", "1:", *netem_args(spec)]]
    child = ([["tc", "qdisc", "add", "dev", ifb, "parent", "1:1", "pfifo", "limit", "100000"]]
             if fifo is None else [])
    return [
        ["ip", "link", "add", ifb, "type", "ifb"],
        ["ip", "link", "set", ifb, "up"],
        ["tc", "qdisc", "add", "dev", dev, "handle", "ffff:", "ingress"],
        ["tc", "filter", "add", "dev", dev, "parent", "ffff:", "protocol", "all", "matchall",
         "action", "mirred", "egress", "redirect", "dev", ifb],
        ["tc", "qdisc", "add", "dev", ifb, "root", "handle", "1:", *netem_args(spec)],
        *child,
    ]


# ---------------------------------------------------------------- iptables rules (command building)


def nfqueue_rules(dev: str, direction: str, queue: int, chain: str
                  ) -> tuple[list[list[str]], list[list[str]]]:
    """(install, remove) iptables commands for the NFQUEUE backend."""
    hook, flag = ("POSTROUTING", "-o") if direction == "egress" else ("PREROUTING", "-i")
    ipt = ["iptables", "-w", "5", "-t", "mangle"]
    install = [
        [*ipt, "-N", chain],
        [*ipt, "-A", chain, "-m", "mark", "--mark", f"{DUP_MARK:#x}", "-j", "RETURN"],
        [*ipt, "-A", chain, "-j", "NFQUEUE", "--queue-num", str(queue)],
        [*ipt, "-I", hook, "1", flag, dev, "-j", chain],
    ]
    remove = [
        [*ipt, "-D", hook, flag, dev, "-j", chain],
        [*ipt, "-F", chain],
        [*ipt, "-X", chain],
    ]
    return install, remove


def _prefix(netns: str | None) -> list[str]:
    return ["ip", "netns", "exec", netns] if netns else []


def _run(netns: str | None, cmd: list[str], check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([*_prefix(netns), *cmd], capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise InjectorError(f"{'[' + netns + '] ' if netns else ''}{shlex.join(cmd)}: {r.stderr.strip()}")
    return r


def netem_available(netns: str | None, dev: str) -> tuple[bool, str]:
    """Does ``tc`` accept a netem qdisc on ``dev``? (Tries one and removes it.)"""
    r = _run(netns, ["tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", "0ms"], check=False)
    if r.returncode == 0:
        _run(netns, ["tc", "qdisc", "del", "dev", dev, "root"], check=False)
        return True, ""
    return False, r.stderr.strip()


# ---------------------------------------------------------------- the injector


_LIVE: set = set()  # strong refs: an unreferenced injector must still be stopped at exit


@atexit.register
def _stop_live() -> None:
    # A forgotten injector would leave its rule behind, and a queue nobody reads drops everything.
    for inj in list(_LIVE):
        try:
            inj.stop()
        except Exception:
            pass


class Injector:
    """Impair one direction of ``dev`` inside ``netns`` (None: the current namespace).

    ``backend``: 'auto' (netem if the kernel accepts it, else nfqueue), 'netem' or 'nfqueue'.
    Use as a context manager or call start()/stop(). ``set(spec)`` retunes it while running;
    ``stats()`` returns the counters (nfqueue backend: seen, delayed, dropped, duplicated, held,
    release lateness percentiles in microseconds).
    """

    def __init__(self, netns: str | None, dev: str, spec: NetemSpec, direction: str = "egress",
                 backend: str = "auto", seed: int | None = None, reinject: bool = True):
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be egress or ingress, not {direction!r}")
        if backend not in ("auto", "netem", "nfqueue"):
            raise ValueError(f"backend must be auto, netem or nfqueue, not {backend!r}")
        self.netns, self.dev, self.spec, self.direction = netns, dev, spec, direction
        self.requested_backend = backend
        self.backend: str | None = None
        self.seed = seed
        # nfqueue: re-send held packets through a raw socket (True) or accept them late (False, egress
        # only; ingress always re-sends). See the module docstring for why re-sending is the default.
        self.reinject = reinject or direction == "ingress"
        self._proc: subprocess.Popen | None = None
        self._remove: list[list[str]] = []
        self._lock = threading.Lock()
        self.final_stats: dict | None = None
        self.worker_pid: int | None = None  # nfqueue backend: the worker's pid (inside the namespace)
        self.sched: str | None = None  # worker's scheduling class: "fifo" (real-time) or "other"
        self.t0_ns: int | None = None  # monotonic time the current spec (and its trace clock) started
        self.queue: int | None = None
        self.chain: str | None = None

    # -- lifecycle
    def start(self) -> Injector:
        if self.backend is not None:
            raise InjectorError("injector already started")
        want = self.requested_backend
        if want == "auto":
            ok, _why = (False, "trace") if self.spec.trace else netem_available(self.netns, self.dev)
            want = "netem" if ok else "nfqueue"
        if want == "netem":
            self._start_netem()
        else:
            self._start_nfqueue()
        self.backend = want
        _LIVE.add(self)
        return self

    def _start_netem(self) -> None:
        done = []
        try:
            for cmd in tc_commands(self.dev, self.direction, self.spec, "add"):
                _run(self.netns, cmd)
                done.append(cmd)
        except InjectorError:
            for cmd in tc_commands(self.dev, self.direction, self.spec, "del"):
                _run(self.netns, cmd, check=False)
            raise
        self._remove = tc_commands(self.dev, self.direction, self.spec, "del")

    def _start_nfqueue(self) -> None:
        try:
            import netfilterqueue  # noqa: F401  (fail here, clearly, not in the worker)
        except ImportError:
            raise InjectorError("the nfqueue backend needs the netfilterqueue package "
                                "(pip install '.[netem]'; Debian libnetfilter-queue-dev)") from None
        last = ""
        for _attempt in range(3):
            queue = 1000 + secrets.randbelow(60000)
            chain = f"{CHAIN_PREFIX}{queue}{self.direction[0].upper()}"
            cmd = [*_prefix(self.netns), sys.executable, "-c",
                   "from probe.netem import worker_main; worker_main()",
                   str(queue), json.dumps(self.spec.to_json()),
                   str(self.seed if self.seed is not None else -1),
                   "1" if self.reinject else "0"]
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, bufsize=1)
            hello = self._readline(proc, 10.0)
            if hello.get("ready"):
                self._proc = proc
                self.worker_pid = int(hello["pid"])
                self.t0_ns = int(hello["t0_ns"])
                self.sched = hello.get("sched")
                self.queue, self.chain = queue, chain
                break
            proc.kill()
            _out, err = proc.communicate(timeout=5)
            last = hello.get("error") or err.strip() or "worker exited"
        else:
            raise InjectorError(f"NFQUEUE worker failed to start: {last}")
        install, remove = nfqueue_rules(self.dev, self.direction, queue, chain)
        self._remove = remove
        try:
            for cmd in install:
                _run(self.netns, cmd)
        except InjectorError:
            self._teardown()
            raise

    @staticmethod
    def _readline(proc: subprocess.Popen, timeout: float) -> dict:
        assert proc.stdout is not None
        r, _, _ = select.select([proc.stdout], [], [], timeout)
        if not r:
            return {"error": "timeout waiting for the worker"}
        line = proc.stdout.readline()
        if not line:
            return {"error": "worker closed its pipe"}
        try:
            return json.loads(line)
        except ValueError:
            return {"error": f"bad worker reply {line!r}"}

    def _call(self, msg: dict, timeout: float = 10.0) -> dict:
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                raise InjectorError("NFQUEUE worker is not running")
            assert self._proc.stdin is not None
            self._proc.stdin.write(json.dumps(msg) + "\n")
            self._proc.stdin.flush()
            rep = self._readline(self._proc, timeout)
        if "error" in rep:
            raise InjectorError(rep["error"])
        return rep

    def set(self, spec: NetemSpec) -> None:
        """Change the impairment while running (takes effect for packets arriving from now on)."""
        if self.backend == "netem":
            for cmd in tc_commands(self.dev, self.direction, spec, "change"):
                _run(self.netns, cmd)
        elif self.backend == "nfqueue":
            self.t0_ns = int(self._call({"op": "set", "spec": spec.to_json()})["t0_ns"])
        else:
            raise InjectorError("injector not started")
        self.spec = spec

    def stats(self) -> dict:
        if self.backend == "nfqueue":
            return self._call({"op": "stats"})
        if self.backend == "netem":
            dev = self.dev if self.direction == "egress" else ifb_name(self.dev)
            r = _run(self.netns, ["tc", "-s", "qdisc", "show", "dev", dev], check=False)
            return {"backend": "netem", "tc": r.stdout}
        return dict(self.final_stats or {})

    def _teardown(self) -> dict:
        final: dict = {}
        first = self._remove[:1] if self.backend == "nfqueue" or self._proc else []
        for cmd in first:  # stop queueing new packets before the worker lets go
            _run(self.netns, cmd, check=False)
        if self._proc is not None:
            try:
                if self._proc.poll() is None:
                    final = self._call({"op": "stop"}, timeout=15.0)
            except (InjectorError, OSError, ValueError):
                pass
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5)
            for f in (self._proc.stdin, self._proc.stdout, self._proc.stderr):
                if f:
                    f.close()
            self._proc = None
        for cmd in self._remove[len(first):]:
            _run(self.netns, cmd, check=False)
        self._remove = []
        return final

    def stop(self) -> dict:
        """Remove the impairment; returns the final counters (nfqueue)."""
        if self.backend is None and self._proc is None:
            return dict(self.final_stats or {})
        self.final_stats = self._teardown()
        self.backend = None
        _LIVE.discard(self)
        return self.final_stats

    def __enter__(self) -> Injector:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def clear(netns: str | None, dev: str | None = None) -> list[str]:
    """Remove every injector/partition chain (ours by name prefix) and netem qdisc left on ``dev``
    (all devices' chains if ``dev`` is None). Returns what was removed."""
    removed = []
    for table, prefix in (("mangle", CHAIN_PREFIX), ("filter", PART_PREFIX)):
        ipt = ["iptables", "-w", "5", "-t", table]
        r = _run(netns, [*ipt, "-S"], check=False)
        chains = set()
        for line in r.stdout.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] == "-A" and "-j" in parts:
                target = parts[parts.index("-j") + 1]
                if target.startswith(prefix) and not parts[1].startswith(prefix):
                    if dev is None or dev in parts:
                        _run(netns, [*ipt, "-D", *parts[1:]], check=False)
                        chains.add(target)
            if dev is None and len(parts) == 2 and parts[0] == "-N" and parts[1].startswith(prefix):
                chains.add(parts[1])
        for ch in sorted(chains):
            _run(netns, [*ipt, "-F", ch], check=False)
            if _run(netns, [*ipt, "-X", ch], check=False).returncode == 0:
                removed.append(f"{table}/{ch}")
    if dev:
        for d in (dev, ifb_name(dev)):
            r = _run(netns, ["tc", "qdisc", "show", "dev", d], check=False)
            if "netem" in r.stdout:
                _run(netns, ["tc", "qdisc", "del", "dev", d, "root"], check=False)
                removed.append(f"netem on {d}")
        r = _run(netns, ["tc", "qdisc", "show", "dev", dev, "ingress"], check=False)
        if "ffff:" in r.stdout:
            _run(netns, ["tc", "qdisc", "del", "dev", dev, "ingress"], check=False)
            _run(netns, ["ip", "link", "del", ifb_name(dev)], check=False)
            removed.append(f"ingress redirect on {dev}")
    return removed


class Partition:
    """Drop all IPv4 traffic in and out of ``dev`` (iptables filter DROP both ways) until removed.
    ``with Partition(ns, dev): ...`` or ``p = Partition(ns, dev).apply(); ...; p.remove()``."""

    def __init__(self, netns: str | None, dev: str):
        self.netns, self.dev = netns, dev
        self.chain = f"{PART_PREFIX}{secrets.token_hex(3)}"
        ipt = ["iptables", "-w", "5"]
        self._install = [
            [*ipt, "-N", self.chain],
            [*ipt, "-A", self.chain, "-j", "DROP"],
            [*ipt, "-I", "INPUT", "1", "-i", dev, "-j", self.chain],
            [*ipt, "-I", "OUTPUT", "1", "-o", dev, "-j", self.chain],
            [*ipt, "-I", "FORWARD", "1", "-i", dev, "-j", self.chain],
            [*ipt, "-I", "FORWARD", "1", "-o", dev, "-j", self.chain],
        ]
        self._remove = [
            [*ipt, "-D", "INPUT", "-i", dev, "-j", self.chain],
            [*ipt, "-D", "OUTPUT", "-o", dev, "-j", self.chain],
            [*ipt, "-D", "FORWARD", "-i", dev, "-j", self.chain],
            [*ipt, "-D", "FORWARD", "-o", dev, "-j", self.chain],
            [*ipt, "-F", self.chain],
            [*ipt, "-X", self.chain],
        ]
        self.active = False

    def apply(self) -> Partition:
        try:
            for cmd in self._install:
                _run(self.netns, cmd)
        except InjectorError:
            self.remove()
            raise
        self.active = True
        return self

    def remove(self) -> None:
        for cmd in self._remove:
            _run(self.netns, cmd, check=False)
        self.active = False

    def __enter__(self) -> Partition:
        return self.apply()

    def __exit__(self, *exc) -> None:
        self.remove()


# ---------------------------------------------------------------- the NFQUEUE worker (subprocess)


_ACCEPT, _REINJECT, _DUP = 0, 1, 2


class _Worker:
    """Runs inside the namespace. Single-threaded: one select loop over the queue fd and stdin.
    ``reinject`` (ingress): packets are re-sent through a raw socket at their due time instead of
    accepted, because the kernel stamps a received packet at the device, before PREROUTING."""

    LATE_KEEP = 200_000

    def __init__(self, queue: int, spec: NetemSpec, seed: int, reinject: bool = False):
        import socket
        import warnings

        from netfilterqueue import NetfilterQueue

        self.rng = random.Random(None if seed < 0 else seed)
        self.model = DelayModel(spec, time.monotonic_ns(), self.rng)
        self.heap: list = []
        self.n = 0
        self.c = {"seen": 0, "passed": 0, "delayed": 0, "dropped": 0, "duplicated": 0, "max_held": 0,
                  "dup_errors": 0, "reinject_errors": 0}
        self.reinject = reinject
        self.late = np.zeros(self.LATE_KEEP, np.int64)  # release lateness ring, ns
        self.late_n = 0
        # Wake-up compensation: the timer fires ~0.1-2 ms late on a loaded VM, even for SCHED_FIFO.
        # Sleep until (due - comp), comp = median of recent measured oversleeps (clamped to 2 ms),
        # so the median release error is ~0 instead of one wake-up latency.
        self.comp = 0
        self.oversleep: list[int] = []
        self.nfq = NetfilterQueue()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # rcvbuf clamp warning: harmless, the bigger queue matters
            self.nfq.bind(queue, self._on_packet, max_len=65536)
        self.raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
        self.raw.setsockopt(socket.SOL_SOCKET, socket.SO_MARK, DUP_MARK)
        self.socket_mod = socket

    def _on_packet(self, pkt) -> None:
        now = time.monotonic_ns()
        self.c["seen"] += 1
        delays = self.model.decide(now)
        if not delays:
            pkt.drop()
            self.c["dropped"] += 1
            return
        heap = self.heap
        if self.reinject or len(delays) > 1:
            payload = pkt.get_payload()
            for d in delays[1:]:
                self.n += 1
                heapq.heappush(heap, (now + int(d), self.n, _DUP, payload))
        self.n += 1
        if self.reinject:
            # Ingress: consume the original now and re-send its bytes at the due time, so the
            # packet is received (and kernel-timestamped, as ping and our probers read it) late.
            pkt.drop()
            heapq.heappush(heap, (now + int(delays[0]), self.n, _REINJECT, payload))
        else:
            heapq.heappush(heap, (now + int(delays[0]), self.n, _ACCEPT, pkt))
        if len(heap) > self.c["max_held"]:
            self.c["max_held"] = len(heap)

    def _send_raw(self, data: bytes) -> bool:
        try:
            self.raw.sendto(data, (self.socket_mod.inet_ntoa(data[16:20]), 0))
            return True
        except (OSError, IndexError):
            return False

    def _release(self, now: int, everything: bool = False) -> None:
        heap = self.heap
        now += self.comp
        while heap and (everything or heap[0][0] <= now):
            due, _, kind, item = heapq.heappop(heap)
            if kind == _DUP:
                ok = self._send_raw(item)
                self.c["duplicated" if ok else "dup_errors"] += 1
                continue
            if kind == _ACCEPT:
                item.accept()
            elif not self._send_raw(item):
                self.c["reinject_errors"] += 1
                continue
            self.c["delayed"] += 1
            if not everything:
                self.late[self.late_n % self.LATE_KEEP] = time.monotonic_ns() - due
                self.late_n += 1

    def _learn(self, over_ns: int) -> None:
        self.oversleep.append(over_ns)
        if len(self.oversleep) >= 64:
            self.comp = int(min(max(float(np.median(self.oversleep)), 0.0), 2e6))
            self.oversleep = self.oversleep[-32:]

    def stats(self) -> dict:
        n = min(self.late_n, self.LATE_KEEP)
        d = dict(self.c, held=len(self.heap), spec=self.model.spec.to_json())
        if n:
            lat = self.late[:n] / 1e3
            # signed release error (actual - due); p99 and max of its magnitude
            d["lateness_us"] = {"p50": float(np.percentile(lat, 50)),
                                "p99": float(np.percentile(np.abs(lat), 99)),
                                "max": float(np.abs(lat).max()), "n": int(n)}
            d["wake_comp_us"] = self.comp / 1e3
        return d

    def _control(self, line: str) -> bool:
        """Handle one control message; False means stop."""
        try:
            msg = json.loads(line)
            op = msg.get("op")
            if op == "set":
                spec = NetemSpec.from_json(msg["spec"])
                self.model = DelayModel(spec, time.monotonic_ns(), self.rng)
                self._reply({"ok": True, "t0_ns": self.model.t0_ns})
            elif op == "stats":
                self._reply(self.stats())
            elif op == "stop":
                return False
            else:
                self._reply({"error": f"unknown op {op!r}"})
        except Exception as e:  # a bad control line must not take the link down
            self._reply({"error": f"{type(e).__name__}: {e}"})
        return True

    @staticmethod
    def _reply(d: dict) -> None:
        sys.stdout.write(json.dumps(d) + "\n")
        sys.stdout.flush()

    def loop(self) -> None:
        qfd = self.nfq.get_fd()
        os.set_blocking(0, False)
        buf = ""
        running = True
        while running:
            now = time.monotonic_ns()
            self._release(now)
            target = self.heap[0][0] - self.comp if self.heap else None
            t = time.monotonic_ns()
            timeout = 0.5 if target is None else max((target - t) / 1e9, 0.0)
            r, _, _ = select.select([qfd, 0], [], [], timeout)
            if not r and target is not None and target > t:
                self._learn(time.monotonic_ns() - target)
            if qfd in r:
                self.nfq.run(block=False)
            if 0 in r:
                chunk = os.read(0, 65536).decode()
                if not chunk:
                    break  # parent gone: release everything and leave
                buf += chunk
                while "\n" in buf and running:
                    line, buf = buf.split("\n", 1)
                    running = self._control(line)
        self.nfq.run(block=False)  # the jump rule is gone: take what is still queued in the kernel
        self._release(0, everything=True)
        final = self.stats()
        self.nfq.unbind()
        self._reply(final)


def worker_main() -> None:
    """Entry point of the worker subprocess: argv = queue, spec JSON, seed, reinject (0/1)."""
    queue, spec_json, seed = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    reinject = len(sys.argv) > 4 and sys.argv[4] == "1"
    try:
        w = _Worker(queue, NetemSpec.from_json(json.loads(spec_json)), seed, reinject)
    except Exception as e:
        _Worker._reply({"error": f"{type(e).__name__}: {e}"})
        return
    _tune_latency()
    _Worker._reply({"ready": True, "queue": queue, "pid": os.getpid(), "t0_ns": w.model.t0_ns,
                    "sched": "fifo" if os.sched_getscheduler(0) == os.SCHED_FIFO else "other"})
    w.loop()


def _tune_latency() -> None:
    """Best effort: release deadlines are what this process exists for, so wake it promptly."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK: 1 us instead of 50 us
    except (OSError, AttributeError):
        pass
    # The lowest real-time priority: on a loaded machine CFS let releases slip by milliseconds. The
    # worker sleeps in select between deadlines and the kernel's RT throttling (sched_rt_runtime_us)
    # caps it below a full CPU, so it cannot take the machine. Opt out: WAVETELEOP_NETEM_NO_RT=1.
    if not os.environ.get("WAVETELEOP_NETEM_NO_RT"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            return
        except (OSError, AttributeError):
            pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -10)
    except OSError:
        pass

