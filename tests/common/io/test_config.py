"""TOML -> frozen dataclasses: defaults, nesting, overrides, and every error naming its dotted key."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from common.errors import UserError
from common.io.config import load_config, to_dict


@dataclass(frozen=True)
class Net:
    listen: tuple[str, ...] = ("udp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    lease_ms: int = field(default=1000, metadata={"min": 100})
    zenoh_config: Path | None = None


@dataclass(frozen=True)
class Loop:
    rate_hz: float = field(default=1000.0, metadata={"min": 1.0, "max": 10_000.0})
    mode: Literal["sleep", "spin"] = "spin"

    def __post_init__(self):
        if self.mode == "sleep" and self.rate_hz > 2000:
            raise ValueError("rate_hz > 2000 needs mode = 'spin'")


@dataclass(frozen=True)
class Cfg:
    session: int = 1
    name: str = "m"
    verbose: bool = False
    net: Net = field(default_factory=Net)
    loop: Loop = field(default_factory=Loop)
    gains: dict[str, float] = field(default_factory=dict)


def write(tmp_path, text) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_defaults_without_file():
    c = load_config(Cfg, None, {})
    assert c == Cfg()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.session = 2


def test_file_and_nested_tables(tmp_path):
    p = write(tmp_path, """
session = 42
[net]
connect = ["tcp/127.0.0.1:9000"]
zenoh_config = "z.json5"
[loop]
rate_hz = 500
[gains]
kp = 2
""")
    c = load_config(Cfg, p, {})
    assert c.session == 42 and c.net.connect == ("tcp/127.0.0.1:9000",)
    assert c.net.listen == ("udp/127.0.0.1:7447",)  # default kept
    assert c.net.zenoh_config == Path("z.json5")
    assert c.loop.rate_hz == 500.0 and isinstance(c.loop.rate_hz, float)
    assert c.gains == {"kp": 2.0}
    assert to_dict(c)["net"]["zenoh_config"] == "z.json5"


def test_overrides_only_when_given(tmp_path):
    p = write(tmp_path, "session = 42\n[net]\nlease_ms = 500\n")
    c = load_config(Cfg, p, {"session": None, "net.lease_ms": 300, "loop.mode": None, "verbose": True})
    assert c.session == 42 and c.net.lease_ms == 300 and c.loop.mode == "spin" and c.verbose


@pytest.mark.parametrize("text, needle", [
    ("sesion = 1\n", "sesion: unknown key"),
    ("[net]\nlisten_on = []\n", "net.listen_on: unknown key"),
    ("session = '1'\n", "session: expected an integer"),
    ("session = 1.5\n", "session: expected an integer"),
    ("verbose = 1\n", "verbose: expected true/false"),
    ("[net]\nlease_ms = 10\n", "net.lease_ms: 10 is below the minimum 100"),
    ("[net]\nconnect = [1]\n", r"net.connect\[0\]: expected a string"),
    ("[net]\nconnect = 'tcp/x'\n", "net.connect: expected an array"),
    ("[loop]\nmode = 'busy'\n", "loop.mode: 'busy' is not one of"),
    ("[loop]\nrate_hz = 1e6\n", "loop.rate_hz: 1000000.0 is above the maximum"),
    ("[loop]\nrate_hz = 5000\nmode = 'sleep'\n", "loop: rate_hz > 2000 needs mode"),
    ("net = 3\n", "net: expected a table"),
    ("[gains]\nkp = 'x'\n", "gains.kp: expected a number"),
    ("session = \n", "invalid TOML"),
])
def test_errors_name_the_key(tmp_path, text, needle):
    p = write(tmp_path, text)
    with pytest.raises(UserError, match=needle) as ei:
        load_config(Cfg, p, {})
    assert str(p) in str(ei.value)


def test_bad_override_and_missing_file(tmp_path):
    with pytest.raises(UserError, match="net.lease_ms: not a duration"):
        load_config(Cfg, None, {"net.lease_ms": "fast"})
    with pytest.raises(UserError, match="session: expected an integer"):
        load_config(Cfg, None, {"session.x": 1})
    with pytest.raises(UserError, match="not found"):
        load_config(Cfg, tmp_path / "nope.toml", {})


def test_required_field():
    @dataclass(frozen=True)
    class Need:
        host: str
        port: int = 1

    with pytest.raises(UserError, match="host: required key missing"):
        load_config(Need, None, {})
    assert load_config(Need, None, {"host": "h"}).host == "h"
