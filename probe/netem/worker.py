"""The NFQUEUE worker subprocess: holds each queued packet for its drawn delay (:class:`NetemDelay`),
then accepts it, drops it (loss) or re-sends it through a raw socket at the due time (see
:mod:`probe.netem.injector` for why), FIFO unless ``reorder``. Driven over a JSON-lines control pipe:
``set`` changes the delay law while running, ``stats`` reads the counters."""

from __future__ import annotations

import heapq
import json
import os
import random
import select
import sys
import time

import numpy as np

from probe.netem.commands import DUP_MARK
from probe.netem.spec import NetemDelay, NetemSpec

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
        self.model = NetemDelay(spec, time.monotonic_ns(), self.rng)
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
                self.model = NetemDelay(spec, time.monotonic_ns(), self.rng)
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

