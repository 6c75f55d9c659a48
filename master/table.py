"""The gain table (paper Fig. 5 and Sec. IV.1, extended to the wave impedance b): a sweep of the task
suite over forecast one-way delay x b x sigma, its error surfaces, the unstable mask and the gain path
the master follows.

A table is computed offline by :func:`build_table` (``teleop table``) and saved as JSON (schema
below, versioned and validated on load). The master loads it and calls :meth:`GainTable.lookup` with
the forecast one-way delay (through master.policy.GainPolicy, which adds ramps and staleness).

The delay axis is the delay the receiver experiences: every cell runs a FIFO channel (common.science.channel:
correlated jitter of std ``jitter`` x delay, no overtaking), whose held-packet age equals its nominal
delay within a few percent, in the same units as the master's forecast (RTT/2).

Objective (stored in the JSON with its version): per task and delay, the equal-weight mean of
pos_rms, F_rms and xdot_rms, each divided by plain wave variables' (b = ``b_ref``, sigma = 0, no
passivity controller) on the same channel (common.science.metrics.normalised_cost); averaged over the tasks.
An unstable cell (any task) is never chosen.

JSON (schema_version 2): ``delays_s`` (D), ``bs`` (B), ``sigmas`` (S), ``tasks`` (T), ``metrics``
{name: [T][D][B][S]} for pos_rms, F_rms, xdot_rms, F_err, xdot_err, ``plain`` {name: [T][D]},
``unstable`` [T][D][B][S] bools, ``cost`` [D][B][S], ``objective`` {"name", "version", "keys",
"b_ref", "smooth"}, ``path`` [[b, sigma]] x D (all tasks), ``task_paths`` {task: [[b, sigma]] x D} (the schedule
tuned for one task, used by ``teleop experiment --task``), ``sigma_path`` (D, sigma at b_ref: the seed's
schedule), ``fallback`` [b, sigma] (least worst-case cost over all delays: used without a forecast),
``pc`` (passivity controller on in the sweep), ``scenario``, ``created_by``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from common.science.channel import ChannelSpec, DelayModel
from common.science.metrics import COST_KEYS, normalised_cost
from common.science.sim import Scenario, default_scenario, simulate_many
from common.science.tasks import TASK_NAMES, task

SCHEMA_VERSION = 2
OBJECTIVE = {"name": "equal-weight-rms", "version": 1, "keys": list(COST_KEYS)}
METRICS = ("pos_rms", "F_rms", "xdot_rms", "F_err", "xdot_err")


class TableError(ValueError):
    """A gain table that cannot be used; the message names the problem."""


def default_delays() -> tuple[float, ...]:
    """The default delay axis of ``teleop table``.

    Returns
    -------
    tuple of float
        Forecast one-way delays (s), 5 ms to 1 s.
    """
    return (0.005, 0.01, 0.02, 0.035, 0.06, 0.1, 0.15, 0.25, 0.4, 0.65, 1.0)


def default_bs() -> tuple[float, ...]:
    """The default wave impedance axis of ``teleop table``.

    Returns
    -------
    tuple of float
        b values (N s/m).
    """
    return (4.0, 7.0, 10.0, 14.0, 20.0, 30.0)


def default_sigmas() -> tuple[float, ...]:
    """The default sigma axis of ``teleop table``.

    Returns
    -------
    tuple of float
        sigma values (1/s), 0 first.
    """
    return (0.0, 1.0, 4.0)


@dataclass(frozen=True)
class TableSpec:
    """What to sweep.

    Parameters
    ----------
    delays_s : tuple of float
        One-way delays (s), strictly increasing.
    bs : tuple of float
        Wave impedances (N s/m), > 0, strictly increasing.
    sigmas : tuple of float
        Energy-balance gains (1/s), strictly increasing.
    tasks : tuple of str
        The tasks (common.science.tasks).
    jitter : float
        FIFO correlated jitter std as a fraction of the delay.
    tau : float
        Its time constant (s).
    steps : float
        Also run each cell with the delay stepping by this factor every 2 s (0: off, the shipped table).
    loss : float
        Bernoulli loss per direction (0..1).
    seeds : int
        Realisations per cell.
    duration : float
        Length of each run (s).
    pc : bool
        Passivity controller on (as in the daemons).
    b_ref : float
        Plain wave variables' b, the normalisation (N s/m).
    smooth : int
        The path minimises the cost averaged over +- this many neighbouring delays (robust to forecast
        error).
    margin : float
        The path leaves the table-wide best setting only for a gain above this fraction.
    base : Scenario
        Everything else (plant, dt, seed).
    """

    delays_s: tuple[float, ...] = field(default_factory=default_delays)
    bs: tuple[float, ...] = field(default_factory=default_bs)
    sigmas: tuple[float, ...] = field(default_factory=default_sigmas)
    tasks: tuple[str, ...] = TASK_NAMES
    jitter: float = 0.1
    tau: float = 0.5
    steps: float = 0.0
    loss: float = 0.0
    seeds: int = 1
    duration: float = 8.0
    pc: bool = False
    b_ref: float = 10.0
    smooth: int = 1
    margin: float = 0.03
    base: Scenario = field(default_factory=default_scenario)

    def __post_init__(self) -> None:
        for name, v in (("delays", self.delays_s), ("bs", self.bs), ("sigmas", self.sigmas)):
            if len(v) < 1:
                raise ValueError(f"need at least one of {name}")
            if any(not (x >= 0 and math.isfinite(x)) for x in v) or list(v) != sorted(set(v)):
                raise ValueError(f"{name} must be finite, >= 0 and strictly increasing")
        if min(self.bs) <= 0:
            raise ValueError("bs must be > 0 N s/m")
        for t in self.tasks:
            task(t)
        if not (self.steps >= 0 and math.isfinite(self.steps)):
            raise ValueError("steps must be a finite factor >= 0")
        if self.seeds < 1 or not self.duration > 0:
            raise ValueError("seeds must be >= 1 and duration > 0 s")
        if not self.b_ref > 0:
            raise ValueError("b_ref must be > 0 N s/m")

    def channel(self, d: float) -> ChannelSpec:
        """The cell's steady channel at the mean one-way delay ``d`` (s): FIFO correlated jitter of std
        ``jitter * d``, Bernoulli ``loss``."""
        return ChannelSpec(DelayModel("normal", mean=d, std=self.jitter * d, tau=self.tau), loss=self.loss)

    def channels(self, d: float) -> list[ChannelSpec]:
        """The cell's realisations: the steady channel, plus (``steps`` > 0) one whose delay steps between
        d/(1 + steps) and d (1 + steps) every 2 s, so the table prices delay jumps too (docs/experiment.md: it
        raises the bound a perfect forecast reaches, and the real forecast does not reach it).

        Parameters
        ----------
        d : float
            Mean one-way delay (s).

        Returns
        -------
        list of ChannelSpec
        """
        out = [self.channel(d)]
        if self.steps > 0:
            lo, hi = d / (1 + self.steps), d * (1 + self.steps)
            lv = tuple((t, lo if i % 2 == 0 else hi) for i, t in enumerate(np.arange(0.0, self.duration, 2.0)))
            out.append(ChannelSpec(DelayModel("steps", mean=d, std=self.jitter * d, tau=self.tau, levels=lv),
                                   loss=self.loss))
        return out

    @property
    def realisations(self) -> int:
        return self.seeds * (2 if self.steps > 0 else 1)

    def scenarios(self) -> tuple[list[Scenario], list[Scenario]]:
        """Every run of the sweep.

        Returns
        -------
        grid : list of Scenario
            The cells in [T][D][B][S][realisation] order.
        plain : list of Scenario
            The plain references (b = ``b_ref``, sigma = 0, no pc) in [T][D][realisation] order.
        """
        grid, plain = [], []
        for tn in self.tasks:
            tk = task(tn)
            base = replace(self.base, operator=tk.operator, wall=tk.wall, duration=self.duration)
            for d in self.delays_s:
                chs = self.channels(d)
                for ch in chs:
                    for k in range(self.seeds):
                        plain.append(replace(base, m2s=ch, s2m=None, b=self.b_ref, sigma=0.0, pc=False,
                                             seed=self.base.seed + k))
                for b in self.bs:
                    for s in self.sigmas:
                        for ch in chs:
                            for k in range(self.seeds):
                                grid.append(replace(base, m2s=ch, s2m=None, b=b, sigma=s, pc=self.pc,
                                                    seed=self.base.seed + k))
        return grid, plain


def _smallest_sigma_within(c: np.ndarray, tol: float) -> tuple[int, int]:
    """(b index, sigma index) of the least cost in ``c`` [B, S], taking the smallest sigma whose best b is
    within ``tol`` (fraction) of the overall best."""
    best = float(np.min(c))
    for s in range(c.shape[1]):
        near = np.nonzero(c[:, s] <= best * (1.0 + tol))[0]
        if near.size:
            return int(near[np.argmin(c[near, s])]), s
    jb, js = np.unravel_index(int(np.argmin(c)), c.shape)
    return int(jb), int(js)


def global_best(cost: np.ndarray, bad: np.ndarray, margin: float = 0.0) -> tuple[int, int]:
    """The setting with the least mean cost over all delays, stable at all of them if any is; a larger sigma
    only when it beats a smaller one by more than ``margin``.

    Parameters
    ----------
    cost : ndarray
        Cost [D, B, S] (1 = plain wave variables).
    bad : ndarray of bool
        Unstable cells [D, B, S].
    margin : float
        Fraction a larger sigma must gain.

    Returns
    -------
    (int, int)
        (b index, sigma index).
    """
    c = np.where(bad.any(axis=0), np.inf, cost.mean(axis=0))
    if not np.isfinite(c).any():
        c = cost.mean(axis=0)
    return _smallest_sigma_within(c, max(margin, 0.0))


def select_path(cost: np.ndarray, bad: np.ndarray, bs, sigmas, smooth: int = 1,
                margin: float = 0.0) -> list[tuple[float, float]]:
    """The gain path: per delay, the (b, sigma) of least cost averaged over +-``smooth`` neighbouring delays
    among cells stable at all those delays; the smallest sigma wins ties within 0.5 % (sigma leaves 0 only
    where it measurably helps).

    ``margin``: stay at the table-wide best setting unless the local best beats it by more than this --
    every switch costs (a ramp, a transient), so the schedule moves only where the table shows a real gain
    -- and take sigma > 0 only where it beats a smaller sigma by more than this (on steady cells sigma = 4
    gains < 1 %, on delay bursts it costs 14 %: docs/experiment.md).

    Parameters
    ----------
    cost : ndarray
        Cost [D, B, S].
    bad : ndarray of bool
        Unstable cells [D, B, S].
    bs : sequence of float
        The b axis (N s/m).
    sigmas : sequence of float
        The sigma axis (1/s).
    smooth : int
        Neighbouring delays averaged on each side.
    margin : float
        Fraction (see above).

    Returns
    -------
    list of (float, float)
        (b, sigma) per delay (N s/m, 1/s).
    """
    D, B, S = cost.shape
    gb, gs = global_best(cost, bad, margin)
    out = []
    for i in range(D):
        lo, hi = max(0, i - smooth), min(D, i + smooth + 1)
        c = np.where(bad[lo:hi].any(axis=0), np.inf, cost[lo:hi].mean(axis=0))
        if not np.isfinite(c).any():
            c = np.where(bad[i], np.inf, cost[i])
        if not np.isfinite(c).any():  # nothing stable: the most damped corner
            out.append((float(bs[-1]), 0.0))
            continue
        best = float(c.min())
        if margin > 0 and np.isfinite(c[gb, gs]) and best >= c[gb, gs] * (1.0 - margin):
            out.append((float(bs[gb]), float(sigmas[gs])))
            continue
        jb, js = _smallest_sigma_within(c, max(margin, 0.005))
        out.append((float(bs[jb]), float(sigmas[js])))
    return out


@dataclass(frozen=True)
class GainTable:
    """A loaded or computed table (module docstring: the JSON it is stored as).

    Attributes
    ----------
    delays_s, bs, sigmas : tuple of float
        The axes (s, N s/m, 1/s).
    tasks : tuple of str
        The tasks swept.
    metrics : dict of str to ndarray
        pos_rms (m), F_rms, F_err (N), xdot_rms, xdot_err (m/s) per [T][D][B][S].
    plain : dict of str to ndarray
        The same of plain wave variables per [T][D].
    unstable : ndarray of bool
        [T][D][B][S].
    cost : ndarray
        The objective per [D][B][S] (1 = plain).
    objective : dict
        Its name, version, keys, ``b_ref``, ``smooth`` (and ``margin``).
    path : tuple of (float, float)
        (b, sigma) per delay, all tasks: what the master follows.
    sigma_path : tuple of float
        sigma at ``b_ref`` per delay: the seed's schedule.
    fallback : (float, float)
        (b, sigma) of least worst-case cost over all delays: used without a forecast.
    pc : bool
        The passivity controller was on in the sweep.
    scenario : dict
        How the sweep was run.
    task_paths : dict of str to tuple
        The path tuned for one task, by task.
    """

    delays_s: tuple[float, ...]
    bs: tuple[float, ...]
    sigmas: tuple[float, ...]
    tasks: tuple[str, ...]
    metrics: dict
    plain: dict
    unstable: np.ndarray
    cost: np.ndarray
    objective: dict
    path: tuple[tuple[float, float], ...]
    sigma_path: tuple[float, ...]
    fallback: tuple[float, float]
    pc: bool
    scenario: dict
    task_paths: dict = field(default_factory=dict)

    def for_task(self, name: str | None) -> GainTable:
        """This table with ``path`` replaced by the one tuned for a task.

        Parameters
        ----------
        name : str or None
            The task; None, ``all`` or a task without a path of its own: unchanged.

        Returns
        -------
        GainTable
        """
        if name in (None, "all") or name not in self.task_paths:
            return self
        return replace(self, path=tuple(tuple(p) for p in self.task_paths[name]))

    @classmethod
    def from_path(cls, delays_s, path, sigma_path=None, fallback=None, pc: bool = True) -> GainTable:
        """A hand-made table (tests, site overrides): just the delays and their (b, sigma).

        Parameters
        ----------
        delays_s : sequence of float
            Forecast one-way delays (s).
        path : sequence of (float, float)
            (b, sigma) per delay (N s/m, 1/s).
        sigma_path : sequence of float, optional
            The sigma-only schedule (default the path's sigmas).
        fallback : (float, float), optional
            Gains without a forecast (default the first entry).
        pc : bool
            Recorded as the sweep's passivity controller.

        Returns
        -------
        GainTable
        """
        d = tuple(float(x) for x in delays_s)
        p = tuple((float(b), float(s)) for b, s in path)
        bs = tuple(sorted({b for b, _ in p}))
        sg = tuple(sorted({s for _, s in p} | {0.0}))
        z = np.zeros((1, len(d), len(bs), len(sg)))
        return cls(d, bs, sg, ("wall",), {k: z for k in METRICS}, {k: np.ones((1, len(d))) for k in METRICS},
                   np.zeros(z.shape, bool), z[0], dict(OBJECTIVE, b_ref=10.0, smooth=0), p,
                   tuple(sigma_path if sigma_path is not None else [s for _, s in p]),
                   tuple(fallback) if fallback is not None else p[0], pc, {"hand_made": True})

    def lookup(self, delay_s: float) -> tuple[float, float, str]:
        """The gains for a forecast one-way delay.

        Outside the grid: the nearest end. Between two grid delays: b interpolated in log b over log delay (b
        is the knob with leverage and moves smoothly), sigma the smaller of the two (the surface is not known in
        between).

        Parameters
        ----------
        delay_s : float
            Forecast one-way delay (s); NaN: the fallback (no forecast).

        Returns
        -------
        b : float
            Wave impedance (N s/m).
        sigma : float
            Energy-balance gain (1/s).
        why : str
            Where in the table it comes from.
        """
        d = self.delays_s
        if not math.isfinite(delay_s):
            return self.fallback[0], self.fallback[1], "no forecast: fallback"
        if delay_s <= d[0]:
            return self.path[0][0], self.path[0][1], f"table at {d[0] * 1e3:.0f} ms (below the grid)"
        if delay_s >= d[-1]:
            return self.path[-1][0], self.path[-1][1], f"table at {d[-1] * 1e3:.0f} ms (above the grid)"
        i = int(np.searchsorted(d, delay_s))
        if abs(d[i] - delay_s) <= 1e-12:
            return self.path[i][0], self.path[i][1], f"table at {d[i] * 1e3:.0f} ms"
        lo, hi = i - 1, i
        f = (math.log(max(delay_s, 1e-6)) - math.log(max(d[lo], 1e-6))) / \
            (math.log(max(d[hi], 1e-6)) - math.log(max(d[lo], 1e-6)))
        b0, b1 = self.path[lo][0], self.path[hi][0]
        b = b0 if b0 == b1 else math.exp(math.log(b0) * (1 - f) + math.log(b1) * f)
        return b, min(self.path[lo][1], self.path[hi][1]), \
            f"table between {d[lo] * 1e3:.0f} and {d[hi] * 1e3:.0f} ms"

    def sigma_lookup(self, delay_s: float) -> float:
        """The seed's sigma-only schedule: sigma of ``sigma_path`` at the nearest delay (b stays at b_ref).

        Parameters
        ----------
        delay_s : float
            Forecast one-way delay (s); NaN: no forecast.

        Returns
        -------
        float
            sigma (1/s); 0 without a forecast.
        """
        d = self.delays_s
        if not math.isfinite(delay_s):
            return 0.0
        i = int(np.argmin(np.abs(np.log(np.maximum(d, 1e-6)) - math.log(max(delay_s, 1e-6)))))
        return self.sigma_path[i]

    def best_fixed(self) -> tuple[float, float]:
        """The single setting of least mean cost over the table's delays (stable everywhere if any), with the
        path's sigma margin.

        Returns
        -------
        (float, float)
            (b, sigma) (N s/m, 1/s).
        """
        jb, js = global_best(self.cost, self.unstable.any(axis=0), float(self.objective.get("margin", 0.0)))
        return float(self.bs[jb]), float(self.sigmas[js])

    def to_json(self) -> dict:
        """The table as the JSON object of the module docstring (schema_version 2).

        Returns
        -------
        dict
        """
        def lst(a):
            return np.asarray(a).tolist()

        return {
            "schema_version": SCHEMA_VERSION,
            "delays_s": list(self.delays_s), "bs": list(self.bs), "sigmas": list(self.sigmas),
            "tasks": list(self.tasks),
            "metrics": {k: lst(v) for k, v in self.metrics.items()},
            "plain": {k: lst(v) for k, v in self.plain.items()},
            "unstable": lst(self.unstable.astype(bool)),
            "cost": lst(self.cost),
            "objective": dict(self.objective),
            "path": [list(p) for p in self.path],
            "task_paths": {k: [list(p) for p in v] for k, v in self.task_paths.items()},
            "sigma_path": list(self.sigma_path),
            "fallback": list(self.fallback),
            "pc": bool(self.pc),
            "scenario": self.scenario,
            "created_by": "teleop table",
        }

    def save(self, path: str | Path) -> None:
        """Write the table as JSON.

        Parameters
        ----------
        path : str or Path
            The file.
        """
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def from_json(cls, obj: dict, source: str = "<table>") -> GainTable:
        """Validate and load a table object.

        Parameters
        ----------
        obj : dict
            The parsed JSON.
        source : str
            Its name, for messages.

        Returns
        -------
        GainTable

        Raises
        ------
        TableError
            Naming the first problem found (schema version, a missing key, a shape, NaN, an order, a bound).
        """
        if not isinstance(obj, dict):
            raise TableError(f"{source}: not a JSON object")
        v = obj.get("schema_version")
        if v != SCHEMA_VERSION:
            raise TableError(f"{source}: schema_version is {v!r}, this build reads {SCHEMA_VERSION} "
                             "(rebuild it with `teleop table`)")
        for k in ("delays_s", "bs", "sigmas", "tasks", "metrics", "plain", "unstable", "cost", "objective",
                  "path", "sigma_path", "fallback", "pc", "scenario"):
            if k not in obj:
                raise TableError(f"{source}: missing key {k!r}")

        def arr(k, shape=None, value=None, ndim=None):
            try:
                a = np.asarray(obj[k] if value is None else value, dtype=float)
            except (TypeError, ValueError):
                raise TableError(f"{source}: {k} is not an array of numbers") from None
            if ndim is not None and a.ndim != ndim:
                raise TableError(f"{source}: {k} must have {ndim} dimension(s)")
            if shape is not None and a.shape != shape:
                raise TableError(f"{source}: {k} has shape {a.shape}, expected {shape}")
            if a.size == 0 or not np.all(np.isfinite(a)):
                raise TableError(f"{source}: {k} is empty or has NaN/infinite values")
            return a

        d, bs, sg = arr("delays_s", ndim=1), arr("bs", ndim=1), arr("sigmas", ndim=1)
        for name, a in (("delays_s", d), ("bs", bs), ("sigmas", sg)):
            if np.any(np.diff(a) <= 0) or a[0] < 0:
                raise TableError(f"{source}: {name} must be >= 0 and strictly increasing")
        if bs[0] <= 0:
            raise TableError(f"{source}: bs must be > 0 N s/m")
        tasks = obj["tasks"]
        if not isinstance(tasks, list) or not tasks or not all(isinstance(t, str) and t in TASK_NAMES for t in tasks):
            raise TableError(f"{source}: tasks must be a non-empty list of {TASK_NAMES}")
        T, D, B, S = len(tasks), d.size, bs.size, sg.size
        if not isinstance(obj["metrics"], dict) or not isinstance(obj["plain"], dict):
            raise TableError(f"{source}: metrics and plain must be objects")
        metrics = {k: arr(f"metrics.{k}", (T, D, B, S), obj["metrics"].get(k)) for k in METRICS
                   if k in obj["metrics"]}
        plain = {k: arr(f"plain.{k}", (T, D), obj["plain"].get(k)) for k in METRICS if k in obj["plain"]}
        unstable = np.asarray(obj["unstable"], dtype=object)
        if unstable.shape != (T, D, B, S) or not all(isinstance(x, bool) for x in unstable.ravel()):
            raise TableError(f"{source}: unstable must be a [task][delay][b][sigma] grid of booleans")
        cost = arr("cost", (D, B, S))
        path = arr("path", (D, 2))
        if np.any(path[:, 0] <= 0) or np.any(path[:, 1] < 0):
            raise TableError(f"{source}: path needs b > 0 and sigma >= 0")
        spath = arr("sigma_path", (D,))
        fb = arr("fallback", (2,))
        if fb[0] <= 0 or fb[1] < 0 or np.any(spath < 0):
            raise TableError(f"{source}: fallback/sigma_path need b > 0 and sigma >= 0")
        tp = obj.get("task_paths", {})
        if not isinstance(tp, dict) or not set(tp) <= set(tasks):
            raise TableError(f"{source}: task_paths must map the table's tasks to paths")
        task_paths = {}
        for k, v in tp.items():
            a = arr(f"task_paths.{k}", (D, 2), v)
            if np.any(a[:, 0] <= 0) or np.any(a[:, 1] < 0):
                raise TableError(f"{source}: task_paths.{k} needs b > 0 and sigma >= 0")
            task_paths[k] = tuple((float(b), float(s)) for b, s in a)
        objective = obj["objective"]
        if not isinstance(objective, dict) or objective.get("name") != OBJECTIVE["name"] \
                or objective.get("version") != OBJECTIVE["version"]:
            raise TableError(f"{source}: objective must be {OBJECTIVE['name']!r} version {OBJECTIVE['version']}")
        if not isinstance(obj["pc"], bool) or not isinstance(obj["scenario"], dict):
            raise TableError(f"{source}: pc must be a boolean and scenario an object")
        return cls(tuple(d.tolist()), tuple(bs.tolist()), tuple(sg.tolist()), tuple(tasks), metrics, plain,
                   unstable.astype(bool), cost, dict(objective), tuple((float(b), float(s)) for b, s in path),
                   tuple(spath.tolist()), (float(fb[0]), float(fb[1])), obj["pc"], obj["scenario"], task_paths)

    @classmethod
    def load(cls, path: str | Path) -> GainTable:
        """Read and validate a table file.

        Parameters
        ----------
        path : str or Path
            The JSON file.

        Returns
        -------
        GainTable
            Validated by :meth:`from_json`, the path naming it in messages.

        Raises
        ------
        TableError
            The file cannot be read, is not JSON, or is not a valid table.
        """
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
    """A JSON-able description of the scenario ``sc`` (trace samples and long schedules elided)."""
    d = asdict(sc)
    for key in ("m2s", "s2m"):
        if d.get(key) and d[key]["delay"]["trace_s"]:
            d[key]["delay"]["trace_s"] = f"<{len(d[key]['delay']['trace_s'])} samples>"
    if d.get("gains"):
        d["gains"] = f"<{len(d['gains'])} steps>"
    d["operator"] = {k: v for k, v in d["operator"].items() if k != "points"}
    return d


def build_table(spec: TableSpec, workers: int = 1, progress=None) -> GainTable:
    """Run the sweep (all cells x realisations in vectorised batches over processes) and derive the table.

    Parameters
    ----------
    spec : TableSpec
        What to sweep.
    workers : int
        Processes.
    progress : callable, optional
        Called with configuration-steps done.

    Returns
    -------
    GainTable
    """
    grid, plain = spec.scenarios()
    res = simulate_many(grid + plain, workers=workers, progress=progress)
    T, D, B, S, K = len(spec.tasks), len(spec.delays_s), len(spec.bs), len(spec.sigmas), spec.realisations
    ng = len(grid)

    def cell(k):
        return res.metrics[k][:ng].reshape(T, D, B, S, K).mean(axis=4)

    def ref(k):
        return res.metrics[k][ng:].reshape(T, D, K).mean(axis=2)

    metrics = {k: cell(k) for k in METRICS}
    pl = {k: ref(k) for k in METRICS}
    # judged unstable (diverged or sustained active power); an inconclusive verdict (too few round trips
    # in the run at the longest delays) is not counted against a cell, but recorded
    conclusive = res.metrics["conclusive"][:ng] > 0
    unstable = (~res.stable[:ng] & conclusive).reshape(T, D, B, S, K).any(axis=4)
    per_task = normalised_cost(metrics, {k: pl[k][:, :, None, None] for k in COST_KEYS})  # (T, D, B, S)
    cost = per_task.mean(axis=0)
    bad = unstable.any(axis=0)
    path = select_path(cost, bad, spec.bs, spec.sigmas, spec.smooth, spec.margin)
    task_paths = {tn: tuple(select_path(per_task[i], unstable[i], spec.bs, spec.sigmas, spec.smooth, spec.margin))
                  for i, tn in enumerate(spec.tasks)} if len(spec.tasks) > 1 else {}
    jb = int(np.argmin(np.abs(np.asarray(spec.bs) - spec.b_ref)))
    spath = [p[1] for p in select_path(cost[:, jb:jb + 1, :], bad[:, jb:jb + 1, :], spec.bs[jb:jb + 1],
                                       spec.sigmas, 0)]
    worst = np.where(bad.any(axis=0), np.inf, cost.max(axis=0))
    if not np.isfinite(worst).any():
        worst = cost.max(axis=0)
    fb_b, fb_s = np.unravel_index(int(np.argmin(worst)), worst.shape)
    scen = {"base": scenario_dict(spec.base), "delay_model": "normal (FIFO, correlated)",
            "jitter_fraction": spec.jitter, "tau_s": spec.tau, "step_variant": spec.steps,
            "loss": spec.loss, "seeds": spec.seeds,
            "duration_s": spec.duration,
            "unstable_plain": int((~res.stable[ng:] & (res.metrics["conclusive"][ng:] > 0)).sum()),
            "inconclusive_cells": int((~conclusive).sum())}
    return GainTable(tuple(spec.delays_s), tuple(spec.bs), tuple(spec.sigmas), tuple(spec.tasks), metrics, pl,
                     unstable, cost, dict(OBJECTIVE, b_ref=spec.b_ref, smooth=spec.smooth, margin=spec.margin),
                     tuple(path), tuple(spath), (float(spec.bs[fb_b]), float(spec.sigmas[fb_s])), spec.pc, scen,
                     task_paths)
