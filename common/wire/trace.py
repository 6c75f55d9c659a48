"""RTT traces: canonical CSV (``t_s,rtt_ms``; empty ``rtt_ms`` = lost probe), raw ``ping`` output
(iputils with or without ``-D``, BusyBox, macOS), ``fping -D -e`` output and irtt's JSON output.

Pure parsing over text; the only file access is in :func:`load_trace` and :func:`write_trace`.

Raw ``ping`` output is read as follows (the choices are ours, iputils does not define a file format):

* a reply line ``64 bytes from HOST: icmp_seq=N ttl=T time=X ms`` is one sample; BusyBox's ``seq=N``
  and a ``time<X`` spelling are accepted too; BusyBox and macOS number probes from 0, iputils from 1;
* ``From HOST icmp_seq=N Destination Host Unreachable`` (iputils), ``Request timeout for icmp_seq N``
  (macOS) and ``no answer yet for icmp_seq=N`` (iputils ``-O``) mark probe N lost; they extend the
  probe range like a reply does;
* a truncated *last* line (a capture cut by Ctrl-C or a full disk: ``64 bytes from 10.6.1.6: icm``,
  with no line end after it, beginning like a line ping writes) is dropped with a
  :class:`TraceWarning` (kept in :attr:`Trace.warnings`), not an error;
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

``fping -D -e`` (or plain ``fping -c``) output: ``[stamp] HOST : [N], 64 bytes, X ms (Y avg, Z% loss)``
per reply, ``HOST : [N], timed out (...)`` per loss, sequence numbers from 0; the ``-D`` stamp is the
receive time as for ping; the summary ``HOST : xmt/rcv/%loss = T/R/L%`` gives trailing losses.
Lines of a second target are an error (one trace is one path).

irtt JSON (``irtt client -o FILE``): ``round_trips[]`` with ``seqno``, ``lost`` ("false", "true",
"true_down", "true_up") and ``delay.rtt`` in ns; ``t_s`` from ``timestamps.client.send.wall`` (ns),
else ``seqno`` x ``config.params.interval``.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class TraceError(ValueError):
    """A trace file that cannot be read; the message names the file and line."""


class TraceWarning(UserWarning):
    """Something in a trace file was dropped (e.g. a truncated last line); the message names file and line."""


@dataclass(frozen=True)
class Trace:
    """An RTT trace.

    Samples are in probe order; ``t_s`` is non-decreasing except for clock jitter smaller than half the
    typical interval, which is kept as measured (see :func:`parse_canonical_csv`).

    Parameters
    ----------
    t_s : ndarray
        Time of each probe since the first (s).
    rtt_ms : ndarray
        Its round trip (ms; NaN: lost).
    source : str
        Where it was read from (for messages).
    warnings : tuple of str
        What was dropped while reading (e.g. a truncated last line).
    """

    t_s: np.ndarray
    rtt_ms: np.ndarray
    source: str = ""
    warnings: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def loss_fraction(self) -> float:
        return float(np.mean(np.isnan(self.rtt_ms))) if len(self) else 0.0


CANONICAL_HEADER = "t_s,rtt_ms"


def parse_canonical_csv(text: str, source: str = "<text>") -> Trace:
    """Parse the canonical CSV (``t_s,rtt_ms``; an empty ``rtt_ms`` is a lost probe); ``text`` and ``source``
    as for :func:`parse_trace`.

    Raises :class:`TraceError` naming the line: a bad header, field count or number, a negative or non-finite
    value, or time going backwards by half a typical interval or more.
    """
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
# How an interrupted write can begin: a stamp, a reply or statistics line, an informational line.
_CUT = re.compile(r"(?:\[|\d|-|rtt|round|From|Request|no answer|PING)")
# Informational lines that name a lost probe: iputils unreachable / -O, macOS "Request timeout".
_LOST = re.compile(
    _STAMP + r"(?:From .*?\b(?:icmp_)?seq=(?P<a>\d+)\b|Request timeout for icmp_seq[= ](?P<b>\d+)\b|"
    r"no answer yet for icmp_seq=(?P<c>\d+)\b)"
)


def _first_line(text: str) -> str:
    """The first non-blank line of ``text``, stripped ("" when there is none)."""
    return next((ln.strip() for ln in text.splitlines() if ln.strip()), "")


def looks_like_ping(text: str) -> bool:
    """Whether the first non-empty line of ``text`` is a ping header or reply (used for auto-detection)."""
    first = _first_line(text)
    return bool(_HEADER.match(first) or _REPLY_LIKE.match(first))


def _check_interval(interval_s: float | None, source: str) -> None:
    if interval_s is not None and not (math.isfinite(interval_s) and interval_s > 0):
        raise TraceError(f"{source}: interval must be a positive number of seconds, got {interval_s!r}")


def _numbered_lines(text: str) -> list[tuple[int, str, str, bool]]:
    """The non-blank lines as (1-based number, line, stripped line, cut): ``cut`` is true for the last one
    when the text ends mid-line (a writer interrupted by Ctrl-C or a full disk leaves no line end)."""
    numbered = [(n, ln, ln.strip(), False) for n, ln in enumerate(text.splitlines(), start=1) if ln.strip()]
    if numbered and not text.endswith(("\n", "\r")):
        numbered[-1] = (*numbered[-1][:3], True)
    return numbered


def _bad_line(source: str, n: int, line: str, what: str, droppable: bool) -> str:
    """A line that does not parse: a :class:`TraceError` naming it, or, when ``droppable`` (a truncated last
    line), a :class:`TraceWarning`, its message returned for :attr:`Trace.warnings` (the caller stops there)."""
    if not droppable:
        raise TraceError(f"{source}:{n}: {what}: {line!r}")
    msg = f"{source}:{n}: dropped the truncated last line ({what}): {line!r}"
    warnings.warn(msg, TraceWarning, stacklevel=3)
    return msg


def _rtt(text: str, source: str, n: int, line: str) -> float:
    """A reply's RTT field (ms): a finite number >= 0, else a :class:`TraceError` naming the line."""
    try:
        rtt = float(text)
    except ValueError:
        raise TraceError(f"{source}:{n}: RTT is not a number: {line!r}") from None
    if not math.isfinite(rtt) or rtt < 0:
        raise TraceError(f"{source}:{n}: RTT out of range: {line!r}")
    return rtt


