"""``teleop device``: a reference device process -- a simulated plant over Zenoh, for a daemon whose plant is
external (common.io.zdevice).

    teleop device --role slave --dof 3                       # connects to tcp/127.0.0.1:7461 (the slave daemon)
    teleop device --role master --task wall --connect tcp/10.0.0.1:7460

Each tick (``--rate-hz``) it takes the newest command the daemon published on
``teleop/<session>/device/<role>/command``, steps its plant (common.science.device.SimMaster or SimSlave, the
very plants a daemon runs in-process) and publishes the state on ``.../state``. It holds -- zero force plus
``--hold-damping``, a brake -- before the first command, on a command with ``safe = 1`` and when no command
came for ``--timeout``; it calls the plant's ``set_safe`` on each change, so a simulated operator starts
pushing when the daemon's teleoperation first comes up. With ``--pd KP,KD`` it renders the slave's PD itself
from the command's set-point, ``kp (x_ref - x) + kd (xdot_ref - xdot)`` on its own state at its own rate (as
a robot's impedance controller would), x_ref carried forward along xdot_ref between commands; at the daemon's
``[control.plant] kp``/``kd`` and rate that is the daemon's own force.

Status lines on stderr (``--json``: one JSON object per line): ``ready`` once the session is open, ``live`` /
``hold`` on each change. The summary (ticks, commands, refused messages) goes to stdout at the end.
SIGINT/SIGTERM stop it cleanly (the Zenoh session is closed: an unclosed one hangs the process at exit).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace

import numpy as np

from app.commands import SignalStop, operator_and_wall
from common.errors import UserError
from common.science.device import SimMaster, SimSlave, zeros
from common.science.plant import OperatorProfile, PlantParams, Wall
from common.units import duration_arg, nonneg
from common.wire.devicemsg import CommandMsg, as_axes, damping_of
from common.wire.packet import MAX_DOF


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--role", choices=("master", "slave"), default="slave",
                   help="whose device: master (a mass under a simulated hand) or slave (a mass against a wall); "
                        "default slave")
    p.add_argument("--dof", type=nonneg(int, positive=True), default=1, help=f"number of axes (1..{MAX_DOF})")
    p.add_argument("--rate-hz", type=nonneg(positive=True), default=1000.0, help="plant rate (Hz, default 1000)")
    p.add_argument("--session", default="default", help="the daemon's session name")
    p.add_argument("--connect", action="append",
                   help="the daemon's device endpoint (default tcp/127.0.0.1:7460 master, :7461 slave)")
    p.add_argument("--listen", action="append", help="listen here instead (the daemon then connects)")
    p.add_argument("--duration", type=duration_arg(allow_zero=False), help="stop after this long, e.g. 30s")
    p.add_argument("--timeout", type=duration_arg("ms", allow_zero=False), default=0.1,
                   help="hold when no command came for this long (default 100ms)")
    p.add_argument("--hold-damping", type=nonneg(), default=20.0,
                   help="the brake's damping while holding (N s/m, default 20)")
    p.add_argument("--pd", type=_floats, metavar="KP,KD",
                   help="slave: render kp (x_ref - x) + kd (xdot_ref - xdot) from the command's set-point itself "
                        "(N/m, N s/m; e.g. the slave daemon's [control.plant] kp,kd) instead of applying its force")
    g = p.add_argument_group("plant")
    g.add_argument("--mass", type=nonneg(positive=True), help="the device's mass (kg, default 1)")
    g.add_argument("--friction", type=nonneg(), help="its viscous damping (N s/m, default 0)")
    g.add_argument("--task", choices=("wall", "free", "cycle"),
                   help="the operator (master) or environment (slave) of a task of the suite")
    g.add_argument("--force", type=float, help="master: operator force step height F_h (N)")
    g.add_argument("--operator", choices=("step", "ramp", "sine"), help="master: operator force profile")
    g.add_argument("--period", type=duration_arg(allow_zero=False), help="master: ramp rise time / sine period")
    g.add_argument("--direction", type=_floats, default=(), help="master: push direction, dof values (default "
                   "the first axis)")
    g.add_argument("--wall-stiffness", type=nonneg(), help="slave: wall stiffness K_e (N/m; 0 = free space)")
    g.add_argument("--wall-damping", type=nonneg(), help="slave: wall contact damping (N s/m)")
    g.add_argument("--wall-position", type=float, help="slave: wall position (m)")
    g.add_argument("--wall-normal", type=_floats, default=(),
                   help="slave: a planar wall's normal, dof values (default: the wall on every axis)")
    p.add_argument("--json", action="store_true", help="status lines and the summary as JSON")


def build_plant(args: argparse.Namespace):
    """The SimMaster or SimSlave the flags describe (ValueError: an inconsistent value)."""
    op, wall = operator_and_wall(args, OperatorProfile(), Wall())
    pl = PlantParams()
    m = "master" if args.role == "master" else "slave"
    if args.mass is not None:
        pl = replace(pl, **{f"m_{m}": args.mass})
    if args.friction is not None:
        pl = replace(pl, **{f"b_{m}": args.friction})
    dt = 1.0 / args.rate_hz
    if args.role == "master":
        return SimMaster(pl, op, dt, args.dof, args.direction)
    return SimSlave(pl, wall, dt, args.dof, args.wall_normal)


class DeviceRunner:
    """One tick of the reference device, without I/O: the newest command (or the hold) applied to the plant.

    Parameters
    ----------
    plant : Device
        The simulated plant (SimMaster / SimSlave).
    timeout_ns : int
        Hold when the newest command is older than this (ns).
    hold_damping : float
        The brake's damping while holding (N s/m).
    pd : (float, float), optional
        ``(kp, kd)`` (N/m, N s/m): render the PD on the command's set-point instead of its force (a command
        without a set-point is applied as it is).

    Attributes
    ----------
    live : bool
        The last tick applied a command (else it held).
    changes : int
        Live/hold transitions so far.
    """

    def __init__(self, plant, timeout_ns: int, hold_damping: float, pd: tuple[float, float] | None = None):
        if pd is not None and not (len(pd) == 2 and all(np.isfinite(pd)) and min(pd) >= 0):
            raise ValueError(f"--pd wants two gains kp,kd >= 0, got {pd}")
        self.pd = pd
        self.plant = plant
        self.dof = plant.dof
        self.timeout_ns = int(timeout_ns)
        d = plant.dof
        self.hold = (zeros(d), float(hold_damping) if d == 1 else np.full(d, float(hold_damping)))
        self.cmd: CommandMsg | None = None
        self.cmd_ns = 0
        self.live = False
        self.changes = 0

    def tick(self, now_ns: int, cmd: CommandMsg | None):
        """Apply the newest command (or hold) for one period and return the plant's state.

        Parameters
        ----------
        now_ns : int
            This process's monotonic time (ns).
        cmd : CommandMsg or None
            A command received since the last tick (checked against the plant's dof), None if none.

        Returns
        -------
        DeviceState
            The state after the step.
        """
        if cmd is not None:
            self.cmd, self.cmd_ns = cmd, now_ns
        c = self.cmd
        live = c is not None and c.safe == 0 and now_ns - self.cmd_ns <= self.timeout_ns
        if live != self.live:
            self.live = live
            self.changes += 1
            self.plant.set_safe(now_ns, not live)
        if live and self.pd is not None and c.x_ref.size:
            # the set-point carried forward from the command's time along its velocity (a device faster than
            # the daemon), the PD on our own state
            st = self.plant.read(now_ns)
            kp, kd = self.pd
            ref = as_axes(c.x_ref + c.xdot_ref * ((now_ns - self.cmd_ns) * 1e-9), self.dof)
            force = kp * (ref - st.x) + kd * (as_axes(c.xdot_ref, self.dof) - st.xdot)
            self.plant.command(now_ns, force, damping_of(c, self.dof))
        elif live:
            self.plant.command(now_ns, as_axes(c.force, self.dof), damping_of(c, self.dof))
        else:
            self.plant.command(now_ns, *self.hold)
        return self.plant.read(now_ns)


def _say(as_json: bool, event: str, text: str, **data) -> None:
    line = json.dumps({"event": event, "role": "device", **data}) if as_json else f"device: {text}"
    print(line, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from common.io.zdevice import DeviceLinkConfig, DeviceServer, device_keys

    if not 1 <= args.dof <= MAX_DOF:
        raise UserError(f"--dof {args.dof}: expected 1..{MAX_DOF}")
    if args.rate_hz > 20_000:
        raise UserError(f"--rate-hz {args.rate_hz:g}: at most 20000 (a Python loop cannot keep more)")
    try:
        plant = build_plant(args)
        cfg = DeviceLinkConfig(session=args.session, role=args.role, dof=args.dof,
                               listen=tuple(args.listen or ()), connect=tuple(args.connect or ()))
    except ValueError as e:
        raise UserError(str(e)) from None
    try:
        runner = DeviceRunner(plant, int(args.timeout * 1e9), args.hold_damping, args.pd)  # --timeout is in s
    except ValueError as e:
        raise UserError(str(e)) from None
    sig = SignalStop()
    stop = sig.stop
    server = DeviceServer(cfg)  # after the handlers: a signal while opening still ends in close()
    period = int(round(1e9 / args.rate_hz))
    ticks = overruns = 0
    try:
        keys = device_keys(cfg.session, cfg.role)
        listen, connect = cfg.endpoints(daemon=False)
        _say(args.json, "ready", f"{args.role} plant, {args.dof} axes at {args.rate_hz:g} Hz; state on "
             f"{keys['state']}, commands on {keys['command']}", keys=keys, listen=list(listen),
             connect=list(connect), dof=args.dof, rate_hz=args.rate_hz)
        clock = time.monotonic_ns
        t0 = clock()
        t_end = None if args.duration is None else t0 + int(args.duration * 1e9)
        deadline = t0
        while not stop.is_set():
            now = clock()
            if t_end is not None and now >= t_end:
                break
            was = runner.live
            st = runner.tick(now, server.poll_command())
            if runner.live != was:
                _say(args.json, "live" if runner.live else "hold",
                     "commands applied" if runner.live else "holding (safe, or no command)", t_ns=now)
            # stamped when published (the sensing latency a daemon sees starts here)
            server.publish_state(clock(), st.x, st.xdot, st.f_ext)
            ticks += 1
            deadline += period
            late = clock() - deadline
            if late > period:  # more than a period behind: skip ahead, do not burst to catch up
                overruns += 1
                deadline = clock()
            elif late < 0:
                time.sleep(-late / 1e9)
    finally:
        server.close()
        sig.restore()
    out = {"ticks": ticks, "overruns": overruns, "changes": runner.changes, "stopped": sig.reason,
           "commands": server.counters["rx"], "states": server.counters["tx"],
           "refused": {k: server.counters[k] for k in ("header", "length", "dof", "value")}}
    print(json.dumps(out) if args.json else
          f"device: {ticks} ticks ({overruns} overruns), {out['commands']} commands, "
          f"refused {sum(out['refused'].values())}, {out['stopped']}")
    return 0
