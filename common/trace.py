"""RTT traces: canonical CSV (``t_s,rtt_ms``; empty ``rtt_ms`` = lost probe) and raw iputils ``ping`` output.

Pure parsing over text; the only file access is in :func:`load_trace` and :func:`write_trace`.

Raw ``ping`` output is read as follows (the choices are ours, iputils does not define a file format):

* a reply line ``64 bytes from HOST: icmp_seq=N ttl=T time=X ms`` is one sample; busybox's ``seq=N``
  and a ``time<X`` spelling are accepted too;
* with ``-D`` every reply line starts with ``[unix.seconds]`` (the *receive* time); the sample's
  ``t_s`` is then the send time, receive stamp minus the RTT, relative to the first send;
* without ``-D`` the time axis is ``(icmp_seq - first seq) * interval``; the interval is the one given,
  else inferred from the statistics line (``time T ms`` over ``transmitted - 1`` probes), else 1 s
  (the iputils default);
* every ``icmp_seq`` between the first and the last one (or up to ``N packets transmitted`` when the
  statistics line says so) that has no reply is a lost probe; sequence numbers wrap at 65536;
* ``(DUP!)`` replies and a second reply for an already seen sequence are ignored;
* informational lines (``PING``, ``From ... Destination Host Unreachable``, ``Request timeout``,
  ``no answer yet``, statistics, warnings) are skipped; a reply-looking line that does not parse and
  any other unrecognised line is an error naming the file and line, because it means the file is not
  what we think it is.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class TraceError(ValueError):
    """A trace file that cannot be read; the message names the file and line."""


@dataclass(frozen=True)
class Trace:
    """An RTT trace. ``t_s``: seconds since the first sample; ``rtt_ms``: round trip in ms, NaN = lost.

    Samples are in probe order; ``t_s`` is non-decreasing except for clock jitter smaller than half the
    typical interval, which is kept as measured (see :func:`parse_canonical_csv`).
    """

    t_s: np.ndarray
    rtt_ms: np.ndarray
    source: str = ""

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def loss_fraction(self) -> float:
        return float(np.mean(np.isnan(self.rtt_ms))) if len(self) else 0.0


CANONICAL_HEADER = "t_s,rtt_ms"


def parse_canonical_csv(text: str, source: str = "<text>") -> Trace:
    lines = text.splitlines()
    if not lines or lines[0].strip().replace(" ", "") != CANONICAL_HEADER:
        raise TraceError(f"{source}:1: expected header 't_s,rtt_ms'")
    t, r = [], []
    backwards: list[tuple[int, float, float]] = []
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
            backwards.append((n, ts, t[-1]))
        t.append(ts)
        r.append(rv)
    if not t:
        raise TraceError(f"{source}: no samples")
    ta = np.asarray(t, float)
    if backwards:
        # Real RIPE Atlas traces step back by ~2 s once in a while (the probe's clock jitter at a
        # 240 s interval); a step back of half a typical interval or more means a corrupt or spliced file.
        steps = np.diff(ta)
        typical = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 0.0
        for n, ts, prev in backwards:
            if prev - ts >= 0.5 * typical:
                raise TraceError(f"{source}:{n}: time goes backwards ({ts} < {prev})")
    return Trace(ta, np.asarray(r, float), source)


# --- raw iputils ping output -------------------------------------------------------------------------

_STAMP = r"(?:\[(?P<stamp>\d+(?:\.\d+)?)\]\s*)?"
_REPLY = re.compile(
    _STAMP + r"\d+ bytes from .*?\b(?:icmp_)?seq=(?P<seq>\d+)\b.*?\btime[=<]\s*(?P<rtt>[^\s]+?)\s*ms\b"
    r"(?P<rest>.*)$"
)
# A line that claims to be a reply; if _REPLY does not match it, the file is corrupt.
_REPLY_LIKE = re.compile(_STAMP + r"\d+ bytes from ")
_STATS = re.compile(
    r"(?P<tx>\d+) packets transmitted, (?P<rx>\d+) (?:packets )?received.*?(?:time (?P<ms>\d+)\s*ms)?$"
)
# Lines iputils (and busybox, macOS) print that carry no sample.
_INFO = re.compile(
    _STAMP
    + r"(?:PING |From |Request timeout|no answer yet|ping: |Warning|WARNING|--- |rtt |round-trip |pipe |"
    r"\d+ packets transmitted|Unable|Destination |Time to live exceeded)"
)
_HEADER = re.compile(_STAMP + r"PING \S+")


def looks_like_ping(text: str) -> bool:
    """True when the first non-empty line is a ping header or reply (used for auto-detection)."""
    for line in text.splitlines():
        s = line.strip()
        if s:
            return bool(_HEADER.match(s) or _REPLY_LIKE.match(s))
    return False


def parse_ping_output(text: str, source: str = "<text>", interval_s: float | None = None) -> Trace:
    """Parse raw iputils ``ping`` output (``-D`` or not) into a :class:`Trace` (rules: module doc)"""
    if interval_s is not None and not (math.isfinite(interval_s) and interval_s > 0):
        raise TraceError(f"{source}: interval must be a positive number of seconds, got {interval_s!r}")
    seqs: list[int] = []
    rtts: list[float] = []
    stamps: list[float] = []
    seen: set[int] = set()
    transmitted: int | None = None
    elapsed_ms: float | None = None
    wrap = 0
    last_raw: int | None = None
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        m = _REPLY.match(s)
        if m is None:
            if _REPLY_LIKE.match(s):
                raise TraceError(f"{source}:{n}: malformed ping reply: {line!r}")
            st = _STATS.match(s)
            if st is not None:
                transmitted = int(st["tx"])
                elapsed_ms = float(st["ms"]) if st["ms"] else None
                continue
            if _INFO.match(s):
                continue
            raise TraceError(f"{source}:{n}: not a ping output line: {line!r}")
        if "DUP!" in m["rest"]:
            continue
        raw = int(m["seq"])
        if raw > 65535:
            raise TraceError(f"{source}:{n}: icmp_seq out of range: {line!r}")
        # icmp_seq is 16 bits; a big step backwards is the counter wrapping, not reordering.
        if last_raw is not None and raw < last_raw - 32768:
            wrap += 65536
        elif last_raw is not None and raw > last_raw + 32768 and wrap:
            wrap -= 65536  # a late reply from before the wrap
        last_raw = raw
        seq = raw + wrap
        try:
            rtt = float(m["rtt"])
        except ValueError:
            raise TraceError(f"{source}:{n}: RTT is not a number: {line!r}") from None
        if not math.isfinite(rtt) or rtt < 0:
            raise TraceError(f"{source}:{n}: RTT out of range: {line!r}")
        has_stamp = m["stamp"] is not None
        if seqs and has_stamp != bool(stamps):
            raise TraceError(f"{source}:{n}: mixes lines with and without -D timestamps")
        if seq in seen:
            continue
        seen.add(seq)
        seqs.append(seq)
        rtts.append(rtt)
        if has_stamp:
            stamps.append(float(m["stamp"]) - rtt / 1000.0)
    if not seqs:
        raise TraceError(f"{source}: no ping replies found")
    order = np.argsort(np.asarray(seqs), kind="stable")
    seq_a = np.asarray(seqs, dtype=np.int64)[order]
    rtt_a = np.asarray(rtts, float)[order]
    first, last = int(seq_a[0]), int(seq_a[-1])
    # iputils numbers probes from 1, so "transmitted" tells how many trailing probes went unanswered.
    if transmitted is not None and first >= 1 and transmitted + first - 1 > last and not wrap:
        last = transmitted + first - 1
    if last - first + 1 > 10_000_000:
        raise TraceError(f"{source}: icmp_seq range {first}..{last} is implausibly large")
    full = np.arange(first, last + 1)
    rtt_full = np.full(len(full), math.nan)
    rtt_full[seq_a - first] = rtt_a
    if stamps:
        st_a = np.asarray(stamps, float)[order]
        if len(st_a) >= 2:
            step = float(np.median(np.diff(st_a) / np.diff(seq_a)))
        else:
            step = interval_s or 1.0
        # Lost probes get a send time interpolated by sequence (extrapolated at the ends).
        t_full = np.interp(full, seq_a, st_a)
        after = full > seq_a[-1]
        t_full[after] = st_a[-1] + (full[after] - seq_a[-1]) * step
        t_full = t_full - t_full[0]
        if np.any(np.diff(t_full) < 0):
            t_full = np.maximum.accumulate(t_full)  # clock steps backwards: keep time monotonic
    else:
        if interval_s is None:
            if transmitted and transmitted > 1 and elapsed_ms:
                interval_s = elapsed_ms / 1000.0 / (transmitted - 1)
            else:
                interval_s = 1.0
        t_full = (full - first) * interval_s
    return Trace(np.asarray(t_full, float), rtt_full, source)


def parse_trace(text: str, source: str = "<text>", interval_s: float | None = None) -> Trace:
    """Auto-detect the format (canonical CSV header or ping output) and parse."""
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    if first.replace(" ", "") == CANONICAL_HEADER:
        return parse_canonical_csv(text, source)
    if looks_like_ping(text):
        return parse_ping_output(text, source, interval_s)
    raise TraceError(f"{source}:1: neither a canonical trace CSV (header 't_s,rtt_ms') nor ping output")


def load_trace(path: str | Path, interval_s: float | None = None) -> Trace:
    """Read a trace file: canonical CSV or raw iputils ``ping`` output, detected from the content.

    ``interval_s`` is the probe interval for ping output without ``-D`` stamps (else inferred).
    """
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8-sig")  # tolerate a BOM from spreadsheet exports
    except OSError as e:
        raise TraceError(f"{p}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise TraceError(f"{p}: not a text file (byte {e.start} is not UTF-8)") from None
    return parse_trace(text, str(p), interval_s)


def format_canonical_csv(trace: Trace) -> str:
    """The canonical CSV text: ``t_s`` to the microsecond, ``rtt_ms`` to the nanosecond, lost = empty."""
    t = np.asarray(trace.t_s, float)
    r = np.asarray(trace.rtt_ms, float)
    if t.shape != r.shape or t.ndim != 1:
        raise TraceError(f"{trace.source or '<trace>'}: t_s and rtt_ms must be 1-D arrays of equal length")
    out = [CANONICAL_HEADER]
    for ts, rv in zip(t.tolist(), r.tolist(), strict=True):
        out.append(f"{ts:.6f}," + ("" if math.isnan(rv) else f"{rv:.6f}"))
    return "\n".join(out) + "\n"


def write_trace(path: str | Path, trace: Trace) -> None:
    """Write ``trace`` as canonical CSV (written to a temporary file and renamed, so never half a file)."""
    p = Path(path)
    text = format_canonical_csv(trace)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(text)
        tmp.replace(p)
    except OSError as e:
        raise TraceError(f"{p}: {e.strerror or e}") from None
