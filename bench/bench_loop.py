"""Loop timing at 1 kHz: our Ticker vs a bare time.sleep loop and a bare sleep+spin loop, same run.

Lateness = how late each tick starts after its absolute deadline t0 + k*period (us). A "miss" is a tick
started a full period or more late (or skipped). The ratio is the Ticker's p99 over the bare sleep+spin
floor's p99 (1.0x = no overhead from our accounting). A fourth line runs the Ticker while an McapLog logger
thread encodes 3 channels per tick, to show what the logger's GIL use costs the loop.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

import numpy as np

RATE = 1000
N = int(os.environ.get("BENCH_LOOP_TICKS", "3000"))
PERIOD = 1_000_000
SPIN = 250_000


def _stats(late_ns: np.ndarray, skipped: int = 0) -> dict:
    us = late_ns / 1000
    miss = (int((late_ns >= PERIOD).sum()) + skipped) / (len(late_ns) + skipped)
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
            "max": float(us.max()), "miss": miss}


def bare_sleep() -> dict:
    clock = time.monotonic_ns
    late = np.zeros(N, np.int64)
    t0 = clock()
    for k in range(N):
        d = t0 + k * PERIOD
        r = d - clock()
        if r > 0:
            time.sleep(r / 1e9)
        late[k] = clock() - d
    return _stats(late)


def bare_spin() -> dict:
    clock = time.monotonic_ns
    late = np.zeros(N, np.int64)
    t0 = clock()
    for k in range(N):
        d = t0 + k * PERIOD
        r = d - clock()
        if r > SPIN:
            time.sleep((r - SPIN) / 1e9)
        while clock() < d:
            pass
        late[k] = clock() - d
    return _stats(late)


def ticker(with_log: bool = False) -> dict:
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
    t = Ticker(RATE, spin_ns=SPIN)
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
    return out


def _line(name: str, s: dict) -> str:
    return (f"  {name:<26} p50 {s['p50']:7.1f} us  p99 {s['p99']:7.1f} us  max {s['max']:8.1f} us  "
            f"miss {100 * s['miss']:5.2f} %")


def main() -> int:
    res = {"bare time.sleep": bare_sleep(), "bare sleep+spin (floor)": bare_spin(), "Ticker": ticker(),
           "Ticker + McapLog 3 ch": ticker(with_log=True)}
    for name, s in res.items():
        print(_line(name, s))
    floor = max(res["bare sleep+spin (floor)"]["p99"], 1.0)
    r_log = res["Ticker + McapLog 3 ch"]["p99"] / floor
    print(f"bench_loop: {N} ticks at {RATE} Hz; Ticker p99 {res['Ticker']['p99']:.1f} us vs floor "
          f"{floor:.1f} us, with logger x{r_log:.1f}; ratio {res['Ticker']['p99'] / floor:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
