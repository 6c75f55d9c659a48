"""Channel semantics: delay models, newest-packet hold with reordering dropped, live delay line."""

import numpy as np
import pytest

from common.channel import ChannelSpec, DelayLine, DelayModel, newest_index, parse_duration, realise


def test_parse_duration():
    assert parse_duration("50ms") == pytest.approx(0.05)
    assert parse_duration("1.5s") == 1.5
    assert parse_duration("200us") == pytest.approx(2e-4)
    assert parse_duration("0.1") == 0.1
    with pytest.raises(ValueError):
        parse_duration("fast")


@pytest.mark.parametrize("spec,kind,mean,std", [
    ("const:50ms", "const", 0.05, 0), ("normal:100ms,20ms", "normal", 0.1, 0.02), ("exp:30ms", "exp", 0.03, 0),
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
    m = DelayModel.parse(f"trace:{f}")
    assert m.step == 1.0
    d = m.draw(np.array([0.0, 0.5, 1.2, 2.1, 3.5]), np.random.default_rng(0))
    # lost sample (t=1) holds the previous value; wraps around after the end
    assert d.tolist() == pytest.approx([0.05, 0.05, 0.05, 0.15, 0.05])


def test_normal_is_truncated_at_zero_and_has_the_right_moments():
    d = DelayModel("normal", mean=0.1, std=0.02).draw(np.zeros(200_000), np.random.default_rng(1))
    assert d.min() >= 0
    assert d.mean() == pytest.approx(0.1, abs=5e-4) and d.std() == pytest.approx(0.02, abs=5e-4)


def test_newest_index_drops_late_older_packets():
    # packet 0 arrives at tick 5, packet 1 overtakes it (tick 3), packet 2 lost, packet 3 at tick 6
    arrive = np.array([5, 3, 4, 6])
    lost = np.array([False, False, True, False])
    assert newest_index(arrive, lost, 8).tolist() == [-1, -1, -1, 1, 1, 1, 3, 3]


def test_realise_is_reproducible_and_direction_dependent():
    spec = ChannelSpec(DelayModel("normal", mean=0.05, std=0.01), loss=0.1)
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
    assert line.next_deadline() == 11_000_000
    assert line.pop(20_000_000) == ["b"]
    lossy = DelayLine(ChannelSpec(DelayModel("const", mean=0.0), loss=0.5), seed=1)
    for i in range(2000):
        lossy.push(i, i)
    got = lossy.pop(10**9)
    assert len(got) + lossy.dropped == 2000 and 850 < lossy.dropped < 1150
