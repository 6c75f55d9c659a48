"""Both daemons and the prober at 1 kHz on this machine: quiet, then with two CPU hogs, against a floor
measured in the same run.

As root: two network namespaces, 20 ms one-way delay injected on the link, UDP-echo probing at 20 Hz,
SCHED_FIFO (what `teleop demo` does); otherwise loopback with emulated delay.

1. Floor: a bare ``Ticker`` (no work) in its own process, with the daemons' scheduling (SCHED_FIFO when
   root), measured by the same lateness histogram as the daemons' loops (1 us bins, so its p99 is
   >= 1 us and a ratio to it is meaningful) and its CPU share.
1b. Transport floor: per role a process with the same Ticker and scheduling and the daemons'
   ``ZenohTransport`` (loopback), each tick one poll and one packet-sized datagram and nothing else --
   what Zenoh and the clock cost without the controller -- and the same through a raw UDP socket. The
   daemons' CPU is printed against it, with the controller's share (the daemon minus the floor).
2. Quiet: per daemon the miss rate (ticks run a period or more late, plus skipped), p50/p99/max
   lateness and CPU share of a core (the loop process, steady state: ``CpuSampler``; the helper
   processes -- MCAP writer, prober, echo responder -- beside it), with ratios to the floor. Targets:
   <= 0.1 % missed, <= 25 % CPU. The load average before each run is printed: other jobs on the
   machine decide how quiet "quiet" is.
3. Contention: the same run while two CPU-bound hog processes at normal priority (SCHED_OTHER, nice 0)
   keep both cores busy; the hogs end themselves after the run's length (bounded even if this process
   dies) and are killed when it ends. Per daemon: missed ticks (target <= 0.5 %), p99 (<= 1 ms), the
   longest stall (the largest tick lateness: <= 10 ms) and the share of the peer's packets, sent after
   link-up, that the link accepted (>= 90 %); ratios to the quiet run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from app.pair import RT, run_pair
from bench import ratio
from common.io.mcaplog import read_log
from common.wire.packet import size

DURATION = float(os.environ.get("BENCH_DAEMON_S", "10"))
FLOOR_TICKS = 5000
HOGS = 2

_FLOOR = """
import json, os, sys, time
from common.io.rtloop import Ticker, try_realtime
rt = try_realtime(50) if sys.argv[1] == "1" else {}
t = Ticker(1000)
c0, w0 = os.times(), time.monotonic()
for _ in t.ticks(int(sys.argv[2])):
    pass
c1, w1 = os.times(), time.monotonic()
st = t.stats().as_dict()
st["cpu_fraction"] = (c1.user + c1.system - c0.user - c0.system) / (w1 - w0)
st["policy"] = rt.get("policy", "SCHED_OTHER")
print(json.dumps(st))
"""

# The transport floor: one process per role doing what a daemon's loop does minus the controller -- the
# daemons' Ticker and scheduling, their ZenohTransport (udp/ with its tcp/ sibling, loopback), each tick a
# poll and one datagram of the n = 1 packet's size -- so its CPU is what Zenoh and the clock cost alone.
_ZFLOOR = """
import json, os, sys, time
from common.io.rtloop import Ticker, try_realtime
from common.io.transport import TransportConfig, ZenohTransport
from common.wire.packet import size
role, port, ticks, kind = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[5]
if kind == "zenoh":
    ep = (f"udp/127.0.0.1:{port}",)
    cfg = TransportConfig(session="zfloor", **({"listen": ep} if role == "slave" else {"connect": ep}))
    tr = ZenohTransport(cfg, role)
else:  # a raw UDP socket with the same two calls, for comparison
    import socket
    class Raw:
        def __init__(self):
            self.s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.s.bind(("127.0.0.1", port + (role == "master")))
            self.s.setblocking(False)
            self.peer = ("127.0.0.1", port + (role == "slave"))
        def poll(self):
            out = []
            while True:
                try:
                    out.append(self.s.recv(2048))
                except BlockingIOError:
                    return out
        def send(self, d):
            try:
                self.s.sendto(d, self.peer)
            except OSError:
                pass
        def close(self):
            self.s.close()
    tr = Raw()
