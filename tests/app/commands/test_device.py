"""``teleop device``: the tick logic without I/O (hold before, on safe and on timeout; live otherwise), and the
real process over Zenoh on localhost at dof 3 -- a constant force moves it as SimSlave's integrator says, the
safe bit brakes it, a killed process freezes the daemon's stamps, SIGTERM ends it cleanly."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.commands.device import DeviceRunner
from common.science.device import SimMaster, SimSlave
from common.science.plant import OperatorProfile, PlantParams, Wall
from common.wire.devicemsg import decode_command, encode_command

ROOT = Path(__file__).resolve().parents[3]
MS = 1_000_000


def cmd(force, safe=False, damping=()):
    m, why = decode_command(encode_command(0, 1, safe, force, damping), len(force))
    assert why is None
    return m


class Recorder(SimSlave):
    """A SimSlave that notes each set_safe call."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.safe_calls = []

    def set_safe(self, now_ns, safe):
        self.safe_calls.append((now_ns, safe))


def free_slave(dof=2, m=1.0):
    return Recorder(PlantParams(m_slave=m), Wall(stiffness=0.0, damping=0.0, position=100.0), 1e-3, dof)


def test_runner_holds_until_a_live_command_and_on_safe():
    r = DeviceRunner(free_slave(), timeout_ns=100 * MS, hold_damping=20.0)
    s = r.tick(0, None)
    assert not r.live and np.all(s.x == 0) and r.plant.safe_calls == []  # born holding: no call needed
    r.tick(1 * MS, cmd([1.0, 2.0], safe=True))
    assert not r.live and np.all(r.plant.xdot == 0)  # safe = 1: force ignored
    r.tick(2 * MS, cmd([1.0, 2.0]))
    assert r.live and r.plant.safe_calls == [(2 * MS, False)]
    np.testing.assert_allclose(r.plant.xdot, [1e-3, 2e-3], rtol=1e-12)  # h F, one step
    for k in range(3, 50):
        r.tick(k * MS, None)  # no new command: the newest still applies
    np.testing.assert_allclose(r.plant.xdot, [48e-3, 96e-3], rtol=1e-12)
    v = r.plant.xdot.copy()
    r.tick(50 * MS, cmd([1.0, 2.0], safe=True))
    assert not r.live and r.plant.safe_calls[-1] == (50 * MS, True)
    np.testing.assert_allclose(r.plant.xdot, v * (1 - 1e-3 * 20.0), rtol=1e-12)  # the brake: -20 xdot


def test_runner_holds_when_commands_stop():
    r = DeviceRunner(free_slave(1), timeout_ns=100 * MS, hold_damping=5.0)
    r.tick(0, cmd([1.0]))
    assert r.live
    r.tick(100 * MS, None)
    assert r.live  # exactly the timeout: still live
    r.tick(100 * MS + 1, None)
    assert not r.live and r.changes == 2
    assert isinstance(r.plant.x, float)  # the one-axis plant keeps its scalar path
    r.tick(101 * MS, cmd([1.0], damping=[3.0]))
    assert r.live and r.changes == 3


def test_runner_starts_a_simulated_operator_at_the_first_live_command():
    op = OperatorProfile("step", amplitude=2.0, start=0.0)
    m = SimMaster(PlantParams(), op, 1e-3, 1)
    r = DeviceRunner(m, 100 * MS, 20.0)
    for k in range(5):
        assert r.tick(k * MS, cmd([0.0], safe=True)).f_ext == 0.0  # no hand before teleoperation
    assert r.tick(5 * MS, cmd([0.0])).f_ext == 2.0


# -- the process -----------------------------------------------------------------------------------------------
def start_device(*extra, ep):
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "device", "--json", "--connect", ep, *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    line = p.stderr.readline()
    assert json.loads(line)["event"] == "ready", line
    return p


