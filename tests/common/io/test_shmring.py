"""The shared-memory SPSC ring (common.io.shmring): records round-trip in order across the wrap, a record
that does not fit is refused whole, and the file is removed by its creator."""

from __future__ import annotations

import os
import random

import pytest

from common.io.shmring import ShmRing


def test_records_round_trip_in_order_across_the_wrap():
    prod = ShmRing(257)
    cons = ShmRing(name=prod.name)
    rng = random.Random(3)
    sent, got = [], []
    for i in range(5000):
        rec = bytes([i % 251]) * rng.randrange(0, 60)
        if prod.put(rec):
            sent.append(rec)
        if rng.random() < 0.3:
            got += cons.take()
    got += cons.take()
    assert got == sent and len(sent) > 1000 and prod.used == 0
    cons.close()
    prod.close()
    assert not os.path.exists(prod.name)


def test_a_full_ring_refuses_whole_records():
    r = ShmRing(64)
    assert r.put(b"x" * 30) and not r.put(b"y" * 31)  # 34 + 35 > 64: refused, nothing half-written
    assert r.put(b"z" * 26)  # 34 + 30 = 64 fits exactly
    assert r.take() == [b"x" * 30, b"z" * 26]
    r.close()


def test_stats_are_shared_and_capacity_is_read_from_the_header():
    prod = ShmRing(1000)
    cons = ShmRing(name=prod.name)
    assert cons.capacity == 1000
    cons.set_stats((1, 2, 3, 4, 5))
    assert prod.stats() == (1, 2, 3, 4, 5)
    cons.close()
    prod.close()


def test_capacity_must_hold_something():
    with pytest.raises(ValueError):
        ShmRing(10)


def _rss_kb_of(path: str) -> int:
    """Rss (kB) of this process's mappings of ``path`` (/proc/self/smaps)."""
    total, inside = 0, False
    with open("/proc/self/smaps") as fh:
        for line in fh:
            head = line.split()
            if "-" in head[0] and len(head) >= 5 and ":" in head[3]:  # a mapping's header line
                inside = head[-1] == path
            elif inside and line.startswith("Rss:"):
                total += int(head[1])
    return total


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="needs /proc/self/smaps (Linux)")
def test_both_ends_hold_the_whole_ring_from_the_start():
    """Prefaulted: the loop takes no page fault in the ring and RSS does not creep up while it first fills."""
    prod = ShmRing(4 << 20)
    cons = ShmRing(name=prod.name)
    try:
        assert _rss_kb_of(prod.name) >= 2 * (4 << 20) // 1024  # both mappings, every page resident
    finally:
        cons.close()
        prod.close()


def _drain(name: str, n: int) -> None:
    import time

    ring, got = ShmRing(name=name), 0
    while got < n:
        recs = ring.take(4096)
        got += len(recs)
        if not recs:
            time.sleep(0.0005)
    ring.close()


def test_a_nearly_empty_ring_never_refuses_across_processes():
    """Producer and consumer in two processes, the ring kept under half full: no put may fail. With the
    indices read through struct's byte-wise "<Q", torn reads of ``tail`` made about one put per 16 MB fail
    (the daemons' logs lost a state row a minute); 120 MB go through here."""
    import multiprocessing as mp
    import time

    prod = ShmRing(1 << 20)
    n, rec = 700_000, b"x" * 170
    p = mp.get_context("spawn").Process(target=_drain, args=(prod.name, n))
    p.start()
    try:
        fails = i = 0
        while i < n:
            if prod.used > (1 << 19):
                time.sleep(0.0002)
            elif prod.put(rec):
                i += 1
            else:
                fails += 1
                assert fails < 5, "a half-empty ring refused records"
        p.join(timeout=60)
        assert fails == 0 and p.exitcode == 0
    finally:
        if p.is_alive():
            p.kill()
        prod.close()