rt = try_realtime(50) if sys.argv[4] == "1" else {}
payload = bytes(size(1))
t = Ticker(1000)
got, c0 = 0, None
deadline = time.monotonic() + 20
for k, now in t.ticks():
    n = len(tr.poll())
    got += n
    tr.send(payload)
    if c0 is None and (got or time.monotonic() > deadline):
        c0, w0, k0, got = os.times(), time.monotonic(), k, 0
    elif c0 is not None and k - k0 >= ticks:
        break
c1, w1 = os.times(), time.monotonic()
for _ in range(200):  # keep sending until the peer has measured too
    tr.send(payload)
    time.sleep(0.001)
print(json.dumps({"cpu_fraction": (c1.user + c1.system - c0.user - c0.system) / (w1 - w0), "received": got,
                  "ticks": ticks, "policy": rt.get("policy", "SCHED_OTHER")}))
tr.close()
"""

_HOG = "import time\nend = time.monotonic() + float({s})\nwhile time.monotonic() < end:\n    pass\n"


def floor(realtime: bool) -> dict:
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", _FLOOR, "1" if realtime else "0", str(FLOOR_TICKS)],
                         capture_output=True, text=True, timeout=120, cwd=root,
                         env={**os.environ, "PYTHONPATH": str(root)})
    if out.returncode != 0:
        raise RuntimeError(f"floor loop failed: {out.stderr.strip()[-300:]}")
    return json.loads(out.stdout)


def transport_floor(realtime: bool, ticks: int = FLOOR_TICKS, kind: str = "zenoh") -> dict:
    """CPU share of each role's transport floor (``_ZFLOOR``; ``kind`` "zenoh" or "raw" UDP), both processes
    at once on loopback."""
    import socket

    root = Path(__file__).resolve().parents[1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as so:  # a free UDP port (tcp/ sibling: same number)
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    procs = {r: subprocess.Popen([sys.executable, "-c", _ZFLOOR, r, str(port), str(ticks), "1" if realtime else "0",
                                  kind],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=root, env=env)
             for r in ("slave", "master")}
    out = {}
    for r, p in procs.items():
        try:
            so, se = p.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            p.kill()
            so, se = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"transport floor ({r}) failed: {se.strip()[-300:]}")
        out[r] = json.loads(so)
    return out


def start_hogs(n: int, seconds: float) -> list[subprocess.Popen]:
    """``n`` busy-loop processes at normal priority that exit by themselves after ``seconds``."""
    def normal():  # the bench may itself run under SCHED_FIFO: the hogs must not
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    return [subprocess.Popen([sys.executable, "-c", _HOG.format(s=seconds)], preexec_fn=normal)
            for _ in range(n)]


def stop_hogs(hogs: list[subprocess.Popen]) -> None:
    for h in hogs:
        if h.poll() is None:
            h.kill()
        h.wait()


_HZ = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) of a live process; NaN if it is gone."""
    try:
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / _HZ
    except (OSError, IndexError, ValueError):
        return float("nan")


def _children(pid: int) -> list[int]:
    out = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as fh:
                out += [int(c) for c in fh.read().split()]
    except OSError:
        pass
    return out + [g for c in out for g in _children(c)]