def _send_times(full: np.ndarray, seqs: np.ndarray, stamps: np.ndarray, interval_s: float | None,
                extrapolate_before: bool = True) -> np.ndarray:
    """The send time (s since the first) of every probe of ``full`` (consecutive sequence numbers).

    With stamps (``stamps[i]``: the send time of reply ``seqs[i]``, s; ``seqs`` ascending): interpolated by
    sequence, extrapolated past the last stamp (and, with ``extrapolate_before``, before the first; else
    held) at the median step per sequence number (``interval_s`` or 1 s with a single stamp), kept
    monotonic where the clock stepped back. Without: ``interval_s`` (s; None: 1 s) apart.
    """
    if not len(stamps):
        return (full - full[0]) * (interval_s or 1.0)
    step = float(np.median(np.diff(stamps) / np.diff(seqs))) if len(seqs) >= 2 else (interval_s or 1.0)
    t = np.interp(full, seqs, stamps)
    after = full > seqs[-1]
    t[after] = stamps[-1] + (full[after] - seqs[-1]) * step
    if extrapolate_before:
        before = full < seqs[0]
        t[before] = stamps[0] - (seqs[0] - full[before]) * step
    return np.maximum.accumulate(t - t[0])


def parse_ping_output(text: str, source: str = "<text>", interval_s: float | None = None) -> Trace:
    """Parse raw ``ping`` output (iputils with or without ``-D``, BusyBox, macOS; rules: module docstring);
    arguments as for :func:`parse_trace`, ``interval_s`` (s) inferred from the statistics line when not given
    (else 1 s).

    Raises :class:`TraceError` for a line that is not what ping writes, naming the file and line.
    """
    _check_interval(interval_s, source)
    seqs: list[int] = []
    rtts: list[float] = []
    stamps: list[float] = []
    seen: set[int] = set()
    lost_seqs: list[int] = []
    transmitted: int | None = None
    elapsed_ms: float | None = None
    wrap = 0
    last_raw: int | None = None
    dropped: list[str] = []
    for n, line, s, cut in _numbered_lines(text):
        m = _REPLY.match(s)
        if m is None:
            lm = _LOST.match(s)
            if lm is not None:
                lost_seqs.append(int(lm["a"] or lm["b"] or lm["c"]))
                continue
            st = _STATS.match(s)
            if st is not None:
                transmitted = int(st["tx"])
                elapsed_ms = float(st["ms"]) if st["ms"] else None
                continue
            if _INFO.match(s) and not _REPLY_LIKE.match(s):
                continue
            what = "malformed ping reply" if _REPLY_LIKE.match(s) else "not a ping output line"
            dropped.append(_bad_line(source, n, line, what, bool(cut and seqs and _CUT.match(s))))
            break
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
        rtt = _rtt(m["rtt"], source, n, line)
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
    if lost_seqs and not wrap:  # probes reported lost before the first / after the last reply
        first, last = min(first, min(lost_seqs)), max(last, max(lost_seqs))
    # iputils numbers probes from 1, BusyBox and macOS from 0; "transmitted" then tells how many
    # trailing probes went unanswered.
    origin = 0 if first == 0 else 1
    if transmitted is not None and first >= origin and transmitted + origin - 1 > last and not wrap:
        last = transmitted + origin - 1
    if last - first + 1 > 10_000_000:
        raise TraceError(f"{source}: icmp_seq range {first}..{last} is implausibly large")
    full = np.arange(first, last + 1)
    rtt_full = np.full(len(full), math.nan)
    rtt_full[seq_a - first] = rtt_a
    if not stamps and interval_s is None and transmitted and transmitted > 1 and elapsed_ms:
        interval_s = elapsed_ms / 1000.0 / (transmitted - 1)
    # Probes reported lost before the first reply keep its send time (they are not extrapolated).
    t_full = _send_times(full, seq_a, np.asarray(stamps, float)[order] if stamps else np.zeros(0), interval_s,
                         extrapolate_before=False)
    return Trace(np.asarray(t_full, float), rtt_full, source, tuple(dropped))


