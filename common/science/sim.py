"""The batch simulator: master + channel + slave loop of Fig. 1, many configurations at once.

Every configuration of a sweep (delay model, sigma, b, seed, plant...) advances together in one
vectorised time loop over arrays of shape (C,). The step functions are the same ones the live daemons
call with scalars (``common.science``: wave, integral, plant). Channel realisations depend only on
(seed, direction, delay model), are drawn up front (``channel.realise``) and shared between
configurations that differ only in the controller, so a configuration run alone and the same
configuration inside a batch see the same packets and give bit-identical results.

Tick order: at tick j each side reads the newest peer packet that has arrived (a packet sent at tick
k is usable from tick k+1 on: the loop's own one-sample transport), applies eq. (5), steps its plant
and sends packet j.

Several axes (``Scenario.dof = n > 1``): the state is (C, n), every axis a wave channel of its own
(its waves, integrals, eq. (5) and passivity observer) sharing the packets' timing, b and sigma; the
operator pushes along ``Scenario.direction`` and the wall is per axis (a box corner,
common.science.device.SimSlave without ``normal``). The axes are then independent, and each is
elementwise the same arithmetic as a 1-DOF run (tests/common/science/test_sim.py checks it to the bit).
Errors are reported as the Euclidean norm over the axes and per axis (``BatchResult.axes``); energies as
the total and per axis; the verdict judges the total balance. One axis keeps the (C,) arrays and the
exact arithmetic of the 1-DOF simulator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from common.science.channel import ChannelSpec, DelayModel, realise
from common.science.device import unit_direction
from common.science.integral import reconstruct_step
from common.science.metrics import StabilityBounds, VerdictRule
from common.science.plant import (
    MasterCoeffs,
    OperatorProfile,
    PlantParams,
    SlaveCoeffs,
    Wall,
    hand_force,
    master_step,
    slave_port,
    slave_step,
    wall_force,
)
from common.science.receiver import apply_passivity, receive_step
from common.wire.packet import MAX_DOF  # the axes a packet carries bound the axes of a scenario


@dataclass(frozen=True)
class Scenario:
    """One teleoperation run.

    The gain schedule ``gains`` is applied by the master; the packet carries the master's b and sigma,
    and the slave decodes with the b and sigma of the packet it holds -- as the daemons do. It is
    computed before the run from delay measurements only (master.experiment via master.policy), never
    from the loop state, so it can be applied to a whole batch.

    Parameters
    ----------
    b : float
        Wave impedance (N s/m).
    sigma : float
        Energy-balance feedback gain of eq. (5) (1/s), applied to u at the slave and, when
        ``sigma_master``, to v at the master.
    sigma_master : bool
        Apply eq. (5) at the master too.
    operator : OperatorProfile
        The simulated operator.
    plant : PlantParams
        Master and slave dynamics.
    wall : Wall
        The slave's environment.
    m2s : ChannelSpec
        Channel master -> slave.
    s2m : ChannelSpec or None
        Channel slave -> master (None: the m2s spec, with its own random stream).
    duration : float
        Simulated time (s).
    dt : float
        Tick period (s).
    seed : int
        Channel randomness.
    reconstruction : str
        "hold" (newest packet held, plus eq. 5) or "integral" (eq. 4 passive reconstruction from the
        transmitted integral and energy, noise margin ``eps``).
    eps : float
        Noise margin of eq. (4) (sqrt(W) s).
    gains : tuple of (float, float, float)
        The gain schedule ((t, b, sigma), ...) (s, N s/m, 1/s), t strictly increasing, step-hold
        (``b``/``sigma`` before the first step).
    pc : bool
        The passivity controller (common.science.passivity) clips each port's used wave so neither
        direction generates energy.
    dof : int
        Number of axes (1 to MAX_DOF), each a wave channel of its own (module docstring).
    direction : tuple of float
        The operator's push (or reach) direction, ``dof`` values, normalised (empty: the first axis;
        ignored for one axis). A force profile pushes with ``F_h(t) * d``; a "track" hand aims at
        ``r(t) * d``.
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
    gains: tuple[tuple[float, float, float], ...] = ()
    pc: bool = False
    dof: int = 1
    direction: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.dof, (int, np.integer)) and 1 <= self.dof <= MAX_DOF):
            raise ValueError(f"dof must be an integer in 1..{MAX_DOF}")
        object.__setattr__(self, "direction", tuple(float(v) for v in self.direction))  # hashable
        unit_direction(self.direction, int(self.dof))  # raises on a bad direction
        if not (self.b > 0 and math.isfinite(self.b)):
            raise ValueError("b must be > 0 (N s/m)")
        if not (self.sigma >= 0 and math.isfinite(self.sigma)):
            raise ValueError("sigma must be finite and >= 0 (1/s)")
        if not (self.dt > 0 and self.duration > 0 and self.duration / self.dt < 1e8):
            raise ValueError("dt and duration must be > 0 s (and duration/dt < 1e8)")
        if self.reconstruction not in ("hold", "integral"):
            raise ValueError("reconstruction must be 'hold' or 'integral'")
        if self.gains:
            try:
                g = np.asarray(self.gains, dtype=float)
            except (TypeError, ValueError):
                raise ValueError("gains must be ((t_s, b, sigma), ...)") from None
            if g.ndim != 2 or g.shape[1] != 3:
                raise ValueError("gains must be ((t_s, b, sigma), ...)")
            if not np.all(np.isfinite(g)) or np.any(g[:, 1] <= 0) or np.any(g[:, 2] < 0):
                raise ValueError("gains: times finite, b > 0 N s/m, sigma >= 0 1/s")
            if np.any(np.diff(g[:, 0]) <= 0):
                raise ValueError("gains: times must be strictly increasing")

    def gains_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The gains in force: the schedule's step-hold, (``b``, ``sigma``) before it.

        Parameters
        ----------
        t : array_like
            Times (s).

        Returns
        -------
        b : ndarray
            Wave impedance (N s/m).
        sigma : ndarray
            Energy-balance gain (1/s).
        """
        t = np.asarray(t, dtype=float)
        if not self.gains:
            return np.full(t.shape, self.b), np.full(t.shape, self.sigma)
        g = np.asarray(self.gains, dtype=float)
        # a step at t_s is in force from the tick whose time is t_s on (tolerance for k*dt rounding)
        i = np.searchsorted(g[:, 0], t + 1e-12, side="right") - 1
        ok = i >= 0
        j = np.maximum(i, 0)
        return np.where(ok, g[j, 1], self.b), np.where(ok, g[j, 2], self.sigma)

    @property
    def unit_direction(self) -> np.ndarray | float:
        """The operator's direction as a unit vector (1.0 for one axis)."""
        return unit_direction(self.direction, int(self.dof))

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def channel_s2m(self) -> ChannelSpec:
        return self.m2s if self.s2m is None else self.s2m

    def with_(self, **kw) -> Scenario:
        """A copy with some fields replaced.

        Parameters
        ----------
        **kw
            Fields and their new values.

        Returns
        -------
        Scenario
        """
        return replace(self, **kw)


