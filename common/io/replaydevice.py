"""A recorded operator replayed from a master's MCAP log: :class:`ReplayMaster`, a
:class:`~common.science.device.Device` for the master core.

Two modes:

- ``"force"``: the recorded hand force ``f_h`` drives a simulated master mass
  (:class:`~common.science.device.SimMaster`'s integrator, under the force and damping the core commands), so
  one real session's hand is replayed against a new controller, gain table or delay. ``read`` gives the mass's
  state and, as ``f_ext``, the recorded force applied in the last step.
- ``"motion"``: the recorded ``x``, ``xdot`` are played back as they were, with ``f_ext`` = the recorded
  ``f_h``; commands are ignored (a position-controlled hand: what the controller sends back cannot move it).

Time: the first row on which the recorded master was live (``has_peer == 1``) maps to the first
``set_safe(now, False)`` (our teleoperation coming up); afterwards the row shown at ``now`` is the newest
recorded row at or before ``t_live + (now - t_start)`` (a zero-order hold on the recorded clock: values are
the recorded ones, bit for bit, and at the recorded rate each tick sees the next row, a different rate or a
late tick skips or repeats rows rather than inventing interpolated ones). A later safe state does not pause
the recording: it is a script, as the operator's hand was. Before the start and after the last row (plus one
recorded period) the hand is still: zero force (force mode), the first live / last row's position at rest
(motion mode); ``done`` says the recording is over.

Logs: one file or the pieces of a rotated run (``common.io.mcaplog.read_run``); a cut-short file replays what it
holds. A missing file, not MCAP, no ``/master/state``, no live row, a dof other than asked, non-finite values
or time running backwards are a one-line :class:`~common.errors.UserError`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import UserError
from common.io.mcaplog import read_run
from common.science.device import DeviceState, SimMaster, zeros
from common.science.plant import OperatorProfile, PlantParams

MODES = ("force", "motion")
TOPIC = "/master/state"


class _DrivenMaster(SimMaster):
    """A SimMaster whose hand is whatever ``hand`` holds (the replayed force), not an OperatorProfile."""

    hand: float | np.ndarray = 0.0

    def operator_force(self):
        return self.hand


class ReplayMaster:
    """The master's device replaying a recorded operator (module docstring).

    Parameters
    ----------
    path : str or Path
        A master's MCAP log (its ``/master/state`` topic).
    mode : str
        ``"force"`` or ``"motion"``.
    dt : float
        The tick period the core runs at (s): the force mode's integration step.
    plant : PlantParams, optional
        The simulated master's mass, damping, stiffness (force mode).
    dof : int, optional
        The number of axes the core expects; None: the log's.

    Attributes
    ----------
    dof : int
        Number of axes (the log's).
    rows : int
        Recorded rows from the first live one on.
    done : bool
        The recording is over (after its last row and one recorded period).
    """

    def __init__(self, path: str | Path, mode: str = "force", *, dt: float, plant: PlantParams | None = None,
                 dof: int | None = None):
        if mode not in MODES:
            raise UserError(f"replay mode {mode!r}: expected force or motion")
        if not dt > 0:
            raise UserError(f"replay dt {dt!r}: must be > 0 s")
        p = Path(path)
        data = read_run(p)  # UserError for a missing file or not MCAP
        st = data.channels.get(TOPIC)
        if st is None or st.size == 0:
            raise UserError(f"{p}: no {TOPIC} messages (not a master's log?)")
        missing = [n for n in ("t_ns", "x", "xdot", "f_h", "has_peer") if n not in (st.dtype.names or ())]
        if missing:
            raise UserError(f"{p}: {TOPIC} has no field {', '.join(missing)} (a log older than has_peer?)")
        live = np.flatnonzero(st["has_peer"] == 1)
        if live.size == 0:
            raise UserError(f"{p}: the recorded master was never live (no row with has_peer = 1)")
        st = st[live[0]:]
        t = st["t_ns"].astype(np.int64)
        if (np.diff(t) < 0).any():
            raise UserError(f"{p}: {TOPIC} t_ns runs backwards (two runs in one file?)")
        f_h = np.array(st["f_h"], dtype=float)
        log_dof = 1 if f_h.ndim == 1 else f_h.shape[1]
        if dof is not None and dof != log_dof:
            raise UserError(f"{p}: the log has {log_dof} axes, the core {dof}")
        x, xdot = np.array(st["x"], dtype=float), np.array(st["xdot"], dtype=float)
        need = {"force": (("f_h", f_h),), "motion": (("x", x), ("xdot", xdot))}[mode]
        for name, a in need:
            if not np.isfinite(a).all():
                raise UserError(f"{p}: {TOPIC} {name} has non-finite values (cannot replay them in {mode} mode)")
        self.path, self.mode, self.dof, self.dt = p, mode, log_dof, float(dt)
        self.rows = len(t)
        self._rel = t - t[0]  # ns since the first live row
        gaps = np.diff(self._rel)
        self._end = int(self._rel[-1] + (np.median(gaps) if gaps.size else round(dt * 1e9)))
        self._f_h, self._x, self._xdot = f_h, x, xdot
        self._t_start: int | None = None
        self.done = False
        self._sim = _DrivenMaster(plant or PlantParams(), OperatorProfile(), dt, log_dof)
        self._sim.hand = zeros(log_dof)

    def _row(self, now_ns: int) -> int | None:
        """The recorded row shown at ``now_ns`` (None: before the start or after the end)."""
        if self._t_start is None:
            return None
        e = now_ns - self._t_start
        if e >= self._end:
            self.done = True
            return None
        return max(int(np.searchsorted(self._rel, e, side="right")) - 1, 0)

    def _axes(self, a: np.ndarray, i: int):
        return float(a[i]) if self.dof == 1 else a[i].copy()

    def read(self, now_ns: int) -> DeviceState:
        """The state at ``now_ns`` (ns, the core's clock): the mass's (force) or the recording's (motion)."""
        if self.mode == "force":
            s = self._sim
            return DeviceState(s.x, s.xdot, s.f_h, now_ns)
        i = self._row(now_ns)
        if i is None:  # still: at the first live row's place before, at the last row's after
            k = 0 if self._t_start is None else -1
            return DeviceState(self._axes(self._x, k), zeros(self.dof), zeros(self.dof), now_ns)
        return DeviceState(self._axes(self._x, i), self._axes(self._xdot, i), self._axes(self._f_h, i), now_ns)

    def command(self, now_ns: int, force, damping=0.0, setpoint=None) -> None:
        """Force mode: one step of the mass under the recorded hand and ``force - damping * xdot`` (N); motion
        mode: ignored."""
        if self.mode != "force":
            return
        i = self._row(now_ns)
        self._sim.hand = zeros(self.dof) if i is None else self._axes(self._f_h, i)
        self._sim.command(now_ns, force, damping)

    def set_safe(self, now_ns: int, safe: bool) -> None:
        """The first ``safe = False`` starts the replay at ``now_ns``."""
        if not safe and self._t_start is None:
            self._t_start = int(now_ns)
        self._sim.set_safe(now_ns, safe)

    def close(self) -> None:
        pass
