"""ZenohDevice and DeviceServer over real Zenoh sessions on 127.0.0.1 (one process): states and commands
both ways, arrival stamps, the safe bit, bad messages counted and dropped, config bounds, clean exit."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from common.io.zdevice import DEFAULT_PORTS, DeviceLinkConfig, DeviceServer, ZenohDevice, device_keys
from common.wire import devicemsg as dm

ROOT = Path(__file__).resolve().parents[3]
pytestmark = pytest.mark.timeout(60)


def wait_for(pred, timeout=5.0, step=0.002):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(step)
    return False


@pytest.fixture
def pair(free_port):
    opened = []

    def make(dof: int, role: str = "slave", session: str = "zt"):
        ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        dev = ZenohDevice(DeviceLinkConfig(session=session, role=role, dof=dof, listen=(ep,)))
        srv = DeviceServer(DeviceLinkConfig(session=session, role=role, dof=dof, connect=(ep,)))
        opened.extend((dev, srv))
        return dev, srv

    yield make
    for o in opened:
        o.close()


@pytest.mark.parametrize("dof", [1, 3])
def test_states_and_commands_both_ways(pair, dof):
    dev, srv = pair(dof)
    assert dev.read(1) is None  # nothing yet
    x = 0.5 if dof == 1 else np.array([0.5, -1.0, 2.0])
    got = []

    def exchange():
        srv.publish_state(time.monotonic_ns(), x, 2 * x, 3 * x)
        dev.command(time.monotonic_ns(), -x, 4.0)
        s = dev.read(time.monotonic_ns())
        c = srv.poll_command()
        if c is not None:
            got.append(c)
        return s is not None and got

    assert wait_for(exchange), "no exchange within 5 s"
    s = dev.read(time.monotonic_ns())
    if dof == 1:
        assert isinstance(s.x, float) and isinstance(s.f_ext, float)  # the protocol's scalar fast path
        assert (s.x, s.xdot, s.f_ext) == (0.5, 1.0, 1.5)
    else:
        assert s.x.shape == (3,)
        np.testing.assert_array_equal(s.xdot, 2 * x)
        np.testing.assert_array_equal(s.f_ext, 3 * x)
    c = got[-1]
    np.testing.assert_array_equal(c.force, -np.atleast_1d(x))
    np.testing.assert_array_equal(c.damping, np.full(dof, 4.0))  # a scalar damping broadcast to every axis
    assert c.safe == 1  # the core never left its safe state
    assert dev.counters["rx"] >= 1 and srv.counters["rx"] >= 1
    assert dev.device_seq is not None and dev.device_t_ns is not None
    assert c.x_ref.size == 0 and c.xdot_ref.size == 0  # no set-point given: none sent


@pytest.mark.parametrize("dof", [1, 3])
def test_the_set_point_crosses_with_the_command(pair, dof):
    dev, srv = pair(dof)
    ref = 0.25 if dof == 1 else np.array([0.25, -0.5, 1.0])
    got = []

    def exchange():
        dev.command(time.monotonic_ns(), 1.0, 0.0, setpoint=(ref, -2 * np.asarray(ref)))
        c = srv.poll_command()
        if c is not None:
            got.append(c)
        return bool(got)

    assert wait_for(exchange), "no command within 5 s"
    np.testing.assert_array_equal(got[-1].x_ref, np.atleast_1d(ref))
    np.testing.assert_array_equal(got[-1].xdot_ref, -2 * np.atleast_1d(ref))
    dev.command(time.monotonic_ns(), 1.0, 0.0, setpoint=([1.0] * (dof + 1), [0.0] * (dof + 1)))  # wrong shape
    assert dev.counters["tx_errors"] == 1  # counted, not raised, not sent


def test_read_stamps_arrival_and_newest_wins(pair):
    dev, srv = pair(1)
    assert wait_for(lambda: (srv.publish_state(0, 0.0, 0.0, 0.0), dev.read(10))[1] is not None)
    for i in range(5):  # several samples between two reads: the newest is the one read
        srv.publish_state(1000 + i, float(i), 0.0, 0.0)
    assert wait_for(lambda: dev.read(20).x == 4.0)
    s = dev.read(30)
    assert s.t_ns == 20  # stamped by the read that received it, not re-stamped by later reads
    assert dev.device_t_ns == 1004  # the device's own stamp is kept apart
    srv.close()  # the device goes away: the sample stays, its stamp does not advance
    time.sleep(0.2)
    assert dev.read(10**12).t_ns == 20


def test_safe_bit_follows_set_safe_and_entering_it_publishes_at_once(pair):
    dev, srv = pair(3)
    assert wait_for(lambda: (dev.command(1, [1.0, 2.0, 3.0]), srv.poll_command())[1] is not None)
    dev.set_safe(2, False)
    dev.command(3, [1.0, 2.0, 3.0], [0.0, 1.0, 2.0])
    assert wait_for(lambda: (c := srv.poll_command()) is not None and c.t_ns == 3 and c.safe == 0)
    n = dev.counters["tx"]
    dev.set_safe(4, True)  # no command() call: the holding command goes out by itself
    assert dev.counters["tx"] == n + 1
    got = []
    assert wait_for(lambda: (c := srv.poll_command()) is not None and got.append(c) is None)
    assert got[-1].safe == 1 and got[-1].t_ns == 4
    np.testing.assert_array_equal(got[-1].damping, [0.0, 1.0, 2.0])  # the last command's, for the record


def test_bad_messages_are_counted_and_dropped(pair):
    dev, srv = pair(3)
    assert wait_for(lambda: (srv.publish_state(0, [0.0] * 3, [0.0] * 3, [0.0] * 3), dev.read(1))[1] is not None)
    time.sleep(0.3)  # the states the wait published after the first one arrive too (else rx grows below)
    dev.read(1)
    rx = dev.counters["rx"]
    good = dm.encode_state(5, 5, [9.0] * 3, [0.0] * 3, [0.0] * 3)
    bad = [good[:-5], b"\x00\x00" + good[2:], dm.encode_state(5, 5, [9.0] * 2, [0.0] * 2, [0.0] * 2),
           dm.encode_state(5, 5, [np.nan] * 3, [0.0] * 3, [0.0] * 3), b""]
    for b in bad:
        srv._z.put(b)  # what a broken device would publish
    assert wait_for(lambda: (dev.read(2), sum(dev.counters[r] for r in dm.REASONS))[1] == len(bad))
    assert {r: dev.counters[r] for r in dm.REASONS} == {"length": 2, "header": 1, "dof": 1, "value": 1}
    assert dev.counters["rx"] == rx
    np.testing.assert_array_equal(dev.read(3).x, [0.0] * 3)  # the last good sample, unchanged
    # and the device's side refuses bad commands the same way
    dev._z.put(dm.encode_command(1, 1, False, [1.0] * 3, [-1.0]))
    assert wait_for(lambda: (srv.poll_command(), srv.counters["value"])[1] == 1)


def test_command_with_a_wrong_shape_is_counted_not_raised(pair):
    dev, _ = pair(3)
    dev.command(1, [1.0, 2.0])  # two values for three axes: a bug upstream, the loop goes on
    dev.command(-5, [1.0, 2.0, 3.0])  # a negative time cannot be a uint64
    assert dev.counters["tx_errors"] == 2


def test_config_defaults_and_bounds():
    c = DeviceLinkConfig(role="master", dof=3)
    assert c.endpoints(daemon=True) == ((f"tcp/127.0.0.1:{DEFAULT_PORTS['master']}",), ())
    assert c.endpoints(daemon=False) == ((), (f"tcp/127.0.0.1:{DEFAULT_PORTS['master']}",))
    assert DeviceLinkConfig(role="slave").endpoints(True)[0] != c.endpoints(True)[0]  # both on one host
    given = DeviceLinkConfig(listen=("tcp/0.0.0.0:9000",))
    assert given.endpoints(True) == given.endpoints(False) == (("tcp/0.0.0.0:9000",), ())
    assert device_keys("s1", "slave") == {"state": "teleop/s1/device/slave/state",
                                          "command": "teleop/s1/device/slave/command"}
    for bad in ({"dof": 0}, {"dof": 17}, {"dof": 2.5}, {"role": "robot"}, {"ring": 0}, {"lease_ms": 10**9},
                {"session": "a/b"}, {"rt_queue": True}):
        with pytest.raises(ValueError):
            DeviceLinkConfig(**bad)


def test_process_exits_after_close(free_port):
    """An unclosed Zenoh session hangs the process at exit: ZenohDevice.close must leave it free to go."""
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    code = textwrap.dedent(f"""
        from common.io.zdevice import DeviceLinkConfig, DeviceServer, ZenohDevice
        d = ZenohDevice(DeviceLinkConfig(session="ex", dof=2, listen=("{ep}",)))
        s = DeviceServer(DeviceLinkConfig(session="ex", dof=2, connect=("{ep}",)))
        d.command(1, [0.0, 0.0]); s.publish_state(1, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
        d.close(); d.close(); s.close()
        print("closed")
    """)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "closed"
    assert time.monotonic() - t0 < 20
