"""``teleop table``: the Fig. 5 sweep over mean delay x sigma; writes the master's lookup table."""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import numpy as np

from common.cli import UserError, check_output
from common.progress import Progress
from common.units import duration_list_arg, nonneg
from master.cli_sim import add_scenario_args, scenario_from_args
from master.table import OBJECTIVES, TableSpec, build_table, default_delays, default_sigmas


def _floats(text: str) -> tuple[float, ...]:
    """'0.02,0.05,0.1' or 'lin:0.02:0.8:20' or 'geom:0.25:64:19' (geom prepends 0)."""
    try:
        if text.startswith(("lin:", "geom:")):
            kind, a, b, n = text.split(":")
            if kind == "lin":
                return tuple(float(x) for x in np.round(np.linspace(float(a), float(b), int(n)), 6))
            return (0.0,) + tuple(float(x) for x in np.round(np.geomspace(float(a), float(b), int(n)), 6))
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of numbers: {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p, sweep="table")
    g = p.add_argument_group("sweep")
    g.add_argument("--delays", type=duration_list_arg(), help="mean one-way delays: list (20ms,50ms,0.1s) or "
                   f"lin:A:B:N (default lin:{default_delays()[0]:g}s:{default_delays()[-1]:g}s:"
                   f"{len(default_delays())})")
    g.add_argument("--sigmas", type=_floats, help=f"sigma values [1/s]: list or geom:A:B:N (default 0 + "
                   f"geom:0.25:64:19, {len(default_sigmas())} values)")
    g.add_argument("--jitter", type=nonneg(), help="normal jitter std as a fraction of the mean (default 0.2)")
    g.add_argument("--seeds", type=nonneg(int, positive=True), help="channel realisations per cell (default 3)")
    g.add_argument("--objective", choices=OBJECTIVES, help="sigma-path objective (default weighted-rms)")
    g.add_argument("--weight", type=float, help="force weight of the weighted objectives (default 0.5)")
    g.add_argument("--tie", type=float, help="cost tolerance under which the smallest sigma wins (default 0.01)")
    g.add_argument("--workers", type=nonneg(int, positive=True), default=None, help="processes (default: CPU count)")
    p.add_argument("--out", metavar="JSON", default="table.json", help="where to write the table (default table.json)")
    p.add_argument("--plot", metavar="PNG", help="draw Fig. 5")
    p.add_argument("--json", action="store_true", help="print a JSON summary (sigma-path, timing)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    check_output(args.out, "--out")
    if args.plot:
        check_output(args.plot, "--plot")
    base = scenario_from_args(args)
    kw = {}
    for name in ("jitter", "seeds", "objective", "weight", "tie"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    if args.delays is not None:
        kw["delays_s"] = args.delays
    if args.sigmas is not None:
        kw["sigmas"] = args.sigmas
    if args.loss is not None:
        kw["loss"] = args.loss
    try:
        spec = replace(TableSpec(base=base), **kw)
    except ValueError as e:
        raise UserError(str(e)) from None
    workers = args.workers or os.cpu_count() or 1
    total = len(spec.delays_s) * len(spec.sigmas) * spec.seeds * base.steps
    t0 = time.monotonic()
    with Progress(total, "table", enabled=None if not args.no_progress else False) as bar:
        table = build_table(spec, workers=workers, progress=bar.update)
    wall = time.monotonic() - t0
    table.save(args.out)
    if args.plot:
        from master.plots import plot_table

        plot_table(table, args.plot)
    n_unst = int(np.asarray(table.unstable).sum())
    summary = {"out": args.out, "cells": [len(spec.delays_s), len(spec.sigmas)], "seeds": spec.seeds,
               "wall_s": round(wall, 3), "unstable_cells": n_unst, "objective": table.objective,
               "delays_s": list(table.delays_s), "sigma_path": list(table.sigma_path)}
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"{len(spec.delays_s)} delays x {len(spec.sigmas)} sigmas x {spec.seeds} seeds "
              f"({base.duration:g} s at {1 / base.dt:g} Hz) in {wall:.2f} s; {n_unst} unstable cells")
        for d, s in zip(table.delays_s, table.sigma_path):
            print(f"  T = {d * 1e3:6.1f} ms  ->  sigma = {s:g}")
        print(f"table written to {args.out}" + (f", plot to {args.plot}" if args.plot else ""))
    return 0
