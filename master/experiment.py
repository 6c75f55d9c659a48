"""The headline experiment (issue 5): does scheduling sigma from the forecast delay beat plain wave
variables and the best fixed sigma, on real RTT traces?

Four conditions run on identical delay sequences per trace:

* ``sigma0``: plain wave variables (eq. 5 off);
* ``best_fixed``: the one sigma of the table's grid that does best across the traces offline (see
  :func:`pick_best_fixed`; picked on the same traces, so it is an in-sample oracle, the strongest
  fixed competitor the table could name);
* ``scheduled_ar24`` / ``scheduled_default``: sigma scheduled by the master's own pipeline, probe RTT
  -> predictor (the seed's AR(24) / our default) -> one-step forecast x 1/2 -> table lookup ->
  rate-limited :class:`master.scheduler.SigmaScheduler`.

Delay sequence. A trace is replayed step-hold, one sample per ``step_s`` (RIPE's 240 s interval is
compressed in time, 5G's ~1 s interval is kept), T = RTT/2 per direction; lost trace samples hold the
previous value (a lost measurement probe says nothing about the link). :func:`load_replay` makes the
replay once, and both modes read that one sequence: the simulator through a ``trace`` delay model,
the daemons through the NFQUEUE injector on a canonical CSV written from it (or the in-process
emulator when not root).

Offline (the simulator) the schedule depends only on delay measurements, never on the loop state,
so it is computed before the batch (:func:`offline_schedule`) from simulated probes of the same delay
realisation: a probe sent at t returns at t + T(t) + T(t + T(t)) with that RTT (lost with the link's
loss both ways), and the predictor sees it on arrival, as the master's prober thread does.

Online the metrics come from the two MCAP logs: eqs. (6)-(7) via ``teleop log metrics``'s causal
alignment, the channel energy E(t) = int P_m dt - int P_s dt from the logged waves
(:func:`log_energy`), and the simulator's stability bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from common.channel import ChannelSpec, DelayModel
from common.metrics import StabilityBounds
from common.sim import Scenario, default_scenario, simulate_batch
from common.trace import Trace, load_trace, write_trace
from master.scheduler import SchedulerParams, SigmaScheduler
from master.table import SigmaTable, objective_values
from probe.predictors import DEFAULT_PREDICTOR

CONDITIONS = ("sigma0", "best_fixed", "scheduled_ar24", "scheduled_default")
PREDICTORS = {"scheduled_ar24": "ar24", "scheduled_default": DEFAULT_PREDICTOR}
METRICS = ("F_err", "xdot_err", "F_rms", "xdot_rms", "energy_generated")


@dataclass(frozen=True)
class Replay:
    """One trace as replayed: ``oneway_s[i]`` (s) in force for packets sent in [i*step_s, (i+1)*step_s).
    ``compression``: trace seconds per replay second (1 = real time)."""

    name: str
    source: str
    step_s: float
    interval_s: float
    oneway_s: np.ndarray

    @property
    def compression(self) -> float:
        return self.interval_s / self.step_s

    def delay_model(self) -> DelayModel:
        return DelayModel("trace", mean=float(np.mean(self.oneway_s)), trace_s=tuple(self.oneway_s.tolist()),
                          step=self.step_s, label=f"replay:{self.name}")

    def write_csv(self, path: Path) -> Path:
        """The replay as a canonical CSV (t_s = i*step_s, rtt_ms = 2 T) for the injector/emulator."""
        n = self.oneway_s.size
        write_trace(path, Trace(np.arange(n) * self.step_s, self.oneway_s * 2000.0, self.name))
        return path


def auto_step(interval_s: float) -> float:
    """Replay step: the trace's own interval up to 1.5 s (real time, 5G), else 250 ms (RIPE's 240 s
    rounds compressed 960x: the path's hour-scale changes happen within seconds of teleoperation)."""
    return interval_s if interval_s <= 1.5 else 0.25


