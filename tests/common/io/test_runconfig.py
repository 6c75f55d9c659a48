"""common.io.runconfig: the refusals of NaN/inf anywhere in a config and of values that disable safety,
the session id both daemons derive (a wire value: it must not change), the packet key, the default log
path and the in-process delay emulator."""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, field, replace

import pytest

from common.errors import UserError
from common.io.runconfig import (
    MAX_TIMEOUT_MS,
    LinkConfig,
    RunConfig,
    check_bounds,
    check_finite,
    default_log_path,
    emulator,
    packet_key,
    session_id,
)


@dataclass(frozen=True)
class Control:
    b: float = 10.0
    timeout_ms: float = 100.0
    rate_hz: float = 1000.0
    points: tuple = ((0.0, 0.0), (1.0, 0.05))
    gains: tuple = (1.0, 2.0)


@dataclass(frozen=True)
class Cfg:
    control: Control = field(default_factory=Control)
    run: RunConfig = field(default_factory=RunConfig)


@pytest.mark.parametrize("control, key", [
    (Control(b=float("nan")), "control.b: nan"),
    (Control(timeout_ms=float("inf")), "control.timeout_ms: inf"),
    (Control(gains=(1.0, float("-inf"))), "control.gains[1]: -inf"),
    (Control(points=((0.0, 0.0), (float("nan"), 0.05))), "control.points[1][0]: nan"),
])
def test_check_finite_names_the_dotted_key(control, key):
    check_finite(Cfg())  # finite: nothing to say
    with pytest.raises(UserError, match=re.escape(key) + " is not a finite number"):
        check_finite(Cfg(control=control))


def test_check_bounds_refuses_what_disables_safety_or_timing():
    check_bounds(Cfg())
    with pytest.raises(UserError, match="control.timeout_ms: 10001 is above the maximum 10000"):
        check_bounds(Cfg(control=Control(timeout_ms=MAX_TIMEOUT_MS + 1)))
    with pytest.raises(UserError, match="run.spin_us: 1000 us is not shorter than one tick"):
        check_bounds(Cfg(run=RunConfig(spin_us=1000)))  # 1 ms of spinning at 1 kHz: no time left to work
    check_bounds(Cfg(control=Control(rate_hz=500.0), run=RunConfig(spin_us=1000)))  # 2 ms ticks: fine
    allowed = sorted(os.sched_getaffinity(0))
    check_bounds(Cfg(run=RunConfig(cpu=allowed[0])))
    with pytest.raises(UserError, match=f"run.cpu: {allowed[-1] + 1} is not a CPU this process may use"):
        check_bounds(Cfg(run=RunConfig(cpu=allowed[-1] + 1)))


def test_session_id_is_a_stable_u64_of_the_name():
    # packets carry it: a master and a slave of different versions must still derive the same id
    assert session_id("default") == 6813580491816396220 and session_id("lab1") == 7723652313227402494
    assert session_id("lab2") != session_id("lab1") and 0 <= session_id("x") < 1 << 64


def test_packet_key(tmp_path, monkeypatch):
    assert packet_key(LinkConfig(insecure=True, key_file=tmp_path / "ignored")) is None
    k = tmp_path / "k.hex"
    k.write_text(bytes(range(32)).hex() + "\n")
    k.chmod(0o600)
    assert packet_key(LinkConfig(key_file=k)) == bytes(range(32))
    monkeypatch.delenv("TELEOP_KEY", raising=False)
    with pytest.raises(UserError, match="no packet key"):
        packet_key(LinkConfig())


def test_default_log_path_names_role_time_and_pid():
    p = default_log_path("slave")
    assert p.parent.name == "runs" and p.suffix == ".mcap"
    assert re.fullmatch(rf"slave-{time.strftime('%Y%m%d')}-\d{{6}}-{os.getpid()}", p.stem)


def test_emulator_delays_what_it_is_given():
    assert emulator(LinkConfig()) is None
    with pytest.raises(UserError, match="link.emulate_delay: "):
        emulator(LinkConfig(emulate_delay="warp:9"))
    emu = emulator(LinkConfig(emulate_delay="const:30ms"))
    now = time.monotonic_ns()
    emu.push(b"a", now)
    assert emu.pop(now + 29_000_000) == [] and emu.pop(now + 30_000_000) == [b"a"]
    lossy = emulator(replace(LinkConfig(emulate_delay="const:1ms"), emulate_loss=0.5))
    for i in range(400):
        lossy.push(i, now)
    assert 150 < len(lossy.pop(now + 10**9)) == 400 - lossy.dropped < 250
    with pytest.raises(UserError, match="loss must be in"):
        emulator(replace(LinkConfig(emulate_delay="const:1ms"), emulate_loss=1.0))