class CpuSampler:
    """Steady-state CPU share of each daemon's loop process and of its helper processes (MCAP writer,
    prober, echo responder), from /proc over the teleoperation window: from 1 s after link-up to 0.5 s
    before the end. (The stop event's cpu_fraction divides the whole process's CPU, imports and start-up
    included, by the loop's run time, which overstates a 10 s run.)"""

    def __init__(self, duration: float):
        self.duration, self.out, self._t = duration, {}, None

    def during(self, ctx) -> None:
        import threading

        pids = {"master": ctx.master.pid, "slave": ctx.slave.pid}

        def sample():
            time.sleep(1.0)
            a = {r: (_cpu_s(p), {c: _cpu_s(c) for c in _children(p)}, time.monotonic()) for r, p in pids.items()}
            time.sleep(max(0.5, self.duration - 1.5))
            for r, p in pids.items():
                own0, kids0, t0 = a[r]
                dt = time.monotonic() - t0
                kids = sum(_cpu_s(c) - v for c, v in kids0.items())
                self.out[r] = {"loop": (_cpu_s(p) - own0) / dt, "helpers": kids / dt, "n_helpers": len(kids0)}

        self._t = threading.Thread(target=sample, daemon=True)
        self._t.start()

    def join(self) -> None:
        if self._t is not None:
            self._t.join(timeout=self.duration + 5)


def _window(log, topic: str, t_up: int):
    tab = log.channels[topic]
    return tab[tab["t_ns"].astype(np.int64) >= t_up]


def analyse(res) -> dict:
    """Per role: loop statistics, CPU share, and the packets of the peer accepted after link-up."""
    t_up = res.t_up_ns or 0
    logs = {r: read_log(p) for r, p in (("master", res.master_log), ("slave", res.slave_log))}
    counters = {r: _window(logs[r], "/net/counters", t_up) for r in logs}
    out = {}
    for role, log in logs.items():
        stop = [e for e in log.events if e.get("kind") == "stop"][-1]
        lp, cpu = stop["loop"], stop.get("cpu", {})
        st = _window(log, f"/{role}/state", t_up)
        span = (int(st["t_ns"][-1]) - int(st["t_ns"][0])) / 1e9
        gaps = np.diff(st["t_ns"].astype(np.int64))
        peer = "slave" if role == "master" else "master"
        mine, theirs = counters[role], counters[peer]
        rx = int(mine["rx_ok"][-1]) - int(mine["rx_ok"][0])
        # the peer's sent count at the times of our first and last rows (the rows are 100 ticks apart and
        # the two daemons' are not aligned; CLOCK_MONOTONIC is shared by the namespaces)
        t_me = mine["t_ns"].astype(np.int64)[[0, -1]].astype(float)
        tx_at = np.interp(t_me, theirs["t_ns"].astype(np.int64).astype(float), theirs["tx"].astype(float))
        tx = float(tx_at[1] - tx_at[0])
        out[role] = {
            "ticks": int(st.shape[0]), "span": span,
            "miss": (lp.get("late", 0) + lp["overruns"]) / max(lp["ticks"] + lp["overruns"], 1),
            "p50": lp["p50_us"], "p99": lp["p99_us"], "max": lp["max_us"], "spun": lp.get("spun_us", float("nan")),
            "gap_ms": float(gaps.max()) / 1e6 if gaps.size else float("nan"),
            "cpu": cpu.get("cpu_fraction", float("nan")), "used": rx / tx if tx > 0 else float("nan"),
        }
    return out