@dataclass
class RunResult:
    """Metrics of one configuration (see common.science.metrics for definitions).

    With several axes (``Scenario.dof > 1``) the error, position and force fields are Euclidean norms over
    the axes (the norm of the mismatch vector, each tick), the energies totals over the axes, and
    ``axes`` holds each metric per axis.

    Attributes
    ----------
    F_err, xdot_err : float
        Eqs. (6)-(7): the largest causally aligned force (N) and velocity (m/s) mismatch.
    F_rms, xdot_rms : float
        The RMS of the same differences (N, m/s).
    pos_rms : float
        RMS position tracking error with the same alignment (m).
    drift : float
        ``|x_s - x_m|`` at the end of the run (m).
    x_m_final, x_s_final : float
        Final positions (m).
    F_m_final, F_s_final : float
        Final forces (N).
    energy_min : float
        The lowest energy stored in the channel (J).
    energy_through : float
        Energy that went through the channel (J).
    generated_u, generated_v : float
        Energy the channel generated in each direction, the observers' deficit (J).
    gen_power_max, gen_power_mean : float
        Worst-window and mean active power of the channel after settling (W).
    conclusive : float
        1.0 when the evaluated part spans enough round trips for a verdict, else 0.0.
    delta_u_final, delta_v_final : float
        Delta of eq. (5) at the end, each direction (sqrt(W) s).
    stable : bool
        The verdict.
    verdict : str
        Why: stable, unstable (and how) or inconclusive.
    axes : dict of str to tuple of float, or None
        ``dof > 1``: the metrics of :data:`AXIS_METRICS` per axis (``dof`` values each; final positions,
        forces and Deltas signed); None for one axis.
    """

    F_err: float
    xdot_err: float
    F_rms: float
    xdot_rms: float
    pos_rms: float
    drift: float
    x_m_final: float
    x_s_final: float
    F_m_final: float
    F_s_final: float
    energy_min: float
    energy_through: float
    generated_u: float
    generated_v: float
    gen_power_max: float
    gen_power_mean: float
    conclusive: float
    delta_u_final: float
    delta_v_final: float
    stable: bool
    verdict: str
    axes: dict[str, tuple[float, ...]] | None = None

    @property
    def energy_generated(self) -> float:
        return self.generated_u + self.generated_v

    @property
    def dof(self) -> int:
        return 1 if self.axes is None else len(self.axes["F_err"])

    def as_dict(self) -> dict:
        """The metrics as plain Python values (numpy floats converted), for JSON.

        Returns
        -------
        dict
        """
        out = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in self.__dict__.items()}
        if self.axes is None:
            del out["axes"]  # one axis: the dict it always was
        else:
            out["axes"] = {k: list(v) for k, v in self.axes.items()}
        return out


