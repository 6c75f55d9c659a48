"""The batch simulator: master + channel + slave loop of Fig. 1, many configurations at once.

Every configuration of a sweep (delay model, sigma, b, seed, plant...) advances together in one
vectorised time loop over arrays of shape (C,). The step functions are the same ones the live daemons
call with scalars (common.wave, common.integral, common.plant). Channel realisations depend only on
(seed, direction, delay model), are drawn up front (common.channel.realise) and shared between
configurations that differ only in the controller, so a configuration run alone and the same
configuration inside a batch see the same packets and give bit-identical results.

Tick order: at tick j each side reads the newest peer packet that has arrived (a packet sent at tick
k is usable from tick k+1 on: the loop's own one-sample transport), applies eq. (5), steps its plant
and sends packet j.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from common.channel import ChannelSpec, DelayModel, realise
from common.integral import balance_step, reconstruct_step
from common.metrics import StabilityBounds
from common.plant import (
    MasterCoeffs,
    OperatorProfile,
    PlantParams,
    SlaveCoeffs,
    Wall,
    master_step,
    slave_port,
    slave_step,
    wall_force,
)


@dataclass(frozen=True)
class Scenario:
    """One teleoperation run.

    b: wave impedance (N s/m). sigma: energy-balance feedback gain of eq. (5) (1/s), applied to u at
    the slave and, when ``sigma_master``, to v at the master. m2s/s2m: channel per direction (s2m
    defaults to the m2s spec, with its own random stream). reconstruction: "hold" (newest packet held,
    plus eq. 5) or "integral" (eq. 4 passive reconstruction from the transmitted integral and energy,
    noise margin ``eps``). duration/dt in s. seed: channel randomness.
    sigma_schedule: sigma scheduled over time, ((t_s, sigma), ...) steps with increasing t_s: sigma
    is in force from its t_s until the next step; before the first step (or with no schedule) it is
    ``sigma``. It is computed before the run from delay measurements only (master.experiment), never
    from the loop state, so it can be applied to a whole batch; ``sigma_master`` applies as for
    ``sigma``.
    """

    b: float = 10.0
    sigma: float = 0.0
    sigma_master: bool = True
    operator: OperatorProfile = field(default_factory=OperatorProfile)
    plant: PlantParams = field(default_factory=PlantParams)
    wall: Wall = field(default_factory=Wall)
    m2s: ChannelSpec = field(default_factory=lambda: ChannelSpec(DelayModel("normal", mean=0.1, std=0.02)))
    s2m: ChannelSpec | None = None
    duration: float = 10.0
    dt: float = 0.001
    seed: int = 0
    reconstruction: str = "hold"
    eps: float = 1e-9
    sigma_schedule: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if not (self.b > 0 and math.isfinite(self.b)):
            raise ValueError("b must be > 0 (N s/m)")
        if not (self.sigma >= 0 and math.isfinite(self.sigma)):
            raise ValueError("sigma must be finite and >= 0 (1/s)")
        if not (self.dt > 0 and self.duration > 0 and self.duration / self.dt < 1e8):
            raise ValueError("dt and duration must be > 0 s (and duration/dt < 1e8)")
        if self.reconstruction not in ("hold", "integral"):
            raise ValueError("reconstruction must be 'hold' or 'integral'")
        if self.sigma_schedule:
            try:
                sched = np.asarray(self.sigma_schedule, dtype=float)
            except (TypeError, ValueError):
                raise ValueError("sigma_schedule must be ((t_s, sigma), ...)") from None
            if sched.ndim != 2 or sched.shape[1] != 2:
                raise ValueError("sigma_schedule must be ((t_s, sigma), ...)")
            if not np.all(np.isfinite(sched)) or np.any(sched[:, 1] < 0):
                raise ValueError("sigma_schedule: times and sigmas must be finite, sigmas >= 0 (1/s)")
            if np.any(np.diff(sched[:, 0]) <= 0):
                raise ValueError("sigma_schedule: times must be strictly increasing")

    def sigma_at(self, t: np.ndarray) -> np.ndarray:
        """Sigma in force at times ``t`` (s): the schedule's step-hold, ``sigma`` before it."""
        t = np.asarray(t, dtype=float)
        if not self.sigma_schedule:
            return np.full(t.shape, self.sigma)
        sched = np.asarray(self.sigma_schedule, dtype=float)
        # a step at t_s is in force from the tick whose time is t_s on (tolerance for k*dt rounding)
        i = np.searchsorted(sched[:, 0], t + 1e-12, side="right") - 1
        return np.where(i < 0, self.sigma, sched[np.maximum(i, 0), 1])

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def channel_s2m(self) -> ChannelSpec:
        return self.m2s if self.s2m is None else self.s2m

    def with_(self, **kw) -> Scenario:
        return replace(self, **kw)


