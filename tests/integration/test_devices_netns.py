"""Issue 12's done-when: master and slave in two network namespaces at n = 3 axes, each driving an external
reference device process (``teleop device``) over its own Zenoh session as its plant. The slave's device
follows the master's (position) and reflects the contact force (force), and a killed device process puts
its daemon in the safe state within the watchdog timeout."""

from __future__ import annotations

import signal
import subprocess
import time

import numpy as np
import pytest

from app.pair import run_pair, teleop_cmd
from common.io.logmetrics import causal_error
from common.io.mcaplog import read_log
from tests.integration import faultlib as fl

pytestmark = [pytest.mark.root, pytest.mark.slow]

DOF = 3
TIMEOUT_MS = 100.0
DIRECTION = "1,0.5,0.25"


def _device(ns: str, role: str, out, extra: list[str]) -> subprocess.Popen:
    cmd = ["ip", "netns", "exec", ns, *teleop_cmd(), "device", "--role", role, "--dof", str(DOF), "--json",
           "--duration", "120s", *extra]
    return subprocess.Popen(cmd, stdout=open(out / f"device-{role}.out", "w"),
                            stderr=open(out / f"device-{role}.err", "w"))


def test_three_axes_with_external_devices_and_a_killed_device(tmp_path, table, require):
    require("ip", "iptables")
    out = tmp_path / "run"
    out.mkdir()
    devs: dict[str, subprocess.Popen] = {}
    marks: dict = {}

    def start_devices_then_kill_the_slaves(ctx):
        # the devices come up after the daemons: both daemons wait safe (device_lost) until they stream
        devs["master"] = _device(ctx.lab.a.ns, "master", out, ["--task", "wall", "--direction", DIRECTION])
        devs["slave"] = _device(ctx.lab.b.ns, "slave", out, ["--task", "wall"])
        time.sleep(7.0)
        marks["kill_ns"] = time.monotonic_ns()
        devs["slave"].send_signal(signal.SIGKILL)
        devs["slave"].wait(timeout=5)
        time.sleep(1.5)

    try:
        # no jitter: a reordering link makes Zenoh drop frames (see test_faults)
        res = run_pair(out, table, 10.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                       during=start_devices_then_kill_the_slaves,
                       extra_master=["--dof", str(DOF), "--device", "zenoh", "--sigma-fixed", "1"],
                       extra_slave=["--dof", str(DOF), "--device", "zenoh"])
    finally:
        for p in devs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    assert devs["master"].returncode == 0, (out / "device-master.err").read_text()[-2000:]

    m, s = read_log(res.master_log), read_log(res.slave_log)
    ms, ss = m.channels["/master/state"], s.channels["/slave/state"]
    assert ms["x"].shape[1:] == (DOF,) and ss["x"].shape[1:] == (DOF,)
    kinds_s = [e["kind"] for e in s.events]
    assert "device_back" in kinds_s and "device_back" in [e["kind"] for e in m.events]

    # teleoperation ran on the external devices: the slave's device was pushed into the wall along the
    # operator's direction, and tracked the master's device
    t_s = fl.t_ns(ss)
    live = (~fl.safe_mask(ss)) & (t_s < marks["kill_ns"])
    assert live.sum() > 3000, live.sum()
    d = np.array([float(x) for x in DIRECTION.split(",")])
    d /= np.linalg.norm(d)
    x_end = ss["x"][live][-500:].mean(axis=0)
    assert x_end[0] > 0.04, x_end  # reached the wall (at 0.05 m on axis 0; the push holds it there)
    # the axes move in the operator's proportions until the wall stops axis 0 (axes 1, 2 are free)
    assert x_end[1] > 0.2 * x_end[0] and x_end[2] > 0.1 * x_end[0], x_end
    # position: the slave follows the master's device (its pose one path delay earlier), within 5 mm
    pos = causal_error(ss, ms, "x")
    assert pos["matched"] > 3000 and pos["axes"]["rms"][0] < 5e-3, pos
    # force: at rest against the wall the force the operator feels equals the wall's force on the robot
    tm = fl.t_ns(ms)
    m_live = (~fl.safe_mask(ms)) & (tm < marks["kill_ns"])
    f_op = -ms["f"][m_live][-300:].mean(axis=0)  # the master shows -F_m to the operator (eq. 1 sign)
    f_env = ss["f_env"][live][-300:].mean(axis=0)
    assert f_env[0] > 1.0, f_env
    assert abs(abs(f_op[0]) - f_env[0]) < 0.15 * f_env[0] + 0.1, (f_op, f_env)

    # the killed slave device: the slave is safe within the watchdog timeout of its last sample
    after = [i for i in fl.safe_onsets(ss) if t_s[i] >= marks["kill_ns"] - 50_000_000]
    assert after, "the slave never went safe after its device was killed"
    onset = after[0]
    lost = [e for e in s.events if e["kind"] == "device_lost" and e.get("t_ns", 0) >= marks["kill_ns"] - 50_000_000]
    assert lost, "no device_lost event"
    gap_ms = (int(t_s[onset]) - marks["kill_ns"]) / 1e6
    assert gap_ms <= TIMEOUT_MS + 20.0, f"safe {gap_ms:.1f} ms after the kill (timeout {TIMEOUT_MS} ms)"
    assert fl.safe_mask(ss[onset:]).all(), "left the safe state without a device"
    assert not np.any(ss["wave_out"][onset:]), "a wave was sent without a device"
    print(f"MEASURED devices_netns safe_after_device_kill_ms={gap_ms:.1f} pos_rms_mm="
          f"{[round(1e3 * v, 3) for v in pos['axes']['rms']]} f_env={f_env.round(3).tolist()} "
          f"f_operator={f_op.round(3).tolist()}")