@dataclass
class BatchResult:
    """Per-configuration metric arrays (C,) and, if recorded, time series (N, C).

    Attributes
    ----------
    metrics : dict of str to ndarray
        :class:`RunResult`'s metrics, one array of length C each.
    stable : ndarray of bool
        The verdict per configuration.
    verdict : list of str
        Why, per configuration.
    t : ndarray
        Tick times (s).
    series : dict of str to ndarray or None
        With ``record``: forces (N), velocities (m/s), positions (m), waves (sqrt(W)), Delta (sqrt(W) s),
        channel energy and balances (J), sigma (1/s), b (N s/m) and held-packet ages (s), shape (N, C);
        with ``dof > 1`` the per-axis ones (:data:`AXIS_SERIES`) are (N, C, dof), ``energy`` is the total
        and ``energy_axes`` (N, C, dof) each axis's.
    axes : dict of str to ndarray or None
        ``dof > 1``: the metrics of :data:`AXIS_METRICS` per axis, shape (C, dof); None for one axis.
    """

    metrics: dict[str, np.ndarray]
    stable: np.ndarray
    verdict: list[str]
    t: np.ndarray
    series: dict[str, np.ndarray] | None = None
    axes: dict[str, np.ndarray] | None = None

    def run(self, i: int) -> RunResult:
        """One configuration's result.

        Parameters
        ----------
        i : int
            Its index in the batch.

        Returns
        -------
        RunResult
        """
        m = {k: float(v[i]) for k, v in self.metrics.items()}
        ax = None if self.axes is None else {k: tuple(float(x) for x in v[i]) for k, v in self.axes.items()}
        return RunResult(**m, stable=bool(self.stable[i]), verdict=self.verdict[i], axes=ax)


_SERIES = ("F_h", "F_m", "F_s", "F_env", "xdot_m", "xdot_s", "x_m", "x_s", "u_m", "v_s",
           "delta_u", "delta_v", "energy", "sigma", "b_m", "b_s", "balance_u", "balance_v",
           "delay_m2s", "delay_s2m")
# the series with one column per axis when dof > 1
AXIS_SERIES = ("F_h", "F_m", "F_s", "F_env", "xdot_m", "xdot_s", "x_m", "x_s", "u_m", "v_s",
               "delta_u", "delta_v", "balance_u", "balance_v")
# the metrics reported per axis when dof > 1 (the verdict and its power figures judge the total)
AXIS_METRICS = ("F_err", "xdot_err", "F_rms", "xdot_rms", "pos_rms", "drift", "x_m_final", "x_s_final",
                "F_m_final", "F_s_final", "energy_min", "energy_through", "generated_u", "generated_v",
                "delta_u_final", "delta_v_final")


def simulate(sc: Scenario, record: bool = True, bounds: StabilityBounds | None = None,
             rule: VerdictRule | None = None) -> tuple[RunResult, BatchResult]:
    """Run one scenario.

    Parameters
    ----------
    sc : Scenario
        The run.
    record : bool
        Keep the time series (``BatchResult.series``).
    bounds : StabilityBounds, optional
        Divergence thresholds (default ``StabilityBounds()``).
    rule : VerdictRule, optional
        Verdict thresholds (default ``VerdictRule()``).

    Returns
    -------
    result : RunResult
        Its metrics and verdict.
    batch : BatchResult
        The batch of one (with the series when recorded).
    """
    res = simulate_batch([sc], record=record, bounds=bounds, rule=rule)
    return res.run(0), res