@dataclass
class RunResult:
    """Metrics of one configuration (see common.metrics for definitions)."""

    F_err: float
    xdot_err: float
    F_rms: float
    xdot_rms: float
    x_m_final: float
    x_s_final: float
    F_m_final: float
    F_s_final: float
    energy_min: float
    energy_generated: float
    energy_through: float
    delta_u_final: float
    delta_v_final: float
    stable: bool
    verdict: str

    def as_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in self.__dict__.items()}


@dataclass
class BatchResult:
    """Per-configuration metric arrays (C,) and, if recorded, time series (N, C)."""

    metrics: dict[str, np.ndarray]
    stable: np.ndarray
    verdict: list[str]
    t: np.ndarray
    series: dict[str, np.ndarray] | None = None

    def run(self, i: int) -> RunResult:
        m = {k: float(v[i]) for k, v in self.metrics.items()}
        return RunResult(**m, stable=bool(self.stable[i]), verdict=self.verdict[i])


_SERIES = ("F_h", "F_m", "F_s", "F_env", "xdot_m", "xdot_s", "x_m", "x_s", "u_m", "v_s",
           "delta_u", "delta_v", "energy", "sigma", "delay_m2s", "delay_s2m")


def simulate(sc: Scenario, record: bool = True, bounds: StabilityBounds | None = None) -> tuple[RunResult, BatchResult]:
    """Run one scenario; returns its metrics and the (recorded) batch of one."""
    res = simulate_batch([sc], record=record, bounds=bounds)
    return res.run(0), res


