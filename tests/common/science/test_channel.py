"""Channel semantics: FIFO delay models (correlated jitter, interpolated traces), the explicit i.i.d.
model, Bernoulli and Gilbert-Elliott loss, newest-packet hold, live delay line."""

import numpy as np
import pytest

from common.science.channel import ChannelSpec, DelayLine, DelayModel, newest_index, realise
from common.units import parse_duration


def test_parse_duration():
    assert parse_duration("50ms") == pytest.approx(0.05)
    assert parse_duration("1.5s") == 1.5
    assert parse_duration("200us") == pytest.approx(2e-4)
    assert parse_duration("0.1") == 0.1
    with pytest.raises(ValueError):
        parse_duration("fast")


@pytest.mark.parametrize("spec,kind,mean,std", [
    ("const:50ms", "const", 0.05, 0), ("normal:100ms,20ms", "normal", 0.1, 0.02), ("exp:30ms", "exp", 0.03, 0),
    ("iid:100ms,20ms", "iid", 0.1, 0.02), ("normal:1s,100ms,tau=2s", "normal", 1.0, 0.1),
])
def test_parse_delay_specs(spec, kind, mean, std):
    m = DelayModel.parse(spec)
    assert (m.kind, m.mean, m.std) == (kind, pytest.approx(mean), pytest.approx(std))


@pytest.mark.parametrize("bad", ["const:", "normal:100ms", "warp:1s", "exp:50ms,10ms", "normal:-1ms,1ms"])
def test_bad_delay_specs_raise_valueerror(bad):
    with pytest.raises(ValueError, match="bad delay spec|mean"):
        DelayModel.parse(bad)


