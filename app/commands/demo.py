"""``teleop demo``: master + slave daemons on this machine, the one-way delay stepping mid-run.

As root it makes two network namespaces joined by a veth pair and injects the delay on the link
(netem, or the NFQUEUE fallback); otherwise both daemons run on loopback with the delay emulated
in-process at each receiver. Both daemons run the ``free`` motion task (common.science.tasks) and the master
follows the shipped gain table's path tuned for it, so the delay step (20 -> 450 ms) visibly switches the
gains (b 10 -> 4 N s/m ramped in log b, sigma 0 -> 1 1/s). It writes ``DIR/master.mcap`` and
``DIR/slave.mcap``, prints the log summaries, the gain switches and the eq. (6)-(7) metrics, and plots
both logs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from common.errors import UserError
from common.units import duration_arg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=duration_arg(allow_zero=False), default=10.0,
                   help="teleoperation time, e.g. 10s (default 10s)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/demo-<time>)")
    p.add_argument("--mode", choices=("auto", "netns", "local"), default="auto",
                   help="netns (root: real link + injected delay) or local (loopback + emulated delay)")
    p.add_argument("--delay", type=duration_arg(unit="ms"), default=20.0,
                   help="one-way delay before the step, e.g. 20ms (default 20ms)")
    p.add_argument("--step-to", type=duration_arg(unit="ms"), default=450.0,
                   help="one-way delay after the step, e.g. 150ms (default 450ms: where the table's path for "
                        "free motion moves both b and sigma, with the RTT inside the 1 s probe timeout)")
    p.add_argument("--table", help="gain table JSON (default: the shipped one, master/table_default.json)")
    p.add_argument("--task", choices=("wall", "free", "cycle"), default="free",
                   help="the task both daemons simulate, and the table path the master follows (default free)")
    p.add_argument("--dof", type=int, default=1, choices=range(1, 7), metavar="N",
                   help="axes of the session (1-6; default 1): with N > 1 the simulated operator pushes along a "
                        "diagonal and the slave meets a tilted planar wall, and the plots show each axis")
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
    from app.pair import netns_possible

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


# the multi-DOF demo: a push along a diagonal into a wall tilted against it, so the axes couple through contact
DEMO_DIRECTION = (1.0, 0.5, 0.25, 0.2, 0.15, 0.1)
DEMO_WALL_NORMAL = (1.0, -0.3, 0.4, 0.0, 0.0, 0.0)


def dof_toml(dof: int, key: str, values: tuple[float, ...]) -> str:
    """A ``[control]`` TOML for an N-axis demo daemon: ``dof`` and its direction or wall normal."""
    return f"[control]\ndof = {dof}\n{key} = [{', '.join(repr(v) for v in values[:dof])}]\n"


def run(args: argparse.Namespace) -> int:
    import sys

    from app.commands.log import format_metrics, format_summary, metrics, plot, summarise_log
    from app.pair import run_pair
    from common.io.mcaplog import read_log

    out = Path(args.out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    mode, why = choose_mode(args.mode)
    if mode == "local" and args.mode == "auto":
        print(f"demo: local mode (loopback, delay emulated in-process): {why}", file=sys.stderr, flush=True)
    from master import DEFAULT_TABLE
    from master.table import GainTable, TableError

    table = Path(args.table) if args.table else DEFAULT_TABLE
    try:
        tab = GainTable.load(table).for_task(args.task)
    except TableError as e:
        raise UserError(f"gain table refused: {e}") from None
    before, after = tab.lookup(args.delay / 1e3), tab.lookup(args.step_to / 1e3)
    if not args.json:
        print(f"gain table {table} (path tuned for {args.task}): {args.delay:g} ms -> b = {before[0]:.3g} N s/m, "
              f"sigma = {before[1]:g} 1/s; {args.step_to:g} ms -> b = {after[0]:.3g}, sigma = {after[1]:g}")
    extra_m, extra_s = ["--task", args.task], ["--task", args.task]
    if args.dof > 1:
        (out / "master-dof.toml").write_text(dof_toml(args.dof, "direction", DEMO_DIRECTION))
        (out / "slave-dof.toml").write_text(dof_toml(args.dof, "wall_normal", DEMO_WALL_NORMAL))
        extra_m += ["--config", str(out / "master-dof.toml")]
        extra_s += ["--config", str(out / "slave-dof.toml")]
    res = run_pair(out, table, args.duration, delay_ms=args.delay, step_to_ms=args.step_to, mode=mode,
                   extra_master=extra_m, extra_slave=extra_s)
    if res.returncodes.get("master") or res.returncodes.get("slave"):
        raise UserError(f"a daemon failed: {res.returncodes}\n{res.stderr.get('master', '')[-2000:]}\n"
                        f"{res.stderr.get('slave', '')[-2000:]}")
    dm, ds = read_log(res.master_log), read_log(res.slave_log)
    sm, ss, mt = summarise_log(dm), summarise_log(ds), metrics(dm, ds)
    plot(dm, out / "master.png")
    plot(ds, out / "slave.png")
    st = dm.channels["/master/state"]
    gains = [{"t_s": round((int(e["t_ns"]) - int(st["t_ns"][0])) / 1e9, 3), **{k: e.get(k) for k in
              ("b_target", "sigma_target", "reason")}} for e in dm.events if e.get("kind") == "gains"]
    used = {}
    for name, log, topic in (("master", dm, "/master/state"), ("slave", ds, "/slave/state")):
        # of the packets that reached this side (accepted or refused), the share the plant used (held
        # for at least one live tick); and of what the peer sent, the share that reached us
        rows = log.channels[topic]
        held = np.unique(rows["peer_seq"][rows["has_peer"] > 0]).size
        me = sm if name == "master" else ss
        other = ss if name == "master" else sm
        received = me["net"]["rx_ok"] + sum(me["drops"].values())
        used[name] = {"used_of_received": held / max(received, 1),
                      "received_of_sent": received / max(other["net"]["tx"], 1)}
    summary = {"mode": res.mode, "out": str(out), "master": sm, "slave": ss, "metrics": mt, "injector": res.injector,
               "task": args.task, "dof": args.dof, "gain_switches": gains,
               "b_range": [float(st["b"].min()), float(st["b"].max())],
               "sigma_range": [float(st["sigma"].min()), float(st["sigma"].max())],
               "packets_used": used}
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
        print(f"gains: b {summary['b_range'][0]:.3g}..{summary['b_range'][1]:.3g} N s/m, sigma "
              f"{summary['sigma_range'][0]:g}..{summary['sigma_range'][1]:g} 1/s, {len(gains)} switches"
              + "".join(f"\n  t = {g['t_s']:.2f} s: {g['reason']}" for g in gains[:6]))
        print("packets used by the plant, of those received: "
              + ", ".join(f"{k} {v['used_of_received']:.1%}" for k, v in used.items())
              + "; received, of those the peer sent: "
              + ", ".join(f"{k} {v['received_of_sent']:.1%}" for k, v in used.items()))
        print(f"logs, plots and summary.json in {out}/")
    return 0
