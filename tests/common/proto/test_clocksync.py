"""common.proto.clocksync: the peer clock's offset and the round trip from synthetic echo exchanges with a
known offset: exact over symmetric paths, within half the RTT over asymmetric ones, the least-queued
sample of the window trusted, impossible stamps refused."""

from __future__ import annotations

import pytest

from common.proto.clocksync import ClockSync

MS = 1_000_000
OFFSET = 5_000_000_123  # the peer's monotonic clock runs 5 s ahead of ours (another boot)


def exchange(cs: ClockSync, t1: int, there: int, back: int, dwell: int = 300_000) -> bool:
    """We send at ``t1`` (our clock); it takes ``there`` ns to the peer, sits ``dwell`` ns, and ``back`` ns
    returns. The peer stamps its reply on its own clock (t3)."""
    t3 = t1 + there + dwell + OFFSET
    return cs.update(t1, t3, dwell, t1 + there + dwell + back)


def test_a_symmetric_path_gives_the_offset_exactly():
    cs = ClockSync()
    assert not cs.valid and cs.offset_ns == 0 and cs.rtt_ns == 0
    assert exchange(cs, 10 * MS, 20 * MS, 20 * MS)
    assert cs.valid and cs.offset_ns == OFFSET and cs.rtt_ns == 40 * MS and cs.uncertainty_ns == 20 * MS
    assert cs.to_local(10 * MS + OFFSET) == 10 * MS


def test_asymmetry_costs_at_most_half_the_rtt():
    for there, back in ((5 * MS, 45 * MS), (45 * MS, 5 * MS), (0, 50 * MS)):
        cs = ClockSync()
        exchange(cs, 10 * MS, there, back)
        err = cs.offset_ns - OFFSET
        assert err == (there - back) // 2 and abs(err) <= cs.uncertainty_ns


def test_the_least_queued_sample_of_the_window_is_trusted():
    cs = ClockSync(window=4)
    exchange(cs, 10 * MS, 20 * MS, 20 * MS)  # clean
    for i in range(3):  # queued one way: longer and asymmetric
        exchange(cs, (20 + i) * MS, 60 * MS, 20 * MS)
    assert cs.offset_ns == OFFSET and cs.rtt_ns == 40 * MS
    exchange(cs, 30 * MS, 50 * MS, 20 * MS)  # the clean one leaves the window: the best left is taken
    assert cs.rtt_ns == 70 * MS and cs.offset_ns == OFFSET + 15 * MS and cs.samples == 5


def test_impossible_stamps_change_nothing():
    cs = ClockSync()
    exchange(cs, 10 * MS, 20 * MS, 20 * MS)
    assert not cs.update(10 * MS, OFFSET, 0, 5 * MS)  # received before it was sent
    assert not cs.update(0, OFFSET, 0, 5 * MS)  # no send stamp
    assert not cs.update(10 * MS, OFFSET, -1, 50 * MS)  # negative dwell
    assert cs.rejected == 3 and cs.samples == 1 and cs.offset_ns == OFFSET
    cs.reset()  # a new peer incarnation: its clock may be another
    assert not cs.valid and cs.offset_ns == 0
    with pytest.raises(ValueError):
        ClockSync(window=0)


@pytest.mark.parametrize("window", [1, 3, 64])
def test_the_minimum_is_the_windows_brute_force_minimum(window):
    """The O(1) monotonic queue keeps exactly the minimum RTT of the last ``window`` samples (ties included:
    the newest of equal RTTs is the one trusted), and its offset."""
    import random

    rng = random.Random(window)
    cs, rtts, offs = ClockSync(window=window), [], []
    for k in range(2000):
        t1 = (k + 1) * MS
        rtt = rng.choice([20, 20, 21, 25, 40, 90]) * MS
        dwell = rng.randrange(0, 2 * MS)
        up = rng.randrange(0, rtt + 1)  # an asymmetric path: each sample sees another offset
        assert cs.update(t1, t1 + up + OFFSET + dwell, dwell, t1 + rtt + dwell)
        rtts.append(rtt)
        offs.append((2 * up + 2 * OFFSET - rtt) // 2)  # RFC 5905 on these stamps
        last = rtts[-window:]
        j = len(rtts) - 1 - last[::-1].index(min(last))  # the newest sample with the window's minimum RTT
        assert (cs.rtt_ns, cs.offset_ns) == (rtts[j], offs[j]), k
        assert abs(cs.offset_ns - OFFSET) <= cs.uncertainty_ns
