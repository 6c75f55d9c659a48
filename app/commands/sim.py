"""``teleop sim``: one simulated teleoperation scenario (flags and/or a TOML file)."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

from app.cli import check_output
from app.commands import operator_and_wall
from common.errors import UserError
from common.io.config import load_config
from common.science.channel import ChannelSpec, DelayModel
from common.science.sim import Scenario, default_scenario, simulate
from common.units import duration_arg, loss_arg, nonneg
from common.wire.trace import TraceError


def add_scenario_args(p: argparse.ArgumentParser, *, sweep: bool = False) -> None:
    """Flags shared by sim, table and sweep-b. Every default is None: a flag overrides the scenario
    (default or TOML) only when given."""
    g = p.add_argument_group("scenario")
    g.add_argument("--config", metavar="TOML", help="scenario TOML file (flags override it)")
    if not sweep:
        g.add_argument("--delay", help="one-way delay model: const:50ms, normal:100ms,20ms[,tau=0.5s] (FIFO, "
                       "correlated), iid:100ms,20ms (independent per packet, reorders), exp:30ms, "
                       "trace:FILE.csv[,step=100ms][,hold] (T = RTT/2), steps:20ms@0s,150ms@5s[,std=2ms]")
        g.add_argument("--delay-s2m", help="delay model slave->master if different (default: same model)")
        g.add_argument("--sigma", type=nonneg(), help="energy-balance gain sigma, eq. (5) [1/s]")
    g.add_argument("--loss", type=loss_arg(), help="Bernoulli packet loss: 0.02 or 2%%")
    g.add_argument("--loss-burst", type=nonneg(), help="mean loss burst length in packets (> 1: Gilbert-Elliott)")
    g.add_argument("--task", choices=("wall", "free", "cycle"),
                   help="operator and environment of a task of the suite (common.science.tasks)")
    if not sweep or sweep == "table":
        g.add_argument("--b", type=nonneg(positive=True), help="wave impedance b [N s/m]")
    g.add_argument("--force", type=float, help="operator force step height F_h [N]")
    g.add_argument("--operator", choices=("step", "ramp", "sine"), help="operator force profile")
    g.add_argument("--period", type=duration_arg(allow_zero=False), help="ramp rise time / sine period (e.g. 2s)")
    g.add_argument("--wall-stiffness", type=nonneg(), help="wall stiffness K_e [N/m] (0 = free space)")
    g.add_argument("--wall-position", type=float, help="wall position [m]")
    g.add_argument("--duration", type=duration_arg(allow_zero=False), help="simulated time (e.g. 10s)")
    g.add_argument("--dt", type=duration_arg(allow_zero=False), help="time step (e.g. 1ms)")
    g.add_argument("--seed", type=nonneg(int), help="channel random seed")
    g.add_argument("--reconstruction", choices=("hold", "integral"),
                   help="hold newest packet + eq. (5) (default) or eq. (4) integral reconstruction")
    g.add_argument("--no-sigma-master", action="store_true", default=None,
                   help="apply eq. (5) at the slave only (not to v at the master)")


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    try:
        sc = default_scenario()
        if getattr(args, "config", None):
            sc = load_config(Scenario, args.config)
        op, wall, plant = sc.operator, sc.wall, sc.plant
        op, wall = operator_and_wall(args, op, wall)
        kw: dict = {"operator": op, "wall": wall, "plant": plant}
        for name in ("b", "sigma", "duration", "dt", "seed", "reconstruction"):
            v = getattr(args, name, None)
            if v is not None:
                kw[name] = v
        if getattr(args, "no_sigma_master", None):
            kw["sigma_master"] = False
        m2s, s2m = sc.m2s, sc.s2m
        if getattr(args, "delay", None):
            m2s = replace(m2s, delay=DelayModel.parse(args.delay))
        if getattr(args, "delay_s2m", None):
            s2m = ChannelSpec(DelayModel.parse(args.delay_s2m), m2s.loss)
        if args.loss is not None:
            m2s = replace(m2s, loss=args.loss)
            s2m = replace(s2m, loss=args.loss) if s2m is not None else None
        if getattr(args, "loss_burst", None) is not None:
            m2s = replace(m2s, burst=args.loss_burst)
            s2m = replace(s2m, burst=args.loss_burst) if s2m is not None else None
        return replace(sc, m2s=m2s, s2m=s2m, **kw)
    except TraceError as e:
        raise UserError(str(e)) from None
    except (ValueError, TypeError) as e:
        raise UserError(str(e)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    p.add_argument("--pc", action="store_true", help="passivity controller on (common.science.passivity)")
    p.add_argument("--json", action="store_true", help="print metrics and verdict as JSON")
    p.add_argument("--plot", metavar="PNG", help="draw forces, velocities, positions, Delta, energy, delay")


def run(args: argparse.Namespace) -> int:
    if args.plot:
        check_output(args.plot, "--plot")
    sc = scenario_from_args(args)
    if args.pc:
        sc = replace(sc, pc=True)
    res, batch = simulate(sc, record=bool(args.plot))
    out = res.as_dict()
    out["energy_generated"] = res.energy_generated
    out["scenario"] = {"delay": sc.m2s.delay.label or sc.m2s.delay.kind, "loss": sc.m2s.loss, "sigma": sc.sigma,
                       "b": sc.b, "duration": sc.duration, "dt": sc.dt, "seed": sc.seed}
    if args.plot:
        from master.plots import plot_run

        plot_run(batch, args.plot, title=f"delay {out['scenario']['delay']}, loss {sc.m2s.loss}, "
                 f"sigma {sc.sigma}, b {sc.b}: {res.verdict}")
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for k in ("F_err", "xdot_err", "F_rms", "xdot_rms", "pos_rms", "drift", "x_m_final", "x_s_final",
                  "F_m_final", "F_s_final", "energy_generated", "gen_power_mean", "energy_through"):
            print(f"{k:18s} {out[k]: .5g}")
        print(f"{'verdict':18s} {res.verdict}")
        if args.plot:
            print(f"plot written to {args.plot}")
    # exit 1 only for a judged instability; an inconclusive verdict (too short a run for the delay) is 0
    return 1 if res.verdict.startswith("unstable") else 0
