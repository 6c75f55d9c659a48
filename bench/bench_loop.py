"""Loop timing and CPU at 1 kHz: our Ticker vs a bare time.sleep loop and a bare sleep+spin loop, same run.

Lateness = how late each tick starts after its absolute deadline t0 + k*period (us). A "miss" is a tick
started a full period or more late (or skipped). CPU = process CPU time / wall time of the loop (a
share of one core; the loops do no work, so it is the cost of sleeping and spinning). The Ticker runs
twice: with the fixed 250 us spin margin (``adaptive=False``, the old behaviour) and with the adaptive
margin (the default, common/io/rtloop.py). Ratios: the Ticker's p99 over the bare sleep+spin floor's
p99 (clamped to the 1 us resolution), and the adaptive Ticker's CPU over the fixed one's. A last line
runs the Ticker while an McapLog logger thread encodes 3 channels per tick (the logger's GIL use).
Each loop runs in its own thread, so the timer slack the Ticker sets does not leak into the bare loops;
as root that thread runs under SCHED_FIFO, as the daemons' loops do.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time

import numpy as np

from bench import ratio

RATE = 1000
N = int(os.environ.get("BENCH_LOOP_TICKS", "3000"))
PERIOD = 1_000_000
SPIN = 250_000
# As root the loops run under SCHED_FIFO 50, as the daemons do (``teleop demo``); BENCH_LOOP_RT=0: not.
REALTIME = os.geteuid() == 0 and os.environ.get("BENCH_LOOP_RT", "1") != "0"


def _stats(late_ns: np.ndarray, skipped: int = 0) -> dict:
    us = late_ns / 1000
    miss = (int((late_ns >= PERIOD).sum()) + skipped) / (len(late_ns) + skipped)
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
            "max": float(us.max()), "miss": miss}


def _timed(fn, *args, **kw) -> dict:
    """Run ``fn`` in a fresh thread; adds its CPU share (thread CPU time / wall time)."""
    box: dict = {}

    def body():
        if REALTIME:  # this thread only (Linux: pid 0 is the calling thread), as the daemons' loops run
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        c0, w0 = time.thread_time(), time.monotonic()
        box["r"] = fn(*args, **kw)
        box["r"]["cpu"] = (time.thread_time() - c0) / (time.monotonic() - w0)

    th = threading.Thread(target=body)
    th.start()
    th.join()
    return box["r"]


def bare(spin_ns: int = 0) -> dict:
    """A bare loop to absolute deadlines: ``time.sleep`` to the deadline (``spin_ns`` 0), or to ``spin_ns``
    (ns) before it and then busy-wait (the sleep+spin floor)."""
    clock = time.monotonic_ns
    late = np.zeros(N, np.int64)
    t0 = clock()
    for k in range(N):
        d = t0 + k * PERIOD
        r = d - clock()
        if r > spin_ns:
            time.sleep((r - spin_ns) / 1e9)
        while spin_ns and clock() < d:
            pass
        late[k] = clock() - d
    return _stats(late)


def ticker(with_log: bool = False, adaptive: bool = True) -> dict:
    from common.io.rtloop import Ticker

    log = chs = None
    tmp = None
    if with_log:
        from common.io import logschema
        from common.io.mcaplog import McapLog

        tmp = tempfile.TemporaryDirectory()
        log = McapLog(os.path.join(tmp.name, "b.mcap"))
        chs = logschema.open_channels(log)
        ms, dl, nc = chs["/master/state"], chs["/master/delay"], chs["/net/counters"]
        row_s = logschema.row("/master/state", t_ns=1, x=0.5)
        row_d = logschema.row("/master/delay", t_ns=1)
        row_c = logschema.counters_row(1, {"ok": 1})
    t = Ticker(RATE, spin_ns=SPIN, adaptive=adaptive)
    late = []
    for k, now in t.ticks(N):
        late.append(now - (t.t0_ns + k * PERIOD))
        if log is not None:
            log.write(ms, now, row_s)
            log.write(dl, now, row_d)
            log.write(nc, now, row_c)
    st = t.stats()
    if log is not None:
        log.close()
        tmp.cleanup()
    out = _stats(np.asarray(late, np.int64), st.overruns)
    out["ticker_p99"] = st.p99_us
    out["spin"], out["spun"] = st.spin_us, st.spun_us
    return out


def _line(name: str, s: dict) -> str:
    extra = f"  margin {s['spin']:4.0f} us, busy-wait {s['spun']:4.0f} us/tick" if "spin" in s else ""
    return (f"  {name:<30} p50 {s['p50']:7.1f} us  p99 {s['p99']:7.1f} us  max {s['max']:8.1f} us  "
            f"miss {100 * s['miss']:5.2f} %  CPU {100 * s['cpu']:5.1f} %{extra}")


def main() -> int:
    res = {"bare time.sleep": _timed(bare), "bare sleep+spin 250 (floor)": _timed(bare, SPIN),
           "Ticker fixed 250 us spin": _timed(ticker, adaptive=False), "Ticker adaptive spin": _timed(ticker),
           "Ticker adaptive + McapLog 3ch": _timed(ticker, with_log=True)}
    for name, s in res.items():
        print(_line(name, s))
    floor = max(res["bare sleep+spin 250 (floor)"]["p99"], 1.0)
    fixed, ad = res["Ticker fixed 250 us spin"], res["Ticker adaptive spin"]
    pol = "SCHED_FIFO" if REALTIME else "SCHED_OTHER"
    logged = res["Ticker adaptive + McapLog 3ch"]["p99"]
    print(f"bench_loop: {N} ticks at {RATE} Hz, {pol}, load average {os.getloadavg()[0]:.1f}; "
          f"Ticker p99 fixed {fixed['p99']:.1f} / adaptive "
          f"{ad['p99']:.1f} us vs floor {floor:.1f} us: {ratio(fixed['p99'], floor)} / {ratio(ad['p99'], floor)}, "
          f"with logger {ratio(logged, floor)}; CPU adaptive vs fixed {100 * ad['cpu']:.1f} vs "
          f"{100 * fixed['cpu']:.1f} %: {ratio(ad['cpu'], fixed['cpu'], 2)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
