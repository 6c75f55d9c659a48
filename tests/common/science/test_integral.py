"""Eq. (5) energy-balance feedback (restoring vs printed sign) and the eq. (4) reconstruction."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common.science.integral import balance_step, reconstruct

DT = 1e-3


def _run(restoring: bool, sigma: float, n: int = 4000):
    """A wave with a DC part goes through a channel whose delay grows from 0 to 100 ticks over the
    first 2000 ticks (held packets repeat, as under a delay increase), then stays. Returns Delta."""
    t = np.arange(n) * DT
    w = 1.0 + 0.3 * np.sin(2 * np.pi * t)
    W = np.cumsum(w) * DT
    used_int = 0.0
    deltas = []
    for j in range(n):
        held = j - min(j // 20, 100)
        _, used_int, d = balance_step(w[held], W[held], used_int, sigma, DT, restoring=restoring)
        deltas.append(d)
    return np.array(deltas)


def test_constant_delay_gives_zero_delta():
    w = np.linspace(-1, 1, 100)
    W = np.cumsum(w) * DT
    I = 0.0
    for k in range(100):  # packet k used at its tick (any constant delay is a relabelling)
        used, I, d = balance_step(w[k], W[k], I, 5.0, DT)
        assert abs(d) < 1e-12 and abs(used - w[k]) < 1e-12


def test_restoring_sign_drives_delta_to_zero_and_printed_sign_diverges():
    restore = np.abs(_run(True, 20.0))
    printed = np.abs(_run(False, 20.0))
    assert restore[-500:].max() < 1e-6  # the lost integral has been restored
    assert printed[-1] > 1e6 * printed[2000] > 0  # grows like exp(sigma t)


def test_sigma_zero_keeps_the_lost_integral():
    none = _run(True, 0.0)
    # 100 ticks of a wave of mean 1 were used twice and never given back: Delta ~ -0.1
    assert -0.12 < none[-1] < -0.08
    assert np.abs(none[-500:]).min() > 0.08


@settings(max_examples=200)
@given(st.floats(-10, 10), st.floats(0, 100), st.floats(1e-9, 1e-3))
def test_reconstruct_never_spends_more_than_the_budget(pending, energy, eps):
    u = float(reconstruct(pending, energy, DT, eps))
    assert u * u * DT <= energy * (1 + 1e-9) + 1e-15
    assert abs(u * DT) <= abs(pending) * (1 + 1e-9)  # never overshoots the pending integral
    if abs(pending) <= eps:
        assert u == 0.0


def test_reconstruct_passes_a_sample_through_when_energy_allows():
    u = 0.7
    assert np.isclose(reconstruct(u * DT, u * u * DT, DT, 1e-9), u)
