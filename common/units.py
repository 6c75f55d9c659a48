"""The one unit grammar of every ``teleop`` command and config key: durations and loss.

Durations: a number with a unit, ``20ms``, ``0.02s``, ``1.5s``, ``200us``, ``500ns``, ``2min``; a bare
number is seconds, except for a flag or key whose name carries its unit (``--timeout-ms 100``,
``--spin-us 250``, ``timeout_ms = 100``), where it is in that unit, so old configs keep their meaning.
Loss: a fraction ``0.02`` or a percentage ``2%``.

    >>> parse_duration("20ms"), parse_duration("1.5s"), parse_duration("250", default_unit="ms")
    (0.02, 1.5, 0.25)
    >>> parse_loss("2%"), parse_loss("0.02")
    (0.02, 0.02)

Everything returns SI (seconds, fractions); errors are ``UnitError`` (a ``ValueError``) with one line
naming the text and showing the grammar. For argparse use ``duration_arg(...)`` / ``loss_arg()`` as
``type=``; ``app.cli`` makes argparse accept a leading minus (``--delay -5ms``) so that the type, not
argparse, reports it. For config files, ``common.io.config`` converts a string given to a float key whose
name ends in ``_s``, ``_ms``, ``_us`` or ``_ns`` with ``parse_duration`` into that key's unit, and a
string given to a ``loss`` key with ``parse_loss``.
"""

from __future__ import annotations

import argparse
import math
import re

# unit -> seconds
DURATION_UNITS: dict[str, float] = {"ns": 1e-9, "us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0,
                                    "h": 3600.0}
_NUM = r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?"
_DURATION = re.compile(rf"\s*({_NUM})\s*([a-zµ]*)\s*")
_LOSS = re.compile(rf"\s*({_NUM})\s*(%?)\s*")
DURATION_HELP = "a duration such as 20ms, 0.02s, 1.5s, 200us"
LOSS_HELP = "a loss such as 0.02 or 2%"


class UnitError(ValueError):
    """Text that is not a valid duration or loss; the message is one line."""


def _number(text: str | float | int, pattern: re.Pattern, what: str, grammar: str) -> tuple[float, str]:
    """``text`` as (number, suffix): a number as itself with no suffix (""), a string by ``pattern`` (group 1
    the number, group 2 the suffix); a bool or a string it does not match is a ``UnitError``, "not a
    {what}", showing ``grammar``."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return float(text), ""
    m = None if isinstance(text, bool) else pattern.fullmatch(str(text))
    if not m:
        raise UnitError(f"not a {what}: {text!r} ({grammar})")
    return float(m.group(1)), m.group(2)


def parse_duration(text: str | float | int, *, default_unit: str = "s", allow_negative: bool = False,
                   allow_zero: bool = True) -> float:
    """``text`` -> seconds. A bare number is in ``default_unit``. Negative values, NaN and infinities
    are refused (``allow_negative`` permits the sign); ``allow_zero=False`` refuses 0 too."""
    if default_unit not in DURATION_UNITS:
        raise ValueError(f"default_unit must be one of {', '.join(DURATION_UNITS)}")
    value, unit = _number(text, _DURATION, "duration", DURATION_HELP)
    unit = unit or default_unit
    if unit not in DURATION_UNITS:
        raise UnitError(f"unknown time unit {unit!r} in {text!r} (units: ns, us, ms, s, min, h)")
    if not math.isfinite(value):
        raise UnitError(f"not a finite duration: {text!r}")
    if value < 0 and not allow_negative:
        raise UnitError(f"negative duration {text!r}: a duration must be >= 0")
    if value == 0 and not allow_zero:
        raise UnitError(f"duration {text!r} must be > 0")
    return value * DURATION_UNITS[unit]


def parse_loss(text: str | float | int) -> float:
    """``0.02`` or ``2%`` -> 0.02; must lie in [0, 1] (0-100 %). A bare number above 1 is refused rather
    than read as a percentage (``tc``'s habit), so ``1`` always means 100 %."""
    value, suffix = _number(text, _LOSS, "loss", LOSS_HELP)
    pct = bool(suffix)
    frac = value / 100 if pct else value
    if not math.isfinite(frac) or not 0 <= frac <= 1:
        hint = f" (did you mean {value:g}%?)" if not pct and 1 < value <= 100 else ""
        raise UnitError(f"loss {text!r} is outside 0..1 (0%..100%){hint}")
    return frac


def format_duration(seconds: float) -> str:
    """A short human form: 0.02 -> '20ms', 1.5 -> '1.5s', 2e-4 -> '200us'."""
    a = abs(seconds)
    if a == 0:
        return "0s"
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6)):
        if a >= scale:
            return f"{seconds / scale:g}{unit}"
    return f"{seconds / 1e-9:g}ns"


