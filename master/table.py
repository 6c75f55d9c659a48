"""The sigma lookup table (paper Fig. 5 and Sec. IV.1): delay x sigma sweep, error surfaces, the
unstable mask and the sigma-path the master follows.

A table is computed offline by :func:`build_table` (``teleop table``) for one scenario and saved as
JSON (schema below, versioned and validated on load). The master loads it and calls
:meth:`SigmaTable.lookup` with the forecast one-way delay.

JSON (schema_version 1): ``delays_s`` (D), ``sigmas`` (S), ``F_err``, ``xdot_err``, ``F_rms``,
``xdot_rms`` (lists [D][S], mean over seeds), ``unstable`` ([D][S] bools: any seed unstable),
``objective`` {"name", "weight"}, ``sigma_path`` (D), ``scenario`` (the base scenario and the sweep's
jitter, loss and seeds), ``created_by``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from common.channel import ChannelSpec, DelayModel
from common.sim import Scenario, default_scenario, simulate_many

SCHEMA_VERSION = 1
OBJECTIVES = ("force", "velocity", "weighted", "force-rms", "velocity-rms", "weighted-rms")


class TableError(ValueError):
    """A sigma table that cannot be used; the message names the problem."""


def default_delays() -> tuple[float, ...]:
    return tuple(float(x) for x in np.round(np.linspace(0.02, 0.8, 20), 4))


def default_sigmas() -> tuple[float, ...]:
    return (0.0,) + tuple(float(x) for x in np.round(np.geomspace(0.25, 64.0, 19), 4))


@dataclass(frozen=True)
class TableSpec:
    """What to sweep: one-way delay means ``delays_s`` (s) x gains ``sigmas`` (1/s), per-packet normal
    jitter with std ``jitter`` x mean (the seed's model), Bernoulli ``loss``, ``seeds`` channel
    realisations per cell, and the sigma-path objective (see :func:`objective_values`)."""

    delays_s: tuple[float, ...] = field(default_factory=default_delays)
    sigmas: tuple[float, ...] = field(default_factory=default_sigmas)
    jitter: float = 0.2
    loss: float = 0.02
    seeds: int = 3
    objective: str = "weighted-rms"
    weight: float = 0.5
    tie: float = 0.01
    base: Scenario = field(default_factory=default_scenario)

    def __post_init__(self) -> None:
        if len(self.delays_s) < 1 or len(self.sigmas) < 1:
            raise ValueError("need at least one delay and one sigma")
        d = self.delays_s
        if any(not (x >= 0 and math.isfinite(x)) for x in d) or list(d) != sorted(d):
            raise ValueError("delays must be finite, >= 0 and increasing")
        if any(not (s >= 0 and math.isfinite(s)) for s in self.sigmas) or list(self.sigmas) != sorted(self.sigmas):
            raise ValueError("sigmas must be finite, >= 0 and increasing")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}")
        if not 0 <= self.weight <= 1:
            raise ValueError("weight must be in [0, 1]")
        if self.seeds < 1:
            raise ValueError("seeds must be >= 1")

    def scenarios(self) -> list[Scenario]:
        out = []
        for d in self.delays_s:
            ch = ChannelSpec(DelayModel("normal", mean=d, std=self.jitter * d), loss=self.loss)
            for s in self.sigmas:
                for k in range(self.seeds):
                    out.append(replace(self.base, m2s=ch, s2m=None, sigma=s, seed=self.base.seed + k))
        return out


def objective_values(name: str, weight: float, F_err, xdot_err, F_rms, xdot_rms) -> np.ndarray:
    """The cost the sigma-path minimises. "force"/"velocity": eqs. (6)/(7); "weighted": weight x
    force + (1 - weight) x velocity, each normalised by its value at sigma = 0 for that delay (so the
    units cancel); "-rms" variants use the RMS errors instead of the maxima."""
    F, X = (F_rms, xdot_rms) if name.endswith("-rms") else (F_err, xdot_err)
    F, X = np.asarray(F, float), np.asarray(X, float)
    base = name.removesuffix("-rms")
    if base == "force":
        return F
    if base == "velocity":
        return X
    f0 = np.maximum(F[:, :1], 1e-12)
    x0 = np.maximum(X[:, :1], 1e-12)
    return weight * F / f0 + (1 - weight) * X / x0


def sigma_path(sigmas, unstable, cost, tie: float = 0.0) -> list[float]:
    """Per delay, the sigma of least cost among stable cells; 0 where no sigma > 0 is stable.

    ``tie`` (fraction): stable sigmas whose cost is within ``tie`` x the minimum count as equally
    good and the smallest of them is taken, so sigma leaves 0 only where it measurably helps (with a
    few seeds per cell, differences below ~1 % are noise)."""
    sig = np.asarray(sigmas, float)
    out = []
    for row_u, row_c in zip(np.asarray(unstable, bool), np.asarray(cost, float)):
        ok = ~row_u & np.isfinite(row_c)
        if not ok[sig > 0].any():
            out.append(0.0)
            continue
        c = np.where(ok, row_c, np.inf)
        best = float(np.min(c))
        near = np.nonzero(c <= best + tie * abs(best))[0]
        out.append(float(sig[int(near[0])]))
    return out


@dataclass(frozen=True)
class SigmaTable:
    """A loaded or computed table (see module docstring for the fields)."""

    delays_s: tuple[float, ...]
    sigmas: tuple[float, ...]
    F_err: np.ndarray
    xdot_err: np.ndarray
    F_rms: np.ndarray
    xdot_rms: np.ndarray
    unstable: np.ndarray
    objective: dict
    sigma_path: tuple[float, ...]
    scenario: dict
    energy_generated: np.ndarray | None = None

    def lookup(self, delay_s: float) -> tuple[float, str]:
        """Sigma for a forecast one-way delay, and why. Outside the table's delay range (or NaN)
        sigma is 0 (passive plain wave variables). Between two grid delays the smaller of their
        two sigma-path values is used: the larger delay usually tolerates less sigma, and the
        surface is not known between grid points."""
        d = self.delays_s
        if not math.isfinite(delay_s):
            return 0.0, "no forecast"
        if delay_s < d[0] - 1e-12 or delay_s > d[-1] + 1e-12:
            return 0.0, f"forecast {delay_s * 1e3:.1f} ms outside table [{d[0] * 1e3:.0f}, {d[-1] * 1e3:.0f}] ms"
        i = int(np.searchsorted(d, delay_s))
        if i < len(d) and abs(d[i] - delay_s) < 1e-12:
            return self.sigma_path[i], f"table at {d[i] * 1e3:.0f} ms"
        lo, hi = max(i - 1, 0), min(i, len(d) - 1)
        return min(self.sigma_path[lo], self.sigma_path[hi]), \
            f"table between {d[lo] * 1e3:.0f} and {d[hi] * 1e3:.0f} ms"

    def to_json(self) -> dict:
        def lst(a):
            return np.asarray(a).tolist()

        out = {
            "schema_version": SCHEMA_VERSION,
            "delays_s": list(self.delays_s),
            "sigmas": list(self.sigmas),
            "F_err": lst(self.F_err),
            "xdot_err": lst(self.xdot_err),
            "F_rms": lst(self.F_rms),
            "xdot_rms": lst(self.xdot_rms),
            "unstable": lst(self.unstable.astype(bool)),
            "objective": dict(self.objective),
            "sigma_path": list(self.sigma_path),
            "scenario": self.scenario,
            "created_by": "teleop table",
        }
        if self.energy_generated is not None:
            out["energy_generated"] = lst(self.energy_generated)
        return out

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def from_json(cls, obj: dict, source: str = "<table>") -> SigmaTable:
        """Validate and load; raises :class:`TableError` naming the first problem found."""
        if not isinstance(obj, dict):
            raise TableError(f"{source}: not a JSON object")
        v = obj.get("schema_version")
        if v != SCHEMA_VERSION:
            raise TableError(f"{source}: schema_version is {v!r}, this build reads {SCHEMA_VERSION}")
        for k in ("delays_s", "sigmas", "F_err", "xdot_err", "unstable", "objective", "sigma_path", "scenario"):
            if k not in obj:
                raise TableError(f"{source}: missing key {k!r}")

        def vec(k):
            try:
                a = np.asarray(obj[k], dtype=float)
            except (TypeError, ValueError):
                raise TableError(f"{source}: {k} is not a list of numbers") from None
            if a.ndim != 1 or a.size == 0:
                raise TableError(f"{source}: {k} must be a non-empty list")
            if not np.all(np.isfinite(a)):
                raise TableError(f"{source}: {k} has NaN or infinite values")
            return a

        d, s, path = vec("delays_s"), vec("sigmas"), vec("sigma_path")
        if np.any(np.diff(d) <= 0) or d[0] < 0:
            raise TableError(f"{source}: delays_s must be >= 0 and strictly increasing")
        if np.any(np.diff(s) <= 0) or s[0] < 0:
            raise TableError(f"{source}: sigmas must be >= 0 and strictly increasing")
        if path.size != d.size:
            raise TableError(f"{source}: sigma_path has {path.size} entries for {d.size} delays")
        if np.any(path < 0):
            raise TableError(f"{source}: sigma_path has negative values")

        def grid(k, dtype=float, required=True):
            if k not in obj:
                if required:
                    raise TableError(f"{source}: missing key {k!r}")
                return None
            try:
                a = np.asarray(obj[k], dtype=dtype)
            except (TypeError, ValueError):
                raise TableError(f"{source}: {k} is not a [delay][sigma] grid of numbers") from None
            if a.shape != (d.size, s.size):
                raise TableError(f"{source}: {k} has shape {a.shape}, expected ({d.size}, {s.size})")
            if dtype is float and not np.all(np.isfinite(a)):
                raise TableError(f"{source}: {k} has NaN or infinite values")
            return a

        unstable = np.asarray(obj["unstable"], dtype=object)
        if unstable.shape != (d.size, s.size) or not all(isinstance(x, bool) for x in unstable.ravel()):
            raise TableError(f"{source}: unstable must be a [delay][sigma] grid of booleans")
        objective = obj["objective"]
        if not isinstance(objective, dict) or objective.get("name") not in OBJECTIVES:
            raise TableError(f"{source}: objective must be an object with name in {OBJECTIVES}")
        F_err, xdot_err = grid("F_err"), grid("xdot_err")
        F_rms = grid("F_rms", required=False)
        xdot_rms = grid("xdot_rms", required=False)
        eg = grid("energy_generated", required=False)
        if not isinstance(obj["scenario"], dict):
            raise TableError(f"{source}: scenario must be an object")
        return cls(tuple(d.tolist()), tuple(s.tolist()), F_err, xdot_err,
                   F_err if F_rms is None else F_rms, xdot_err if xdot_rms is None else xdot_rms,
                   unstable.astype(bool), dict(objective), tuple(path.tolist()), obj["scenario"], eg)

    @classmethod
    def load(cls, path: str | Path) -> SigmaTable:
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as e:
            raise TableError(f"{p}: cannot read: {e.strerror}") from None
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as e:
            raise TableError(f"{p}: not valid JSON: {e}") from None
        return cls.from_json(obj, str(p))


def scenario_dict(sc: Scenario) -> dict:
    """A JSON-able description of a scenario (trace samples elided)."""
    d = asdict(sc)
    for key in ("m2s", "s2m"):
        if d.get(key) and d[key]["delay"]["trace_s"]:
            d[key]["delay"]["trace_s"] = f"<{len(d[key]['delay']['trace_s'])} samples>"
    return d


def build_table(spec: TableSpec, workers: int = 1, progress=None) -> SigmaTable:
    """Run the sweep (all cells x seeds in one vectorised batch per worker) and derive the table."""
    scs = spec.scenarios()
    res = simulate_many(scs, workers=workers, progress=progress)
    D, S, K = len(spec.delays_s), len(spec.sigmas), spec.seeds

    def cell(k):
        return res.metrics[k].reshape(D, S, K).mean(axis=2)

    unstable = (~res.stable).reshape(D, S, K).any(axis=2)
    F_err, xdot_err, F_rms, xdot_rms = cell("F_err"), cell("xdot_err"), cell("F_rms"), cell("xdot_rms")
    cost = objective_values(spec.objective, spec.weight, F_err, xdot_err, F_rms, xdot_rms)
    path = sigma_path(spec.sigmas, unstable, cost, spec.tie)
    scen = {"base": scenario_dict(spec.base), "delay_model": "normal", "jitter_fraction": spec.jitter,
            "loss": spec.loss, "seeds": spec.seeds}
    return SigmaTable(tuple(spec.delays_s), tuple(spec.sigmas), F_err, xdot_err, F_rms, xdot_rms, unstable,
                      {"name": spec.objective, "weight": spec.weight, "tie": spec.tie}, tuple(path), scen,
                      res.metrics["energy_generated"].reshape(D, S, K).max(axis=2))