def simulate_batch(scs: Sequence[Scenario], record: bool = False, bounds: StabilityBounds | None = None,
                   progress=None) -> BatchResult:
    """Advance all scenarios together. They must share ``dt`` and ``duration``."""
    if not scs:
        raise ValueError("no scenarios")
    dt, n = scs[0].dt, scs[0].steps
    if any(s.dt != dt or s.steps != n for s in scs):
        raise ValueError("all scenarios in a batch must share dt and duration")
    if any(s.reconstruction != scs[0].reconstruction for s in scs):
        raise ValueError("all scenarios in a batch must share the reconstruction mode")
    bounds = bounds or StabilityBounds()
    C = len(scs)
    col = np.arange(C)
    t = np.arange(n) * dt

    def arr(f):
        return np.array([f(s) for s in scs], dtype=float)

    b = arr(lambda s: s.b)
    sig_s = arr(lambda s: s.sigma)
    sig_m = arr(lambda s: s.sigma if s.sigma_master else 0.0)
    # Scheduled sigma: (n, C) tables built only when some configuration has a schedule, so plain
    # sweeps keep their constant gains (and their exact arithmetic).
    scheduled = any(s.sigma_schedule for s in scs)
    if scheduled:
        sig_s_tab = np.stack([s.sigma_at(t) for s in scs], axis=1)
        sig_m_tab = sig_s_tab * arr(lambda s: 1.0 if s.sigma_master else 0.0)
    mm, cm, km = arr(lambda s: s.plant.m_master), arr(lambda s: s.plant.b_master), arr(lambda s: s.plant.k_master)
    ms, cs = arr(lambda s: s.plant.m_slave), arr(lambda s: s.plant.b_slave)
    kp, kd = arr(lambda s: s.plant.kp), arr(lambda s: s.plant.kd)
    mcoef = MasterCoeffs.make(b, dt, mm, cm, km)
    scoef = SlaveCoeffs.make(b, dt, ms, kp, kd, cs)
    wk, wc, wp = arr(lambda s: s.wall.stiffness), arr(lambda s: s.wall.damping), arr(lambda s: s.wall.position)

    # Operator forces: one row per distinct profile.
    profiles: dict[OperatorProfile, int] = {}
    pidx = np.array([profiles.setdefault(s.operator, len(profiles)) for s in scs])
    F_h_tab = np.stack([p.force(t) for p in profiles]).astype(float)

    # Channel realisations, shared between configurations with the same (spec, seed, direction).
    real: dict[tuple, int] = {}
    rows: list[np.ndarray] = []

    def ridx(spec: ChannelSpec, seed: int, direction: int) -> int:
        key = (spec, seed, direction)
        if key not in real:
            real[key] = len(rows)
            rows.append(realise(spec, n, dt, seed, direction))
        return real[key]

    r_m2s = np.array([ridx(s.m2s, s.seed, 0) for s in scs])
    r_s2m = np.array([ridx(s.channel_s2m, s.seed, 1) for s in scs])
    newest = np.stack(rows)  # (R, n) packet index held at each tick, -1 = none
    # +1: history row 0 is the zero "no packet yet" packet.
    # Packet histories are rings of L rows (L > the oldest packet ever held) plus a zero row for
    # "no packet yet", small enough to stay in cache; gathers use flat indices, one np.take each.
    ages = np.arange(n)[None, :] - newest
    L = int(ages[newest >= 0].max()) + 1 if (newest >= 0).any() else 1

    def ring(held: np.ndarray) -> np.ndarray:
        return np.where(held < 0, L, held % L).astype(np.int64) * C + col

    held_m2s = ring(newest[r_m2s].T)  # (n, C)
    held_s2m = ring(newest[r_s2m].T)
    has_m2s = (newest[r_m2s].T >= 0).astype(float)
    has_s2m = (newest[r_s2m].T >= 0).astype(float)

    integral_mode = scs[0].reconstruction == "integral"
    eps = np.array([s.eps for s in scs])

    shape = (L + 1, C)
    u_hist, U_hist = np.zeros(shape), np.zeros(shape)
    v_hist, V_hist = np.zeros(shape), np.zeros(shape)
    Fs_hist, xdm_hist = np.zeros(shape), np.zeros(shape)
    if integral_mode:
        Ue_hist, Ve_hist = np.zeros(shape), np.zeros(shape)

    z = np.zeros(C)
    x_m, xd_m, x_s, xd_s, x_sd = z.copy(), z.copy(), z.copy(), z.copy(), z.copy()
    U_m, V_s, Iu, Iv = z.copy(), z.copy(), z.copy(), z.copy()
    Ue_m, Ve_s, Iue, Ive = z.copy(), z.copy(), z.copy(), z.copy()
    E_ch, E_thru = z.copy(), z.copy()
    e_min = z.copy()
    ferr_max, xerr_max, ferr_ss, xerr_ss = z.copy(), z.copy(), z.copy(), z.copy()
    ferr_n, xerr_n = z.copy(), z.copy()
    diverged_at = np.full(C, -1.0)
    F_lim = bounds.force_limit(np.abs(F_h_tab).max(axis=1)[pidx])
    du = dv = z
    F_m = F_s = z

    if record:
        ser = {k: np.zeros((n, C)) for k in _SERIES}

    for j in range(n):
        w = j % L
        if scheduled:
            sig_s, sig_m = sig_s_tab[j], sig_m_tab[j]
        ks = held_s2m[j]
        km_ = held_m2s[j]
        # --- master tick: v from the newest slave packet, eq. (5), plant, send u ---
        v_hat = v_hist.take(ks)
        V_rx = V_hist.take(ks)
        if integral_mode:
            v_used, Iv, Ive, dv = reconstruct_step(V_rx, Ve_hist.take(ks), Iv, Ive, dt, eps)
        else:
            v_used, Iv, dv = balance_step(v_hat, V_rx, Iv, sig_m, dt)
        F_hj = F_h_tab[:, j][pidx]
        x_m, xd_m, F_m, u_m = master_step(x_m, xd_m, F_hj, v_used, mcoef)
        U_m = U_m + u_m * dt
        u_hist[w] = u_m
        U_hist[w] = U_m
        xdm_hist[w] = xd_m
        # --- slave tick: u from the newest master packet, eq. (5), PD + wall, send v ---
        u_hat = u_hist.take(km_)
        U_rx = U_hist.take(km_)
        if integral_mode:
            Ue_m = Ue_m + u_m * u_m * dt
            Ue_hist[w] = Ue_m
            u_used, Iu, Iue, du = reconstruct_step(U_rx, Ue_hist.take(km_), Iu, Iue, dt, eps)
        else:
            u_used, Iu, du = balance_step(u_hat, U_rx, Iu, sig_s, dt)
        F_s, xd_sd, v_s = slave_port(u_used, x_sd, x_s, xd_s, scoef)
        F_env = wall_force(x_s, xd_s, stiffness=wk, damping=wc, position=wp)
        x_s, xd_s, x_sd = slave_step(x_s, xd_s, x_sd, F_s, xd_sd, F_env, scoef)
        V_s = V_s + v_s * dt
        v_hist[w] = v_s
        V_hist[w] = V_s
        Fs_hist[w] = F_s
        if integral_mode:
            Ve_s = Ve_s + v_s * v_s * dt
            Ve_hist[w] = Ve_s
        # --- energy stored in the channel (eq. 1 sign convention, common.wave) ---
        P_m = F_m * xd_m
        P_s = F_s * xd_sd
        E_ch += (P_m - P_s) * dt
        E_thru += (np.abs(P_m) + np.abs(P_s)) * dt
        np.minimum(e_min, E_ch, out=e_min)
        # --- eqs. (6)-(7): each side against the peer sample it is actually using ---
        hs, hm = has_s2m[j], has_m2s[j]
        fe = np.abs(F_m - Fs_hist.take(ks)) * hs
        xe = np.abs(xd_s - xdm_hist.take(km_)) * hm
        np.maximum(ferr_max, fe, out=ferr_max)
        np.maximum(xerr_max, xe, out=xerr_max)
        ferr_ss += fe * fe
        xerr_ss += xe * xe
        ferr_n += hs
        xerr_n += hm
        if j % 10 == 0 or j == n - 1:
            # NaN compares False, so a non-finite force counts as diverged too
            bad = ~(np.maximum(np.abs(F_m), np.abs(F_s)) <= F_lim)
            if bad.any():
                diverged_at = np.where(bad & (diverged_at < 0), t[j], diverged_at)
        if record:
            for k, val in (("F_h", F_hj), ("F_m", F_m), ("F_s", F_s), ("F_env", F_env), ("xdot_m", xd_m),
                           ("xdot_s", xd_s), ("x_m", x_m), ("x_s", x_s), ("u_m", u_m), ("v_s", v_s),
                           ("delta_u", du), ("delta_v", dv), ("energy", E_ch), ("sigma", sig_s)):
                ser[k][j] = val
        if progress is not None and j % 500 == 499:
            progress(500 * C)

    generated = np.maximum(-e_min, 0.0)
    active = generated > bounds.energy_abs + bounds.energy_rel * E_thru
    with np.errstate(invalid="ignore", divide="ignore"):
        metrics = {
            "F_err": ferr_max,
            "xdot_err": xerr_max,
            "F_rms": np.sqrt(ferr_ss / np.maximum(ferr_n, 1)),
            "xdot_rms": np.sqrt(xerr_ss / np.maximum(xerr_n, 1)),
            "x_m_final": x_m,
            "x_s_final": x_s,
            "F_m_final": F_m,
            "F_s_final": F_s,
            "energy_min": e_min,
            "energy_generated": generated,
            "energy_through": E_thru,
            "delta_u_final": du,
            "delta_v_final": dv,
        }
    stable = (diverged_at < 0) & ~active
    verdict = []
    for i in range(C):
        if diverged_at[i] >= 0:
            verdict.append(f"unstable: state diverged by t={diverged_at[i]:.2f} s "
                           f"(|F| > {F_lim[i]:.3g} N or non-finite)")
        elif active[i]:
            verdict.append(f"unstable: channel generated {generated[i]:.4g} J (stored energy down to "
                           f"{e_min[i]:.4g} J), beyond the bound "
                           f"{bounds.energy_abs:g} J + {bounds.energy_rel:g} x {E_thru[i]:.4g} J through the ports")
        else:
            verdict.append(f"stable: state bounded; channel generated at most {generated[i]:.4g} J, within "
                           f"{bounds.energy_abs:g} J + {bounds.energy_rel:g} x {E_thru[i]:.4g} J through the ports")
    series = None
    if record:
        d_m2s = np.stack([realise_delays(s.m2s, n, dt, s.seed, 0) for s in scs]).T
        d_s2m = np.stack([realise_delays(s.channel_s2m, n, dt, s.seed, 1) for s in scs]).T
        ser["delay_m2s"], ser["delay_s2m"] = d_m2s, d_s2m
        series = ser
    return BatchResult(metrics=metrics, stable=stable, verdict=verdict, t=t, series=series)


