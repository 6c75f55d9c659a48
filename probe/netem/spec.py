"""The injector's impairment spec and its delay law, pure (no processes, no root).

:class:`NetemSpec`: one direction's delay, jitter, loss, duplication, trace. :class:`NetemDelay`: the
law the NFQUEUE worker draws each packet's delay from -- constant ``delay_ms`` plus jitter of standard
deviation ``jitter_ms`` truncated at 0, by default the simulator's correlated process
(``common.science.channel.SmoothJitter``, time constant ``jitter_tau_ms``), FIFO; ``reorder=True``
draws it i.i.d. per packet (netem's own law); or trace replay -- the one-way delay is RTT/2 of the trace
interpolated at the elapsed wall time since the spec was set (looping; a lost sample drops the packets
of its interval), plus the jitter if given. Bernoulli loss and duplication on top.
"""

from __future__ import annotations

import math
import random
from dataclasses import asdict, dataclass

import numpy as np


class InjectorError(RuntimeError):
    """The injector could not be installed or controlled; the message says which command failed."""


# ---------------------------------------------------------------- spec and parsing


def parse_ms(text: str) -> float:
    """A duration in milliseconds (``common.units``: one grammar for every command).

    Parameters
    ----------
    text : str
        '50ms', '0.05s', '500us' or '50' (a bare number is ms).

    Returns
    -------
    float
        Milliseconds.

    Raises
    ------
    ValueError
        Not a duration, or negative.
    """
    from common.units import parse_duration

    return parse_duration(text, default_unit="ms") * 1e3


def parse_fraction(text: str) -> float:
    """A loss or duplication probability (``common.units.parse_loss``: a bare number is a fraction, as
    everywhere).

    Parameters
    ----------
    text : str
        '1%' or '0.01'.

    Returns
    -------
    float
        The fraction (0..1).

    Raises
    ------
    ValueError
        Not a fraction (a bare number above 1 says: did you mean N%).
    """
    from common.units import parse_loss

    return parse_loss(text)


@dataclass(frozen=True)
class NetemSpec:
    """One direction's impairment.

    Parameters
    ----------
    delay_ms : float
        Mean one-way delay (ms, 0..60000).
    jitter_ms : float
        Jitter standard deviation (ms, 0..60000), truncated at 0 delay.
    loss : float
        Bernoulli loss probability (0..1).
    duplicate : float
        Duplication probability (0..1).
    trace : str, optional
        A canonical RTT trace CSV to replay: one-way delay = RTT/2 (NFQUEUE backend only).
    reorder : bool
        i.i.d. jitter per packet, which reorders (netem's own law); default: correlated FIFO jitter.
    jitter_tau_ms : float
        Time constant of the correlated jitter (ms).
    trace_hold : bool
        Step-hold the trace instead of interpolating.

    Raises
    ------
    ValueError
        A value out of its range.
    """

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    duplicate: float = 0.0
    trace: str | None = None
    reorder: bool = False
    jitter_tau_ms: float = 500.0
    trace_hold: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.jitter_tau_ms) and 0 < self.jitter_tau_ms <= 600_000):
            raise ValueError(f"jitter_tau_ms must be within 0..600000 ms, got {self.jitter_tau_ms}")
        for k in ("delay_ms", "jitter_ms"):
            v = getattr(self, k)
            if not (math.isfinite(v) and 0 <= v <= 60_000):
                raise ValueError(f"{k} must be within 0..60000 ms, got {v}")
        for k in ("loss", "duplicate"):
            v = getattr(self, k)
            if not 0 <= v <= 1:
                raise ValueError(f"{k} must be a fraction in [0, 1], got {v}")

    def to_json(self) -> dict:
        """The spec as a JSON object (the worker's command line and control pipe).

        Returns
        -------
        dict
        """
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> NetemSpec:
        """A spec from its JSON object.

        Parameters
        ----------
        d : dict
            As :meth:`to_json` writes it.

        Returns
        -------
        NetemSpec

        Raises
        ------
        ValueError
            Unknown keys or a value out of range.
        """
        unknown = set(d) - {"delay_ms", "jitter_ms", "loss", "duplicate", "trace", "reorder", "jitter_tau_ms",
                            "trace_hold"}
        if unknown:
            raise ValueError(f"unknown spec keys: {sorted(unknown)}")
        return cls(**d)


