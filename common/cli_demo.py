"""``teleop demo``: master + slave daemons on this machine, the one-way delay stepping mid-run.

As root it makes two network namespaces joined by a veth pair and injects the delay on the link
(netem, or the NFQUEUE fallback); otherwise both daemons run on loopback with the delay emulated
in-process at each receiver. It builds a sigma table first (a coarse `teleop table`), then writes
``DIR/master.mcap`` and ``DIR/slave.mcap``, prints the log summaries and the eq. (6)-(7) metrics and
plots both logs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from common.cli import UserError
from common.units import duration_arg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=duration_arg(allow_zero=False), default=10.0,
                   help="teleoperation time, e.g. 10s (default 10s)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/demo-<time>)")
    p.add_argument("--mode", choices=("auto", "netns", "local"), default="auto",
                   help="netns (root: real link + injected delay) or local (loopback + emulated delay)")
    p.add_argument("--delay", type=duration_arg(unit="ms"), default=20.0,
                   help="one-way delay before the step, e.g. 20ms (default 20ms)")
    p.add_argument("--step-to", type=duration_arg(unit="ms"), default=150.0,
                   help="one-way delay after the step, e.g. 150ms (default 150ms)")
    p.add_argument("--table", help="use this sigma table instead of building one")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def injector_possible() -> tuple[bool, str]:
    """Can this machine inject delay on a veth (netem in the kernel, or NFQUEUE + the netfilterqueue package)?"""
    import importlib.util
    import os
    import platform

    if importlib.util.find_spec("netfilterqueue") is not None:
        return True, ""
    rel = platform.release()
    if os.path.isdir("/sys/module/sch_netem") or any(
            os.path.exists(f"/lib/modules/{rel}/kernel/net/sched/sch_netem.ko{ext}") for ext in ("", ".xz", ".zst")):
        return True, ""
    return False, ("this kernel has no sch_netem and the netfilterqueue package is missing (as root, `make demo` "
                   "installs it: deploy/apt-packages.sh install, then pip install '.[netem]')")


def choose_mode(requested: str) -> tuple[str, str]:
    """(mode, why local) for --mode auto|netns|local."""
    from common.pair import netns_possible

    if requested == "local":
        return "local", "asked for"
    ok, why = netns_possible()
    if ok:
        ok, why = injector_possible()
    if requested == "netns":
        if not ok:
            raise UserError(f"--mode netns: {why}")
        return "netns", ""
    return ("netns", "") if ok else ("local", why)


def run(args: argparse.Namespace) -> int:
    import sys

    from common.cli_log import format_metrics, format_summary, metrics, plot, summarize
    from common.mcaplog import read_log
    from common.pair import run_pair

    out = Path(args.out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    mode, why = choose_mode(args.mode)
    if mode == "local" and args.mode == "auto":
        print(f"demo: local mode (loopback, delay emulated in-process): {why}", file=sys.stderr, flush=True)
    if args.table:
        table = Path(args.table)
    else:
        from master.plots import plot_table
        from master.table import TableSpec, build_table

        t0 = time.monotonic()
        spec = TableSpec(delays_s=(0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4), seeds=2)
        tab = build_table(spec, workers=2)
        table = out / "table.json"
        tab.save(table)
        plot_table(tab, str(out / "table.png"))
        if not args.json:
            print(f"sigma table ({len(spec.delays_s)} delays x {len(spec.sigmas)} sigmas x {spec.seeds} seeds) "
                  f"built in {time.monotonic() - t0:.1f} s: sigma-path {list(tab.sigma_path)}")
    res = run_pair(out, table, args.duration, delay_ms=args.delay, step_to_ms=args.step_to, mode=mode)
    if res.returncodes.get("master") or res.returncodes.get("slave"):
        raise UserError(f"a daemon failed: {res.returncodes}\n{res.stderr.get('master', '')[-2000:]}\n"
                        f"{res.stderr.get('slave', '')[-2000:]}")
    dm, ds = read_log(res.master_log), read_log(res.slave_log)
    sm, ss, mt = summarize(dm), summarize(ds), metrics(dm, ds)
    plot(dm, out / "master.png")
    plot(ds, out / "slave.png")
    summary = {"mode": res.mode, "out": str(out), "master": sm, "slave": ss, "metrics": mt, "injector": res.injector}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    if args.json:
        print(json.dumps(summary, indent=1, default=str))
    else:
        how = ("two network namespaces, delay injected on the veth link" if res.mode == "netns"
               else "loopback, delay emulated in-process (run as root for a real netns link)")
        print(f"demo: {args.duration:g} s, one-way delay {args.delay:g} -> {args.step_to:g} ms, {how}")
        print(format_summary(sm))
        print(format_summary(ss))
        print(format_metrics(mt))
        print(f"logs, plots and summary.json in {out}/")
    return 0
