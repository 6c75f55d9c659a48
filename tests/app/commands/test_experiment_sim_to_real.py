"""teleop experiment's sim-to-real report: the gap to the simulator and the spread over repeats, on
hand-made runs with known answers."""

from __future__ import annotations

import math

import pytest

from app.commands.experiment import _mean_run, sim_to_real

OFF = {"per_trace": {"t": {"plain": {"pos_rms": 1.0, "F_rms": 2.0, "xdot_rms": 4.0}}}}


def run(pos, f, x, ok=True):
    return {"ok": ok, "pos_rms": pos, "F_rms": f, "xdot_rms": x, "unstable": False}


def test_gap_is_the_mean_relative_difference_and_spread_the_mean_range():
    reps = {"t": {"plain": [run(1.1, 2.0, 4.4), run(1.3, 2.0, 4.4)]}}
    r = sim_to_real(reps, OFF, "wall")["per_run"]["t/plain"]
    # online means 1.2, 2.0, 4.4 -> ratios -1: 0.2, 0, 0.1 -> gap 0.1
    assert r["gap"] == pytest.approx(0.1) and r["per_metric"]["pos_rms"] == pytest.approx(0.2)
    # ranges 0.2/1.2, 0, 0 -> spread 0.0556
    assert r["spread"] == pytest.approx(0.2 / 1.2 / 3, abs=1e-4) and r["ok"] == 2


def test_failed_runs_are_left_out_and_a_single_run_has_no_spread():
    reps = {"t": {"plain": [run(1.0, 2.0, 4.0), run(math.nan, math.nan, math.nan, ok=False)]}}
    s = sim_to_real(reps, OFF, "free")
    assert s["per_run"]["t/plain"]["gap"] == pytest.approx(0.0) and s["per_run"]["t/plain"]["spread"] is None
    assert s["max_abs_gap"] == pytest.approx(0.0) and s["max_spread"] is None


def test_all_tasks_cannot_be_compared():
    assert "needs --task" in sim_to_real({"t": {"plain": [run(1, 1, 1)]}}, OFF, "all")["note"]


def test_repeats_average_into_one_run():
    m = _mean_run([run(1.0, 2.0, 3.0), {**run(3.0, 2.0, 3.0), "unstable": True}])
    assert m["pos_rms"] == 2.0 and m["unstable"] and m["ok"]