def load_replay(path: str | Path, duration_s: float, step_s: float | None = None, offset: int = 0,
                rtt_scale: float = 1.0) -> Replay:
    """The first ``duration_s / step_s`` samples (from ``offset``, wrapping) of the trace at ``path``;
    ``rtt_scale`` != 1 multiplies the RTTs (a synthetic longer or shorter path, named ``NAMExF``)."""
    tr = load_trace(path)
    if len(tr) == 0 or not np.any(np.isfinite(tr.rtt_ms)):
        raise ValueError(f"{path}: no finite RTT samples")
    dts = np.diff(tr.t_s)
    interval = float(np.median(dts)) if dts.size else 1.0
    if not (interval > 0 and math.isfinite(interval)):
        interval = 1.0
    step = auto_step(interval) if step_s is None else float(step_s)
    if not step > 0:
        raise ValueError("replay step must be > 0 s")
    from common.channel import hold_nan

    rtt = hold_nan(np.asarray(tr.rtt_ms, float))
    n = int(math.ceil(duration_s / step)) + 1
    idx = (offset + np.arange(n)) % rtt.size
    name = Path(path).stem.replace("mmWave_delay__", "")
    if not (rtt_scale > 0 and math.isfinite(rtt_scale)):
        raise ValueError("rtt_scale must be > 0")
    if rtt_scale != 1.0:
        name = f"{name}x{rtt_scale:g}"
    return Replay(name, str(path), step, interval, rtt[idx] * rtt_scale / 2000.0)


# ------------------------------------------------------------------------------------- offline schedule