@pytest.fixture
def device(free_port):
    from common.io.zdevice import DeviceLinkConfig, ZenohDevice

    procs, devs = [], []

    def make(dof, *extra, session="dt"):
        ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        dev = ZenohDevice(DeviceLinkConfig(session=session, role="slave", dof=dof, listen=(ep,)))
        devs.append(dev)
        procs.append(start_device("--session", session, "--role", "slave", "--dof", str(dof), *extra, ep=ep))
        return dev, procs[-1]

    yield make
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(10)
        p.stdout.close()
        p.stderr.close()
    for d in devs:
        d.close()


def wait_state(dev, timeout=10.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        s = dev.read(time.monotonic_ns())
        if s is not None:
            return s
        time.sleep(0.001)
    raise AssertionError("no state from the device process")


FREE = ("--mass", "2", "--friction", "0", "--wall-stiffness", "0", "--wall-damping", "0", "--wall-position", "100")


@pytest.mark.timeout(90)
def test_constant_force_over_zenoh_moves_it_as_simslave_predicts(device):
    dev, proc = device(3, *FREE, "--timeout", "1s", "--hold-damping", "20")
    s = wait_state(dev)
    assert np.all(s.x == 0) and np.all(s.xdot == 0) and np.all(s.f_ext == 0)  # holding, at rest
    F = np.array([1.0, -0.5, 0.25])
    dev.set_safe(time.monotonic_ns(), False)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.6:
        now = time.monotonic_ns()
        dev.command(now, F, 0.0)
        s = dev.read(now)
        time.sleep(0.001)
    elapsed = time.monotonic() - t0
    # From rest under a constant F, SimSlave's semi-implicit step gives xdot_k = k h F and
    # x_k = dt h F k(k+1)/2 (h = dt/m) after k live ticks. k is unknown (it depends on when the first command
    # arrived and on the process's timing), but every axis must give the same integer k = xdot/(hF), and
    # x must follow from it. Tolerance: floating-point rounding only (k < 1000 additions: ~1e-13
    # relative); another integrator (implicit x_k ~ k(k-1)/2, exact t^2/2) is off by ~1/k > 1e-3.
    dt, m = 1e-3, 2.0
    h = dt / m
    k = s.xdot / (h * F)
    assert np.ptp(k) < 1e-6 * k[0], k
    k = round(float(k[0]))
    assert 50 <= k <= elapsed / dt + 2, (k, elapsed)  # it ran, and no faster than its rate
    np.testing.assert_allclose(s.xdot, k * h * F, rtol=1e-9)
    np.testing.assert_allclose(s.x, dt * h * F * k * (k + 1) / 2, rtol=1e-9)
    assert np.all(s.f_ext == 0)  # free space
    # the safe bit: it brakes (factor 1 - h * 20 = 0.99 per tick: < 1 % left after 0.5 s)
    v = np.abs(s.xdot).max()
    dev.set_safe(time.monotonic_ns(), True)
    t1 = time.monotonic()
    while time.monotonic() - t1 < 0.6:
        now = time.monotonic_ns()
        dev.command(now, F, 0.0)  # still pushing: a held device ignores it
        s = dev.read(now)
        time.sleep(0.001)
    assert np.abs(s.xdot).max() < 0.1 * v
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["stopped"] == "SIGTERM" and summary["commands"] > 500 and summary["changes"] == 2
    assert sum(summary["refused"].values()) == 0
    events = [json.loads(ln)["event"] for ln in err.splitlines() if ln.startswith("{")]
    assert events == ["live", "hold"]
    assert dev.counters["rx"] > 500 and sum(dev.counters[r] for r in ("header", "length", "dof", "value")) == 0


@pytest.mark.timeout(60)
def test_a_killed_device_freezes_the_stamps(device):
    dev, proc = device(3, *FREE)
    s0 = wait_state(dev)
    time.sleep(0.05)
    s1 = dev.read(time.monotonic_ns())
    assert s1.t_ns > s0.t_ns  # while it runs, every read sees a new sample
    proc.kill()
    proc.wait(10)
    time.sleep(0.2)  # what was in flight has arrived
    frozen = dev.read(time.monotonic_ns()).t_ns
    t_kill = time.monotonic_ns()
    for _ in range(30):
        time.sleep(0.01)
        assert dev.read(time.monotonic_ns()).t_ns == frozen
    assert time.monotonic_ns() - frozen > 0.3e9 and frozen < t_kill  # a core's watchdog would time it out


def test_sigint_before_any_daemon_exits_cleanly(free_port):
    p = start_device("--dof", "2", ep=f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}")
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stopped"] == "SIGINT" and s["commands"] == 0 and s["ticks"] > 0


@pytest.mark.parametrize("args, msg", [
    (["--dof", "17"], "--dof 17: expected 1..16"),
    (["--dof", "2", "--direction", "1,0,0", "--role", "master"], "operator.direction has 3 values"),
    (["--dof", "0"], "must be > 0"),
    (["--rate-hz", "1e6"], "at most 20000"),
    (["--session", "a/b"], "session"),
])
def test_bad_flags_are_one_line_errors(args, msg):
    r = subprocess.run([sys.executable, "-m", "app.cli", "device", *args, "--duration", "0.2s"],
                       capture_output=True, text=True, timeout=30, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and msg in r.stderr, r.stderr


@pytest.mark.timeout(60)
def test_it_holds_a_timeout_after_the_last_command(device):
    """The default --timeout is 100 ms: one command, then silence -- live, then hold ~100 ms later."""
    dev, proc = device(2, *FREE)
    wait_state(dev)
    dev.set_safe(time.monotonic_ns(), False)
    dev.command(time.monotonic_ns(), [1.0, 0.0], 0.0)
    time.sleep(0.6)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    ev = [json.loads(ln) for ln in err.splitlines() if ln.startswith("{")]
    assert [e["event"] for e in ev] == ["live", "hold"], err
    gap = ev[1]["t_ns"] - ev[0]["t_ns"]
    assert 100 * MS <= gap <= 300 * MS, gap  # not before the timeout; late by at most the loaded machine's ticks


@pytest.mark.parametrize("dof", [1, 3])
def test_pd_from_the_set_point_at_the_daemons_gains_and_rate_is_the_daemons_force(dof):
    """``--pd kp,kd``: the reference device closes the slave's PD on the command's set-point itself. Fed the
    slave core's commands at the core's rate, its plant follows the core's own simulated plant."""
    from tests.corepair import cores, step

    sent = []

    class Tap(SimSlave):
        def command(self, now_ns, force, damping=0.0, setpoint=None):
            if setpoint is not None:
                sent.append((now_ns, setpoint))
            super().command(now_ns, force, damping, setpoint)

    m, s, sc = cores(dof, Tap)
    core_dev = s.dev
    r = DeviceRunner(SimSlave(sc.plant, sc.wall, 1e-3, dof), 100 * MS, 20.0, pd=(sc.plant.kp, sc.plant.kd))
    worst, n = 0.0, 0
    for k in range(3000):
        now = step(m, s, k) - 2
        if sent and sent[-1][0] == now + 2:
            x_ref, xd_ref = (np.atleast_1d(v) for v in sent[-1][1])
            msg, why = decode_command(encode_command(now + 2, k, False, np.zeros(dof), [], x_ref, xd_ref), dof)
            assert why is None
            r.tick(now + 2, msg)
            worst = max(worst, float(np.max(np.abs(np.atleast_1d(r.plant.x) - np.atleast_1d(core_dev.x)))))
            n += 1
    assert n > 2500 and r.live
    assert np.max(np.abs(np.atleast_1d(core_dev.x))) > 0.01  # it moved (into the wall)
    assert worst < 1e-9, worst  # the same trajectory, up to rounding


def test_pd_gains_are_checked():
    with pytest.raises(ValueError):
        DeviceRunner(free_slave(), 100 * MS, 20.0, pd=(1.0,))
    with pytest.raises(ValueError):
        DeviceRunner(free_slave(), 100 * MS, 20.0, pd=(-1.0, 2.0))
