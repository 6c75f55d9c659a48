"""master.plots: each figure is written as a PNG whose axes carry their quantities and units (matplotlib
is an optional extra: without it the tests skip, and the plots name the extra to install)."""

from __future__ import annotations

import pytest

pytest.importorskip("matplotlib", reason="plots need the optional matplotlib (pip install 'waveteleop[plot]')")

from matplotlib.figure import Figure  # noqa: E402

from master import plots  # noqa: E402


@pytest.fixture
def saved(monkeypatch):
    """The axis labels of every figure saved during the test, by path."""
    labels: dict[str, list[tuple[str, str]]] = {}
    real = Figure.savefig

    def savefig(fig, path, *a, **kw):
        labels[str(path)] = [(ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes]
        return real(fig, path, *a, **kw)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return labels


def png(path) -> bool:
    data = path.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_plot_run(tmp_path, saved):
    from common.science.sim import default_scenario, simulate

    _, batch = simulate(default_scenario(duration=1.0))
    out = tmp_path / "run.png"
    plots.plot_run(batch, str(out), title="t")
    ys = [y for _, y in saved[str(out)]]
    assert png(out) and ys == ["force [N]", "velocity [m/s]", "position [m]", "Delta, eq. (5) [sqrt(W) s]",
                               "energy [J]", "delay [ms]"]
    assert saved[str(out)][-1][0] == "time [s]"


def test_plot_table(tmp_path, saved):
    from master import DEFAULT_TABLE
    from master.table import GainTable

    out = tmp_path / "fig5.png"
    plots.plot_table(GainTable.load(DEFAULT_TABLE), str(out))
    labels = saved[str(out)]
    assert png(out)
    assert ("forecast one-way delay T [ms]", "wave impedance b [N s/m]") in labels
    assert sum(x == "forecast one-way delay T [ms]" for x, _ in labels) == 3
    assert any("cost vs plain" in y for _, y in labels)  # the colour bar says what 1 means


def test_plot_sweep_b(tmp_path, saved):
    out = tmp_path / "fig4.png"
    result = {"b": [1.0, 10.0, 100.0], "delays_s": [0.05, 0.2], "xdot_err": [[0.3, 0.2, 0.1], [0.4, 0.3, 0.2]],
              "F_err": [[0.5, 1.0, 2.0], [0.7, 1.5, 3.0]]}
    plots.plot_sweep_b(result, str(out))
    assert png(out) and [x for x, _ in saved[str(out)]] == ["wave impedance b [N s/m]"] * 2


def test_without_matplotlib_the_extra_is_named(monkeypatch):
    import builtins

    from common.errors import UserError

    real = builtins.__import__

    def no_mpl(name, *a, **kw):
        if name.startswith("matplotlib"):
            raise ImportError("hidden by the test")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_mpl)
    with pytest.raises(UserError, match=r"pip install 'waveteleop\[plot\]'"):
        plots.plot_sweep_b({}, "x.png")
