"""The communication channel between the two wave ports (pure; no sockets, no clocks).

Each packet carries (seq, send tick, wave value, running integral of the wave up to its send tick).
Its one-way delay is drawn from a :class:`DelayModel`; it is lost with probability ``loss``
(Bernoulli). The receiver holds the newest packet by sequence number: a packet that arrives after a
newer one (reordering under jitter) is dropped, as the daemons do.

For the offline simulator the whole delay realisation is independent of the loop state, so it is
drawn up front: :func:`newest_index` turns per-packet arrival ticks into "index of the newest packet
held at each receive tick", a vectorised scatter-max + running max. The live daemons use
:class:`DelayLine`, the same semantics on real timestamps.
"""

from __future__ import annotations

import heapq
import math
import zlib
from dataclasses import dataclass

import numpy as np


def parse_duration(text: str) -> float:
    """'50ms' -> 0.05, '1.5s' -> 1.5, '200us' -> 2e-4; a bare number is seconds; negatives refused
    (the one grammar: ``common.units.parse_duration``)."""
    from common.units import parse_duration as _parse

    return _parse(text)


@dataclass(frozen=True)
class DelayModel:
    """One-way delay per packet, in seconds.

    kind "const": ``mean``; "normal": N(``mean``, ``std``) truncated at 0 (the seed's model, Sec. IV);
    "exp": ``base`` + Exp(mean ``mean`` - ``base``) (the seed saw exponential delays on short paths);
    "trace": replay ``trace_s`` (one-way delays, e.g. RTT/2 of a measured trace), sample i in force for
    packets sent in [i*``step``, (i+1)*``step``), NaN samples hold the previous value, wrapping around;
    "steps": piecewise constant ``levels`` = ((t_start_s, delay_s), ...) plus optional normal ``std``.
    """

    kind: str = "const"
    mean: float = 0.05
    std: float = 0.0
    base: float = 0.0
    trace_s: tuple[float, ...] = ()
    step: float = 1.0
    levels: tuple[tuple[float, float], ...] = ()
    label: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("const", "normal", "exp", "trace", "steps"):
            raise ValueError(f"delay kind must be const, normal, exp, trace or steps, not {self.kind!r}")
        if not (math.isfinite(self.mean) and self.mean >= 0 and self.std >= 0 and self.base >= 0):
            raise ValueError("delay mean/std/base must be finite and >= 0")
        if self.kind == "exp" and self.mean < self.base:
            raise ValueError("exp delay: mean must be >= base")
        if self.kind == "trace":
            arr = np.asarray(self.trace_s, dtype=float)
            if arr.size == 0 or not np.any(np.isfinite(arr)):
                raise ValueError("trace delay model needs at least one finite sample")
            if np.any(arr[np.isfinite(arr)] < 0):
                raise ValueError("trace delays must be >= 0")
            if not self.step > 0:
                raise ValueError("trace step must be > 0 s")
        if self.kind == "steps" and not self.levels:
            raise ValueError("steps delay model needs levels")

    @staticmethod
    def parse(text: str, trace_loader=None) -> DelayModel:
        """Parse ``const:50ms``, ``normal:100ms,20ms``, ``exp:30ms`` (or ``exp:BASE,MEAN``),
        ``trace:FILE.csv`` (optionally ``trace:FILE.csv,step=100ms``: T = RTT/2, one sample per step,
        default step the trace's own interval), ``steps:20ms@0s,150ms@5s[,std=2ms]``."""
        kind, _, rest = text.partition(":")
        kind = kind.strip()
        try:
            if kind == "const":
                return DelayModel("const", mean=parse_duration(rest), label=text)
            if kind == "normal":
                m, s = rest.split(",")
                return DelayModel("normal", mean=parse_duration(m), std=parse_duration(s), label=text)
            if kind == "exp":
                parts = rest.split(",")
                if len(parts) == 1:
                    return DelayModel("exp", mean=parse_duration(parts[0]), label=text)
                return DelayModel("exp", base=parse_duration(parts[0]), mean=parse_duration(parts[1]),
                                  label=text)
            if kind == "steps":
                std = 0.0
                levels = []
                for part in rest.split(","):
                    if part.startswith("std="):
                        std = parse_duration(part[4:])
                        continue
                    d, _, t = part.partition("@")
                    levels.append((parse_duration(t or "0"), parse_duration(d)))
                levels.sort()
                mean = levels[0][1]
                return DelayModel("steps", mean=mean, std=std, levels=tuple(levels), label=text)
            if kind == "trace":
                path, *opts = rest.split(",")
                step = None
                for o in opts:
                    if o.startswith("step="):
                        step = parse_duration(o[5:])
                    else:
                        raise ValueError(f"unknown trace option {o!r}")
                if trace_loader is None:
                    from common.trace import load_trace as trace_loader
                tr = trace_loader(path)
                one_way = np.asarray(tr.rtt_ms, float) / 2000.0
                if step is None:
                    dts = np.diff(tr.t_s)
                    step = float(np.median(dts)) if dts.size else 1.0
                fin = one_way[np.isfinite(one_way)]
                return DelayModel("trace", mean=float(fin.mean()) if fin.size else 0.0,
                                  trace_s=tuple(one_way.tolist()), step=step, label=text)
        except (ValueError, TypeError) as e:
            raise ValueError(f"bad delay spec {text!r}: {e}") from None
        raise ValueError(f"bad delay spec {text!r}: kind must be const, normal, exp, trace or steps")

    def stable_id(self) -> int:
        """A hash of the model that does not change between processes (for seeding)."""
        return zlib.crc32(repr((self.kind, self.mean, self.std, self.base, self.step, self.levels,
                                len(self.trace_s))).encode())

    def draw(self, send_t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One-way delay (s) for packets sent at times ``send_t`` (s)."""
        n = send_t.shape[0]
        if self.kind == "const":
            return np.full(n, self.mean)
        if self.kind == "normal":
            return np.maximum(rng.normal(self.mean, self.std, n), 0.0)
        if self.kind == "exp":
            return self.base + rng.exponential(self.mean - self.base, n) if self.mean > self.base \
                else np.full(n, self.base)
        if self.kind == "steps":
            ts = np.array([lv[0] for lv in self.levels])
            ds = np.array([lv[1] for lv in self.levels])
            idx = np.clip(np.searchsorted(ts, send_t, side="right") - 1, 0, len(ds) - 1)
            d = ds[idx]
            if self.std > 0:
                d = np.maximum(d + rng.normal(0.0, self.std, n), 0.0)
            return d
        # trace
        tr = hold_nan(np.asarray(self.trace_s, float))
        idx = (np.floor(send_t / self.step).astype(np.int64)) % tr.size
        return tr[idx]

    def mean_at(self, t: float) -> float:
        """The model's nominal (mean) delay at time ``t`` (s): what a perfect predictor would say."""
        if self.kind == "steps":
            cur = self.levels[0][1]
            for ts, d in self.levels:
                if t >= ts:
                    cur = d
            return cur
        if self.kind == "trace":
            tr = hold_nan(np.asarray(self.trace_s, float))
            return float(tr[int(t // self.step) % tr.size])
        return self.mean


def hold_nan(x: np.ndarray) -> np.ndarray:
    """Replace NaNs by the previous finite value (leading NaNs by the first finite one)."""
    x = np.array(x, dtype=float)
    ok = np.isfinite(x)
    if not ok.any():
        raise ValueError("no finite samples")
    idx = np.where(ok, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    first = np.argmax(ok)
    idx[: first] = first
    return x[idx]


@dataclass(frozen=True)
class ChannelSpec:
    """Delay model for one direction plus Bernoulli loss probability ``loss`` (0..1)."""

    delay: DelayModel = DelayModel()
    loss: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), not {self.loss}")


def realise(spec: ChannelSpec, n: int, dt: float, seed: int, direction: int) -> np.ndarray:
    """Draw one channel realisation for ``n`` packets sent one per tick.

    Returns ``newest`` (int32, length n): at receive tick j, the index of the newest packet that has
    arrived (delay rounded up to the next receive tick, so a packet is used at the first tick at or
    after its arrival), or -1 if none yet. The RNG depends only on (seed, direction, model), so a
    configuration realised alone or inside a batch sees the same packets.
    """
    rng = np.random.default_rng([seed & 0xFFFFFFFF, direction, spec.delay.stable_id()])
    send_t = np.arange(n) * dt
    d = spec.delay.draw(send_t, rng)
    lost = rng.random(n) < spec.loss if spec.loss > 0 else np.zeros(n, bool)
    # ceil with a tolerance so a delay of exactly k ticks is k ticks despite rounding of k*dt; a packet
    # sent at tick k is usable from tick k+1 at the earliest (the loop's one-sample transport)
    arrive = np.arange(n) + np.maximum(np.ceil(d / dt - 1e-9).astype(np.int64), 1)
    return newest_index(arrive, lost, n)


def newest_index(arrive: np.ndarray, lost: np.ndarray, n: int) -> np.ndarray:
    """Index of the newest delivered packet at each of ``n`` receive ticks (-1 before the first)."""
    best = np.full(n, -1, dtype=np.int64)
    ok = (~lost) & (arrive < n)
    np.maximum.at(best, arrive[ok], np.nonzero(ok)[0])
    np.maximum.accumulate(best, out=best)
    return best.astype(np.int32)


class DelayLine:
    """Live in-process channel emulation (sans-I/O): ``push(item, now_ns)`` draws a delay and a loss
    decision; ``pop(now_ns)`` returns the items due by ``now_ns`` in arrival order. Used by the demo
    when it cannot inject delay on a real link. Items due at the same instant keep push order."""

    def __init__(self, spec: ChannelSpec, seed: int = 0, start_ns: int = 0):
        self.spec = spec
        self._rng = np.random.default_rng([seed & 0xFFFFFFFF, 7, spec.delay.stable_id()])
        self._heap: list[tuple[int, int, object]] = []
        self._n = 0
        self._start = start_ns
        self.dropped = 0

    def set_spec(self, spec: ChannelSpec) -> None:
        self.spec = spec

    def push(self, item, now_ns: int) -> None:
        t = np.array([(now_ns - self._start) * 1e-9])
        d = float(self.spec.delay.draw(t, self._rng)[0])
        if self.spec.loss > 0 and self._rng.random() < self.spec.loss:
            self.dropped += 1
            return
        heapq.heappush(self._heap, (now_ns + int(d * 1e9), self._n, item))
        self._n += 1

    def pop(self, now_ns: int) -> list:
        out = []
        while self._heap and self._heap[0][0] <= now_ns:
            out.append(heapq.heappop(self._heap)[2])
        return out

    def next_deadline(self) -> int | None:
        return self._heap[0][0] if self._heap else None
