"""probe.netem.injector: argument checks; on a real netns link (root) the NFQUEUE backend installed per
direction and removed cleanly, retuned while running, leftovers of a killed worker cleared, a forgotten
injector removed at exit, and the partition."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import threading
import time

import pytest

from probe.netem.injector import Injector, Partition, clear
from probe.netem.spec import NetemSpec

MS = 1_000_000


def test_bad_arguments():
    with pytest.raises(ValueError):
        Injector(None, "lo", NetemSpec(), direction="up")
    with pytest.raises(ValueError):
        Injector(None, "lo", NetemSpec(), backend="magic")


def test_an_injector_not_started_cannot_be_driven():
    from probe.netem.spec import InjectorError

    inj = Injector(None, "lo", NetemSpec(delay_ms=5))
    with pytest.raises(InjectorError, match="not started"):
        inj.set(NetemSpec(delay_ms=6))
    assert inj.stats() == {} and inj.stop() == {}  # stopping what never ran is harmless


# ------------------------------------------------------------------ real link (root)


@pytest.mark.root
def test_delay_per_direction_and_clean_removal(lab, echo_pair, mangle_rules):
    pair = echo_pair()
    with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=25), "egress") as eg:
        assert eg.backend == "nfqueue"  # this kernel has no sch_netem
        assert "NFQUEUE" in mangle_rules(lab.a)
        one = statistics.median(s.rtt_ms for s in pair.prober.run(100, 100) if not s.lost)
        with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=25), "ingress"):
            both = statistics.median(s.rtt_ms for s in pair.prober.run(100, 100) if not s.lost)
        pid = eg.worker_pid
        st = eg.stats()
    assert abs(one - 25) < 1.0, one
    assert abs(both - 50) < 1.0, both
    assert st["delayed"] >= 200 and st["dropped"] == 0 and st["lateness_us"]["p50"] < 1000
    # removed: no rule, no chain, no worker; the link is fast again
    assert "WTQ" not in mangle_rules(lab.a) and "NFQUEUE" not in mangle_rules(lab.a)
    assert not os.path.exists(f"/proc/{pid}")
    after = statistics.median(s.rtt_ms for s in pair.prober.run(50, 100) if not s.lost)
    assert after < 2.0


@pytest.mark.root
def test_delay_changed_while_running(lab, echo_pair):
    """The later integration test steps the mean delay 20 -> 150 ms mid-run; it must take effect."""
    pair = echo_pair(timeout_s=1.0)
    with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=20)) as inj:
        t_set: list[int] = []

        def step():
            t_set.append(time.monotonic_ns())
            inj.set(NetemSpec(delay_ms=150))

        timer = threading.Timer(1.0, step)
        timer.start()
        samples = pair.prober.run(100, 50)  # 2 s
        timer.join()
    ts = t_set[0]
    before = [s.rtt_ms for s in samples if s.sent_ns < ts - 50 * MS and not s.lost]
    after = [s.rtt_ms for s in samples if s.sent_ns > ts + 50 * MS and not s.lost]
    assert len(before) > 30 and len(after) > 30
    assert abs(statistics.median(before) - 20) < 1.0
    assert abs(statistics.median(after) - 150) < 1.0
    assert not any(s.lost for s in samples)


@pytest.mark.root
def test_partition_cuts_both_ways_and_heals(lab):
    def ping_ok():
        return lab.a.run(["ping", "-q", "-c", "3", "-i", "0.05", "-W", "0.3", lab.b.addr], check=False
                         ).returncode == 0

    assert ping_ok()
    with Partition(lab.b.ns, lab.b.dev):
        assert not ping_ok()
        assert lab.b.run(["ping", "-q", "-c", "2", "-i", "0.05", "-W", "0.3", lab.a.addr],
                         check=False).returncode != 0
    assert ping_ok()
    assert "WTPART" not in lab.b.run(["iptables", "-S"]).stdout


@pytest.mark.root
def test_clear_removes_leftovers_of_a_killed_worker(lab):
    inj = Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5)).start()
    os.kill(inj.worker_pid, 9)  # the worker dies; the rule stays and black-holes the link
    inj._proc.wait(5)
    assert lab.a.run(["ping", "-q", "-c", "2", "-i", "0.05", "-W", "0.3", lab.b.addr], check=False
                     ).returncode != 0
    removed = clear(lab.a.ns, lab.a.dev)
    assert removed == [f"mangle/{inj.chain}"]
    assert lab.a.run(["ping", "-q", "-c", "2", "-i", "0.05", "-W", "0.5", lab.b.addr], check=False
                     ).returncode == 0
    inj.stop()  # stopping after clear is harmless
    assert clear(lab.a.ns, lab.a.dev) == []


@pytest.mark.root
def test_forgotten_injector_is_removed_at_interpreter_exit(lab, mangle_rules):
    code = (f"from probe.netem import Injector, NetemSpec\n"
            f"Injector({lab.a.ns!r}, {lab.a.dev!r}, NetemSpec(delay_ms=5)).start()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "WTQ" not in mangle_rules(lab.a)
    assert lab.a.run(["ping", "-q", "-c", "1", "-W", "1", lab.b.addr], check=False).returncode == 0
