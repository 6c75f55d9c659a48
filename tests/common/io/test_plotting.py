"""Plot helpers: a spike does not squash the axis; short categorical axes keep every tick label; every axis
of `teleop log plot` has a unit."""

from __future__ import annotations

import numpy as np
import pytest

from common.io.plotting import robust_ylim, tick_stride

plt = pytest.importorskip("matplotlib.pyplot")


def test_a_single_spike_no_longer_sets_the_range():
    rng = np.random.default_rng(0)
    y = 20 + rng.normal(0, 1, 2000)
    y[700] = 2300.0  # one 2.3 s spike in a ~20 ms trace
    fig, ax = plt.subplots()
    ax.plot(y)
    assert 1 <= robust_ylim(ax, y) <= 10  # the spike and a few extreme noise samples
    lo, hi = ax.get_ylim()
    assert hi < 40 and lo > 0
    fig2, ax2 = plt.subplots()
    ax2.plot(y[:600])  # no spike: untouched
    assert robust_ylim(ax2, y[:600]) == 0
    plt.close("all")


def test_tick_stride_labels_short_axes_fully():
    assert [tick_stride(n) for n in (1, 3, 10, 11, 20, 40)] == [1, 1, 1, 2, 2, 4]


def test_log_plot_axes_have_units(tmp_path):
    from app.commands.log import plot
    from common.io import logschema
    from common.io.mcaplog import McapLog, read_log

    p = tmp_path / "m.mcap"
    with McapLog(p) as log:
        ch = logschema.open_channels(log, ["/master/state", "/master/delay"])
        for i in range(200):
            log.write(ch["/master/state"], i * 10**6, logschema.row("/master/state", t_ns=i * 10**6, seq=i, x=i))
            if i % 10 == 0:
                log.write(ch["/master/delay"], i * 10**6, logschema.row("/master/delay", t_ns=i * 10**6, rtt_ms=20))
        log.event(50 * 10**6, "safe")
        log.event(80 * 10**6, "resume")
    seen = {}
    orig = plt.Figure.savefig

    def grab(fig, *a, **k):
        seen["labels"] = [ax.get_ylabel() for ax in fig.axes]
        seen["lines"] = [ln.get_label() for ax in fig.axes for ln in ax.get_lines()]
        return orig(fig, *a, **k)

    plt.Figure.savefig = grab
    try:
        plot(read_log(p), tmp_path / "m.png")
    finally:
        plt.Figure.savefig = orig
    assert all("[" in lab for lab in seen["labels"]), seen["labels"]
    assert any(lab.startswith("safe") for lab in seen["lines"]) and any(lab.startswith("resume")
                                                                       for lab in seen["lines"])