def simulate_batch(scs: Sequence[Scenario], record: bool = False, bounds: StabilityBounds | None = None,
                   progress=None, rule: VerdictRule | None = None) -> BatchResult:
    """Advance all scenarios together in one vectorised time loop.

    Parameters
    ----------
    scs : sequence of Scenario
        The configurations; they must share ``dt``, ``duration``, the reconstruction mode and ``dof``.
    record : bool
        Keep the time series.
    bounds : StabilityBounds, optional
        Divergence thresholds.
    progress : callable, optional
        Called with the number of configuration-steps done since the previous call.
    rule : VerdictRule, optional
        Verdict thresholds.

    Returns
    -------
    BatchResult

    Raises
    ------
    ValueError
        No scenarios, or scenarios that do not share dt, duration, reconstruction and dof.
    """
    if not scs:
        raise ValueError("no scenarios")
    dt, n = scs[0].dt, scs[0].steps
    if any(s.dt != dt or s.steps != n for s in scs):
        raise ValueError("all scenarios in a batch must share dt and duration")
    if any(s.reconstruction != scs[0].reconstruction for s in scs):
        raise ValueError("all scenarios in a batch must share the reconstruction mode")
    nd = int(scs[0].dof)
    if any(s.dof != nd for s in scs):
        raise ValueError("all scenarios in a batch must share dof")
    multi = nd > 1
    bounds = bounds or StabilityBounds()
    rule = rule or VerdictRule()
    C = len(scs)
    col = np.arange(C)
    t = np.arange(n) * dt

    def arr(f):
        return np.array([f(s) for s in scs], dtype=float)

    def per(a):
        # a per-configuration constant, shaped to broadcast over the axes of a (C, nd) state
        return a[:, None] if multi else a

    smask = arr(lambda s: 1.0 if s.sigma_master else 0.0)
    # Scheduled gains: (n, C) tables built only when some configuration has a schedule, so plain
    # sweeps keep their constant coefficients (and their exact arithmetic).
    scheduled = any(s.gains for s in scs)
    b0, sig0 = arr(lambda s: s.b), arr(lambda s: s.sigma)
    if scheduled:
        tabs = [s.gains_at(t) for s in scs]
        b_tab = np.stack([g[0] for g in tabs], axis=1)
        s_tab = np.stack([g[1] for g in tabs], axis=1)
    pc = np.array([s.pc for s in scs], bool)
    any_pc = bool(pc.any())
    pcm = per(pc) if any_pc else False  # the controller's mask, or off for the whole batch
    smask = per(smask)
    mm, cm, km = arr(lambda s: s.plant.m_master), arr(lambda s: s.plant.b_master), arr(lambda s: s.plant.k_master)
    ms, cs = arr(lambda s: s.plant.m_slave), arr(lambda s: s.plant.b_slave)
    kp, kd = arr(lambda s: s.plant.kp), arr(lambda s: s.plant.kd)
    mm, cm, km, ms, cs, kp, kd = (per(a) for a in (mm, cm, km, ms, cs, kp, kd))
    mcoef = MasterCoeffs.make(per(b0), dt, mm, cm, km)
    scoef = SlaveCoeffs.make(per(b0), dt, ms, kp, kd, cs)
    wk, wc, wp = arr(lambda s: s.wall.stiffness), arr(lambda s: s.wall.damping), arr(lambda s: s.wall.position)
    wk, wc, wp = per(wk), per(wc), per(wp)
    if multi:
        dirs = np.stack([s.unit_direction for s in scs])  # (C, nd) unit vectors
        axr = np.arange(nd)

    # Operator forces: one row per distinct profile.
    profiles: dict[OperatorProfile, int] = {}
    pidx = np.array([profiles.setdefault(s.operator, len(profiles)) for s in scs])
    F_h_tab = np.stack([p.force(t) for p in profiles]).astype(float)
    # "track" operators (a hand impedance): F_h depends on the master's state; tabulate r, r'
    track = np.array([s.operator.is_track for s in scs])
    any_track = bool(track.any())
    if any_track:
        refs = [p.reference(t) if p.is_track else (np.zeros(n), np.zeros(n)) for p in profiles]
        R_tab = np.stack([r[0] for r in refs])
        Rd_tab = np.stack([r[1] for r in refs])
        kh_op = per(arr(lambda s: s.operator.kh if s.operator.is_track else 0.0))
        bh_op = per(arr(lambda s: s.operator.bh if s.operator.is_track else 0.0))
        track_c = per(track)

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
    # Packet histories are rings of L rows (L > the oldest packet ever held) plus a zero row for
    # "no packet yet", small enough to stay in cache; gathers use flat indices, one np.take each.
    ages = np.arange(n)[None, :] - newest
    L = int(ages[newest >= 0].max()) + 1 if (newest >= 0).any() else 1
    win = max(1, int(round(rule.window_s / dt)))
    # the RTT the verdict's horizon scales with: mean age of the held packets, both ways
    rtt = np.zeros(C)
    for i in range(C):
        a, b_ = newest[r_m2s[i]], newest[r_s2m[i]]
        if (a >= 0).any() and (b_ >= 0).any():
            rtt[i] = (ages[r_m2s[i]][a >= 0].mean() + ages[r_s2m[i]][b_ >= 0].mean()) * dt

    def ring(held: np.ndarray) -> np.ndarray:
        return np.where(held < 0, L, held % L).astype(np.int64) * C + col

    held_m2s = ring(newest[r_m2s].T)  # (n, C)
    held_s2m = ring(newest[r_s2m].T)
    has_m2s = (newest[r_m2s].T >= 0).astype(float)
    has_s2m = (newest[r_s2m].T >= 0).astype(float)

    integral_mode = scs[0].reconstruction == "integral"
    eps = per(np.array([s.eps for s in scs]))

    # the packets' per-axis fields: (L + 1, C) rings, (L + 1, C, nd) with several axes (gathered with
    # flat indices ring * nd + axis); b and sigma are one per packet
    shape = (L + 1, C) + ((nd,) if multi else ())
    u_hist, U_hist = np.zeros(shape), np.zeros(shape)
    v_hist, V_hist = np.zeros(shape), np.zeros(shape)
    Fs_hist, xdm_hist, xm_hist = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    Eu_hist, Ev_hist = np.zeros(shape), np.zeros(shape)  # running wave energy sent (packet field)
    # b and sigma carried by the master's packets; the zero row ("no packet yet") holds the initial gains
    bh, sh = np.empty((L + 1, C)), np.empty((L + 1, C))
    bh[:] = b0
    sh[:] = sig0
    if integral_mode:
        Ue_hist, Ve_hist = np.zeros(shape), np.zeros(shape)

    z = np.zeros(C)
    zs = np.zeros((C, nd)) if multi else z  # the zero of a state
    x_m, xd_m, x_s, xd_s, x_sd = zs.copy(), zs.copy(), zs.copy(), zs.copy(), zs.copy()
    U_m, V_s, Iu, Iv = zs.copy(), zs.copy(), zs.copy(), zs.copy()
    Ue_m, Ve_s, Iue, Ive = zs.copy(), zs.copy(), zs.copy(), zs.copy()
    Eu_m, Ev_s, Eu_used, Ev_used = zs.copy(), zs.copy(), zs.copy(), zs.copy()
    gen_u, gen_v = z.copy(), z.copy()
    if multi:  # the per-axis accounts beside the totals and norms
        gen_u_ax, gen_v_ax, E_ax, Ethru_ax, emin_ax = (zs.copy() for _ in range(5))
        ferr_ax, xerr_ax, ferr_ss_ax, xerr_ss_ax, perr_ss_ax = (zs.copy() for _ in range(5))
    W_win: list[np.ndarray] = [z.copy()]
    E_ch, E_thru = z.copy(), z.copy()
    e_min = z.copy()
    ferr_max, xerr_max, ferr_ss, xerr_ss, perr_ss = z.copy(), z.copy(), z.copy(), z.copy(), z.copy()
    ferr_n, xerr_n = z.copy(), z.copy()
    diverged_at = np.full(C, -1.0)
    F_lim = bounds.force_limit(np.abs(F_h_tab).max(axis=1)[pidx])
    if any_track:  # a hand's force is bounded by its stiffness times the reach (+ its damping)
        reach = np.abs(R_tab).max(axis=1)[pidx] + np.abs(Rd_tab).max(axis=1)[pidx] * 0.1
        F_lim = np.where(track, bounds.force_limit(kh_op * reach + 1.0), F_lim)
    du = dv = zs
    F_m = F_s = zs
    b_m, sig_m_raw = b0, sig0
    b_s = b0
    sig_s = per(sig0)

    if record:
        ser = {k: np.zeros((n, C, nd) if multi and k in AXIS_SERIES else (n, C)) for k in _SERIES}
        if multi:
            ser["energy_axes"] = np.zeros((n, C, nd))

    for j in range(n):
        w = j % L
        ks = held_s2m[j]  # flat ring indices of the held packets
        km_ = kb_m2s = held_m2s[j]  # (kb_m2s: of the b and sigma they carry)
        if multi:  # and of their axes
            ks = ks[:, None] * nd + axr
            km_ = km_[:, None] * nd + axr
        if scheduled:
            b_m, sig_m_raw = b_tab[j], s_tab[j]
            mcoef = MasterCoeffs.make(per(b_m), dt, mm, cm, km)
        sig_m = per(sig_m_raw) * smask
        # --- master tick: v from the newest slave packet, eq. (5), passivity, plant, send u ---
        v_hat = v_hist.take(ks)
        V_rx = V_hist.take(ks)
        if integral_mode:
            v_used, Iv, Ive, dv = reconstruct_step(V_rx, Ve_hist.take(ks), Iv, Ive, dt, eps)
            v_used, Iv, Ev_used, bal_v = apply_passivity(v_used, Iv, Ev_hist.take(ks), Ev_used, dt, pcm)
        else:  # the live receiver's own step (common.science.receiver.receive_step)
            v_used, Iv, dv, Ev_used, bal_v = receive_step(v_hat, V_rx, Iv, Ev_hist.take(ks), Ev_used, sig_m, dt, pcm)
        if multi:
            np.maximum(gen_v_ax, -bal_v, out=gen_v_ax)
            np.maximum(gen_v, -bal_v.sum(axis=1), out=gen_v)  # the total: the channel's energy, all axes
        else:
            np.maximum(gen_v, -bal_v, out=gen_v)
        F_hj = F_h_tab[:, j][pidx]
        if multi:
            F_hj = F_hj[:, None] * dirs
        if any_track:
            R_j, Rd_j = R_tab[:, j][pidx], Rd_tab[:, j][pidx]
            if multi:
                R_j, Rd_j = R_j[:, None] * dirs, Rd_j[:, None] * dirs
            F_hj = np.where(track_c, hand_force(R_j, Rd_j, x_m, xd_m, kh_op, bh_op), F_hj)
        x_m, xd_m, F_m, u_m = master_step(x_m, xd_m, F_hj, v_used, mcoef)
        U_m = U_m + u_m * dt
        Eu_m = Eu_m + 0.5 * u_m * u_m * dt
        u_hist[w] = u_m
        U_hist[w] = U_m
        Eu_hist[w] = Eu_m
        xdm_hist[w] = xd_m
        xm_hist[w] = x_m
        if scheduled:
            bh[w] = b_m
            sh[w] = sig_m_raw
        # --- slave tick: u from the newest master packet (decoded with its b), eq. (5) with its sigma,
        #     passivity, PD + wall, send v ---
        if scheduled:
            b_s = bh.take(kb_m2s)
            sig_s = per(sh.take(kb_m2s))
            scoef = SlaveCoeffs.make(per(b_s), dt, ms, kp, kd, cs)
        u_hat = u_hist.take(km_)
        U_rx = U_hist.take(km_)
        if integral_mode:
            Ue_m = Ue_m + u_m * u_m * dt
            Ue_hist[w] = Ue_m
            u_used, Iu, Iue, du = reconstruct_step(U_rx, Ue_hist.take(km_), Iu, Iue, dt, eps)
            u_used, Iu, Eu_used, bal_u = apply_passivity(u_used, Iu, Eu_hist.take(km_), Eu_used, dt, pcm)
        else:
            u_used, Iu, du, Eu_used, bal_u = receive_step(u_hat, U_rx, Iu, Eu_hist.take(km_), Eu_used, sig_s, dt, pcm)
        if multi:
            np.maximum(gen_u_ax, -bal_u, out=gen_u_ax)
            np.maximum(gen_u, -bal_u.sum(axis=1), out=gen_u)
        else:
            np.maximum(gen_u, -bal_u, out=gen_u)
        F_s, xd_sd, v_s = slave_port(u_used, x_sd, x_s, xd_s, scoef)
        F_env = wall_force(x_s, xd_s, stiffness=wk, damping=wc, position=wp)
        x_s, xd_s, x_sd = slave_step(x_s, xd_s, x_sd, F_s, xd_sd, F_env, scoef)
        V_s = V_s + v_s * dt
        Ev_s = Ev_s + 0.5 * v_s * v_s * dt
        v_hist[w] = v_s
        V_hist[w] = V_s
        Ev_hist[w] = Ev_s
        Fs_hist[w] = F_s
        if integral_mode:
            Ve_s = Ve_s + v_s * v_s * dt
            Ve_hist[w] = Ve_s
        # --- energy stored in the channel (eq. 1 sign convention, common.science.wave) ---
        P_m = F_m * xd_m
        P_s = F_s * xd_sd
        hs, hm = has_s2m[j], has_m2s[j]
        if multi:
            E_ax += (P_m - P_s) * dt
            Ethru_ax += (np.abs(P_m) + np.abs(P_s)) * dt
            np.minimum(emin_ax, E_ax, out=emin_ax)
            E_ch = E_ax.sum(axis=1)
            np.minimum(e_min, E_ch, out=e_min)
            # eqs. (6)-(7) per axis, and as the norm of the mismatch vector
            fe = np.abs(F_m - Fs_hist.take(ks)) * hs[:, None]
            xe = np.abs(xd_s - xdm_hist.take(km_)) * hm[:, None]
            pe = (x_s - xm_hist.take(km_)) * hm[:, None]
            np.maximum(ferr_ax, fe, out=ferr_ax)
            np.maximum(xerr_ax, xe, out=xerr_ax)
            fe2, xe2, pe2 = fe * fe, xe * xe, pe * pe
            ferr_ss_ax += fe2
            xerr_ss_ax += xe2
            perr_ss_ax += pe2
            fe2, xe2, pe2 = fe2.sum(axis=1), xe2.sum(axis=1), pe2.sum(axis=1)
            np.maximum(ferr_max, np.sqrt(fe2), out=ferr_max)
            np.maximum(xerr_max, np.sqrt(xe2), out=xerr_max)
            ferr_ss += fe2
            xerr_ss += xe2
            perr_ss += pe2
        else:
            E_ch += (P_m - P_s) * dt
            E_thru += (np.abs(P_m) + np.abs(P_s)) * dt
            np.minimum(e_min, E_ch, out=e_min)
            # --- eqs. (6)-(7) and position tracking: each side against the peer sample it is using ---
            fe = np.abs(F_m - Fs_hist.take(ks)) * hs
            xe = np.abs(xd_s - xdm_hist.take(km_)) * hm
            pe = (x_s - xm_hist.take(km_)) * hm
            np.maximum(ferr_max, fe, out=ferr_max)
            np.maximum(xerr_max, xe, out=xerr_max)
            ferr_ss += fe * fe
            xerr_ss += xe * xe
            perr_ss += pe * pe
        ferr_n += hs
        xerr_n += hm
        if j % 10 == 0 or j == n - 1:
            # NaN compares False, so a non-finite force counts as diverged too
            if multi:  # the force vectors' norms (the bound scales with |F_h|, the norm of the push)
                bad = ~(np.sqrt(np.maximum((F_m * F_m).sum(axis=1), (F_s * F_s).sum(axis=1))) <= F_lim)
            else:
                bad = ~(np.maximum(np.abs(F_m), np.abs(F_s)) <= F_lim)
            if bad.any():
                diverged_at = np.where(bad & (diverged_at < 0), t[j], diverged_at)
        if j % win == win - 1:
            # the windowed verdict: the observers' net balance at each window end (all axes)
            W_win.append((bal_u + bal_v).sum(axis=1) if multi else bal_u + bal_v)
        if record:
            for k, val in (("F_h", F_hj), ("F_m", F_m), ("F_s", F_s), ("F_env", F_env), ("xdot_m", xd_m),
                           ("xdot_s", xd_s), ("x_m", x_m), ("x_s", x_s), ("u_m", u_m), ("v_s", v_s),
                           ("delta_u", du), ("delta_v", dv), ("energy", E_ch),
                           ("sigma", sig_s[:, 0] if multi else sig_s),
                           ("b_m", b_m), ("b_s", b_s), ("balance_u", bal_u), ("balance_v", bal_v)):
                ser[k][j] = val
            if multi:
                ser["energy_axes"][j] = E_ax
        if progress is not None and j % 500 == 499:
            progress(500 * C)

    # net generated power: the observers' balance lost per second over the run after the settling
    # windows (the contact transient), and the worst single window
    Wa = np.stack(W_win)  # (windows + 1, C), J
    k0 = min(int(rule.settle_s / rule.window_s), max(Wa.shape[0] - 2, 0))
    span = max(Wa.shape[0] - 1 - k0, 1) * win * dt
    drop = -(Wa[-1] - Wa[k0])
    pmean = drop / span
    # the balance's own wander about its trend (a jittered hold's W is a bounded random process whose
    # swing grows with the delay): residual std of a straight-line fit over the windows after settling
    Wt = Wa[k0:]
    if Wt.shape[0] >= 3:
        x = np.arange(Wt.shape[0], dtype=float)
        x -= x.mean()
        slope = (x[:, None] * (Wt - Wt.mean(axis=0))).sum(axis=0) / (x * x).sum()
        resid = Wt - Wt.mean(axis=0) - slope * x[:, None]
        wander = resid.std(axis=0)
    else:
        wander = z.copy()
    pmax = np.max(-np.diff(Wa, axis=0), axis=0) / (win * dt) if Wa.shape[0] > 1 else z.copy()
    allowance = rule.power_w * span + rule.fluct_j + rule.wander_k * wander
    active = drop > allowance
    # a slow energy exchange cannot be judged in a few round trips: below min_rtts RTTs of evaluated
    # run the verdict is "inconclusive" (not stable), so a run judged stable stays stable when longer
    conclusive = span >= rule.min_rtts * rtt
    axes = None
    if multi:
        def norm(a):
            return np.sqrt((a * a).sum(axis=1))

        with np.errstate(invalid="ignore", divide="ignore"):
            axes = {
                "F_err": ferr_ax,
                "xdot_err": xerr_ax,
                "F_rms": np.sqrt(ferr_ss_ax / np.maximum(ferr_n, 1)[:, None]),
                "xdot_rms": np.sqrt(xerr_ss_ax / np.maximum(xerr_n, 1)[:, None]),
                "pos_rms": np.sqrt(perr_ss_ax / np.maximum(xerr_n, 1)[:, None]),
                "drift": np.abs(x_s - x_m),
                "x_m_final": x_m,
                "x_s_final": x_s,
                "F_m_final": F_m,
                "F_s_final": F_s,
                "energy_min": emin_ax,
                "energy_through": Ethru_ax,
                "generated_u": gen_u_ax,
                "generated_v": gen_v_ax,
                "delta_u_final": du,
                "delta_v_final": dv,
            }
        # the scalar fields: norms of the final vectors, totals of the energies
        E_thru = Ethru_ax.sum(axis=1)
        x_s, x_m = norm(x_s), norm(x_m)
        drift = norm(axes["x_s_final"] - axes["x_m_final"])
        F_m, F_s, du, dv = norm(F_m), norm(F_s), norm(du), norm(dv)
    else:
        drift = np.abs(x_s - x_m)
    with np.errstate(invalid="ignore", divide="ignore"):
        metrics = {
            "F_err": ferr_max,
            "xdot_err": xerr_max,
            "F_rms": np.sqrt(ferr_ss / np.maximum(ferr_n, 1)),
            "xdot_rms": np.sqrt(xerr_ss / np.maximum(xerr_n, 1)),
            "pos_rms": np.sqrt(perr_ss / np.maximum(xerr_n, 1)),
            "drift": drift,
            "x_m_final": x_m,
            "x_s_final": x_s,
            "F_m_final": F_m,
            "F_s_final": F_s,
            "energy_min": e_min,
            "energy_through": E_thru,
            "generated_u": gen_u,
            "generated_v": gen_v,
            "gen_power_max": pmax,
            "gen_power_mean": pmean,
            "conclusive": conclusive.astype(float),
            "delta_u_final": du,
            "delta_v_final": dv,
        }
    stable = (diverged_at < 0) & ~active & conclusive
    verdict = []
    for i in range(C):
        if diverged_at[i] >= 0:
            verdict.append(f"unstable: state diverged by t={diverged_at[i]:.2f} s "
                           f"(|F| > {F_lim[i]:.3g} N or non-finite)")
        elif not conclusive[i]:
            verdict.append(f"inconclusive: {span:g} s evaluated < {rule.min_rtts:g} RTTs ({rtt[i]:.3g} s each); "
                           f"net generated power so far {pmean[i] * 1e3:.3g} mW")
        elif active[i]:
            verdict.append(f"unstable: sustained active power: the channel generated {pmean[i] * 1e3:.3g} mW on "
                           f"average after {rule.settle_s:g} s ({drop[i]:.3g} J > {allowance[i]:.3g} J = "
                           f"{rule.power_w * 1e3:g} mW x {span:g} s + {rule.fluct_j:g} J + {rule.wander_k:g} x "
                           f"wander {wander[i]:.3g} J)")
        else:
            verdict.append(f"stable: bounded; net generated power {pmean[i] * 1e3:.3g} mW "
                           f"(<= {rule.power_w * 1e3:g} mW), worst {rule.window_s:g} s window {pmax[i] * 1e3:.3g} mW")
    series = None
    if record:
        d_m2s = np.stack([realise_delays(s.m2s, n, dt, s.seed, 0) for s in scs]).T
        d_s2m = np.stack([realise_delays(s.channel_s2m, n, dt, s.seed, 1) for s in scs]).T
        ser["delay_m2s"], ser["delay_s2m"] = d_m2s, d_s2m
        series = ser
    return BatchResult(metrics=metrics, stable=stable, verdict=verdict, t=t, series=series, axes=axes)


