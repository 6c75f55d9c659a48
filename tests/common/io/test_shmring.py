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
