"""``teleop sweep-b``: the Fig. 4 sweep of the wave impedance b against force and velocity error."""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace

import numpy as np

from app.commands import add_output_arguments, check_outputs
from app.commands.sim import add_scenario_args, scenario_from_args
from app.commands.table import _floats
from common.io.progress import Progress
from common.science.channel import ChannelSpec, DelayModel
from common.science.sim import simulate_many
from common.units import duration_list_arg, nonneg


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p, sweep=True)
    p.add_argument("--bs", type=_floats, default=tuple(float(x) for x in np.round(np.geomspace(1, 100, 12), 3)),
                   help="b values [N s/m] (default 12 values, 1..100 log-spaced)")
    p.add_argument("--delays", type=duration_list_arg(), default=(0.05, 0.1, 0.2, 0.4),
                   help="mean one-way delays, e.g. 50ms,0.1s or lin:50ms:400ms:4")
    p.add_argument("--jitter", type=nonneg(), default=0.2, help="normal jitter std / mean")
    p.add_argument("--sigma", type=nonneg(), default=0.0, help="sigma during the sweep [1/s]")
    p.add_argument("--seeds", type=nonneg(int, positive=True), default=3, help="channel realisations per cell")
    p.add_argument("--workers", type=nonneg(int, positive=True), default=None, help="processes (default: CPU count)")
    add_output_arguments(p, "sweep_b.json", None, "draw Fig. 4", "print the result as JSON")


def run(args: argparse.Namespace) -> int:
    check_outputs(args)
    base = scenario_from_args(args)
    loss = base.m2s.loss
    scs = [replace(base, b=b, sigma=args.sigma, seed=base.seed + k, s2m=None,
                   m2s=ChannelSpec(DelayModel("normal", mean=d, std=args.jitter * d), loss=loss))
           for d in args.delays for b in args.bs for k in range(args.seeds)]
    with Progress(len(scs) * base.steps, "sweep-b") as bar:
        res = simulate_many(scs, workers=args.workers or os.cpu_count() or 1, progress=bar.update)
    D, B, K = len(args.delays), len(args.bs), args.seeds

    def cell(k):
        return res.metrics[k].reshape(D, B, K).mean(axis=2).tolist()

    out = {"schema_version": 1, "b": list(args.bs), "delays_s": list(args.delays), "sigma": args.sigma,
           "jitter_fraction": args.jitter, "loss": loss, "seeds": K,
           "F_err": cell("F_err"), "xdot_err": cell("xdot_err"), "F_rms": cell("F_rms"),
           "xdot_rms": cell("xdot_rms"),
           "unstable": (~res.stable).reshape(D, B, K).any(axis=2).tolist()}
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    if args.plot:
        from master.plots import plot_sweep_b

        plot_sweep_b(out, args.plot)
    if args.json:
        print(json.dumps(out))
    else:
        print("b [N s/m]  " + "  ".join(f"F_err@{d * 1e3:.0f}ms xdot_err@{d * 1e3:.0f}ms" for d in args.delays))
        for j, b in enumerate(args.bs):
            print(f"{b:9.3g}  " + "  ".join(f"{out['F_err'][i][j]:12.3f} {out['xdot_err'][i][j]:14.4f}"
                                            for i in range(D)))
        print(f"written to {args.out}" + (f", plot to {args.plot}" if args.plot else ""))
    return 0
