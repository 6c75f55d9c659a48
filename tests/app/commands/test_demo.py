"""``teleop demo``: help, the choice between netns and local mode, refusals before any daemon starts, and
one short real run in local mode (both daemons on loopback, the delay emulated in-process)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app import pair
from app.commands.demo import choose_mode, injector_possible
from common.errors import UserError


def test_help(teleop):
    rc, out, _ = teleop("demo", "--help")
    assert rc == 0 and all(f in out for f in ("--duration", "--mode", "--delay", "--step-to", "--table", "--task"))


def test_mode_choice(monkeypatch):
    assert choose_mode("local") == ("local", "asked for")
    monkeypatch.setattr(pair, "netns_possible", lambda: (False, "not root"))
    assert choose_mode("auto") == ("local", "not root")  # auto falls back, saying why
    with pytest.raises(UserError, match="--mode netns: not root"):
        choose_mode("netns")
    monkeypatch.setattr(pair, "netns_possible", lambda: (True, ""))
    ok, why = injector_possible()
    assert choose_mode("auto") == (("netns", "") if ok else ("local", why))


def test_refusals_start_no_daemon(refused, tmp_path, monkeypatch):
    bad = tmp_path / "t.json"
    bad.write_text('{"schema_version": 1}')
    refused(["demo", "--mode", "local", "--table", str(bad), "--out", str(tmp_path / "a")], "gain table refused")
    monkeypatch.setattr(pair, "netns_possible", lambda: (False, "not root"))
    refused(["demo", "--mode", "netns", "--out", str(tmp_path / "b")], "--mode netns: not root")
    assert not list(tmp_path.glob("*/*.mcap"))


@pytest.mark.slow
def test_a_short_local_demo_runs_and_writes_its_files(tmp_path, teleop):
    out = tmp_path / "demo"
    rc, stdout, err = teleop("demo", "--mode", "local", "--duration", "2s", "--out", out, "--json")
    assert rc == 0, err
    s = json.loads(stdout)
    assert s == json.loads((out / "summary.json").read_text())
    assert s["mode"] == "local" and s["task"] == "free" and s["injector"] == {}
    assert {p.name for p in out.iterdir()} >= {"master.mcap", "slave.mcap", "master.png", "slave.png"}
    # both daemons came up (the run's clock starts at their link_up) and exchanged packets
    assert s["master"]["net"]["rx_ok"] > 0 and s["slave"]["net"]["rx_ok"] > 0
    assert 4.0 <= s["b_range"][0] <= s["b_range"][1] == 10.0  # the free task's path: b from 10 towards 4
    assert (out / "master.png").stat().st_size > 10_000


def test_a_three_axis_demo_logs_three_axes_and_plots_each(tmp_path, teleop):
    from common.io.mcaplog import read_log

    out = tmp_path / "demo3"
    rc, stdout, err = teleop("demo", "--mode", "local", "--duration", "2s", "--out", out, "--json", "--dof", "3",
                             "--task", "wall")
    assert rc == 0, err
    s = json.loads(stdout)
    assert s["dof"] == 3 and s["master"]["net"]["rx_ok"] > 0
    st = read_log(out / "slave.mcap").channels["/slave/state"]
    assert st["x"].shape[1:] == (3,) and st["f_env"].shape[1:] == (3,)
    # the hand pushes along the demo's diagonal into the tilted wall: every axis moved, and the wall's force on
    # the robot lies along the wall's normal (one planar wall couples the axes)
    from app.commands.demo import DEMO_WALL_NORMAL

    assert (abs(st["x"]).max(axis=0) > 1e-3).all()
    f = st["f_env"][np.linalg.norm(st["f_env"], axis=1) > 0.1]
    assert len(f) > 100, "never touched the wall"
    n = np.array(DEMO_WALL_NORMAL[:3]) / np.linalg.norm(DEMO_WALL_NORMAL[:3])
    np.testing.assert_allclose(f / np.linalg.norm(f, axis=1)[:, None], np.broadcast_to(n, f.shape), atol=1e-9)
    # the metrics report the norm and each axis
    assert len(s["metrics"]["force"]["axes"]["rms"]) == 3
    assert (out / "slave.png").stat().st_size > 10_000
    rc, _, err = teleop("demo", "--dof", "9", "--mode", "local")
    assert rc == 2 and "dof" in err
