"""RTT traces: the canonical CSV (``t_s,rtt_ms``; empty ``rtt_ms`` = lost probe).

Pure parsing over text; the only file access is in :func:`load_trace`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class TraceError(ValueError):
    """A trace file that cannot be read; the message names the file and line."""


@dataclass(frozen=True)
class Trace:
    """An RTT trace. ``t_s``: seconds since the first sample; ``rtt_ms``: round trip in ms, NaN = lost."""

    t_s: np.ndarray
    rtt_ms: np.ndarray
    source: str = ""

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def loss_fraction(self) -> float:
        return float(np.mean(np.isnan(self.rtt_ms))) if len(self) else 0.0


def parse_canonical_csv(text: str, source: str = "<text>") -> Trace:
    lines = text.splitlines()
    if not lines or lines[0].strip().replace(" ", "") != "t_s,rtt_ms":
        raise TraceError(f"{source}:1: expected header 't_s,rtt_ms'")
    t, r = [], []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) != 2:
            raise TraceError(f"{source}:{n}: expected 2 fields, got {len(parts)}: {line!r}")
        try:
            ts = float(parts[0])
            rv = float(parts[1]) if parts[1].strip() else math.nan
        except ValueError:
            raise TraceError(f"{source}:{n}: not a number: {line!r}") from None
        if not math.isfinite(ts) or (not math.isnan(rv) and (not math.isfinite(rv) or rv < 0)):
            raise TraceError(f"{source}:{n}: value out of range: {line!r}")
        if t and ts < t[-1]:
            raise TraceError(f"{source}:{n}: time goes backwards ({ts} < {t[-1]})")
        t.append(ts)
        r.append(rv)
    if not t:
        raise TraceError(f"{source}: no samples")
    return Trace(np.asarray(t, float), np.asarray(r, float), source)


def load_trace(path: str | Path) -> Trace:
    """Read a trace file (canonical CSV)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise TraceError(f"{p}: {e.strerror}") from None
    return parse_canonical_csv(text, str(p))