# --- fping ---------------------------------------------------------------------------------------------

_FPING = re.compile(
    _STAMP + r"(?P<host>\S+)\s+:\s+\[(?P<seq>\d+)\],\s+(?:(?P<bytes>\d+) bytes,\s+(?P<rtt>[^\s]+) ms"
    r"|(?P<lost>timed out))\b"
)
_FPING_LIKE = re.compile(_STAMP + r"\S+\s+:\s+\[")
_FPING_SUMMARY = re.compile(r"(?P<host>\S+)\s+:\s+xmt/rcv/%(?:loss|return) = (?P<tx>\d+)/(?P<rx>\d+)/")


def looks_like_fping(text: str) -> bool:
    """Whether the first non-empty line of ``text`` is an fping reply or loss line (used for auto-detection)."""
    return bool(_FPING_LIKE.match(_first_line(text)))


def parse_fping_output(text: str, source: str = "<text>", interval_s: float | None = None) -> Trace:
    """Parse ``fping -D -e -c N HOST`` (or without ``-D``) output (module docstring); arguments as for
    :func:`parse_trace`.

    Raises :class:`TraceError` for a line that does not parse, or lines of a second target.
    """
    _check_interval(interval_s, source)
    rtt_by_seq: dict[int, float] = {}
    stamp_by_seq: dict[int, float] = {}
    seen: set[int] = set()
    host: str | None = None
    transmitted: int | None = None
    dropped: list[str] = []
    for n, line, s, cut in _numbered_lines(text):
        summary = _FPING_SUMMARY.match(s)  # never a reply or loss line: no ``[N]``
        if summary is not None:
            transmitted = int(summary["tx"])
            continue
        m = _FPING.match(s)
        if m is None:
            what = "malformed fping line" if _FPING_LIKE.match(s) else "not an fping output line"
            droppable = bool(cut and seen and (_FPING_LIKE.match(s) or _CUT.match(s)))
            dropped.append(_bad_line(source, n, line, what, droppable))
            break
        if host is None:
            host = m["host"]
        elif m["host"] != host:
            raise TraceError(f"{source}:{n}: a second target {m['host']!r} (one trace is one path, {host!r})")
        seq = int(m["seq"])
        if seq in seen:
            continue
        seen.add(seq)
        if m["lost"]:
            continue
        rtt = rtt_by_seq[seq] = _rtt(m["rtt"], source, n, line)
        if m["stamp"] is not None:
            stamp_by_seq[seq] = float(m["stamp"]) - rtt / 1000.0
    if not rtt_by_seq:
        raise TraceError(f"{source}: no fping replies found")
    first, last = min(seen), max(seen)
    if transmitted is not None and transmitted - 1 > last:
        last = transmitted - 1  # fping numbers from 0
    full = np.arange(first, last + 1)
    rtt_full = np.full(full.size, math.nan)
    for q, r in rtt_by_seq.items():
        rtt_full[q - first] = r
    ks = np.array(sorted(stamp_by_seq), dtype=np.int64)
    t = _send_times(full, ks, np.array([stamp_by_seq[k] for k in ks], float), interval_s)
    return Trace(np.asarray(t, float), rtt_full, source, tuple(dropped))