def main() -> int:
    root = Path(__file__).resolve().parents[1]
    realtime = os.geteuid() == 0 and bool(RT)
    fl = floor(realtime)
    print(f"floor (load average {os.getloadavg()[0]:.1f}): bare Ticker alone, {FLOOR_TICKS} ticks at 1 kHz, "
          f"{fl['policy']}: miss {100 * (fl['late'] + fl['overruns']) / max(fl['ticks'] + fl['overruns'], 1):.2f} %, "
          f"p50 {fl['p50_us']:.0f} us, "
          f"p99 {fl['p99_us']:.0f} us, max {fl['max_us']:.0f} us, spin margin {fl['spin_us']:.0f} us "
          f"(busy-wait {fl['spun_us']:.0f} us/tick), CPU {100 * fl['cpu_fraction']:.1f} % of a core")
    zf, raw = transport_floor(realtime), transport_floor(realtime, kind="raw")
    print(f"transport floor (load average {os.getloadavg()[0]:.1f}): per role a Ticker + ZenohTransport (udp/, "
          f"loopback), each tick one poll and one {size(1)} B datagram, no controller, {FLOOR_TICKS} ticks: "
          + ", ".join(f"{r} CPU {100 * z['cpu_fraction']:.1f} % of a core ({z['received']} received; a raw UDP "
                      f"socket instead: {100 * raw[r]['cpu_fraction']:.1f} %, "
                      f"{ratio(z['cpu_fraction'], raw[r]['cpu_fraction'])})" for r, z in zf.items())
          + "; what a 25 % budget leaves the controller: "
          + ", ".join(f"{r} {100 * (0.25 - z['cpu_fraction']):.1f} %" for r, z in zf.items()))
    runs = {}
    rc = 0
    for label in ("quiet", "contention"):
        load = os.getloadavg()[0]  # other jobs on the machine: the "quiet" run is only as quiet as they let it
        hogs = start_hogs(HOGS, DURATION + 60) if label == "contention" else []
        try:
            with tempfile.TemporaryDirectory() as d:
                cs = CpuSampler(DURATION)
                res = run_pair(Path(d) / "run", root / "master" / "table_default.json", DURATION, delay_ms=20,
                               step_to_ms=None, jitter_frac=0.1, during=cs.during)
                cs.join()
                if res.returncodes != {"master": 0, "slave": 0} or res.t_up_ns is None:
                    print(f"{label}: daemon pair failed: {res.returncodes}")
                    rc = 1
                    continue
                runs[label] = analyse(res)
                for role, c in cs.out.items():
                    runs[label][role].update(cpu=c["loop"], helpers=c["helpers"], n_helpers=c["n_helpers"])
        finally:
            stop_hogs(hogs)
        print(f"{label}: load average {load:.1f} before, mode {res.mode}, {DURATION:g} s of teleoperation, "
              f"20 ms one-way, probe "
              f"{'udp 20 Hz' if res.mode == 'netns' else 'in-band'}"
              + (f", {HOGS} CPU hogs at normal priority, realtime {'on' if realtime else 'off'}"
                 if label == "contention" else ""))
        for role, m in runs[label].items():
            line = (f"  {label} {role}: {m['ticks']} ticks in {m['span']:.2f} s ({m['ticks'] / m['span']:.1f} Hz), "
                    f"miss {100 * m['miss']:.2f} %, p50 {m['p50']:.0f} us, p99 {m['p99']:.0f} us, "
                    f"max {m['max']:.0f} us, busy-wait {m['spun']:.0f} us/tick, CPU {100 * m['cpu']:.0f} % of a core "
                    f"(+ {100 * m.get('helpers', float('nan')):.0f} % in {m.get('n_helpers', '?')} helper processes), "
                    f"packets used {100 * m['used']:.1f} %; ")
            if label == "quiet":
                line += (f"p99 vs floor {ratio(m['p99'], fl['p99_us'])}, "
                         f"CPU vs floor {ratio(m['cpu'], fl['cpu_fraction'])}, "
                         f"vs transport floor {ratio(m['cpu'], zf[role]['cpu_fraction'])} "
                         f"(the controller's share {100 * (m['cpu'] - zf[role]['cpu_fraction']):.0f} % of a core); "
                         f"targets: miss <= 0.1 % {'met' if m['miss'] <= 0.001 else 'MISSED'}, "
                         f"CPU <= 25 % {'met' if m['cpu'] <= 0.25 else 'MISSED'}")
            else:
                q = runs.get("quiet", {}).get(role)
                if q is not None:
                    line += f"p99 vs quiet {ratio(m['p99'], q['p99'])}, max vs quiet {ratio(m['max'], q['max'])}; "
                ok = {"miss <= 0.5 %": m["miss"] <= 0.005, "p99 <= 1 ms": m["p99"] <= 1000,
                      "stall <= 10 ms": m["max"] <= 10_000, "used >= 90 %": m["used"] >= 0.9}
                line += "targets: " + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in ok.items())
            print(line)
        time.sleep(1.0)  # let the namespaces' teardown settle before the next pair
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