# -- argparse adapters --------------------------------------------------------------------------------------
def duration_arg(default_unit: str = "s", *, unit: str | None = None, allow_negative: bool = False,
                 allow_zero: bool = True):
    """An argparse ``type=``: parse a duration and return it in ``unit`` (default seconds; e.g. ``"ms"`` for
    a flag whose code wants milliseconds). A bare number is in ``default_unit``."""
    out = DURATION_UNITS[unit or "s"]

    def conv(text: str) -> float:
        try:
            return parse_duration(text, default_unit=default_unit, allow_negative=allow_negative,
                                  allow_zero=allow_zero) / out
        except UnitError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    conv.__name__ = "duration"
    return conv


def loss_arg():
    """An argparse ``type=`` for a loss (fraction)."""

    def conv(text: str) -> float:
        try:
            return parse_loss(text)
        except UnitError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    conv.__name__ = "loss"
    return conv


def nonneg(kind=float, *, positive: bool = False):
    """An argparse ``type=`` for a plain number that must be >= 0 (or > 0): counts, rates, gains."""

    def conv(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a{'n integer' if kind is int else ' number'}: {text!r}") from None
        if isinstance(v, float) and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
        if v < 0 or (positive and v == 0):
            raise argparse.ArgumentTypeError(f"{text!r} must be {'> 0' if positive else '>= 0'}")
        return v

    conv.__name__ = "int" if kind is int else "number"
    return conv


def key_unit(key: str) -> str | None:
    """The duration unit a config key's name declares (``timeout_ms`` -> ``"ms"``), else None."""
    for suffix in ("_ns", "_us", "_ms", "_s"):
        if key.endswith(suffix):
            return suffix[1:]
    return None


def duration_list_arg(default_unit: str = "s"):
    """An argparse ``type=`` for a list of durations in seconds: ``20ms,50ms,0.1s``, ``lin:20ms:800ms:20``
    (evenly spaced, N values) or ``geom:10ms:1s:8`` (log-spaced)."""

    def conv(text: str) -> tuple[float, ...]:
        try:
            if text.startswith(("lin:", "geom:")):
                parts = text.split(":")
                if len(parts) != 4:
                    raise UnitError(f"{text!r}: expected lin:A:B:N or geom:A:B:N")
                kind, a, b, n = parts
                lo, hi = (parse_duration(x, default_unit=default_unit) for x in (a, b))
                try:
                    count = int(n)
                except ValueError:
                    raise UnitError(f"{text!r}: N must be an integer") from None
                if count < 1:
                    raise UnitError(f"{text!r}: N must be >= 1")
                if kind == "lin":
                    vals = [lo + (hi - lo) * i / max(count - 1, 1) for i in range(count)]
                else:
                    if lo <= 0 or hi <= 0:
                        raise UnitError(f"{text!r}: geom needs A, B > 0")
                    vals = [lo * (hi / lo) ** (i / max(count - 1, 1)) for i in range(count)]
                return tuple(round(v, 9) for v in vals)
            items = [x for x in text.split(",") if x.strip()]
            if not items:
                raise UnitError(f"not a list of durations: {text!r}")
            return tuple(parse_duration(x, default_unit=default_unit) for x in items)
        except UnitError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    conv.__name__ = "durations"
    return conv


def port_arg(text: str) -> int:
    """An argparse ``type=`` for a UDP/TCP port, 1..65535."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port {v} is outside 1..65535")
    return v