def probe_samples(model: DelayModel, duration_s: float, rate_hz: float = 20.0, loss: float = 0.0,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Simulated probes on the delay realisation ``model``: (arrival time s, RTT ms or NaN if lost),
    sorted by arrival. A probe sent at t goes out with T(t) and its echo back with T(t + T(t))."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    d1 = np.array([model.mean_at(x) for x in t])
    d2 = np.array([model.mean_at(x) for x in t + d1])
    rtt = d1 + d2
    rng = np.random.default_rng([seed & 0xFFFFFFFF, 99])
    lost = rng.random(t.size) < 1.0 - (1.0 - loss) ** 2
    arrive = t + rtt
    rtt_ms = np.where(lost, np.nan, rtt * 1e3)
    order = np.argsort(arrive, kind="stable")
    return arrive[order], rtt_ms[order]


def offline_schedule(table: SigmaTable, predictor: str, arrive_s: np.ndarray, rtt_ms: np.ndarray,
                     duration_s: float, dt: float = 0.001, params: SchedulerParams | None = None,
                     oneway_factor: float = 0.5) -> tuple[tuple[float, float], ...]:
    """The master's sigma over time as ((t_s, sigma), ...) change points: per tick, feed the probes that
    arrived by then to the predictor, forecast one step, x ``oneway_factor`` -> one-way delay, and let
    the scheduler pick and rate-limit sigma (as master.core does; its passivity observer, which
    watches the loop state, is not modelled offline)."""
    from probe.predictors import make_predictor

    pred = make_predictor(predictor)
    sched = SigmaScheduler(table, params or SchedulerParams())
    n = int(round(duration_s / dt))
    out: list[tuple[float, float]] = []
    last = 0.0
    k = 0
    forecast_ms = math.nan
    for j in range(n):
        t = j * dt
        fed = False
        while k < arrive_s.size and arrive_s[k] <= t:
            pred.update(float(rtt_ms[k]))
            k += 1
            fed = True
        if fed:
            forecast_ms = pred.forecast(1)
        sigma, _ = sched.update(int(round(t * 1e9)), forecast_ms * oneway_factor / 1e3, True, True)
        if sigma != last or (j == 0 and sigma != 0.0):
            out.append((round(t, 9), float(sigma)))
            last = sigma
    return tuple(out)


# ------------------------------------------------------------------------------------- aggregation

def cost(table: SigmaTable, F_rms: float, xdot_rms: float, F_err: float, xdot_err: float,
         ref: dict) -> float:
    """The table's own objective for one run, normalised by the sigma0 run of the same trace (``ref``)."""
    obj = table.objective
    c = objective_values(obj.get("name", "weighted-rms"), float(obj.get("weight", 0.5)),
                         np.array([[ref["F_err"], F_err]]), np.array([[ref["xdot_err"], xdot_err]]),
                         np.array([[ref["F_rms"], F_rms]]), np.array([[ref["xdot_rms"], xdot_rms]]))
    return float(c[0, 1])


def pick_best_fixed(table: SigmaTable, per_sigma: dict[float, list[dict]], tie: float = 0.01) -> tuple[float, dict]:
    """Best single sigma of the table's grid across traces: stable on every trace, least mean cost
    (the table's objective, each trace normalised by its own sigma = 0 run); costs within ``tie`` of
    the best count as equal and the smallest sigma wins (the table's rule). ``per_sigma[s]`` lists the
    run metrics per trace, in the same trace order, and must hold sigma 0."""
    ref = per_sigma[0.0]
    costs = {}
    for s, runs in per_sigma.items():
        if any(r["unstable"] for r in runs):
            continue
        costs[s] = float(np.mean([cost(table, r["F_rms"], r["xdot_rms"], r["F_err"], r["xdot_err"], r0)
                                  for r, r0 in zip(runs, ref)]))
    best = min(costs.values())
    pick = min(s for s, c in costs.items() if c <= best + tie * abs(best))
    return pick, costs


def summarise(table: SigmaTable, per_trace: dict[str, dict[str, dict]]) -> dict[str, dict]:
    """Overall M per condition: errors and energy averaged over traces, ``unstable`` the count of
    unstable runs, ``cost`` the mean normalised objective (the ranking key), ``wins`` the traces where
    the condition has the least cost."""
    out = {}
    names = list(per_trace)
    for c in CONDITIONS:
        runs = [per_trace[t][c] for t in names]
        m = {k: float(np.mean([r[k] for r in runs])) for k in METRICS}
        m["F_err_max"] = float(np.max([r["F_err"] for r in runs]))
        m["unstable"] = int(sum(int(r["unstable"]) for r in runs))  # a bool per run, or a count of repeats
        m["cost"] = float(np.mean([r["cost"] for r in runs]))
        m["sigma_mean"] = float(np.mean([r["sigma_mean"] for r in runs]))
        m["runs"] = int(sum(int(r.get("runs", 1)) for r in runs))
        out[c] = m
    for c in CONDITIONS:
        # ties (within 0.1 %) are shared wins: identical runs must not credit whichever comes first
        out[c]["wins"] = sum(1 for t in names
                             if per_trace[t][c]["cost"] <= 1.001 * min(per_trace[t][k]["cost"] for k in CONDITIONS))
    return out


def ranking(conditions: dict[str, dict]) -> list[str]:
    """Conditions from best to worst: fewest unstable runs, then least mean cost."""
    return sorted(conditions, key=lambda c: (conditions[c]["unstable"], conditions[c]["cost"]))


def compare_rankings(a: dict[str, dict], b: dict[str, dict], tol: float = 0.02) -> dict:
    """Pairwise order of mean cost in two result sets. A pair counts as ordered in a set only if the
    costs differ by more than ``tol`` (relative) or the unstable counts differ; ``disagree`` lists
    the pairs ordered oppositely, ``tied_in_one`` those tied in one set and ordered in the other,
    ``ordered_in_both`` the agreeing pairs that are not ties (if empty, agreement says nothing)."""
    def order(m, x, y):
        if m[x]["unstable"] != m[y]["unstable"]:
            return -1 if m[x]["unstable"] < m[y]["unstable"] else 1
        cx, cy = m[x]["cost"], m[y]["cost"]
        if abs(cx - cy) <= tol * max(abs(cx), abs(cy), 1e-12):
            return 0
        return -1 if cx < cy else 1

    disagree, tied, agree = [], [], []
    for i, x in enumerate(CONDITIONS):
        for y in CONDITIONS[i + 1:]:
            oa, ob = order(a, x, y), order(b, x, y)
            if oa == ob:
                agree.append([x, y])
            elif oa == 0 or ob == 0:
                tied.append([x, y])
            else:
                disagree.append([x, y])
    def text(m):
        rk = ranking(m)
        out = rk[0]
        for x, y in zip(rk, rk[1:]):
            out += (" = " if order(m, x, y) == 0 else " > ") + y
        return out

    both = [p for p in agree if order(a, *p) != 0]
    return {"agree": not disagree, "tolerance": tol, "agreeing_pairs": agree, "ordered_in_both": both,
            "tied_in_one": tied,
            "disagreeing_pairs": disagree, "ranking_a": ranking(a), "ranking_b": ranking(b),
            "ranking_a_text": text(a), "ranking_b_text": text(b)}


# ------------------------------------------------------------------------------------- offline run

@dataclass(frozen=True)
class ExperimentParams:
    """duration_s: per run; loss: Bernoulli per direction; probe_hz: the master's probe rate;
    seed: channel (loss) and probe randomness; scheduler: the master's scheduler parameters."""

    duration_s: float = 20.0
    loss: float = 0.0
    probe_hz: float = 20.0
    seed: int = 0
    scheduler: SchedulerParams = SchedulerParams()
    base: Scenario = default_scenario()


def _run_metrics(res, i: int, sigma_mean: float) -> dict:
    r = res.run(i)
    return {"F_err": r.F_err, "xdot_err": r.xdot_err, "F_rms": r.F_rms, "xdot_rms": r.xdot_rms,
            "energy_generated": r.energy_generated, "unstable": not r.stable, "verdict": r.verdict,
            "sigma_mean": sigma_mean}


def offline_scenarios(table: SigmaTable, replays: list[Replay], p: ExperimentParams) -> tuple[list, list, dict]:
    """Per trace: one scenario per grid sigma and one per schedule, all with the trace's ChannelSpec
    and seed, so every condition of a trace sees the same packets (delays and losses). Returns
    (scenarios, keys (trace, condition), schedules)."""
    base = replace(p.base, duration=p.duration_s)
    scs, keys, schedules = [], [], {}
    for rp in replays:
        ch = ChannelSpec(rp.delay_model(), loss=p.loss)
        arrive, rtt = probe_samples(ch.delay, p.duration_s, p.probe_hz, p.loss, p.seed)
        for s in table.sigmas:
            scs.append(replace(base, m2s=ch, s2m=None, sigma=float(s), seed=p.seed))
            keys.append((rp.name, ("fixed", float(s))))
        for cond, pred in PREDICTORS.items():
            sch = offline_schedule(table, pred, arrive, rtt, p.duration_s, base.dt, p.scheduler)
            schedules[(rp.name, cond)] = sch
            scs.append(replace(base, m2s=ch, s2m=None, sigma=0.0, sigma_schedule=sch, seed=p.seed))
            keys.append((rp.name, cond))
    return scs, keys, schedules


def run_offline(table: SigmaTable, replays: list[Replay], p: ExperimentParams = ExperimentParams(),
                progress=None) -> dict:
    """All traces x (every grid sigma + the two schedules) in one simulator batch."""
    scs, keys, schedules = offline_scenarios(table, replays, p)
    res = simulate_batch(scs, record=False, progress=progress)
    t = np.arange(scs[0].steps) * scs[0].dt
    runs: dict = {}
    for i, (name, key) in enumerate(keys):
        sm = float(np.mean(scs[i].sigma_at(t)))
        runs.setdefault(name, {})[key] = _run_metrics(res, i, sm)
    per_sigma = {float(s): [runs[rp.name][("fixed", float(s))] for rp in replays] for s in table.sigmas}
    if 0.0 not in per_sigma:
        raise ValueError("the table's sigma grid must hold 0")
    best, fixed_costs = pick_best_fixed(table, per_sigma)
    per_trace = {}
    for rp in replays:
        r = runs[rp.name]
        ref = r[("fixed", 0.0)]
        d = {"sigma0": dict(r[("fixed", 0.0)]), "best_fixed": dict(r[("fixed", best)]),
             "scheduled_ar24": dict(r["scheduled_ar24"]), "scheduled_default": dict(r["scheduled_default"])}
        for c, m in d.items():
            m["cost"] = cost(table, m["F_rms"], m["xdot_rms"], m["F_err"], m["xdot_err"], ref)
            if c in PREDICTORS:
                m["sigma_changes"] = len(schedules[(rp.name, c)])
                m["sigma_max"] = max((s for _, s in schedules[(rp.name, c)]), default=0.0)
        d["_replay"] = replay_info(rp)
        per_trace[rp.name] = d
    return {"mode": "offline", "best_fixed_sigma": best,
            "best_fixed_costs": {f"{k:g}": v for k, v in fixed_costs.items()},
            "per_trace": per_trace, "schedules": {f"{k[0]}/{k[1]}": list(v) for k, v in schedules.items()}}


def replay_info(rp: Replay) -> dict:
    ms = rp.oneway_s * 1e3
    return {"source": rp.source, "step_s": rp.step_s, "trace_interval_s": rp.interval_s,
            "compression": rp.compression, "samples": int(rp.oneway_s.size),
            "oneway_ms": {"min": float(ms.min()), "median": float(np.median(ms)), "max": float(ms.max())}}


def conditions_of(per_trace: dict) -> dict[str, dict[str, dict]]:
    return {t: {c: v[c] for c in CONDITIONS} for t, v in per_trace.items()}


# ------------------------------------------------------------------------------------- online metrics

def log_energy(master_state: np.ndarray, slave_state: np.ndarray, dt: float = 0.001,
               t_from_ns: int | None = None, t_to_ns: int | None = None) -> dict:
    """Channel energy from the two logs: P_m = (u_m^2 - v_m^2)/2 with the wave the master sent and the
    (eq. 5 corrected) wave it used, P_s = (u_s^2 - v_s^2)/2 likewise at the slave; E(t) = int P_m dt -
    int P_s dt on the master's time stamps (both daemons stamp with the same monotonic clock).
    Returns the generated energy max(0, -min E), the throughput int |P_m| + |P_s| dt, and the max |F|."""
    def window(a):
        t = a["t_ns"].astype(np.int64)
        keep = np.ones(t.size, bool)
        if t_from_ns is not None:
            keep &= t >= t_from_ns
        if t_to_ns is not None:
            keep &= t <= t_to_ns
        return a[keep]

    m, s = window(master_state), window(slave_state)
    if m.size < 2 or s.size < 2:
        raise ValueError("too few state rows in the window")
    pm = 0.5 * (m["wave_out"] ** 2 - m["wave_used"] ** 2)
    ps = 0.5 * (s["wave_used"] ** 2 - s["wave_out"] ** 2)
    em = np.cumsum(pm) * dt
    es = np.cumsum(ps) * dt
    tm, ts = m["t_ns"].astype(np.int64), s["t_ns"].astype(np.int64)
    es_on_m = np.interp(tm, ts, es, left=0.0)
    E = em - es_on_m
    thru = float(np.sum(np.abs(pm)) * dt + np.sum(np.abs(ps)) * dt)
    f_h = float(np.max(np.abs(m["F_h"]))) if "F_h" in (m.dtype.fields or ()) else 0.0  # fields: also f_h logs
    fmax = float(max(np.max(np.abs(m["F"])), np.max(np.abs(s["F"]))))
    finite = bool(np.all(np.isfinite(m["F"])) and np.all(np.isfinite(s["F"])))
    return {"energy_generated": float(max(0.0, -E.min())), "energy_min": float(E.min()), "energy_through": thru,
            "F_max": fmax, "F_h_max": f_h, "finite": finite}


def verdict(e: dict, bounds: StabilityBounds | None = None) -> tuple[bool, str]:
    """The simulator's stability bounds (common.metrics) applied to :func:`log_energy`'s numbers."""
    bounds = bounds or StabilityBounds()
    lim = float(bounds.force_limit(e["F_h_max"]))
    if not e["finite"] or e["F_max"] > lim:
        return True, f"unstable: |F| reached {e['F_max']:.3g} N > {lim:.3g} N"
    budget = bounds.energy_abs + bounds.energy_rel * e["energy_through"]
    if e["energy_generated"] > budget:
        return True, f"unstable: channel generated {e['energy_generated']:.4g} J > {budget:.4g} J"
    return False, f"stable: channel generated at most {e['energy_generated']:.4g} J (bound {budget:.4g} J)"
