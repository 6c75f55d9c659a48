"""Synthetic volatile paths: deterministic per seed, volatile where they claim to be, the shapes they model."""

from __future__ import annotations

import numpy as np
import pytest

from common.wire.trace import load_trace
from probe.synthetic import KINDS, VOLATILE_KINDS, synthetic_trace


@pytest.mark.parametrize("kind", KINDS)
def test_deterministic_and_well_formed(kind):
    a, b = synthetic_trace(kind, 120, 0.2, seed=3), synthetic_trace(kind, 120, 0.2, seed=3)
    assert np.array_equal(a.rtt_ms, b.rtt_ms, equal_nan=True)
    assert len(a) == 600 and np.allclose(np.diff(a.t_s), 0.2)
    r = a.rtt_ms[np.isfinite(a.rtt_ms)]
    assert r.min() >= 5.0 and 0 <= a.loss_fraction < 0.2
    assert not np.array_equal(a.rtt_ms, synthetic_trace(kind, 120, 0.2, seed=4).rtt_ms, equal_nan=True)


@pytest.mark.parametrize("kind", VOLATILE_KINDS)
def test_volatile_kinds_meet_the_volatility_definition(kind):
    # the issues define a volatile path as RTT p95/p5 >= 2; steady ones stay far below it
    for seed in range(3):
        r = synthetic_trace(kind, 300, 0.2, seed=seed).rtt_ms
        r = r[np.isfinite(r)]
        assert np.percentile(r, 95) / np.percentile(r, 5) >= 2.0, (kind, seed)
    r = synthetic_trace("steady", 300, 0.2).rtt_ms
    r = r[np.isfinite(r)]
    assert np.percentile(r, 95) / np.percentile(r, 5) < 1.2


def test_shapes():
    cel = synthetic_trace("cellular", 600, 0.2, seed=1).rtt_ms
    assert np.nanmax(cel) > 300  # bufferbloat bursts reach hundreds of ms
    ho = synthetic_trace("handover", 600, 0.2, seed=1).rtt_ms
    lo, hi = np.nanpercentile(ho, 20), np.nanpercentile(ho, 80)
    assert lo < 60 and hi > 150  # two levels
    sat = synthetic_trace("satellite", 600, 0.2, seed=1)
    big = sat.t_s[np.nan_to_num(sat.rtt_ms) > 75]
    # spikes recur with the 15 s reconfiguration period
    assert len(np.unique(np.floor((big - big.min()) / 15.0))) >= 30


def test_cli_writes_a_loadable_trace(tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "h.csv"
    assert main(["synth", "handover", "--duration", "60s", "--interval", "200ms", "--out", str(out)]) == 0
    tr = load_trace(out)
    assert len(tr) == 300
    assert main(["synth", "handover", "--duration=-1s", "--out", str(out)]) == 2
    assert "error" in capsys.readouterr().err
