"""Per-tick CPU of the control path at n axes (issue 12): a master and a slave core in one process, each tick
receive + tick + send (packet encode/decode, eq. (5), the devices, the row), against n = 1 in the same run.

The cores are the daemons' own (sans-I/O); the datagrams go through an in-memory 20-tick FIFO, so what is
measured is the control path's CPU and nothing of Zenoh or the log writer (both cost the same per tick at any
n but for the bytes). Target: n = 6 costs at most 1.2x n = 1 per tick.
"""

from __future__ import annotations

import gc
import os
import sys
import time
from collections import deque

from bench import ratio

TICKS = int(os.environ.get("BENCH_NDOF_TICKS", "4000"))
REPEAT = 3


def _pair(dof: int):
    from common.proto.link import Link
    from common.science.sim import default_scenario
    from master.core import MasterCore, MasterParams
    from master.policy import GainPolicy, PolicyParams
    from slave.core import SlaveCore, SlaveParams

    sc = default_scenario()
    d = tuple(1.0 / (i + 1) for i in range(dof)) if dof > 1 else ()
    key = bytes(range(32))
    mp = MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator, dof=dof, direction=d)
    sp = SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, dof=dof)
    ml, sl = Link(7, key, "master", dof=dof), Link(7, key, "slave", dof=dof)
    ml.candidate_epoch = sl.epoch
    m = MasterCore(mp, ml, GainPolicy(None, PolicyParams(mode="fixed", sigma=1.0)))
    s = SlaveCore(sp, sl)
    return m, s


def per_tick_us(dof: int) -> float:
    """CPU time per tick of the pair (us), the best of ``REPEAT`` runs of ``TICKS`` ticks."""
    best = float("inf")
    for _ in range(REPEAT):
        m, s = _pair(dof)
        m2s, s2m = deque(), deque()
        gc.collect()
        gc.disable()  # as the daemons run (run.gc_off)
        c0 = time.thread_time_ns()
        for k in range(TICKS):
            now = k * 1_000_000
            while s2m and s2m[0][0] <= k:
                m.receive(s2m.popleft()[1], now)
            while m2s and m2s[0][0] <= k:
                s.receive(m2s.popleft()[1], now)
            om, os_ = m.tick(k, now), s.tick(k, now)
            m2s.append((k + 20, om.datagram))
            s2m.append((k + 20, os_.datagram))
        cpu = (time.thread_time_ns() - c0) / 1e3 / TICKS / 2  # per core per tick
        gc.enable()
        assert m.link.counters["ok"] > TICKS // 2 and s.link.counters["ok"] > TICKS // 2  # it ran live
        best = min(best, cpu)
    return best


def main() -> int:
    res = {n: per_tick_us(n) for n in (1, 3, 6)}
    for n, us in res.items():
        print(f"  n = {n}: {us:6.1f} us CPU per core per tick (receive + tick + send)")
    r6 = res[6] / res[1]
    print(f"bench_ndof: {TICKS} ticks x {REPEAT}, load average {os.getloadavg()[0]:.1f}; n = 6 vs n = 1: "
          f"{ratio(res[6], res[1], 2)} (target <= 1.2x), n = 3: {ratio(res[3], res[1], 2)}"
          + ("" if r6 <= 1.2 else "  MISSED"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