# --- irtt JSON ----------------------------------------------------------------------------------------


def parse_irtt_json(text: str, source: str = "<text>") -> Trace:
    """Parse irtt's JSON output (``irtt client -o FILE``; module docstring); ``text`` and ``source`` as for
    :func:`parse_trace`.

    Raises :class:`TraceError`: not JSON, or no usable round trips.
    """
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise TraceError(f"{source}:{e.lineno}: not valid JSON: {e.msg}") from None
    trips = doc.get("round_trips") if isinstance(doc, dict) else None
    if not isinstance(trips, list) or not trips:
        raise TraceError(f"{source}: no irtt round_trips found")
    interval_ns = None
    try:
        interval_ns = float(doc["config"]["params"]["interval"])
    except (KeyError, TypeError, ValueError):
        pass
    seqs, rtts, sends = [], [], []
    for i, rt in enumerate(trips):
        try:
            seq = int(rt["seqno"])
            lost = str(rt.get("lost", "false")).lower()
            if lost in ("false", "0", ""):
                rtt = float(rt["delay"]["rtt"]) / 1e6
                if not math.isfinite(rtt) or rtt < 0:
                    raise ValueError("rtt out of range")
            else:
                rtt = math.nan
            send = rt.get("timestamps", {}).get("client", {}).get("send", {}).get("wall")
            send = int(send) if send is not None else None  # ns since 1970: float64 would lose 0.2 us
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise TraceError(f"{source}: round_trips[{i}] is not an irtt round trip ({e})") from None
        seqs.append(seq)
        rtts.append(rtt)
        sends.append(send)
    t0 = next((v for v in sends if v is not None), 0)
    sends = [math.nan if v is None else (v - t0) / 1e9 for v in sends]
    order = np.argsort(np.asarray(seqs), kind="stable")
    seq_a = np.asarray(seqs, np.int64)[order]
    rtt_a = np.asarray(rtts, float)[order]
    send_a = np.asarray(sends, float)[order]
    keep = np.concatenate(([True], np.diff(seq_a) > 0))  # a duplicate seqno: the first one counts
    seq_a, rtt_a, send_a = seq_a[keep], rtt_a[keep], send_a[keep]
    ok = np.isfinite(send_a)
    if ok.sum() >= 2:
        t = np.interp(seq_a, seq_a[ok], send_a[ok])
        t = np.maximum.accumulate(t - t[0])
    else:
        step = interval_ns / 1e9 if interval_ns and interval_ns > 0 else 1.0
        t = (seq_a - seq_a[0]) * step
    full = np.arange(seq_a[0], seq_a[-1] + 1)
    if full.size != seq_a.size:  # seqnos missing from the file altogether: lost as well
        r = np.full(full.size, math.nan)
        r[seq_a - seq_a[0]] = rtt_a
        t = np.interp(full, seq_a, t)
        rtt_a = r
    return Trace(np.asarray(t, float), rtt_a, source)


