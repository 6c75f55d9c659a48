"""``teleop table``: the Fig. 5 sweep over forecast one-way delay x b x sigma x the task suite; writes
the master's gain table (master.table)."""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import numpy as np

from app.commands import add_output_arguments, check_outputs
from common.errors import UserError
from common.io.progress import Progress
from common.units import duration_arg, duration_list_arg, loss_arg, nonneg
from master.table import TableSpec, build_table, default_bs, default_delays, default_sigmas


def _floats(text: str) -> tuple[float, ...]:
    """'0.02,0.05,0.1' or 'lin:0.02:0.8:20' or 'geom:0.25:64:19' (geom prepends 0 for sigmas)."""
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
    g = p.add_argument_group("sweep")
    g.add_argument("--delays", type=duration_list_arg(), help="one-way delays: list (20ms,50ms,0.1s) or lin:A:B:N "
                   f"(default {','.join(f'{d * 1e3:g}ms' for d in default_delays())})")
    g.add_argument("--bs", type=_floats,
                   help=f"wave impedances [N s/m] (default {','.join(f'{b:g}' for b in default_bs())})")
    g.add_argument("--sigmas", type=_floats,
                   help=f"sigma values [1/s] (default {','.join(f'{s:g}' for s in default_sigmas())})")
    g.add_argument("--tasks", help="all (default) or a comma-separated list of wall, free, cycle")
    g.add_argument("--jitter", type=nonneg(), help="FIFO jitter std as a fraction of the delay (default 0.1)")
    g.add_argument("--loss", type=loss_arg(), help="Bernoulli loss per direction: 0.02 or 2%% (default 0)")
    g.add_argument("--seeds", type=nonneg(int, positive=True), help="channel realisations per cell (default 1)")
    g.add_argument("--duration", type=duration_arg(allow_zero=False), help="per run (default 8s)")
    g.add_argument("--pc", action="store_true", default=None, help="sweep with the passivity controller on")
    g.add_argument("--margin", type=nonneg(), help="leave the table-wide best setting only for a gain above "
                   "this fraction (default 0.03)")
    g.add_argument("--steps", type=nonneg(), help="also run each cell with the delay stepping between d/(1+F) "
                   "and d(1+F) every 2 s (default 0: off)")
    g.add_argument("--workers", type=nonneg(int, positive=True), default=None, help="processes (default: CPU count)")
    add_output_arguments(p, "table.json", "where to write the table (default table.json)",
                         "draw Fig. 5 (b and sigma over the delay)", "print a JSON summary (paths, timing)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    check_outputs(args)
    kw = {}
    for name in ("jitter", "seeds", "loss", "duration", "pc", "margin", "steps"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    if args.delays is not None:
        kw["delays_s"] = tuple(args.delays)
    if args.bs is not None:
        kw["bs"] = args.bs
    if args.sigmas is not None:
        kw["sigmas"] = args.sigmas
    if args.tasks is not None and args.tasks != "all":
        kw["tasks"] = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    try:
        spec = replace(TableSpec(), **kw)
    except ValueError as e:
        raise UserError(str(e)) from None
    workers = args.workers or os.cpu_count() or 1
    grid, plain = spec.scenarios()
    total = (len(grid) + len(plain)) * grid[0].steps
    t0 = time.monotonic()
    with Progress(total, "table", enabled=None if not args.no_progress else False) as bar:
        table = build_table(spec, workers=workers, progress=bar.update)
    wall = time.monotonic() - t0
    table.save(args.out)
    if args.plot:
        from master.plots import plot_table

        plot_table(table, args.plot)
    n_unst = int(np.asarray(table.unstable).sum())
    summary = {"out": args.out, "cells": [len(spec.tasks), len(spec.delays_s), len(spec.bs), len(spec.sigmas)],
               "seeds": spec.seeds, "wall_s": round(wall, 3), "unstable_cells": n_unst,
               "inconclusive_cells": table.scenario.get("inconclusive_cells", 0), "objective": table.objective,
               "delays_s": list(table.delays_s), "path": [list(p) for p in table.path],
               "task_paths": {k: [list(p) for p in v] for k, v in table.task_paths.items()},
               "sigma_path": list(table.sigma_path), "fallback": list(table.fallback),
               "best_fixed": list(table.best_fixed())}
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"{len(spec.tasks)} tasks x {len(spec.delays_s)} delays x {len(spec.bs)} b x {len(spec.sigmas)} sigmas "
              f"x {spec.seeds} seeds ({spec.duration:g} s at 1 kHz) in {wall:.2f} s; {n_unst} unstable cells")
        for i, d in enumerate(table.delays_s):
            b, sg = table.path[i]
            per = "  ".join(f"{k}: {v[i][0]:g}/{v[i][1]:g}" for k, v in table.task_paths.items())
            print(f"  T = {d * 1e3:6.1f} ms  ->  b = {b:g} N s/m, sigma = {sg:g} 1/s   (per task b/sigma: {per})")
        print(f"fallback (no fresh forecast): b = {table.fallback[0]:g}, sigma = {table.fallback[1]:g}")
        print(f"table written to {args.out}" + (f", plot to {args.plot}" if args.plot else ""))
    return 0
