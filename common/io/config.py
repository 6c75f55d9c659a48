"""Generic TOML -> nested frozen dataclasses, with dotted-key errors and CLI overrides.

``load_config(cls, path, overrides)``: start from the dataclass defaults, apply the TOML file's tables,
then each override whose value is not None (None = "flag not given"). Unknown keys, wrong types and
out-of-range values raise ``common.errors.UserError`` naming the dotted key, e.g. ``net.lease_ms``.

Supported field types: bool, int, float (ints accepted), str, pathlib.Path, ``X | None``, ``Literal[...]``,
``list[X]``/``tuple[X, ...]``, ``dict[str, X]`` and nested dataclasses (TOML tables). Per-field checks via
``field(metadata={"min": 0, "max": 10, "choices": (...)})``; a dataclass's ``__post_init__`` may raise
``ValueError`` for cross-field rules (reported with the table's dotted name). Units (``common.units``): a
numeric key whose name ends in ``_s``/``_ms``/``_us``/``_ns`` also takes a duration string (``timeout_ms =
"0.1s"`` is 100), a key named ``*loss*`` a loss string (``"2%"``).
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from common.errors import UserError

T = TypeVar("T")


class ConfigError(UserError):
    """A config value is wrong; the message names the dotted key."""


def _fmt(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _convert(tp: Any, v: Any, key: str) -> Any:
    origin, args = get_origin(tp), get_args(tp)
    if tp is Any:
        return v
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        errs = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, v, key)
            except ConfigError as e:
                errs.append(str(e))
        raise ConfigError(errs[0] if len(errs) == 1 else f"{key}: {_fmt(v)} matches none of {tp}")
    if origin is Literal:
        if v not in args:
            raise ConfigError(f"{key}: {_fmt(v)} is not one of {', '.join(map(repr, args))}")
        return v
    if dataclasses.is_dataclass(tp):
        if isinstance(v, tp):
            return v
        if not isinstance(v, dict):
            raise ConfigError(f"{key}: expected a table, got {type(v).__name__} {_fmt(v)}")
        return _build(tp, v, key)
    if origin in (list, tuple):
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{key}: expected an array, got {type(v).__name__} {_fmt(v)}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(v) != len(args):
                raise ConfigError(f"{key}: expected {len(args)} items, got {len(v)}")
            return tuple(_convert(a, x, f"{key}[{i}]") for i, (a, x) in enumerate(zip(args, v, strict=True)))
        et = args[0] if args else Any
        out = [_convert(et, x, f"{key}[{i}]") for i, x in enumerate(v)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(v, dict):
            raise ConfigError(f"{key}: expected a table, got {type(v).__name__} {_fmt(v)}")
        vt = args[1] if len(args) == 2 else Any
        return {str(k): _convert(vt, x, f"{key}.{k}") for k, x in v.items()}
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{key}: expected true/false, got {_fmt(v)}")
        return v
    if tp in (int, float) and isinstance(v, str):
        v = _unit_string(v, key)  # "100ms" for timeout_ms, "2%" for a loss: the grammar of common.units
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{key}: expected an integer, got {_fmt(v)}")
        return v
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {_fmt(v)}")
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise ConfigError(f"{key}: expected a string, got {_fmt(v)}")
        return v
    if tp is Path:
        if not isinstance(v, (str, Path)):
            raise ConfigError(f"{key}: expected a path string, got {_fmt(v)}")
        return Path(v)
    raise ConfigError(f"{key}: unsupported field type {tp!r}")  # a bug in the dataclass, named anyway


def _unit_string(v: str, key: str) -> Any:
    """A string for a numeric key: a duration if the key's name ends in a time unit (``timeout_ms``,
    ``holdoff_s``; converted to that unit), a loss if the name says loss; else left for the type check."""
    from common.units import DURATION_UNITS, UnitError, key_unit, parse_duration, parse_loss

    name = key.rsplit(".", 1)[-1]
    unit = key_unit(name)
    try:
        if unit is not None:
            x = parse_duration(v, default_unit=unit) / DURATION_UNITS[unit]
            return int(round(x)) if abs(x - round(x)) < 1e-9 else x
        if "loss" in name:
            return parse_loss(v)
    except UnitError as e:
        raise ConfigError(f"{key}: {e}") from None
    return v


def _check(f: dataclasses.Field, v: Any, key: str) -> None:
    md = f.metadata
    if v is None:
        return
    if "min" in md and v < md["min"]:
        raise ConfigError(f"{key}: {_fmt(v)} is below the minimum {md['min']}")
    if "max" in md and v > md["max"]:
        raise ConfigError(f"{key}: {_fmt(v)} is above the maximum {md['max']}")
    if "choices" in md and v not in md["choices"]:
        raise ConfigError(f"{key}: {_fmt(v)} is not one of {', '.join(map(repr, md['choices']))}")


def _build(cls: type[T], table: dict, prefix: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for k in table:
        if k not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{prefix + '.' if prefix else ''}{k}: unknown key (known: {known})")
    kw = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in table:
            v = _convert(hints[name], table[name], key)
            _check(f, v, key)
            kw[name] = v
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            if dataclasses.is_dataclass(hints[name]):
                kw[name] = _build(hints[name], {}, key)
            else:
                raise ConfigError(f"{key}: required key missing")
    try:
        return cls(**kw)
    except ValueError as e:
        raise ConfigError(f"{prefix or cls.__name__}: {e}") from None


def _as_table(obj: Any) -> Any:
    """Dataclass instance -> plain nested dict (so defaults and file merge the same way)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _as_table(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    return obj


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(cls: type[T], path: Path | str | None = None, overrides: dict[str, Any] | None = None) -> T:
    """Build a config from its defaults, a TOML file and dotted-key overrides.

    Parameters
    ----------
    cls : type
        The (frozen dataclass) config type; unknown keys are refused.
    path : Path or str, optional
        The TOML file.
    overrides : dict, optional
        Dotted key -> value (e.g. ``{"control.b": 12.0}``); a None value is ignored (a CLI flag that was
        not given).

    Returns
    -------
    cls
        The config.

    Raises
    ------
    ConfigError
        A missing or invalid file, an unknown key or a bad value, naming the dotted key (one line).
    """
    table: dict = {}
    if path is not None:
        p = Path(path)
        try:
            with p.open("rb") as fh:
                table = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {p}") from None
        except OSError as e:
            raise ConfigError(f"cannot read config file {p}: {e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: invalid TOML: {e}") from None
    for dotted, v in (overrides or {}).items():
        if v is None:
            continue
        parts = dotted.split(".")
        node = table
        for i, part in enumerate(parts[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"{'.'.join(parts[:i + 1])}: is not a table (override {dotted})")
            node = nxt
        node[parts[-1]] = _as_table(v)
    try:
        return _build(cls, table, "")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path is not None else str(e)) from None


def to_dict(obj: Any) -> Any:
    """A loaded config as plain data (Paths as strings), e.g. to log it as a JSON event.

    Parameters
    ----------
    obj : object
        A config dataclass (or any value).

    Returns
    -------
    dict or object
        Nested dicts and lists of plain values.
    """
    t = _as_table(obj)

    def conv(x):
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [conv(v) for v in x]
        return str(x) if isinstance(x, Path) else x

    return conv(t)