def parse_trace(text: str, source: str = "<text>", interval_s: float | None = None) -> Trace:
    """Auto-detect the format (canonical CSV, irtt JSON, fping or ping output) and parse.

    Parameters
    ----------
    text : str
        The file's text.
    source : str
        Its name, for messages.
    interval_s : float, optional
        The probe interval (s) for ping/fping output without ``-D`` stamps.

    Returns
    -------
    Trace
        Every probe in sequence order, a lost one with NaN RTT.

    Raises
    ------
    TraceError
        An unknown format or a line that does not parse, naming the file and line.
    """
    first = _first_line(text)
    if first.replace(" ", "") == CANONICAL_HEADER:
        return parse_canonical_csv(text, source)
    if first.startswith("{"):
        return parse_irtt_json(text, source)
    if looks_like_ping(text):
        return parse_ping_output(text, source, interval_s)
    if looks_like_fping(text):
        return parse_fping_output(text, source, interval_s)
    raise TraceError(f"{source}:1: neither a canonical trace CSV (header 't_s,rtt_ms'), ping or fping output"
                     " nor irtt JSON")


def load_trace(path: str | Path, interval_s: float | None = None) -> Trace:
    """Read a trace file: canonical CSV, ping/fping output or irtt JSON, detected from the content.

    Parameters
    ----------
    path : str or Path
        The file (a UTF-8 BOM is tolerated).
    interval_s : float, optional
        The probe interval (s) for ping output without ``-D`` stamps (else inferred).

    Returns
    -------
    Trace
        As :func:`parse_trace`, with the path as ``source``.

    Raises
    ------
    TraceError
        The file cannot be read or parsed; the message names it (and the line).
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
    """The canonical CSV text: ``t_s`` to the microsecond, ``rtt_ms`` to the nanosecond, lost = empty.

    Parameters
    ----------
    trace : Trace
        What to format (1-D arrays of equal length).

    Returns
    -------
    str
    """
    t = np.asarray(trace.t_s, float)
    r = np.asarray(trace.rtt_ms, float)
    if t.shape != r.shape or t.ndim != 1:
        raise TraceError(f"{trace.source or '<trace>'}: t_s and rtt_ms must be 1-D arrays of equal length")
    out = [CANONICAL_HEADER]
    for ts, rv in zip(t.tolist(), r.tolist(), strict=True):
        out.append(f"{ts:.6f}," + ("" if math.isnan(rv) else f"{rv:.6f}"))
    return "\n".join(out) + "\n"


def write_trace(path: str | Path, trace: Trace) -> None:
    """Write a trace as canonical CSV (written to a temporary file and renamed, so never half a file).

    Parameters
    ----------
    path : str or Path
        Where to write.
    trace : Trace
        What to write.

    Raises
    ------
    TraceError
        The file cannot be written.
    """
    p = Path(path)
    text = format_canonical_csv(trace)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(text)
        tmp.replace(p)
    except OSError as e:
        raise TraceError(f"{p}: {e.strerror or e}") from None
