"""The fault tests' own log readers, on synthetic rows (no daemons)."""

from __future__ import annotations

import numpy as np

from tests.integration.faultlib import tick_lateness_us

P = 1_000_000


def test_tick_lateness_follows_the_tickers_catch_up_and_skips():
    """The Ticker's rules (common.io.rtloop): up to 50 periods behind, missed deadlines run back to back;
    beyond, they are skipped and the next tick is on time again."""
    t, seq, k = [], [], 0
    t0 = 7 * P + 123

    def tick(late_ns: int) -> None:
        t.append(t0 + k * P + late_ns)
        seq.append(len(seq))

    for _ in range(100):
        tick(2000)
        k += 1
    for j in range(12):  # 10 ms late, caught up one period per tick
        tick(max(10 * P - j * P, 0) + 2000)
        k += 1
    tick(130 * P + 2000)  # a 130 ms stall: this tick 130 ms late, then 130 deadlines skipped
    k += 131
    for _ in range(50):
        tick(2000)
        k += 1
    st = np.array(list(zip(t, seq, strict=True)), dtype=[("t_ns", "<u8"), ("seq", "<u8")])
    late = tick_lateness_us(st)
    assert np.allclose(late[:100], 0.0)
    assert np.allclose(late[100:111], np.arange(10, -1, -1) * 1000.0)
    assert late[112] == 130_000.0 and np.allclose(late[113:], 0.0)
