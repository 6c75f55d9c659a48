"""The sigma table: the seed's qualitative findings on the default scenario, the JSON schema and its
validation, the lookup the master uses."""

import json

import numpy as np
import pytest

from master.table import SCHEMA_VERSION, SigmaTable, TableError, TableSpec, build_table, sigma_path


@pytest.fixture(scope="module")
def coarse_table():
    """The default scenario on a coarser grid (same physics, fewer cells) to keep the suite fast."""
    spec = TableSpec(delays_s=(0.02, 0.1, 0.25, 0.45, 0.8), sigmas=(0.0, 1.0, 4.0, 16.0, 64.0), seeds=2)
    return build_table(spec, workers=2)


def _largest_stable(table):
    s = np.asarray(table.sigmas)
    return [float(s[~row].max()) if (~row).any() else 0.0 for row in table.unstable]


def test_largest_stable_sigma_does_not_grow_with_delay(coarse_table):
    ls = _largest_stable(coarse_table)
    assert ls[-1] < ls[0], ls
    assert all(b <= a for a, b in zip(ls, ls[1:])), ls


def test_unstable_region_at_large_sigma(coarse_table):
    u = np.asarray(coarse_table.unstable)
    assert u[1:, -1].all(), "the largest sigma should be unstable beyond the shortest delay"
    assert not u[:, 0].any(), "plain wave variables (sigma = 0) should be stable"


def test_sigma_path_only_uses_stable_cells(coarse_table):
    s = list(coarse_table.sigmas)
    for i, p in enumerate(coarse_table.sigma_path):
        assert p == 0.0 or not coarse_table.unstable[i][s.index(p)]


def test_sigma_path_rule():
    sig = [0.0, 1.0, 2.0, 4.0]
    unstable = np.array([[False, False, False, True], [False, True, True, True], [True, False, False, False]])
    cost = np.array([[1.0, 0.8, 0.9, 0.1], [1.0, 0.5, 0.5, 0.5], [0.1, 1.0, 0.995, 0.7]])
    assert sigma_path(sig, unstable, cost) == [1.0, 0.0, 4.0]
    # within the tie tolerance the smallest sigma wins
    assert sigma_path(sig, unstable, np.array([[1.0, 0.999, 0.995, 1], [1, 1, 1, 1], [1, 1, 1, 1]]), tie=0.01)[0] == 0.0


def test_json_round_trip_and_lookup(tmp_path, coarse_table):
    f = tmp_path / "t.json"
    coarse_table.save(f)
    t2 = SigmaTable.load(f)
    assert t2.sigma_path == coarse_table.sigma_path and t2.delays_s == coarse_table.delays_s
    obj = json.loads(f.read_text())
    for key in ("schema_version", "delays_s", "sigmas", "F_err", "xdot_err", "unstable", "objective",
                "sigma_path", "scenario"):
        assert key in obj
    assert np.asarray(obj["F_err"]).shape == (5, 5)
    assert t2.lookup(10.0)[0] == 0.0 and "outside" in t2.lookup(10.0)[1]
    assert t2.lookup(float("nan"))[0] == 0.0
    d = t2.delays_s
    assert t2.lookup(d[1])[0] == t2.sigma_path[1]
    mid = 0.5 * (d[1] + d[2])
    assert t2.lookup(mid)[0] == min(t2.sigma_path[1], t2.sigma_path[2])


def _valid():
    return {"schema_version": SCHEMA_VERSION, "delays_s": [0.1, 0.2], "sigmas": [0.0, 1.0],
            "F_err": [[1, 2], [3, 4]], "xdot_err": [[1, 2], [3, 4]], "unstable": [[False, False], [False, True]],
            "objective": {"name": "force", "weight": 0.5}, "sigma_path": [1.0, 0.0], "scenario": {}}


@pytest.mark.parametrize("mutate,match", [
    (lambda o: o.pop("sigma_path"), "missing key 'sigma_path'"),
    (lambda o: o.update(schema_version=99), "schema_version is 99"),
    (lambda o: o.update(F_err=[[1, float("nan")], [3, 4]]), "F_err has NaN"),
    (lambda o: o.update(delays_s=[0.2, 0.1]), "strictly increasing"),
    (lambda o: o.update(sigma_path=[1.0]), "sigma_path has 1 entries"),
    (lambda o: o.update(unstable=[[0, 1], [1, 1]]), "booleans"),
    (lambda o: o.update(xdot_err=[[1, 2]]), "xdot_err has shape"),
    (lambda o: o.update(objective={"name": "vibes"}), "objective"),
    (lambda o: o.update(sigmas=["a", "b"]), "sigmas is not a list of numbers"),
])
def test_bad_tables_are_refused_naming_the_problem(mutate, match):
    o = _valid()
    SigmaTable.from_json(o)
    mutate(o)
    with pytest.raises(TableError, match=match):
        SigmaTable.from_json(o)


def test_unreadable_table_files(tmp_path):
    with pytest.raises(TableError, match="cannot read"):
        SigmaTable.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(TableError, match="not valid JSON"):
        SigmaTable.load(tmp_path / "bad.json")
