"""ReplayMaster: a master's log written with McapLog + logschema, replayed in force mode (the recorded f_h,
exactly, driving the SimMaster integrator) and motion mode (the recorded state, commands ignored); the time
origin at the first live row; bad logs are one-line UserErrors."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import UserError
from common.io.logschema import TOPICS, open_channels, row
from common.io.mcaplog import McapLog
from common.io.replaydevice import ReplayMaster
from common.science.plant import MasterCoeffs, PlantParams, master_plant_step

DT_NS = 1_000_000
T0 = 5_000_000_000  # the recording's monotonic clock
N0 = 77_000_000_123  # ours: another origin


def write_log(path, n=300, dof=1, first_live=10, seed=1, f_h=None, x=None, t_ns=None):
    """A master log of ``n`` ticks at 1 kHz; has_peer from row ``first_live`` on; returns the columns."""
    rng = np.random.default_rng(seed)
    shape = (n,) if dof == 1 else (n, dof)
    f_h = rng.normal(size=shape) if f_h is None else f_h
    x = np.cumsum(rng.normal(size=shape), axis=0) * 1e-3 if x is None else x
    xdot = rng.normal(size=shape)
    t_ns = T0 + DT_NS * np.arange(n) if t_ns is None else t_ns
    # row() fills what is not given with a scalar 0; a multi-DOF row needs its other per-axis fields as arrays
    axes = {f.name: np.zeros(dof) for f in TOPICS["/master/state"].fields if f.axis} if dof > 1 else {}
    with McapLog(path) as log:
        ch = open_channels(log, ["/master/state"], dof)["/master/state"]
        for i in range(n):
            log.write(ch, int(t_ns[i]), row("/master/state", **{**axes, "t_ns": int(t_ns[i]), "x": x[i],
                                                                "xdot": xdot[i], "f_h": f_h[i],
                                                                "has_peer": int(i >= first_live), "seq": i}))
    return {"f_h": f_h, "x": x, "xdot": xdot, "t_ns": t_ns}


@pytest.mark.parametrize("dof", [1, 3])
def test_force_mode_reproduces_the_recorded_hand_exactly(tmp_path, dof):
    rec = write_log(tmp_path / "m.mcap", dof=dof)
    plant = PlantParams(m_master=0.7, b_master=0.3)
    dev = ReplayMaster(tmp_path / "m.mcap", "force", dt=1e-3, plant=plant)
    assert dev.dof == dof and dev.rows == 290
    dev.command(N0 - DT_NS, 0.0, 0.0)  # before teleoperation: no hand
    assert np.all(dev.read(N0).f_ext == 0)
    dev.set_safe(N0, False)
    mc = MasterCoeffs.make(2.0, 1e-3, 0.7, 0.3, 0.0)
    x = xd = 0.0 if dof == 1 else np.zeros(dof)
    got = []
    for i in range(290):
        f_cmd = 0.1 * i if dof == 1 else np.full(dof, 0.1 * i)
        dev.command(N0 + i * DT_NS, f_cmd, 2.0)
        s = dev.read(N0 + i * DT_NS)
        got.append(s.f_ext)
        x, xd = master_plant_step(x, xd, rec["f_h"][10 + i], f_cmd, mc)  # the same mass, by hand
        np.testing.assert_array_equal(s.x, x)
        np.testing.assert_array_equal(s.xdot, xd)
    np.testing.assert_array_equal(np.array(got), rec["f_h"][10:])  # bit for bit, from the first live row on
    assert not dev.done
    dev.command(N0 + 291 * DT_NS, 0.0, 0.0)  # past the last row and one period: the hand is gone
    assert dev.done and np.all(dev.read(0).f_ext == 0)


def test_force_mode_holds_rows_on_the_recorded_clock(tmp_path):
    """Half-period jitter on our ticks still shows each tick the row at or before its time, none invented."""
    rec = write_log(tmp_path / "m.mcap", n=50, first_live=0)
    dev = ReplayMaster(tmp_path / "m.mcap", "force", dt=1e-3)
    dev.set_safe(N0, False)
    jitter = [0, 400_000, 999_999, 1_000_000, 2_500_000]  # ns after the start
    want = [0, 0, 0, 1, 2]
    for e, w in zip(jitter, want):
        dev.command(N0 + e, 0.0)
        assert dev.read(N0 + e).f_ext == rec["f_h"][w]


def test_a_later_safe_state_does_not_pause_the_script(tmp_path):
    rec = write_log(tmp_path / "m.mcap", n=50, first_live=0)
    dev = ReplayMaster(tmp_path / "m.mcap", "force", dt=1e-3)
    dev.set_safe(N0, False)
    dev.set_safe(N0 + 5 * DT_NS, True)
    dev.set_safe(N0 + 9 * DT_NS, False)  # not a new origin
    dev.command(N0 + 20 * DT_NS, 0.0)
    assert dev.read(0).f_ext == rec["f_h"][20]


@pytest.mark.parametrize("dof", [1, 2])
def test_motion_mode_plays_the_state_back_and_ignores_commands(tmp_path, dof):
    rec = write_log(tmp_path / "m.mcap", dof=dof, n=40, first_live=4)
    dev = ReplayMaster(tmp_path / "m.mcap", "motion", dt=1e-3)
    before = dev.read(N0)
    np.testing.assert_array_equal(before.x, rec["x"][4])  # waiting where teleoperation began, at rest
    assert np.all(before.xdot == 0) and np.all(before.f_ext == 0)
    dev.set_safe(N0, False)
    for i in range(36):
        dev.command(N0 + i * DT_NS, 1e6 if dof == 1 else np.full(dof, 1e6), 0.0)  # pushes nothing
        s = dev.read(N0 + i * DT_NS)
        np.testing.assert_array_equal(s.x, rec["x"][4 + i])
        np.testing.assert_array_equal(s.xdot, rec["xdot"][4 + i])
        np.testing.assert_array_equal(s.f_ext, rec["f_h"][4 + i])
    end = dev.read(N0 + 100 * DT_NS)
    assert dev.done
    np.testing.assert_array_equal(end.x, rec["x"][-1])
    assert np.all(end.xdot == 0)


def test_a_motion_replay_may_carry_unmeasured_forces(tmp_path):
    f = np.full(20, np.nan)
    write_log(tmp_path / "m.mcap", n=20, first_live=0, f_h=f)
    dev = ReplayMaster(tmp_path / "m.mcap", "motion", dt=1e-3)
    dev.set_safe(N0, False)
    assert np.isnan(dev.read(N0).f_ext)
    with pytest.raises(UserError, match="f_h has non-finite"):
        ReplayMaster(tmp_path / "m.mcap", "force", dt=1e-3)


def test_bad_logs_are_one_line_user_errors(tmp_path):
    with pytest.raises(UserError, match="no such log file"):
        ReplayMaster(tmp_path / "missing.mcap", dt=1e-3)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(UserError, match="not an MCAP file"):
        ReplayMaster(tmp_path / "junk.mcap", dt=1e-3)
    with McapLog(tmp_path / "slave.mcap") as log:
        ch = open_channels(log, ["/slave/state"])["/slave/state"]
        log.write(ch, 1, row("/slave/state", t_ns=1))
    with pytest.raises(UserError, match="no /master/state"):
        ReplayMaster(tmp_path / "slave.mcap", dt=1e-3)
    write_log(tmp_path / "never.mcap", n=20, first_live=99)
    with pytest.raises(UserError, match="never live"):
        ReplayMaster(tmp_path / "never.mcap", dt=1e-3)
    write_log(tmp_path / "three.mcap", n=20, dof=3, first_live=0)
    with pytest.raises(UserError, match="3 axes, the core 2"):
        ReplayMaster(tmp_path / "three.mcap", dt=1e-3, dof=2)
    t = T0 + DT_NS * np.arange(20)
    t[12] = T0  # two runs in one file
    write_log(tmp_path / "back.mcap", n=20, first_live=0, t_ns=t)
    with pytest.raises(UserError, match="backwards"):
        ReplayMaster(tmp_path / "back.mcap", dt=1e-3)
    x = np.zeros(20)
    x[3] = np.inf
    write_log(tmp_path / "inf.mcap", n=20, first_live=0, x=x)
    with pytest.raises(UserError, match="x has non-finite"):
        ReplayMaster(tmp_path / "inf.mcap", "motion", dt=1e-3)
    ReplayMaster(tmp_path / "inf.mcap", "force", dt=1e-3)  # force mode does not use x
    for kw in ({"mode": "position"}, {"dt": 0.0}):
        with pytest.raises(UserError):
            ReplayMaster(tmp_path / "three.mcap", **{"dt": 1e-3, **kw})
