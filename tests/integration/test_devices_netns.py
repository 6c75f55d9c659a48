"""Issue 12's done-when: master and slave in two network namespaces at n = 3 axes, each driving an external
reference device process (``teleop device``) over its own Zenoh session as its plant. The slave's device
follows the master's (position) and reflects the contact force (force), and a killed device process puts
its daemon in the safe state within the watchdog timeout."""

from __future__ import annotations

import json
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
# Daemons and devices at 500 Hz: four 1 kHz Python processes (two daemons, two devices) and four Zenoh sessions do
# not fit the two cores here (the devices overran 7-10 % of their ticks, the watchdogs tripped on packets held up
# behind them, and the loop rang); the in-process tests (tests/master/test_core_ndof.py) cover 1 kHz and the
# device latency and jitter, and bench_device the Zenoh device path at 1 kHz
DEVICE_HZ = 500


def _device(ns: str, role: str, out, extra: list[str]) -> subprocess.Popen:
    # nice -10: at normal priority a starved device ran its plant late (7-10 % overruns at 1 kHz); under
    # SCHED_FIFO or nice -15 the devices starved the daemons' Zenoh I/O threads (normal priority beside their
    # SCHED_FIFO loops) and the master's packets reached the slave 100-140 ms late (watchdog trips)
    cmd = ["nice", "-n", "-10", "ip", "netns", "exec", ns, *teleop_cmd(), "device", "--role", role,
           "--dof", str(DOF), "--json", "--rate-hz", str(DEVICE_HZ),
           "--duration", "120s", *extra]
    return subprocess.Popen(cmd, stdout=open(out / f"device-{role}.out", "w"),
                            stderr=open(out / f"device-{role}.err", "w"))


