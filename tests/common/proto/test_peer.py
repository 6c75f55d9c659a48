"""common.proto.peer: one side of the link plus its receiver, driven with literal timestamps.

Two ports exchange real encoded packets (insecure links: the epoch proof is tests/common/proto/
test_fresh.py's business). A BYE is the safe state at once; a new peer incarnation resynchronises the
receiver; ``send`` keeps the running integral and energy the peer reads; a stall of our own loop is
reported and makes the link wait for post-stall packets."""

from __future__ import annotations

import pytest

from common.proto.events import PeerBye, PeerEpoch, Stall
from common.proto.link import Link
from common.proto.peer import PeerPort, PortParams
from common.wire.packet import FLAG_SAFE

MS = 1_000_000
DT = 1e-3


def port(role: str, timeout_ms: float = 100.0) -> PeerPort:
    return PeerPort(1000.0, timeout_ms, Link(7, None, role, insecure=True))


def feed(tx: PeerPort, rx: PeerPort, ticks: range, wave: float = 1.0, sigma: float = 0.0):
    """One packet a tick from ``tx`` to ``rx``, delivered at once; returns rx's last RxSample."""
    s = None
    for k in ticks:
        now = k * MS
        _, d = tx.send(now, wave, 0.0, tx.safe, 10.0)
        rx.receive(d, now)
        s = rx.step(now, sigma)
    return s


def test_send_keeps_the_running_integral_and_energy_the_peer_reads():
    m, s = port("master"), port("slave")
    waves = [1.0, 2.0, -3.0, 0.5]
    for k, w in enumerate(waves):
        seq, d = m.send(k * MS, w, 0.25, k == 3, 14.0)
        assert seq == m.link.next_seq - 1
        pkt = s.receive(d, k * MS)
    assert m.int_out == pytest.approx(sum(waves) * DT)
    assert m.energy_out == pytest.approx(0.5 * sum(w * w for w in waves) * DT)
    assert (pkt.wave, pkt.integral, pkt.energy) == (0.5, m.int_out, m.energy_out)
    assert (pkt.sigma, pkt.b, pkt.seq, pkt.flags & FLAG_SAFE) == (0.25, 14.0, seq, FLAG_SAFE) and m.b_out == 14.0


def test_bye_is_the_safe_state_at_once_and_retires_the_peer():
    m, s = port("master"), port("slave")
    assert not feed(m, s, range(20)).safe
    old = m.send(20 * MS, 1.0, 0.0, False, 10.0)[1]  # recorded, replayed after the BYE below
    assert s.receive(m.bye(21 * MS), 21 * MS) is None  # a BYE is not a wave to use
    out = s.step(21 * MS, 0.0)  # 1 ms later, not after the 100 ms watchdog
    assert out.safe and out.event == "safe" and s.link.peer is None
    assert [e for e in s.take_events() if isinstance(e, PeerBye)] == [PeerBye(21)]
    assert s.receive(old, 22 * MS) is None and s.link.counters["old_epoch"] == 1  # that incarnation is over


def test_a_new_peer_incarnation_resyncs_the_receiver():
    m, s = port("master"), port("slave")
    feed(m, s, range(50))  # the last packet of this incarnation arrives at 49 ms
    for k in range(50, 150):  # silence; the held packet's age reaches the 100 ms timeout, still live
        out = s.step(k * MS, 5.0)
    assert not out.safe
    s.take_events()
    restarted = port("master")  # a new epoch, its integral from 0: accepted once the old one's hold is over
    out = feed(restarted, s, range(150, 151), sigma=5.0)
    assert not out.safe and out.event is None and s.link.epoch_changes == 2
    assert out.delta == 0.0 and out.wave_used == pytest.approx(1.0)  # the old integral is not paid back
    assert any(isinstance(e, PeerEpoch) for e in s.take_events())
    assert feed(restarted, s, range(151, 153), sigma=5.0).delta == pytest.approx(0.0, abs=1e-12)


def test_the_timeout_is_the_links_age_gate_and_one_peer_hold():
    p = port("slave", timeout_ms=250.0)
    assert p.timeout_ns == p.link.max_age_ns == p.link.hold_ns == 250 * MS
    link = Link(7, None, "slave", insecure=True, max_age_ns=40 * MS)
    assert PeerPort(1000.0, 250.0, link).link.max_age_ns == 40 * MS  # a tighter gate of its own stays


def test_our_own_stall_is_reported_and_the_link_waits_for_post_stall_packets():
    m, s = port("master"), port("slave")
    feed(m, s, range(10))
    s.take_events()
    now = 309 * MS  # our loop did not run for 300 ms
    _, d = m.send(now, 1.0, 0.0, False, 10.0)
    s.receive(d, now)
    assert s.take_events() == [Stall(300.0, 100.0)] and s.link.echo_floor_ns == now
    out = s.step(now, 0.0)
    assert out.safe and out.stall


def test_port_params_refuse_a_zero_impedance():
    with pytest.raises(ValueError, match="b must be > 0"):
        PortParams(b=0.0)
    assert PortParams().b == 10.0 and PortParams().timeout_ms == 100.0