class NetemDelay:
    """The pure delay law (module docstring).

    Parameters
    ----------
    spec : NetemSpec
        The impairment.
    t0_ns : int
        When the spec was set (ns, monotonic clock): the trace's time zero.
    rng : random.Random, optional
        Random stream (seeded in tests).
    trace : (ndarray, ndarray), optional
        (t_s, rtt_ms) of the trace (default: read from ``spec.trace``).

    Raises
    ------
    ValueError
        An empty trace.
    """

    def __init__(self, spec: NetemSpec, t0_ns: int, rng: random.Random | None = None,
                 trace: tuple[np.ndarray, np.ndarray] | None = None):
        self.spec = spec
        self.t0_ns = t0_ns
        self.rng = rng or random.Random()
        self.trace = trace
        self._last_due_ns = 0
        self._jitter = None
        if spec.jitter_ms > 0 and not spec.reorder:
            from common.science.channel import SmoothJitter

            self._jitter = SmoothJitter(spec.jitter_tau_ms / 1e3,
                                        np.random.default_rng(self.rng.getrandbits(64)))
        if spec.trace and trace is None:
            from common.wire.trace import load_trace

            tr = load_trace(spec.trace)
            self.trace = (np.asarray(tr.t_s, float), np.asarray(tr.rtt_ms, float))
        if self.trace is not None:
            t, r = self.trace
            if len(t) == 0:
                raise ValueError("empty trace")
            # The loop period: last time plus one median step, so the last sample gets its interval.
            step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
            self._period = float(t[-1] - t[0]) + step
            self._t = t - t[0]

    def base_ms(self, now_ns: int) -> float:
        """The mean one-way delay at a time.

        Parameters
        ----------
        now_ns : int
            Time (ns, monotonic clock).

        Returns
        -------
        float
            Delay (ms); NaN: this interval of the trace is a loss.
        """
        if self.trace is None:
            return self.spec.delay_ms
        tau = ((now_ns - self.t0_ns) / 1e9) % self._period
        i = int(np.searchsorted(self._t, tau, side="right")) - 1
        i = max(i, 0)
        r = self.trace[1]
        if self.spec.trace_hold or math.isnan(r[i]) or i + 1 >= len(r) or math.isnan(r[i + 1]):
            return float(r[i]) / 2  # a lost sample drops its interval; the last one is held
        f = (tau - self._t[i]) / max(self._t[i + 1] - self._t[i], 1e-9)
        return float(r[i] + (r[i + 1] - r[i]) * min(max(f, 0.0), 1.0)) / 2  # interpolated, as the simulator

    def one(self, now_ns: int) -> float | None:
        """One copy's delay (ns) for a packet arriving at ``now_ns`` (ns, monotonic clock), for :meth:`decide`:
        the base plus jitter, truncated at 0, never due before the packet queued ahead of it unless ``reorder``;
        None: lost (a lost trace sample)."""
        base = self.base_ms(now_ns)
        if math.isnan(base):
            return None
        j = self.spec.jitter_ms
        if j > 0:
            d = base + j * self._jitter.next(now_ns / 1e9) if self._jitter is not None else self.rng.gauss(base, j)
        else:
            d = base
        d_ns = max(d, 0.0) * 1e6
        if not self.spec.reorder:
            # FIFO: never due before the packet queued ahead of this one
            d_ns = max(d_ns, self._last_due_ns - now_ns)
            self._last_due_ns = now_ns + int(d_ns)
        return d_ns

    def decide(self, now_ns: int) -> list[float]:
        """What happens to a packet arriving now.

        Parameters
        ----------
        now_ns : int
            Arrival time (ns, monotonic clock).

        Returns
        -------
        list of float
            One delay (ns) per copy to release: ``[]`` drop, ``[d]`` deliver after d, ``[d, d2]`` deliver and
            duplicate.
        """
        s = self.spec
        if s.loss > 0 and self.rng.random() < s.loss:
            return []
        d = self.one(now_ns)
        if d is None:
            return []
        if s.duplicate > 0 and self.rng.random() < s.duplicate:
            d2 = self.one(now_ns)
            return [d] if d2 is None else [d, d2]
        return [d]


# ---------------------------------------------------------------- tc netem backend (command building)

