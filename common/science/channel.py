"""The communication channel between the two wave ports (pure; no sockets, no clocks).

Each packet carries (seq, send tick, wave value, running integral of the wave up to its send tick).
Its one-way delay is drawn from a :class:`DelayModel`; it is lost by a :class:`ChannelSpec` loss
process (Bernoulli, or Gilbert-Elliott bursts). The receiver holds the newest packet by sequence
number: a packet that arrives after a newer one is dropped, as the daemons do.

**FIFO is the default.** A real path is a chain of queues: delay varies smoothly and a packet does not
overtake the one sent before it. The default models are FIFO -- "normal" and "steps" jitter is a
correlated (second-order low-pass, time constant ``tau``) process, traces are interpolated to the tick,
and every arrival is clamped to be no earlier than the previous packet's. The seed's independent
per-packet jitter, under which 1 kHz packets overtake each other (at 100 +- 20 ms only ~9 % of packets
are used and the held packet is ~0.7x the nominal delay old), stays available as the explicit ``iid``
kind (and ``exp``, also i.i.d.).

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

from common.units import parse_duration


@dataclass(frozen=True)
class DelayModel:
    """One-way delay per packet, in seconds.

    kind "const": ``mean``; "normal": ``mean`` + ``std`` x a correlated unit process (FIFO, time constant
    ``tau`` s), truncated at 0; "iid": N(``mean``, ``std``) drawn independently per packet, truncated at 0
    (the seed's model, Sec. IV; packets overtake each other); "exp": ``base`` + Exp(mean ``mean`` -
    ``base``), i.i.d. (the seed saw exponential delays on short paths); "trace": replay ``trace_s``
    (one-way delays, e.g. RTT/2 of a measured trace), sample i at t = i*``step``, linearly interpolated
    in between (``hold=True``: step-hold), NaN samples hold the previous value, wrapping around;
    "steps": piecewise constant ``levels`` = ((t_start_s, delay_s), ...) plus optional correlated ``std``.

    Parameters
    ----------
    kind : str
        One of :data:`KINDS`.
    mean : float
        Mean one-way delay (s); for "steps" the first level, for "trace" the mean of the samples.
    std : float
        Jitter standard deviation (s) of "normal", "iid" and "steps".
    base : float
        Minimum delay of "exp" (s).
    trace_s : tuple of float
        "trace": the one-way delay samples (s; NaN: lost, the previous value is held).
    step : float
        "trace": the time between samples (s).
    levels : tuple of (float, float)
        "steps": ``(t_start, delay)`` pairs (s, s), sorted.
    label : str
        The spec text it was parsed from (for reports).
    tau : float
        Time constant of the correlated jitter (s).
    hold : bool
        "trace": step-hold instead of linear interpolation.
    """

    kind: str = "const"
    mean: float = 0.05
    std: float = 0.0
    base: float = 0.0
    trace_s: tuple[float, ...] = ()
    step: float = 1.0
    levels: tuple[tuple[float, float], ...] = ()
    label: str = ""
    tau: float = 0.5
    hold: bool = False

    @property
    def fifo(self) -> bool:
        """True when packets never overtake each other (every kind but the i.i.d. ones)."""
        return self.kind not in ("iid", "exp")

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"delay kind must be one of {', '.join(KINDS)}, not {self.kind!r}")
        if not (math.isfinite(self.tau) and self.tau > 0):
            raise ValueError("jitter time constant tau must be > 0 s")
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
        """Parse a delay spec.

        Parameters
        ----------
        text : str
            ``const:50ms``, ``normal:100ms,20ms[,tau=500ms]`` (FIFO, correlated), ``iid:100ms,20ms``
            (independent per packet, reorders), ``exp:30ms`` (or ``exp:BASE,MEAN``), ``trace:FILE.csv``
            (optionally ``,step=100ms`` and ``,hold``: T = RTT/2, one sample per step, default step the
            trace's own interval), ``steps:20ms@0s,150ms@5s[,std=2ms][,tau=...]``. Durations take the unit
            grammar of :mod:`common.units` (a bare number is seconds).
        trace_loader : callable, optional
            ``path -> Trace`` for "trace" (default :func:`common.wire.trace.load_trace`).

        Returns
        -------
        DelayModel

        Raises
        ------
        ValueError
            ``bad delay spec '...': ...`` naming the problem.
        """
        kind, _, rest = text.partition(":")
        kind = kind.strip()
        try:
            if kind == "const":
                return DelayModel("const", mean=parse_duration(rest), label=text)
            if kind in ("normal", "iid"):
                m, s, *opts = rest.split(",")
                tau = 0.5
                for o in opts:
                    if not o.startswith("tau="):
                        raise ValueError(f"unknown option {o!r}")
                    tau = parse_duration(o[4:])
                return DelayModel(kind, mean=parse_duration(m), std=parse_duration(s), tau=tau, label=text)
            if kind == "exp":
                parts = rest.split(",")
                if len(parts) == 1:
                    return DelayModel("exp", mean=parse_duration(parts[0]), label=text)
                return DelayModel("exp", base=parse_duration(parts[0]), mean=parse_duration(parts[1]),
                                  label=text)
            if kind == "steps":
                std, tau = 0.0, 0.5
                levels = []
                for part in rest.split(","):
                    if part.startswith("std="):
                        std = parse_duration(part[4:])
                        continue
                    if part.startswith("tau="):
                        tau = parse_duration(part[4:])
                        continue
                    d, _, t = part.partition("@")
                    levels.append((parse_duration(t or "0"), parse_duration(d)))
                levels.sort()
                mean = levels[0][1]
                return DelayModel("steps", mean=mean, std=std, levels=tuple(levels), tau=tau, label=text)
            if kind == "trace":
                path, *opts = rest.split(",")
                step = None
                hold = False
                for o in opts:
                    if o.startswith("step="):
                        step = parse_duration(o[5:])
                    elif o == "hold":
                        hold = True
                    else:
                        raise ValueError(f"unknown trace option {o!r}")
                if trace_loader is None:
                    from common.wire.trace import load_trace as trace_loader
                tr = trace_loader(path)
                one_way = np.asarray(tr.rtt_ms, float) / 2000.0
                if step is None:
                    dts = np.diff(tr.t_s)
                    step = float(np.median(dts)) if dts.size else 1.0
                fin = one_way[np.isfinite(one_way)]
                return DelayModel("trace", mean=float(fin.mean()) if fin.size else 0.0,
                                  trace_s=tuple(one_way.tolist()), step=step, hold=hold, label=text)
        except (ValueError, TypeError) as e:
            raise ValueError(f"bad delay spec {text!r}: {e}") from None
        raise ValueError(f"bad delay spec {text!r}: kind must be one of {', '.join(KINDS)}")

    def stable_id(self) -> int:
        """A hash of the model that does not change between processes (for seeding).

        Returns
        -------
        int
            CRC-32 of the model's parameters.
        """
        return zlib.crc32(repr((self.kind, self.mean, self.std, self.base, self.step, self.levels,
                                len(self.trace_s), self.tau, self.hold)).encode())

    def draw(self, send_t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One-way delays for packets sent at the given times.

        Parameters
        ----------
        send_t : ndarray
            Send times (s), evenly spaced for the correlated kinds.
        rng : numpy.random.Generator
            The realisation's random stream.

        Returns
        -------
        ndarray
            One-way delay of each packet (s), >= 0.
        """
        n = send_t.shape[0]
        if self.kind == "const":
            return np.full(n, self.mean)
        if self.kind == "iid":
            return np.maximum(rng.normal(self.mean, self.std, n), 0.0)
        if self.kind == "normal":
            dt = float(send_t[1] - send_t[0]) if n > 1 else 1e-3
            return np.maximum(self.mean + self.std * smooth_noise(n, dt, self.tau, rng), 0.0)
        if self.kind == "exp":
            return self.base + rng.exponential(self.mean - self.base, n) if self.mean > self.base \
                else np.full(n, self.base)
        if self.kind == "steps":
            ts = np.array([lv[0] for lv in self.levels])
            ds = np.array([lv[1] for lv in self.levels])
            idx = np.clip(np.searchsorted(ts, send_t, side="right") - 1, 0, len(ds) - 1)
            d = ds[idx]
            if self.std > 0:
                dt = float(send_t[1] - send_t[0]) if n > 1 else 1e-3
                d = np.maximum(d + self.std * smooth_noise(n, dt, self.tau, rng), 0.0)
            return d
        return self._trace_at(send_t)

    def _trace_at(self, t: np.ndarray) -> np.ndarray:
        tr = hold_nan(np.asarray(self.trace_s, float))
        if self.hold or tr.size == 1:
            return tr[(np.floor(np.asarray(t) / self.step).astype(np.int64)) % tr.size]
        # linear interpolation between samples, wrapping from the last sample back to the first
        period = tr.size * self.step
        ph = np.mod(np.asarray(t, float), period) / self.step
        i = np.floor(ph).astype(np.int64) % tr.size
        f = ph - np.floor(ph)
        return tr[i] * (1.0 - f) + tr[(i + 1) % tr.size] * f

    def mean_at(self, t: float) -> float:
        """The model's nominal (mean) delay at a time: what a perfect predictor would say.

        Parameters
        ----------
        t : float
            Time since the start of the run (s).

        Returns
        -------
        float
            Mean one-way delay (s).
        """
        if self.kind == "steps":
            cur = self.levels[0][1]
            for ts, d in self.levels:
                if t >= ts:
                    cur = d
            return cur
        if self.kind == "trace":
            return float(self._trace_at(np.array([t]))[0])
        return self.mean


KINDS = ("const", "normal", "iid", "exp", "trace", "steps")


def _ar_coef(dt: float, tau: float) -> float:
    return math.exp(-dt / tau)


def smooth_noise(n: int, dt: float, tau: float, rng: np.random.Generator) -> np.ndarray:
    """A stationary unit-variance correlated process: white noise through two first-order low-passes of time
    constant ``tau`` (a second-order process, so the delay is smooth, as a queue's is). Started in its
    stationary state (a 5 tau burn-in).

    Parameters
    ----------
    n : int
        Number of samples.
    dt : float
        Sample spacing (s).
    tau : float
        Time constant of each low-pass (s).
    rng : numpy.random.Generator
        Random stream.

    Returns
    -------
    ndarray
        ``n`` samples of unit variance (dimensionless).
    """
    from scipy.signal import lfilter

    a = _ar_coef(dt, tau)
    burn = int(min(5 * tau / dt, 200_000))
    # stage 1: unit-variance AR(1); stage 2: unit-DC-gain low-pass of it, whose stationary variance is
    # (1 - a)^2 sum_m a^2m (2m + 1) = (1 + a^2)/(1 + a)^2 -- divided out
    x1 = lfilter([math.sqrt(1 - a * a)], [1.0, -a], rng.standard_normal(n + burn))
    x2 = lfilter([1 - a], [1.0, -a], x1)
    return x2[burn:] / _stage2_std(a)


def _stage2_std(a: float) -> float:
    return math.sqrt((1 + a * a) / ((1 + a) ** 2))


class SmoothJitter:
    """The live (scalar, per packet) twin of :func:`smooth_noise`: ``next(t_s)`` advances the same two
    low-passes by the time since the previous call and returns the unit-variance value.

    Parameters
    ----------
    tau : float
        Time constant of each low-pass (s).
    rng : numpy.random.Generator
        Random stream.
    dt_hint : float
        Expected time between calls (s), for the starting state.
    """

    def __init__(self, tau: float, rng: np.random.Generator, dt_hint: float = 1e-3):
        self.tau, self.rng = tau, rng
        a = _ar_coef(dt_hint, tau)
        self.x1 = float(rng.standard_normal())
        # start x2 near its stationary spread (it lags x1, so a fresh draw is close enough after the
        # first tau of running)
        self.x2 = float(rng.standard_normal()) * _stage2_std(a) * 0.5 + 0.5 * self.x1 * _stage2_std(a)
        self._a = a
        self._t: float | None = None

    def next(self, t_s: float) -> float:
        """Advance the process to a time.

        Parameters
        ----------
        t_s : float
            Time of this sample (s); a time not after the previous one repeats the previous value.

        Returns
        -------
        float
            The unit-variance jitter value (dimensionless).
        """
        if self._t is not None and t_s > self._t:
            a = _ar_coef(t_s - self._t, self.tau)
            self.x1 = a * self.x1 + math.sqrt(1 - a * a) * float(self.rng.standard_normal())
            self.x2 = a * self.x2 + (1 - a) * self.x1
            self._a = a
        self._t = t_s
        return self.x2 / _stage2_std(self._a)


def hold_nan(x: np.ndarray) -> np.ndarray:
    """Replace NaNs by the previous finite value (leading NaNs by the first finite one).

    Parameters
    ----------
    x : array_like
        Samples, NaN where missing.

    Returns
    -------
    ndarray
        A copy without NaNs.

    Raises
    ------
    ValueError
        No finite sample at all.
    """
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
    """Delay model for one direction plus packet loss. ``burst`` = 1: Bernoulli (independent losses); > 1:
    Gilbert-Elliott (a two-state Markov chain, every packet of the bad state lost, bad-state runs geometric
    with mean ``burst``) -- the bursty loss of cellular handovers and Wi-Fi.

    Parameters
    ----------
    delay : DelayModel
        The one-way delay.
    loss : float
        Long-run loss fraction, in [0, 1).
    burst : float
        Mean loss burst length (packets, >= 1).
    """

    delay: DelayModel = DelayModel()
    loss: float = 0.0
    burst: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), not {self.loss}")
        if not (math.isfinite(self.burst) and self.burst >= 1.0):
            raise ValueError(f"loss burst length must be >= 1 packet, not {self.burst}")

    @staticmethod
    def parse_loss(text: str) -> tuple[float, float]:
        """Parse a loss spec.

        Parameters
        ----------
        text : str
            ``2%`` / ``0.02`` (Bernoulli) or ``gilbert:2%,burst=30`` (Gilbert-Elliott).

        Returns
        -------
        loss : float
            Loss fraction (0..1).
        burst : float
            Mean burst length (packets; 1 for Bernoulli).
        """
        from common.units import parse_loss

        kind, sep, rest = text.partition(":")
        if not sep:
            return parse_loss(text), 1.0
        if kind.strip() not in ("gilbert", "bernoulli"):
            raise ValueError(f"bad loss spec {text!r}: use 2% or gilbert:2%,burst=30")
        frac, *opts = rest.split(",")
        burst = 1.0
        for o in opts:
            k, _, v = o.partition("=")
            if k.strip() != "burst":
                raise ValueError(f"bad loss spec {text!r}: unknown option {o!r}")
            burst = float(v)
        return parse_loss(frac), (burst if kind.strip() == "gilbert" else 1.0)

    def lost(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Loss decisions for consecutive packets.

        Parameters
        ----------
        n : int
            Number of packets.
        rng : numpy.random.Generator
            Random stream.

        Returns
        -------
        ndarray of bool
            True where the packet is lost.
        """
        if self.loss <= 0:
            return np.zeros(n, bool)
        if self.burst <= 1.0:
            return rng.random(n) < self.loss
        # Gilbert-Elliott: bad runs Geom(1/burst), good runs Geom(p_gb) with the stationary bad
        # fraction = loss, i.e. mean good run = burst (1 - loss)/loss
        mean_good = self.burst * (1.0 - self.loss) / self.loss
        out = np.zeros(n, bool)
        i = int(rng.geometric(1.0 / (mean_good + 1.0))) - 1 if rng.random() >= self.loss else 0
        while i < n:
            k = int(rng.geometric(1.0 / self.burst))
            out[i:i + k] = True
            i += k + int(rng.geometric(1.0 / (mean_good + 1.0)))
        return out


def realise(spec: ChannelSpec, n: int, dt: float, seed: int, direction: int) -> np.ndarray:
    """Draw one channel realisation for ``n`` packets sent one per tick.

    The RNG depends only on (seed, direction, model), so a configuration realised alone or inside a batch
    sees the same packets.

    Parameters
    ----------
    spec : ChannelSpec
        Delay and loss of this direction.
    n : int
        Number of ticks (one packet each).
    dt : float
        Tick period (s).
    seed : int
        Channel seed of the configuration.
    direction : int
        0 master -> slave, 1 slave -> master (independent streams).

    Returns
    -------
    ndarray of int32
        ``newest``: at receive tick j, the index of the newest packet that has arrived (delay rounded up
        to the next receive tick, so a packet is used at the first tick at or after its arrival), or -1 if
        none yet.
    """
    rng = np.random.default_rng([seed & 0xFFFFFFFF, direction, spec.delay.stable_id()])
    send_t = np.arange(n) * dt
    d = spec.delay.draw(send_t, rng)
    lost = spec.lost(n, rng)
    return newest_index(arrival_ticks(d, dt, spec.delay.fifo), lost, n)


def arrival_ticks(d: np.ndarray, dt: float, fifo: bool = True) -> np.ndarray:
    """Receive tick of packet k sent at tick k: ceil with a tolerance, so a delay of exactly k ticks is k
    ticks despite rounding of k*dt; a packet sent at tick k is usable from tick k+1 at the earliest (the
    loop's one-sample transport).

    Parameters
    ----------
    d : ndarray
        One-way delay of each packet (s).
    dt : float
        Tick period (s).
    fifo : bool
        No packet arrives before the one sent ahead of it (a queue), i.e. a running maximum.

    Returns
    -------
    ndarray of int64
        Arrival tick of each packet.
    """
    arrive = np.arange(d.shape[0]) + np.maximum(np.ceil(d / dt - 1e-9).astype(np.int64), 1)
    if fifo:
        np.maximum.accumulate(arrive, out=arrive)
    return arrive


def newest_index(arrive: np.ndarray, lost: np.ndarray, n: int) -> np.ndarray:
    """Index of the newest delivered packet at each receive tick.

    Parameters
    ----------
    arrive : ndarray of int
        Arrival tick of each packet (:func:`arrival_ticks`).
    lost : ndarray of bool
        True where the packet is lost.
    n : int
        Number of receive ticks.

    Returns
    -------
    ndarray of int32
        The newest packet's index at each tick (-1 before the first).
    """
    best = np.full(n, -1, dtype=np.int64)
    ok = (~lost) & (arrive < n)
    np.maximum.at(best, arrive[ok], np.nonzero(ok)[0])
    np.maximum.accumulate(best, out=best)
    return best.astype(np.int32)


class DelayLine:
    """Live in-process channel emulation (sans-I/O): ``push(item, now_ns)`` draws a delay and a loss
    decision; ``pop(now_ns)`` returns the items due by ``now_ns`` in arrival order. Used by the demo
    when it cannot inject delay on a real link. Items due at the same instant keep push order. FIFO
    models (the default) release no item before the one pushed ahead of it, with the same correlated
    jitter as the simulator (:class:`SmoothJitter`); ``iid``/``exp`` models draw independently.

    Parameters
    ----------
    spec : ChannelSpec
        Delay and loss.
    seed : int
        Random seed.
    start_ns : int
        Time zero of the delay model (ns, the caller's monotonic clock): "steps" and "trace" count from it.
    """

    def __init__(self, spec: ChannelSpec, seed: int = 0, start_ns: int = 0):
        self._rng = np.random.default_rng([seed & 0xFFFFFFFF, 7, spec.delay.stable_id()])
        self._heap: list[tuple[int, int, object]] = []
        self._n = 0
        self._start = start_ns
        self._last_due = 0
        self._bad = False  # Gilbert-Elliott state
        self.dropped = 0
        self.spec = spec
        self._jitter = SmoothJitter(spec.delay.tau, self._rng) if spec.delay.std > 0 else None

    def _delay(self, t: float) -> float:
        m = self.spec.delay
        if not m.fifo:
            return float(m.draw(np.array([t]), self._rng)[0])
        base = m.mean_at(t) if m.kind in ("steps", "trace") else m.mean
        if self._jitter is not None and m.kind in ("normal", "steps"):
            base += m.std * self._jitter.next(t)
        return max(base, 0.0)

    def _lost(self) -> bool:
        s = self.spec
        if s.loss <= 0:
            return False
        if s.burst <= 1.0:
            return bool(self._rng.random() < s.loss)
        # per-packet Gilbert-Elliott transitions with the rates of ChannelSpec.lost
        if self._bad:
            self._bad = not (self._rng.random() < 1.0 / s.burst)
        else:
            self._bad = bool(self._rng.random() < 1.0 / (s.burst * (1.0 - s.loss) / s.loss + 1.0))
        return self._bad

    def push(self, item, now_ns: int) -> None:
        """Send an item into the channel: it is dropped (counted in ``dropped``) or queued for its delay.

        Parameters
        ----------
        item : object
            What to deliver (the daemons: a datagram).
        now_ns : int
            Send time (ns, the caller's monotonic clock).
        """
        d = self._delay((now_ns - self._start) * 1e-9)
        if self._lost():
            self.dropped += 1
            return
        due = now_ns + int(d * 1e9)
        if self.spec.delay.fifo:
            due = max(due, self._last_due)
            self._last_due = due
        heapq.heappush(self._heap, (due, self._n, item))
        self._n += 1

    def pop(self, now_ns: int) -> list:
        """The items due by a time, in arrival order.

        Parameters
        ----------
        now_ns : int
            Current time (ns, the caller's monotonic clock).

        Returns
        -------
        list
            The items whose delay has passed (removed from the channel).
        """
        out = []
        while self._heap and self._heap[0][0] <= now_ns:
            out.append(heapq.heappop(self._heap)[2])
        return out
