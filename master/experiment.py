"""The headline experiment (issue 15): does scheduling the controller's gains (b, sigma) from the
forecast delay beat plain wave variables and the best fixed setting, on volatile and steady paths?

Five conditions run on identical delay sequences per trace and task (common.science.tasks):

* ``plain``: plain wave variables, the table's b_ref (10 N s/m), sigma = 0, no passivity controller;
* ``best_fixed``: the single (b, sigma) of the table's grid with the least mean cost on these same
  traces and tasks (an in-sample oracle: the strongest fixed competitor the grid can name);
* ``sigma_path``: the seed's schedule, sigma from the table's sigma path, b fixed at b_ref;
* ``scheduled``: the default schedule, (b, sigma) from the table for the real forecast (simulated
  probes -> the master's predictor -> RTT/2);
* ``oracle``: the same schedule fed the true future delay (at t + ``oracle_lead_s``): the bound a
  forecast can reach.

All but ``plain`` run with the passivity controller the daemons run (common.science.passivity) when the table
was built with it. Every schedule goes through :class:`master.policy.GainPolicy`, the master's own
pipeline (retarget hysteresis, log-b ramps, the staleness rule). Cost: common.science.metrics.normalised_cost
against ``plain`` on the same trace and task (``plain`` = 1), averaged over the tasks.

Delay sequence. A trace is replayed one sample per ``step_s`` (RIPE's 240 s interval compressed in
time, 5G's ~1 s interval kept), T = RTT/2 per direction, interpolated between samples and FIFO (no
packet overtakes another); lost trace samples hold the previous value. :func:`load_replay` makes the
replay once, and both modes read that one sequence: the simulator through a ``trace`` delay model,
the daemons through the NFQUEUE injector on a canonical CSV written from it (or the in-process
emulator when not root).

Offline the schedule depends only on delay measurements, never on the loop state, so it is computed
before the batch (:func:`offline_gains`) from simulated probes of the same delay realisation: a probe
sent at t returns at t + T(t) + T(t + T(t)) with that RTT, and the predictor sees it on arrival, as
the master's prober thread does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from common.science.channel import ChannelSpec, DelayModel
from common.science.metrics import COST_KEYS, StabilityBounds, normalised_cost
from common.science.sim import Scenario, default_scenario, simulate_many
from common.science.tasks import tasks as task_list
from common.wire.trace import Trace, load_trace, write_trace
from master.policy import GainPolicy, PolicyParams
from master.table import GainTable
from probe.predictors import DEFAULT_PREDICTOR

CONDITIONS = ("plain", "best_fixed", "sigma_path", "scheduled", "oracle")
METRICS = ("pos_rms", "F_rms", "xdot_rms", "F_err", "xdot_err", "drift", "generated")
VOLATILE_RATIO = 2.0  # RTT p95/p5 at or above this: a volatile path (issue 15's class)


@dataclass(frozen=True)
class Replay:
    """One trace as replayed: ``oneway_s[i]`` is in force for packets sent in [i*step_s, (i+1)*step_s).

    Parameters
    ----------
    name : str
        The trace's name (its file stem; ``NAMExF`` when scaled).
    source : str
        Its file.
    step_s : float
        Replay time per trace sample (s).
    interval_s : float
        The trace's own probe interval (s); ``compression`` = interval_s / step_s trace seconds per replay
        second (1 = real time).
    oneway_s : ndarray
        One-way delay per sample, RTT/2 (s).
    """

    name: str
    source: str
    step_s: float
    interval_s: float
    oneway_s: np.ndarray

    @property
    def compression(self) -> float:
        return self.interval_s / self.step_s

    def delay_model(self) -> DelayModel:
        """The replay as the simulator's delay model (interpolated, FIFO).

        Returns
        -------
        DelayModel
        """
        return DelayModel("trace", mean=float(np.mean(self.oneway_s)), trace_s=tuple(self.oneway_s.tolist()),
                          step=self.step_s, label=f"replay:{self.name}")

    def write_csv(self, path: Path) -> Path:
        """Write the replay to ``path`` as a canonical CSV (t_s = i*step_s, rtt_ms = 2 T) for the
        injector/emulator; returns ``path``."""
        n = self.oneway_s.size
        write_trace(path, Trace(np.arange(n) * self.step_s, self.oneway_s * 2000.0, self.name))
        return path


def auto_step(interval_s: float) -> float:
    """The replay step: the trace's own interval up to 1.5 s (real time, 5G), else 250 ms (RIPE's 240 s
    rounds compressed 960x: the path's hour-scale changes happen within seconds of teleoperation).

    Parameters
    ----------
    interval_s : float
        The trace's probe interval (s).

    Returns
    -------
    float
        Replay time per sample (s).
    """
    return interval_s if interval_s <= 1.5 else 0.25


def load_replay(path: str | Path, duration_s: float, step_s: float | None = None, offset: int = 0,
                rtt_scale: float = 1.0) -> Replay:
    """The first ``duration_s / step_s`` samples of a trace (from ``offset``, wrapping), lost samples holding
    the previous value.

    Parameters
    ----------
    path : str or Path
        The trace file (any format ``load_trace`` reads).
    duration_s : float
        Replay length (s).
    step_s : float, optional
        Replay time per sample (s; default :func:`auto_step`).
    offset : int
        First sample.
    rtt_scale : float
        Multiplies the RTTs (a synthetic longer or shorter path, named ``NAMExF``).

    Returns
    -------
    Replay

    Raises
    ------
    ValueError
        No finite sample, a step or scale <= 0; ``common.wire.trace.TraceError`` for a bad file.
    """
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
    from common.science.channel import hold_nan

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
    """Simulated probes on a delay realisation: a probe sent at t goes out with T(t) and its echo back with
    T(t + T(t)).

    Parameters
    ----------
    model : DelayModel
        The one-way delay (its ``mean_at``).
    duration_s : float
        How long to probe (s).
    rate_hz : float
        Probes per second (Hz).
    loss : float
        Loss per direction (0..1).
    seed : int
        Loss randomness.

    Returns
    -------
    arrive : ndarray
        Arrival time of each probe's answer (s), sorted.
    rtt_ms : ndarray
        Its RTT (ms; NaN: lost).
    """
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


def offline_gains(policy: GainPolicy, forecast, duration_s: float, dt: float = 0.001,
                  decide_every: int = 1) -> tuple[tuple[float, float, float], ...]:
    """The master's gains over time: per decision tick, ask the forecast and let the policy pick, ramp and
    rate-limit the gains (as master.core does; the passivity observer, which watches the loop state, is not
    modelled offline -- the passivity controller in the simulator is).

    Parameters
    ----------
    policy : GainPolicy
        The policy (its state advances).
    forecast : callable
        ``forecast(t) -> (one-way delay s, time of its newest sample s or None)``.
    duration_s : float
        Run length (s).
    dt : float
        Tick period (s).
    decide_every : int
        Ask the policy every this many ticks.

    Returns
    -------
    tuple of (float, float, float)
        The change points ((t, b, sigma), ...) (s, N s/m, 1/s): a :class:`Scenario` gain schedule.
    """
    n = int(round(duration_s / dt))
    out: list[tuple[float, float, float]] = []
    last = (math.nan, math.nan)
    for j in range(0, n, decide_every):
        t = j * dt
        d, t_sample = forecast(t)
        g = policy.update(int(round(t * 1e9)), d, None if t_sample is None else int(round(t_sample * 1e9)))
        cur = (g.b, g.sigma)
        if j == 0 or abs(cur[0] - last[0]) > 1e-4 * last[0] or cur[1] != last[1]:
            out.append((round(t, 9), float(g.b), float(g.sigma)))
            last = cur
    return tuple(out)


def predictor_forecast(predictor: str, arrive_s: np.ndarray, rtt_ms: np.ndarray, oneway_factor: float = 0.5,
                       upper_q: float | None = None):
    """``forecast(t)`` over simulated probes: the predictor fed each probe on arrival.

    Parameters
    ----------
    predictor : str
        A name of ``probe.predictors``.
    arrive_s : ndarray
        Arrival times (s), sorted.
    rtt_ms : ndarray
        RTTs (ms; NaN: lost).
    oneway_factor : float
        One-way delay = this x the RTT forecast.
    upper_q : float, optional
        Use the calibrated upper bound ``forecast_upper(q)`` at this quantile instead of the point forecast.

    Returns
    -------
    callable
        ``forecast(t) -> (one-way delay s, arrival time of the newest valid sample s or None)``; ``t``
        must not decrease between calls.
    """
    from probe.predictors import make_predictor

    pred = make_predictor(predictor)
    state = {"k": 0, "f": math.nan, "t": None}

    def f(t: float):
        fed = False
        while state["k"] < arrive_s.size and arrive_s[state["k"]] <= t:
            r = float(rtt_ms[state["k"]])
            pred.update(r)
            if math.isfinite(r):
                state["t"] = float(arrive_s[state["k"]])
            state["k"] += 1
            fed = True
        if fed:
            state["f"] = pred.forecast(1) if upper_q is None else pred.forecast_upper(upper_q, 1)
        return state["f"] * oneway_factor / 1e3, state["t"]

    return f


def oracle_forecast(model: DelayModel, lead_s: float):
    """The perfect forecast: the true one-way delay at t + ``lead_s``, always fresh.

    Parameters
    ----------
    model : DelayModel
        The delay realisation.
    lead_s : float
        How far ahead it looks (s).

    Returns
    -------
    callable
        ``forecast(t) -> (one-way delay s, t)``.
    """
    return lambda t: (model.mean_at(t + lead_s), t)


# ------------------------------------------------------------------------------------- aggregation

def summarise_conditions(per_trace: dict[str, dict[str, dict]], names=None) -> dict[str, dict]:
    """Overall metrics per condition over some traces.

    Parameters
    ----------
    per_trace : dict
        Trace -> condition -> metrics (as :func:`run_offline` builds them).
    names : iterable of str, optional
        The traces (default all).

    Returns
    -------
    dict
        Condition -> metrics averaged, ``unstable`` the count of unstable runs, ``cost`` the mean
        normalised cost, ``runs``, and ``wins`` the traces where it has the least cost (within 0.1 %).
    """
    names = list(per_trace) if names is None else list(names)
    out = {}
    if not names:
        return out
    for c in CONDITIONS:
        runs = [per_trace[t][c] for t in names]
        m = {k: float(np.mean([r[k] for r in runs])) for k in METRICS}
        m["unstable"] = int(sum(int(r["unstable"]) for r in runs))
        m["cost"] = float(np.mean([r["cost"] for r in runs]))
        m["runs"] = int(sum(int(r.get("runs", 1)) for r in runs))
        out[c] = m
    for c in CONDITIONS:
        out[c]["wins"] = sum(1 for t in names
                             if per_trace[t][c]["cost"] <= 1.001 * min(per_trace[t][k]["cost"] for k in CONDITIONS))
    return out


def targets(groups: dict[str, dict]) -> dict:
    """Issue 15's targets on the volatile and steady groups, each with the numbers behind it.

    Parameters
    ----------
    groups : dict
        ``volatile`` and/or ``steady`` -> :func:`summarise_conditions` of that group.

    Returns
    -------
    dict
        Target name -> ``{"ok": bool, ...the ratios it compares}``.
    """
    out = {}
    v = groups.get("volatile")
    if v:
        s, p, bf, o = (v[c]["cost"] for c in ("scheduled", "plain", "best_fixed", "oracle"))
        gain_o = 1 - o / bf
        gain_s = 1 - s / bf
        out["volatile_scheduled_le_0.70_plain"] = {"ok": s <= 0.70 * p, "scheduled_over_plain": s / p}
        out["volatile_captures_80pct_of_oracle_gain"] = {
            "ok": gain_s >= 0.8 * gain_o if gain_o > 0 else gain_s >= 0,
            "scheduled_gain_over_best_fixed": gain_s, "oracle_gain_over_best_fixed": gain_o}
        out["volatile_scheduled_le_best_fixed"] = {"ok": s <= bf, "scheduled_over_best_fixed": s / bf}
        out["volatile_oracle_le_0.85_best_fixed"] = {"ok": o <= 0.85 * bf, "oracle_over_best_fixed": o / bf}
        out["volatile_zero_unstable"] = {"ok": v["scheduled"]["unstable"] == 0,
                                         "unstable_scheduled": v["scheduled"]["unstable"]}
    st = groups.get("steady")
    if st:
        r = st["scheduled"]["cost"] / st["best_fixed"]["cost"]
        out["steady_scheduled_within_2pct_of_best_fixed"] = {"ok": r <= 1.02, "scheduled_over_best_fixed": r}
    return out


# ------------------------------------------------------------------------------------- offline run

@dataclass(frozen=True)
class ExperimentParams:
    """How the experiment runs.

    Parameters
    ----------
    duration_s : float
        Per run (s).
    loss : float
        Loss per direction (0..1; common.science.channel.ChannelSpec).
    burst : float
        Mean loss burst length (packets).
    probe_hz : float
        The master's probe rate (Hz).
    seed : int
        Channel and probe randomness.
    policy : PolicyParams
        The master's policy parameters (its mode is set per condition).
    predictor : str
        The master's predictor.
    oracle_lead_s : float, optional
        How far ahead the oracle looks (s; default the policy's ramp time, so a ramp ends as the delay
        arrives).
    task : str
        ``all`` or a task name (single task: the table's schedule tuned for it).
    upper_q : float, optional
        Schedule from the forecast's calibrated upper bound at this quantile instead of the point forecast
        (docs/experiment.md).
    base : Scenario
        Everything else (plant, dt).
    """

    duration_s: float = 40.0
    loss: float = 0.0
    burst: float = 1.0
    probe_hz: float = 20.0
    seed: int = 0
    policy: PolicyParams = PolicyParams()
    predictor: str = DEFAULT_PREDICTOR
    oracle_lead_s: float | None = None
    task: str = "all"
    upper_q: float | None = None
    base: Scenario = field(default_factory=default_scenario)


def _metrics(res, i: int) -> dict:
    r = res.run(i)
    return {"pos_rms": r.pos_rms, "F_rms": r.F_rms, "xdot_rms": r.xdot_rms, "F_err": r.F_err,
            "xdot_err": r.xdot_err, "drift": r.drift, "generated": r.energy_generated,
            "unstable": not r.stable and r.conclusive > 0, "verdict": r.verdict}


def offline_scenarios(table: GainTable, replays: list[Replay], p: ExperimentParams):
    """Per trace x task: plain, one scenario per grid (b, sigma), and one per schedule, all with the trace's
    ChannelSpec and seed, so every condition of a trace sees the same packets.

    Parameters
    ----------
    table : GainTable
        The gain table (its grid and paths).
    replays : list of Replay
        The traces.
    p : ExperimentParams
        How to run.

    Returns
    -------
    scenarios : list of Scenario
    keys : list of tuple
        (trace, task, condition) per scenario; a grid setting's condition is ``("fixed", b, sigma)``.
    schedules : dict
        (trace, condition) -> gain schedule.
    """
    base = replace(p.base, duration=p.duration_s)
    tks = task_list(p.task)
    tab = table.for_task(p.task if len(tks) == 1 else None)
    lead = p.policy.ramp_s if p.oracle_lead_s is None else p.oracle_lead_s
    b_ref = float(table.objective.get("b_ref", 10.0))
    scs, keys, schedules = [], [], {}
    for rp in replays:
        ch = ChannelSpec(rp.delay_model(), loss=p.loss, burst=p.burst)
        arrive, rtt = probe_samples(ch.delay, p.duration_s, p.probe_hz, p.loss, p.seed)
        gains = {
            "sigma_path": offline_gains(GainPolicy(tab, replace(p.policy, mode="sigma_path", b=b_ref)),
                                        predictor_forecast(p.predictor, arrive, rtt), p.duration_s, base.dt),
            "scheduled": offline_gains(GainPolicy(tab, replace(p.policy, mode="schedule")),
                                       predictor_forecast(p.predictor, arrive, rtt, upper_q=p.upper_q),
                                       p.duration_s, base.dt),
            "oracle": offline_gains(GainPolicy(tab, replace(p.policy, mode="schedule")),
                                    oracle_forecast(ch.delay, lead), p.duration_s, base.dt),
        }
        for c, g in gains.items():
            schedules[(rp.name, c)] = g
        for tk in tks:
            tb = replace(base, operator=tk.operator, wall=tk.wall, m2s=ch, s2m=None, seed=p.seed)
            scs.append(replace(tb, b=b_ref, sigma=0.0, pc=False))
            keys.append((rp.name, tk.name, "plain"))
            for b in table.bs:
                for s in table.sigmas:
                    scs.append(replace(tb, b=float(b), sigma=float(s), pc=table.pc))
                    keys.append((rp.name, tk.name, ("fixed", float(b), float(s))))
            for c, g in gains.items():
                scs.append(replace(tb, b=g[0][1], sigma=g[0][2], gains=g, pc=table.pc))
                keys.append((rp.name, tk.name, c))
    return scs, keys, schedules


def run_offline(table: GainTable, replays: list[Replay], p: ExperimentParams = ExperimentParams(),
                progress=None, workers: int = 2) -> dict:
    """All traces x tasks x (plain + every grid setting + the three schedules) in simulator batches.

    Parameters
    ----------
    table : GainTable
        The gain table.
    replays : list of Replay
        The traces.
    p : ExperimentParams
        How to run.
    progress : callable, optional
        Called with configuration-steps done.
    workers : int
        Processes.

    Returns
    -------
    dict
        ``conditions``, ``per_trace``, ``per_task_cost``, ``groups``, ``group_members``, ``targets``,
        ``best_fixed`` (b N s/m, sigma 1/s), ``fixed_costs`` and ``schedules``: the JSON of ``teleop
        experiment --offline``.
    """
    scs, keys, schedules = offline_scenarios(table, replays, p)
    res = simulate_many(scs, workers=workers, progress=progress)
    runs: dict = {}
    for i, (name, tk, key) in enumerate(keys):
        runs.setdefault(name, {}).setdefault(tk, {})[key] = _metrics(res, i)

    def with_cost(m: dict, ref: dict) -> dict:
        m = dict(m)
        m["cost"] = float(normalised_cost(m, ref, COST_KEYS))
        return m

    # best fixed: least mean cost over traces and tasks, stable everywhere if any setting is
    fixed = [("fixed", float(b), float(s)) for b in table.bs for s in table.sigmas]
    fixed_costs = {}
    for k in fixed:
        cs = [with_cost(runs[n][t][k], runs[n][t]["plain"]) for n in runs for t in runs[n]]
        fixed_costs[k] = (any(c["unstable"] for c in cs), float(np.mean([c["cost"] for c in cs])))
    best = min(fixed, key=lambda k: fixed_costs[k])
    per_trace, per_task = {}, {}
    for rp in replays:
        tasks_here = runs[rp.name]
        d = {}
        for c in CONDITIONS:
            key = best if c == "best_fixed" else c
            ms = [with_cost(tasks_here[t][key], tasks_here[t]["plain"]) for t in tasks_here]
            m = {k: float(np.mean([x[k] for x in ms])) for k in (*METRICS, "cost")}
            m["unstable"] = int(sum(int(x["unstable"]) for x in ms))
            m["runs"] = len(ms)
            if c in schedules_conds():
                g = np.asarray(schedules[(rp.name, c)])
                m["switches"] = int(g.shape[0])
                m["b_range"] = [float(g[:, 1].min()), float(g[:, 1].max())]
                m["sigma_max"] = float(g[:, 2].max())
            d[c] = m
            per_task.setdefault(rp.name, {})[c] = {t: round(x["cost"], 4) for t, x in zip(tasks_here, ms)}
        per_trace[rp.name] = d
    volatile = [rp.name for rp in replays if is_volatile(rp)]
    steady = [rp.name for rp in replays if not is_volatile(rp)]
    groups = {"volatile": summarise_conditions(per_trace, volatile), "steady": summarise_conditions(per_trace, steady)}
    return {"mode": "offline", "conditions": summarise_conditions(per_trace), "per_trace": per_trace,
            "per_task_cost": per_task, "groups": groups, "group_members": {"volatile": volatile, "steady": steady},
            "targets": targets(groups), "best_fixed": {"b": best[1], "sigma": best[2]},
            "fixed_costs": {f"b={k[1]:g},sigma={k[2]:g}": v[1] for k, v in fixed_costs.items()},
            "schedules": {f"{k[0]}/{k[1]}": [list(x) for x in v] for k, v in schedules.items()}}


def schedules_conds() -> tuple[str, ...]:
    """The conditions whose gains come from a schedule.

    Returns
    -------
    tuple of str
    """
    return ("sigma_path", "scheduled", "oracle")


def is_volatile(rp: Replay) -> bool:
    """Whether the replay ``rp`` is volatile: RTT p95/p5 >= ``VOLATILE_RATIO`` (2; cellular bursts, handovers,
    satellite spikes)."""
    x = rp.oneway_s[np.isfinite(rp.oneway_s)]
    p5, p95 = np.percentile(x, [5, 95])
    return bool(p95 >= VOLATILE_RATIO * max(p5, 1e-9))


def replay_info(rp: Replay) -> dict:
    """What the report says about the replay ``rp``: source, step (s), trace interval (s), compression,
    samples and the one-way delay's min, median, max (ms)."""
    ms = rp.oneway_s * 1e3
    return {"source": rp.source, "step_s": rp.step_s, "trace_interval_s": rp.interval_s,
            "compression": rp.compression, "samples": int(rp.oneway_s.size),
            "oneway_ms": {"min": float(ms.min()), "median": float(np.median(ms)), "max": float(ms.max())}}


# ------------------------------------------------------------------------------------- online metrics

def log_energy(master_state: np.ndarray, slave_state: np.ndarray, dt: float = 0.001,
               t_from_ns: int | None = None, t_to_ns: int | None = None) -> dict:
    """Channel energy from the two logs: P_m = (u_m^2 - v_m^2)/2 with the wave the master sent and the
    (eq. 5 corrected) wave it used, P_s = (u_s^2 - v_s^2)/2 likewise at the slave; E(t) = int P_m dt -
    int P_s dt on the master's time stamps (both daemons stamp with the same monotonic clock).

    Parameters
    ----------
    master_state, slave_state : ndarray
        The ``/master/state`` and ``/slave/state`` rows.
    dt : float
        Tick period (s).
    t_from_ns, t_to_ns : int, optional
        The window (ns, monotonic clock).

    Returns
    -------
    dict
        ``energy_generated`` max(0, -min E) and ``energy_min`` (J), ``energy_through`` int |P_m| + |P_s|
        dt (J), ``F_max`` and ``F_h_max`` (N), ``finite``.

    Raises
    ------
    ValueError
        Fewer than two rows in the window.
    """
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
    """The simulator's stability bounds (common.science.metrics) applied to :func:`log_energy`'s numbers.

    Parameters
    ----------
    e : dict
        :func:`log_energy`'s result.
    bounds : StabilityBounds, optional
        The thresholds.

    Returns
    -------
    unstable : bool
        True when the run diverged or generated more energy than the bound.
    why : str
    """
    bounds = bounds or StabilityBounds()
    lim = float(bounds.force_limit(e["F_h_max"]))
    if not e["finite"] or e["F_max"] > lim:
        return True, f"unstable: |F| reached {e['F_max']:.3g} N > {lim:.3g} N"
    budget = bounds.energy_abs + bounds.energy_rel * e["energy_through"]
    if e["energy_generated"] > budget:
        return True, f"unstable: channel generated {e['energy_generated']:.4g} J > {budget:.4g} J"
    return False, f"stable: channel generated at most {e['energy_generated']:.4g} J (bound {budget:.4g} J)"
