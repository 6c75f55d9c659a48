"""The gain table: the sweep over delay x b x sigma x tasks, its objective, the path rule, lookup,
JSON round trip and refusal of bad files, and the shipped default table."""

import json
import math

import numpy as np
import pytest

from master import DEFAULT_TABLE
from master.table import (
    SCHEMA_VERSION,
    GainTable,
    TableError,
    TableSpec,
    build_table,
    global_best,
    select_path,
)


@pytest.fixture(scope="module")
def small_table():
    spec = TableSpec(delays_s=(0.02, 0.15), bs=(4.0, 14.0), sigmas=(0.0, 4.0), duration=4.0)
    return spec, build_table(spec, workers=1)


def test_table_holds_every_cell_and_the_declared_objective(small_table):
    spec, t = small_table
    assert t.metrics["pos_rms"].shape == (3, 2, 2, 2) and t.unstable.shape == (3, 2, 2, 2)
    assert t.cost.shape == (2, 2, 2) and t.objective["name"] == "equal-weight-rms" and t.objective["version"] == 1
    # the cost is the mean over tasks of each metric over plain's on the same channel
    tb = 1  # b = 14
    want = np.mean([np.mean([t.metrics[k][i, 0, tb, 0] / t.plain[k][i, 0] for k in ("pos_rms", "F_rms", "xdot_rms")])
                    for i in range(3)])
    assert t.cost[0, tb, 0] == pytest.approx(want, rel=1e-12)
    assert len(t.path) == 2 and set(t.task_paths) == {"wall", "free", "cycle"}


def test_the_step_variant_adds_a_jumping_realisation_per_cell():
    spec = TableSpec(delays_s=(0.1,), bs=(10.0,), sigmas=(0.0,), tasks=("free",), duration=4.0, steps=1.0)
    grid, plain = spec.scenarios()
    assert len(grid) == 2 and len(plain) == 2 and spec.realisations == 2
    m = grid[1].m2s.delay
    assert m.kind == "steps" and [lv[1] for lv in m.levels] == [0.05, 0.2]
    t = build_table(spec, workers=1)
    assert t.scenario["step_variant"] == 1.0 and t.metrics["pos_rms"].shape == (1, 1, 1, 1)
    with pytest.raises(ValueError, match="steps"):
        TableSpec(steps=-1.0)


def test_path_rule_margin_and_smoothing():
    cost = np.ones((3, 2, 2))
    cost[:, 1, 0] = 0.9  # b index 1, sigma 0: best everywhere
    cost[2, 0, 0] = 0.85  # a local optimum only 5.6 % better at one delay
    bad = np.zeros(cost.shape, bool)
    assert global_best(cost, bad) == (1, 0)
    bs, sg = (4.0, 14.0), (0.0, 4.0)
    assert select_path(cost, bad, bs, sg, smooth=0, margin=0.0)[2] == (4.0, 0.0)
    assert select_path(cost, bad, bs, sg, smooth=0, margin=0.1)[2] == (14.0, 0.0)  # not worth a switch
    bad[:, 1, 0] = True  # the global best unstable somewhere: never chosen
    assert (14.0, 0.0) not in select_path(cost, bad, bs, sg, smooth=1, margin=0.1)


def test_lookup_interpolates_log_b_and_takes_the_smaller_sigma():
    t = GainTable.from_path([0.02, 0.2], [(16.0, 4.0), (4.0, 1.0)], fallback=(10.0, 0.0))
    assert t.lookup(0.02)[:2] == (16.0, 4.0) and t.lookup(0.01)[:2] == (16.0, 4.0)
    b, s, why = t.lookup(math.sqrt(0.02 * 0.2))  # half-way in log delay: half-way in log b
    assert b == pytest.approx(8.0) and s == 1.0 and "between" in why
    assert t.lookup(5.0)[:2] == (4.0, 1.0)  # above the grid: the last entry
    assert t.lookup(math.nan)[:2] == (10.0, 0.0)  # no forecast: the fallback


def test_json_round_trip(tmp_path, small_table):
    _, t = small_table
    f = tmp_path / "t.json"
    t.save(f)
    t2 = GainTable.load(f)
    assert t2.path == t.path and t2.task_paths == t.task_paths and t2.fallback == t.fallback
    assert np.array_equal(t2.cost, t.cost) and np.array_equal(t2.unstable, t.unstable)
    assert t2.for_task("free").path == t.task_paths["free"] and t2.for_task("all").path == t.path


@pytest.mark.parametrize("mutate,match", [
    (lambda o: o.update(schema_version=1), "schema_version is 1"),
    (lambda o: o.pop("path"), "missing key 'path'"),
    (lambda o: o.update(bs=[0.0, 14.0]), "bs must be > 0"),
    (lambda o: o.update(cost="x"), "not an array of numbers"),
    (lambda o: o.update(path=[[1.0, 0.0]]), "path has shape"),
    (lambda o: o.update(task_paths={"juggle": o["path"]}), "task_paths must map"),
    (lambda o: o.update(pc="yes"), "pc must be a boolean"),
])
def test_bad_tables_are_refused_naming_the_problem(small_table, mutate, match):
    o = json.loads(json.dumps(small_table[1].to_json()))
    mutate(o)
    with pytest.raises(TableError, match=match):
        GainTable.from_json(o)


def test_unreadable_table_files(tmp_path):
    with pytest.raises(TableError, match="cannot read"):
        GainTable.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(TableError, match="not valid JSON"):
        GainTable.load(tmp_path / "bad.json")


def test_the_shipped_table_is_built_from_the_default_spec():
    """master/table_default.json is `teleop table` with its defaults (rebuild it when the physics changes)."""
    t = GainTable.load(DEFAULT_TABLE)
    spec = TableSpec()
    assert t.delays_s == spec.delays_s and t.bs == spec.bs and t.sigmas == spec.sigmas
    assert t.tasks == spec.tasks and t.objective["margin"] == spec.margin and t.pc == spec.pc
    assert t.scenario["duration_s"] == spec.duration and SCHEMA_VERSION == 2


def test_table_axis_is_the_delay_the_receiver_experiences():
    """On a FIFO path the held packet's age (what the table's axis means) and the forecast's one-way
    delay (RTT/2) agree within 5 %."""
    from common.science.channel import realise

    spec = TableSpec()
    for d in (0.02, 0.1, 0.4):
        held = realise(spec.channel(d), 40_000, 1e-3, seed=0, direction=0)
        age = ((np.arange(held.size) - held)[held >= 0] * 1e-3).mean()
        assert abs(age / d - 1) < 0.05, (d, age)
