"""The one unit grammar (common/units.py) and its adoption by argparse flags and config keys."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

from app.cli import main
from common.errors import UserError
from common.io.config import load_config
from common.units import (
    UnitError,
    duration_arg,
    duration_list_arg,
    format_duration,
    key_unit,
    loss_arg,
    parse_duration,
    parse_loss,
)


@pytest.mark.parametrize("text, seconds", [
    ("20ms", 0.02), ("0.02s", 0.02), ("1.5s", 1.5), ("200us", 2e-4), ("500ns", 5e-7), ("2min", 120.0),
    (" 7 ms ", 0.007), (".5s", 0.5), ("1e-3s", 1e-3), ("3", 3.0), (0.25, 0.25), (4, 4.0)])
def test_durations(text, seconds):
    assert parse_duration(text) == pytest.approx(seconds, rel=1e-12)


def test_bare_numbers_take_the_default_unit():
    assert parse_duration("250", default_unit="ms") == pytest.approx(0.25)
    assert parse_duration(100, default_unit="ms") == pytest.approx(0.1)
    assert parse_duration("1s", default_unit="ms") == 1.0  # an explicit unit wins


@pytest.mark.parametrize("bad, msg", [
    ("-5ms", "negative duration"), ("fast", "not a duration"), ("5 m", "unknown time unit"), ("nan", "not a duration"),
    ("inf s", "not a duration"), ("", "not a duration"), ("1.2.3s", "not a duration"), (True, "not a duration")])
def test_bad_durations(bad, msg):
    with pytest.raises(UnitError, match=msg):
        parse_duration(bad)


def test_zero_and_sign_policy():
    assert parse_duration("-5ms", allow_negative=True) == pytest.approx(-0.005)
    with pytest.raises(UnitError, match="must be > 0"):
        parse_duration("0s", allow_zero=False)


@pytest.mark.parametrize("text, frac", [("0.02", 0.02), ("2%", 0.02), ("0", 0.0), ("100%", 1.0), ("1", 1.0),
                                        (" 2.5 % ", 0.025), (0.3, 0.3)])
def test_loss(text, frac):
    assert parse_loss(text) == pytest.approx(frac)


@pytest.mark.parametrize("bad, msg", [("2.5", "did you mean 2.5%"), ("101%", "outside"), ("-1%", "outside"),
                                      ("lots", "not a loss"), ("nan", "not a loss")])
def test_bad_loss(bad, msg):
    with pytest.raises(UnitError, match=msg):
        parse_loss(bad)


def test_format_round_trips():
    for s in (0.02, 1.5, 2e-4, 3e-8, 0.0):
        assert parse_duration(format_duration(s)) == pytest.approx(s)


def test_argparse_adapters():
    p = argparse.ArgumentParser()
    p.add_argument("--d", type=duration_arg("ms", unit="ms"))
    p.add_argument("--l", type=loss_arg())
    p.add_argument("--ds", type=duration_list_arg())
    a = p.parse_args(["--d", "0.15s", "--l", "3%", "--ds", "20ms,0.1s"])
    assert a.d == pytest.approx(150) and a.l == pytest.approx(0.03) and a.ds == pytest.approx((0.02, 0.1))
    assert p.parse_args(["--ds", "lin:10ms:30ms:3"]).ds == pytest.approx((0.01, 0.02, 0.03))
    assert p.parse_args(["--ds", "geom:10ms:1s:3"]).ds == pytest.approx((0.01, 0.1, 1.0))


def test_key_unit():
    assert [key_unit(k) for k in ("timeout_ms", "holdoff_s", "spin_us", "x_ns", "rate_hz", "b")] == \
        ["ms", "s", "us", "ns", None, None]


@dataclass(frozen=True)
class _Cfg:
    timeout_ms: float = 100.0
    lease_ms: int = 1000
    holdoff_s: float = 2.0
    loss: float = 0.0
    name: str = "x"


def test_config_keys_take_the_grammar(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('timeout_ms = "0.25s"\nlease_ms = "2s"\nholdoff_s = "1500ms"\nloss = "2%"\nname = "20ms"\n')
    c = load_config(_Cfg, p)
    assert c.timeout_ms == pytest.approx(250) and c.lease_ms == 2000 and isinstance(c.lease_ms, int)
    assert c.holdoff_s == pytest.approx(1.5) and c.loss == pytest.approx(0.02) and c.name == "20ms"
    assert load_config(_Cfg, None, {"timeout_ms": 50}).timeout_ms == 50  # bare numbers: the key's unit
    for bad, msg in (('timeout_ms = "-5ms"', "timeout_ms: negative duration"), ('loss = "3"', "loss: loss '3'"),
                     ('lease_ms = "1.5ms"', "lease_ms: expected an integer")):
        p.write_text(bad + "\n")
        with pytest.raises(UserError, match=msg):
            load_config(_Cfg, p)


@pytest.mark.parametrize("argv, msg", [
    (["demo", "--delay", "-5ms"], "argument --delay: negative duration '-5ms'"),
    (["sim", "--loss", "-0.1"], "argument --loss"),
    (["sim", "--duration", "-1"], "negative duration"),
    (["table", "--delays", "20ms,-1s"], "negative duration"),
    (["master", "--timeout", "-5ms"], "negative duration"),
    (["netem", "--dev", "lo", "--delay", "-5ms"], "negative duration"),
])
def test_negative_values_are_named_not_expected_one_argument(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and "expected one argument" not in err
    assert len(err.strip().splitlines()) == 1


def test_one_grammar_across_commands(capsys):
    """The same spellings are accepted by commands that used to disagree (table: seconds only; demo: bare ms;
    netem: percent)."""
    from app.cli import build_parser

    for argv in (["table", "--delays", "20ms,0.05s", "--loss", "2%"], ["demo", "--delay", "20ms", "--step-to", "0.15s"],
                 ["netem", "--dev", "lo", "--delay", "20ms", "--loss", "0.02"], ["sim", "--loss", "2%", "--dt", "1ms"],
                 ["experiment", "--loss", "2%", "--duration", "1.5s"], ["probe", "x", "--udp", "--timeout", "500ms"]):
        parser, _ = build_parser(argv)
        parser.parse_args(argv)


def test_a_bare_number_is_seconds_on_every_flag_without_a_unit_in_its_name():
    from app.cli import build_parser

    for argv, dest, want in ((["demo", "--delay", "0.02"], "delay", 20.0),  # the demo keeps ms internally
                             (["netem", "--dev", "lo", "--delay", "0.05"], "delay", 50.0),
                             (["sim", "--duration", "2"], "duration", 2.0),
                             (["master", "--timeout-ms", "150"], "timeout_ms", 150.0),
                             (["master", "--timeout", "0.15s"], "timeout_ms", 150.0)):
        parser, _ = build_parser(argv)
        assert getattr(parser.parse_args(argv), dest) == pytest.approx(want), argv
