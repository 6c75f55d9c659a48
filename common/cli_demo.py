"""``teleop demo``: the quick look. Runs a scenario whose delay steps mid-run and writes plots + JSON.

(The daemon pair over Zenoh replaces the simulated loop here once the daemons exist.)
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from common.channel import ChannelSpec, DelayModel
from common.sim import default_scenario, simulate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=10.0, help="seconds (default 10)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/demo-<time>)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    half = args.duration / 2
    delay = DelayModel("steps", mean=0.02, std=0.004, levels=((0.0, 0.02), (half, 0.15)),
                       label=f"steps:20ms@0s,150ms@{half:g}s,std=4ms")
    results = {}
    for sigma in (0.0, 2.0):
        sc = replace(default_scenario(), m2s=ChannelSpec(delay, loss=0.02), sigma=sigma, duration=args.duration)
        res, batch = simulate(sc)
        from master.plots import plot_run

        png = out / f"sim-sigma{sigma:g}.png"
        plot_run(batch, str(png), title=f"{delay.label}, loss 2 %, sigma {sigma:g}: {res.verdict}")
        results[f"sigma={sigma:g}"] = {**res.as_dict(), "plot": str(png)}
    (out / "summary.json").write_text(json.dumps(results, indent=1))
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        print(f"simulated teleoperation, delay {delay.label}, 2 % loss, {args.duration:g} s")
        for k, r in results.items():
            print(f"  {k:9s} F_err {r['F_err']:.3f} N  xdot_err {r['xdot_err']:.4f} m/s  F_rms {r['F_rms']:.3f} N  "
                  f"x_s {r['x_s_final']:.4f} m  {r['verdict']}")
        print(f"plots and summary.json in {out}/")
    return 0