def realise_delays(spec: ChannelSpec, n: int, dt: float, seed: int, direction: int) -> np.ndarray:
    """Age of the packet held at each receive tick: the delay T(t) the receiver actually experiences, as
    plotted and as used by eqs. (6)-(7).

    Parameters
    ----------
    spec : ChannelSpec
        The direction's channel.
    n : int
        Number of ticks.
    dt : float
        Tick period (s).
    seed : int
        Channel seed.
    direction : int
        0 master -> slave, 1 slave -> master.

    Returns
    -------
    ndarray
        Age (s; NaN before the first packet).
    """
    held = realise(spec, n, dt, seed, direction).astype(float)
    age = (np.arange(n) - held) * dt
    age[held < 0] = np.nan
    return age


def default_scenario(**kw) -> Scenario:
    """The scenario the table and the tests default to (see README: the default physics).

    Parameters
    ----------
    **kw
        Fields of :class:`Scenario` to set.

    Returns
    -------
    Scenario
    """
    return Scenario(**kw)


def _run_chunk(args) -> tuple[dict, np.ndarray, list[str], dict | None]:
    scs, bounds, rule = args
    r = simulate_batch(scs, record=False, bounds=bounds, rule=rule)
    return r.metrics, r.stable, r.verdict, r.axes


def simulate_many(scs: Sequence[Scenario], workers: int = 1, bounds: StabilityBounds | None = None,
                  progress=None, chunks_per_worker: int = 2, rule: VerdictRule | None = None) -> BatchResult:
    """:func:`simulate_batch` split over processes (configurations are independent, so the results are the
    same as one batch).

    Parameters
    ----------
    scs : sequence of Scenario
        The configurations.
    workers : int
        Processes (spawned, never forked); 1 runs in this process.
    bounds : StabilityBounds, optional
        Divergence thresholds.
    progress : callable, optional
        Called with configuration-steps done.
    chunks_per_worker : int
        Batches per process (smaller ones balance the load).
    rule : VerdictRule, optional
        Verdict thresholds.

    Returns
    -------
    BatchResult
        Metrics and verdicts (no series).
    """
    scs = list(scs)
    if any(s.dof != scs[0].dof for s in scs):
        raise ValueError("all scenarios must share dof")  # before the chunks, whose results are joined
    if workers <= 1 or len(scs) < 2 * workers:
        return simulate_batch(scs, bounds=bounds, progress=progress, rule=rule)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    nchunk = min(len(scs), workers * chunks_per_worker)
    edges = np.linspace(0, len(scs), nchunk + 1).astype(int)
    parts = [scs[a:b] for a, b in zip(edges[:-1], edges[1:])]
    out: list = [None] * len(parts)
    # spawn, never fork: a forked child of a process that holds a Zenoh session hangs
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(_run_chunk, (p, bounds, rule)): i for i, p in enumerate(parts)}
        from concurrent.futures import as_completed

        for f in as_completed(futs):
            i = futs[f]
            out[i] = f.result()
            if progress:
                progress(len(parts[i]) * scs[0].steps)
    metrics = {k: np.concatenate([o[0][k] for o in out]) for k in out[0][0]}
    stable = np.concatenate([o[1] for o in out])
    verdict = [v for o in out for v in o[2]]
    axes = None if out[0][3] is None else {k: np.concatenate([o[3][k] for o in out]) for k in out[0][3]}
    return BatchResult(metrics=metrics, stable=stable, verdict=verdict, t=np.arange(scs[0].steps) * scs[0].dt,
                       axes=axes)