def test_trace_spec_reads_rtt_over_two(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("t_s,rtt_ms\n0,100\n1,\n2,300\n")
    m = DelayModel.parse(f"trace:{f},hold")
    assert m.step == 1.0
    d = m.draw(np.array([0.0, 0.5, 1.2, 2.1, 3.5]), np.random.default_rng(0))
    # lost sample (t=1) holds the previous value; wraps around after the end
    assert d.tolist() == pytest.approx([0.05, 0.05, 0.05, 0.15, 0.05])
    # default: interpolated to the tick (a path's delay moves smoothly), wrapping from the last sample
    m = DelayModel.parse(f"trace:{f}")
    d = m.draw(np.array([0.0, 0.5, 1.5, 2.5]), np.random.default_rng(0))
    assert d.tolist() == pytest.approx([0.05, 0.05, 0.1, 0.1])


def test_iid_is_truncated_at_zero_and_has_the_right_moments():
    d = DelayModel("iid", mean=0.1, std=0.02).draw(np.zeros(200_000), np.random.default_rng(1))
    assert d.min() >= 0
    assert d.mean() == pytest.approx(0.1, abs=5e-4) and d.std() == pytest.approx(0.02, abs=5e-4)


def test_normal_jitter_is_correlated_with_the_right_spread():
    t = np.arange(400_000) * 1e-3
    d = DelayModel("normal", mean=0.1, std=0.02, tau=0.5).draw(t, np.random.default_rng(1))
    assert d.mean() == pytest.approx(0.1, abs=0.004) and d.std() == pytest.approx(0.02, rel=0.15)
    assert np.abs(np.diff(d)).max() < 5e-4  # smooth: < 0.5 ms per 1 ms tick (i.i.d.: ~20 ms)


def test_fifo_channel_uses_almost_every_packet_and_the_age_is_the_delay():
    """The i.i.d. artefact: at 100 +- 20 ms i.i.d. only ~9 % of 1 kHz packets are used and the held
    packet is ~0.7x the nominal delay old; the FIFO default uses > 95 % and its age is the delay."""
    n = 40_000
    for spec, used_lo, used_hi, age_lo, age_hi in (("normal:100ms,20ms", 0.95, 1.0, 0.095, 0.11),
                                                   ("iid:100ms,20ms", 0.0, 0.2, 0.06, 0.08)):
        m = DelayModel.parse(spec)
        held = realise(ChannelSpec(m), n, 1e-3, seed=2, direction=0)
        used = np.unique(held[held >= 0]).size / n
        age = ((np.arange(n) - held)[held >= 0] * 1e-3).mean()
        assert used_lo <= used <= used_hi and age_lo <= age <= age_hi, (spec, used, age)
        if m.fifo:
            assert np.all(np.diff(held) >= 0)


@pytest.mark.parametrize("loss,burst", [(0.05, 1.0), (0.05, 20.0), (0.2, 5.0)])
def test_loss_processes_have_the_asked_rate_and_burst_length(loss, burst):
    lost = ChannelSpec(loss=loss, burst=burst).lost(2_000_000, np.random.default_rng(3))
    edges = np.diff(np.r_[0, lost.astype(np.int8), 0])
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert lost.mean() == pytest.approx(loss, rel=0.05)
    assert runs.mean() == pytest.approx(burst / (1 - loss) if burst == 1.0 else burst, rel=0.08)


def test_loss_spec_grammar():
    assert ChannelSpec.parse_loss("2%") == (pytest.approx(0.02), 1.0)
    assert ChannelSpec.parse_loss("gilbert:2%,burst=30") == (pytest.approx(0.02), 30.0)
    for bad in ("gilbert:2%,len=3", "markov:1%"):
        with pytest.raises(ValueError):
            ChannelSpec.parse_loss(bad)
    with pytest.raises(ValueError):
        ChannelSpec(loss=0.1, burst=0.5)


def test_newest_index_drops_late_older_packets():
    # packet 0 arrives at tick 5, packet 1 overtakes it (tick 3), packet 2 lost, packet 3 at tick 6
    arrive = np.array([5, 3, 4, 6])
    lost = np.array([False, False, True, False])
    assert newest_index(arrive, lost, 8).tolist() == [-1, -1, -1, 1, 1, 1, 3, 3]


def test_realise_is_reproducible_and_direction_dependent():
    spec = ChannelSpec(DelayModel("iid", mean=0.05, std=0.01), loss=0.1)
    a = realise(spec, 2000, 1e-3, seed=3, direction=0)
    assert np.array_equal(a, realise(spec, 2000, 1e-3, seed=3, direction=0))
    assert not np.array_equal(a, realise(spec, 2000, 1e-3, seed=3, direction=1))
    ages = np.arange(2000) - a
    assert (ages[a >= 0] >= 1).all()  # never usable in the tick it was sent


def test_constant_delay_holds_exactly_k_ticks():
    a = realise(ChannelSpec(DelayModel("const", mean=0.05)), 200, 1e-3, 0, 0)
    assert a[49] == -1 and a[50] == 0 and a[199] == 149


def test_delay_line_orders_by_due_time_and_counts_loss():
    line = DelayLine(ChannelSpec(DelayModel("const", mean=0.01), loss=0.0))
    line.push("a", 0)
    line.push("b", 1_000_000)
    assert line.pop(9_999_999) == []
    assert line.pop(10_000_000) == ["a"]
    assert line.pop(20_000_000) == ["b"]
    lossy = DelayLine(ChannelSpec(DelayModel("const", mean=0.0), loss=0.5), seed=1)
    for i in range(2000):
        lossy.push(i, i)
    got = lossy.pop(10**9)
    assert len(got) + lossy.dropped == 2000 and 850 < lossy.dropped < 1150


def test_delay_line_is_fifo_with_correlated_jitter_and_bursty_loss():
    line = DelayLine(ChannelSpec(DelayModel.parse("normal:100ms,20ms"), loss=0.05, burst=10), seed=4)
    out = []
    for k in range(30_000):
        line.push(k, k * 1_000_000)
        out += line.pop(k * 1_000_000)
    out += line.pop(10**12)
    assert np.all(np.diff(out) > 0)  # never reordered
    assert len(out) + line.dropped == 30_000
    assert 0.03 < line.dropped / 30_000 < 0.08
    iid = DelayLine(ChannelSpec(DelayModel.parse("iid:100ms,20ms")), seed=4)
    got = []
    for k in range(3000):
        iid.push(k, k * 1_000_000)
        got += iid.pop(k * 1_000_000)
    assert (np.diff(got) < 0).mean() > 0.3  # the explicit i.i.d. model still reorders