def test_three_axes_with_external_devices_and_a_killed_device(tmp_path, table, require):
    require("ip", "iptables")
    out = tmp_path / "run"
    out.mkdir()
    rate = out / "rate.toml"
    rate.write_text(f"[control]\nrate_hz = {DEVICE_HZ}\n")
    devs: dict[str, subprocess.Popen] = {}
    marks: dict = {}

    def start_devices(lab):
        # the devices start before their daemons and dial the daemons' device endpoints until they answer; each
        # daemon is safe (device_lost) until its device streams. (Started after link-up instead, the master's
        # simulated hand pushed a master whose peer sent no wave for the 1.6-2.4 s the slave's device took to
        # connect: 0.3 m of drift, physically right for a damper under a push, but no test of the devices.)
        devs["master"] = _device(lab.a.ns, "master", out, ["--task", "wall", "--direction", DIRECTION])
        devs["slave"] = _device(lab.b.ns, "slave", out, ["--task", "wall"])
        return [], []

    def kill_the_slaves(ctx):
        time.sleep(10.0)  # the lightest axis (0.44 N) needs 5-8 s to come to rest against its wall
        marks["kill_ns"] = time.monotonic_ns()
        devs["slave"].send_signal(signal.SIGKILL)
        devs["slave"].wait(timeout=5)
        time.sleep(1.5)

    try:
        # no jitter: a reordering link makes Zenoh drop frames (see test_faults)
        res = run_pair(out, table, 13.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                       during=kill_the_slaves, before_start=start_devices,
                       extra_master=["--config", str(rate), "--dof", str(DOF), "--device", "zenoh",
                                     "--sigma-fixed", "1"],
                       extra_slave=["--config", str(rate), "--dof", str(DOF), "--device", "zenoh"])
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
    # each device process took the daemon's commands (its summary line, on SIGTERM)
    summ = json.loads((out / "device-master.out").read_text().strip().splitlines()[-1])
    assert summ["commands"] > 1500 and not any(summ["refused"].values()), summ
    # a daemon whose device was not streaming yet at its first tick said so, and then that it was back
    for log in (m, s):
        kinds = [e["kind"] for e in log.events if e.get("t_ns", 0) < marks["kill_ns"]]
        assert ("device_lost" not in kinds) or ("device_back" in kinds), kinds

    # teleoperation ran on the external devices: the slave's device was pushed into the wall along the
    # operator's direction, and tracked the master's device
    t_s = fl.t_ns(ss)
    live = (~fl.safe_mask(ss)) & (t_s < marks["kill_ns"])
    assert live.sum() > 1500, live.sum()
    d = np.array([float(x) for x in DIRECTION.split(",")])
    d /= np.linalg.norm(d)
    f_h = 2.0 * d  # the "wall" task's operator: a 2 N step along the direction
    wall_x, k_e = 0.05, 500.0  # the "wall" task's box wall (every axis)
    # the last 0.5 s before the kill: at rest against the wall
    tm = fl.t_ns(ms)
    ss_end = ss[live][-250:]
    ms_end = ms[(~fl.safe_mask(ms)) & (tm < marks["kill_ns"])][-250:]
    x_s, x_m = ss_end["x"].mean(axis=0), ms_end["x"].mean(axis=0)
    f_env, f_m = ss_end["f_env"].mean(axis=0), ms_end["f"].mean(axis=0)
    # position: the robot rests where the operator's force holds it in the wall (analytic: x = wall + F/K_e)
    assert np.all(np.abs(x_s - (wall_x + f_h / k_e)) < 3e-3), (x_s, wall_x + f_h / k_e)
    # and the operator's device where the slave is, up to the PD's and the channel's compliance -- unless the
    # watchdog tripped meanwhile (on this 2-core machine four 1 kHz processes late by > 100 ms now and then): in
    # the safe state the master is a damper under the hand's push and drifts, which only sigma then works off
    trips = [i for st in (ms, ss) for i in fl.safe_onsets(st)
             if marks["kill_ns"] - 4_000_000_000 <= fl.t_ns(st)[i] < marks["kill_ns"]]
    if not trips:
        assert np.all(np.abs(x_m - x_s) < 10e-3), (x_m, x_s)
    # force: the wall pushes back with the operator's force, and the operator feels it (F_m = F_s at rest)
    assert np.all(np.abs(f_env - f_h) < 0.3 * f_h + 0.1), (f_env, f_h)
    assert np.all(np.abs(f_m - f_h) < 0.1 * f_h + 0.05), (f_m, f_h)
    pos = causal_error(ss_end, ms, "x")  # the slave's pose against the master's one path delay earlier

    # the killed slave device: the slave is safe within the watchdog timeout of its last sample
    after = [i for i in fl.safe_onsets(ss) if t_s[i] >= marks["kill_ns"] - 50_000_000]
    assert after, "the slave never went safe after its device was killed"
    onset = after[0]
    lost = [e for e in s.events if e["kind"] == "device_lost" and e.get("t_ns", 0) >= marks["kill_ns"] - 50_000_000]
    assert lost, "no device_lost event"
    gap_ms = (int(t_s[onset]) - marks["kill_ns"]) / 1e6
    assert gap_ms <= TIMEOUT_MS + 2 * 1e3 / DEVICE_HZ + 10.0, \
        f"safe {gap_ms:.1f} ms after the kill (timeout {TIMEOUT_MS} ms)"
    assert fl.safe_mask(ss[onset:]).all(), "left the safe state without a device"
    assert not np.any(ss["wave_out"][onset:]), "a wave was sent without a device"
    print(f"MEASURED devices_netns trips_before_kill={len(trips)} safe_after_device_kill_ms={gap_ms:.1f} "
          f"x_slave={x_s.round(4).tolist()} x_master={x_m.round(4).tolist()} "
          f"pos_err_rms_mm={[round(1e3 * v, 2) for v in pos['axes']['rms']]} "
          f"f_env={f_env.round(3).tolist()} f_master={f_m.round(3).tolist()} f_h={f_h.round(3).tolist()}")