def realise_delays(spec: ChannelSpec, n: int, dt: float, seed: int, direction: int) -> np.ndarray:
    """Age (s) of the packet held at each receive tick (NaN before the first): the delay T(t) the
    receiver actually experiences, as plotted and as used by eqs. (6)-(7)."""
    held = realise(spec, n, dt, seed, direction).astype(float)
    age = (np.arange(n) - held) * dt
    age[held < 0] = np.nan
    return age


def default_scenario(**kw) -> Scenario:
    """The scenario the table and the tests default to (see README: the default physics)."""
    return Scenario(**kw)


def _run_chunk(args) -> tuple[dict, np.ndarray, list[str]]:
    scs, bounds = args
    r = simulate_batch(scs, record=False, bounds=bounds)
    return r.metrics, r.stable, r.verdict


def simulate_many(scs: Sequence[Scenario], workers: int = 1, bounds: StabilityBounds | None = None,
                  progress=None, chunks_per_worker: int = 2) -> BatchResult:
    """:func:`simulate_batch` split over ``workers`` processes (configurations are independent, so
    the results are the same as one batch). ``progress(k)`` is called with configuration-steps done."""
    scs = list(scs)
    if workers <= 1 or len(scs) < 2 * workers:
        return simulate_batch(scs, bounds=bounds, progress=progress)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    nchunk = min(len(scs), workers * chunks_per_worker)
    edges = np.linspace(0, len(scs), nchunk + 1).astype(int)
    parts = [scs[a:b] for a, b in zip(edges[:-1], edges[1:])]
    out: list = [None] * len(parts)
    # spawn, never fork: a forked child of a process that holds a Zenoh session hangs
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(_run_chunk, (p, bounds)): i for i, p in enumerate(parts)}
        from concurrent.futures import as_completed

        for f in as_completed(futs):
            i = futs[f]
            out[i] = f.result()
            if progress:
                progress(len(parts[i]) * scs[0].steps)
    metrics = {k: np.concatenate([o[0][k] for o in out]) for k in out[0][0]}
    stable = np.concatenate([o[1] for o in out])
    verdict = [v for o in out for v in o[2]]
    return BatchResult(metrics=metrics, stable=stable, verdict=verdict, t=np.arange(scs[0].steps) * scs[0].dt)
