"""``teleop experiment``: the headline experiment (see master.experiment).

    teleop experiment [--offline] [--trace FILE...] [--synthetic KIND...] [--task wall|free|cycle|all]
                      [--json] [--out DIR] [--table T] [--duration 40s] [--loss P] [--rtt-scale F]

Offline (the simulator): the five conditions plain, best_fixed, sigma_path, scheduled and oracle on
every trace x task. Unless ``--offline`` it then runs the daemon pair once per trace and condition
(all but the oracle, which needs the future), in two network namespaces with the trace replayed on the
veth by the injector when root, else on loopback with the delay emulated in-process.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from app.cli import check_output
from common.errors import UserError
from common.io.progress import Progress
from common.science.metrics import COST_KEYS, normalised_cost
from common.units import duration_arg, loss_arg, nonneg
from master import DEFAULT_TABLE
from master.experiment import (
    CONDITIONS,
    ExperimentParams,
    is_volatile,
    load_replay,
    replay_info,
    run_offline,
    summarise_conditions,
    targets,
)
from master.table import GainTable, TableError

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TRACES = ("ripe-atlas/ripe-13746.csv", "ripe-atlas/ripe-11815.csv",
                  "5g-mmwave/mmWave_delay__ping-cloud-cmWave.txt")
LABELS = {"plain": "plain (b_ref, σ = 0)", "best_fixed": "best fixed (b, σ)", "sigma_path": "σ path (seed)",
          "scheduled": "scheduled (b, σ)", "oracle": "oracle (true future delay)"}
ONLINE = ("plain", "best_fixed", "sigma_path", "scheduled")


def rtt_dir() -> Path:
    """../shared/data/rtt from the repo root (one more level up when the repo is a worktree under wt/)."""
    for cand in (ROOT / ".." / "shared" / "data" / "rtt", ROOT / ".." / ".." / "shared" / "data" / "rtt"):
        if cand.is_dir():
            return cand.resolve()
    raise UserError("no --trace given and the default traces (../shared/data/rtt) are not present "
                    "(use --trace FILE or --synthetic cellular,handover,satellite,steady)")


def default_traces() -> list[str]:
    base = rtt_dir()
    return [str(base / t) for t in DEFAULT_TRACES]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trace", nargs="+", metavar="FILE",
                   help="RTT traces (canonical CSV or ping output; default: 2 RIPE + 1 5G trace from "
                        "../shared/data/rtt)")
    p.add_argument("--synthetic", metavar="KINDS",
                   help="also (or instead) synthetic paths: comma list of cellular, handover, satellite, steady "
                        "(probe.synthetic, seeded)")
    p.add_argument("--task", default="all", help="wall, free, cycle or all (default all: the mean over the three)")
    p.add_argument("--loss", type=loss_arg(), default=0.0, help="Bernoulli loss per direction: 0.02 or 2%% (default 0)")
    p.add_argument("--loss-burst", type=nonneg(), default=1.0,
                   help="mean loss burst in packets (> 1: Gilbert-Elliott; default 1 = Bernoulli)")
    p.add_argument("--duration", type=duration_arg(allow_zero=False), default=40.0, help="per run (default 40s)")
    p.add_argument("--offline", action="store_true", help="the simulator only (no daemons)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--out", default="experiment-out", help="directory for results.md/json, the PNG and logs")
    p.add_argument("--table", default=str(DEFAULT_TABLE),
                   help="gain table JSON (default: the table shipped with the package, master/table_default.json)")
    p.add_argument("--step", type=duration_arg(allow_zero=False), default=None,
                   help="replay step per trace sample, e.g. 250ms (default: the trace's interval up to 1.5 s, "
                        "else 250 ms, i.e. RIPE compressed 960x)")
    p.add_argument("--offset", type=nonneg(int), default=0, help="first trace sample to replay (default 0)")
    p.add_argument("--rtt-scale", type=nonneg(positive=True), default=1.0,
                   help="multiply every RTT by this (a synthetic longer path; default 1 = as measured)")
    p.add_argument("--seed", type=nonneg(int), default=0, help="loss/probe randomness (default 0)")
    p.add_argument("--upper", type=float, metavar="Q",
                   help="offline: schedule from the forecast's calibrated upper bound forecast_upper(Q), e.g. 0.95, "
                        "instead of the point forecast")
    p.add_argument("--workers", type=nonneg(int, positive=True), default=2, help="simulator processes (default 2)")
    p.add_argument("--repeat", type=nonneg(int, positive=True), default=1,
                   help="online: run each trace and condition this many times; the report gives the spread and "
                        "the gap to the simulator (sim-to-real; needs --task wall, free or cycle)")
    p.add_argument("--mode", choices=("auto", "netns", "local"), default="auto",
                   help="online: netns (root) or local (loopback, emulated delay); default auto")
    p.add_argument("--plot", metavar="PNG", help="where to draw the figure (default OUT/experiment.png)")
    p.add_argument("--no-plot", action="store_true", help="no PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _synthetic(kinds: str, duration: float, out: Path) -> list[str]:
    from common.wire.trace import write_trace
    from probe.synthetic import KINDS, synthetic_trace

    files = []
    for i, k in enumerate(x.strip() for x in kinds.split(",") if x.strip()):
        if k not in KINDS:
            raise UserError(f"--synthetic: {k!r} is not one of {', '.join(KINDS)}")
        tr = synthetic_trace(k, duration_s=max(duration * 2, 60.0), seed=i + 1)
        f = out / f"{k}{i + 1}.csv"
        write_trace(f, tr)
        files.append(str(f))
    return files


def run(args: argparse.Namespace) -> int:
    if args.plot and not args.no_plot:
        check_output(args.plot, "--plot")
    if not (0 <= args.loss < 1):
        raise UserError("--loss must be in [0, 1)")
    if not (0 < args.duration <= 3600):
        raise UserError("--duration must be in (0, 3600] s")
    if args.task != "all":
        from common.science.tasks import TASK_NAMES

        if args.task not in TASK_NAMES:
            raise UserError(f"--task must be all or one of {', '.join(TASK_NAMES)}, not {args.task!r}")
    try:
        table = GainTable.load(args.table)
    except TableError as e:
        raise UserError(f"gain table refused: {e}") from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    traces = list(args.trace or [])
    if args.synthetic:
        traces += _synthetic(args.synthetic, args.duration, out)
    if not traces:
        traces = default_traces()
    replays = []
    for t in traces:
        try:
            replays.append(load_replay(t, args.duration, args.step, args.offset, args.rtt_scale))
        except (ValueError, OSError) as e:
            raise UserError(f"trace {t}: {e}") from None
    names = [r.name for r in replays]
    if len(set(names)) != len(names):
        raise UserError(f"traces must have distinct file names, got {names}")
    if args.upper is not None and not 0.5 <= args.upper < 1.0:
        raise UserError("--upper must be a quantile in [0.5, 1)")
    params = ExperimentParams(duration_s=args.duration, loss=args.loss, burst=max(args.loss_burst, 1.0),
                              seed=args.seed, task=args.task, upper_q=args.upper)
    ntask = 3 if args.task == "all" else 1
    n_off = len(replays) * ntask * (len(table.bs) * len(table.sigmas) + 4) * int(round(args.duration / 1e-3))
    t0 = time.monotonic()
    with Progress(n_off, "offline", enabled=False if args.no_progress else None) as bar:
        off = run_offline(table, replays, params, progress=bar.update, workers=args.workers)
    result = {"command": " ".join(["teleop", "experiment", *sys.argv[2:]]) if sys.argv[1:2] == ["experiment"] else None,
              "table": str(args.table), "task": args.task, "rtt_scale": args.rtt_scale, "loss": args.loss,
              "loss_burst": args.loss_burst, "duration_s": args.duration,
              "objective": table.objective, "pc": table.pc,
              "replays": {r.name: {**replay_info(r), "volatile": is_volatile(r)} for r in replays},
              "offline": {**off, "seconds": time.monotonic() - t0}}
    if args.offline:
        result["mode"] = "offline"
        for k in ("conditions", "per_trace", "groups", "targets", "best_fixed"):
            result[k] = off[k]
    else:
        t1 = time.monotonic()
        on = run_online(args, table, replays, off, out)
        result["online"] = {**on, "seconds": time.monotonic() - t1}
        result["mode"] = on["mode"]
        for k in ("conditions", "per_trace", "groups", "targets"):
            result[k] = on[k]
        result["best_fixed"] = off["best_fixed"]
    md = markdown(result)
    (out / "results.md").write_text(md)
    (out / "results.json").write_text(json.dumps(result, indent=1, default=_json_default))
    if not args.no_plot:
        plot(result, replays, Path(args.plot) if args.plot else out / "experiment.png")
    if args.json:
        print(json.dumps(result, indent=1, default=_json_default))
    else:
        print(md)
    return 0


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.bool_):
        return bool(x)
    raise TypeError(type(x))


# ------------------------------------------------------------------------------------- online

def master_args(cond: str, best: dict, task: str) -> list[str]:
    tk = [] if task == "all" else ["--task", task]
    if cond == "plain":
        return ["--gains-fixed", "10,0", *tk]
    if cond == "best_fixed":
        return ["--gains-fixed", f"{best['b']:g},{best['sigma']:g}", *tk]
    if cond == "sigma_path":
        return ["--policy", "sigma_path", *tk]
    return ["--policy", "schedule", *tk]


def run_online(args, table: GainTable, replays, off: dict, out: Path) -> dict:
    """One daemon-pair run per trace and condition (the task of --task, or the wall task for all);
    metrics from the MCAP logs with the same definitions (common.science.metrics)."""
    from app.pair import netns_possible, run_pair

    ok, why = netns_possible()
    mode = args.mode
    if mode == "auto":
        mode = "netns" if ok else "local"
    if mode == "netns" and not ok:
        raise UserError(f"--mode netns needs root and iproute2/iptables: {why}")
    task = args.task if args.task != "all" else "wall"
    note = (f"{mode}: daemons with the {task} task, trace replayed "
            + ("per direction on the veth by the injector (T = RTT/2)" if mode == "netns"
               else "by the in-process emulator at each receiver (no loss)"))
    print(f"online mode: {note}", file=sys.stderr)
    repeat = max(1, int(getattr(args, "repeat", 1)))
    reps: dict = {}
    jobs = [(r, rp, c) for r in range(repeat) for rp in replays for c in ONLINE]
    with Progress(len(jobs), "online", enabled=False if args.no_progress else None) as bar:
        for r, rp, cond in jobs:
            d = out / "runs" / rp.name / cond / (f"r{r + 1}" if repeat > 1 else "")
            d.mkdir(parents=True, exist_ok=True)
            csv = rp.write_csv(d / "replay.csv")
            reps.setdefault(rp.name, {}).setdefault(cond, []).append(
                _one_online(d, csv, rp, cond, off["best_fixed"], task, mode, args, run_pair))
            bar.update(1)
    runs = {name: {c: _mean_run(ms) for c, ms in conds.items()} for name, conds in reps.items()}
    per_trace = {}
    for name, conds in runs.items():
        ref = conds["plain"]
        for m in conds.values():
            good = m.get("ok") and ref.get("ok")
            m["cost"] = float(normalised_cost(m, ref, COST_KEYS)) if good else math.nan
        # the oracle needs the future: offline only
        conds["oracle"] = dict(off["per_trace"][name]["oracle"], note="offline (needs the future delay)")
        per_trace[name] = conds
    vol = [rp.name for rp in replays if is_volatile(rp)]
    st = [rp.name for rp in replays if not is_volatile(rp)]
    groups = {"volatile": summarise_conditions(per_trace, vol), "steady": summarise_conditions(per_trace, st)}
    return {"mode": mode, "note": note, "per_trace": per_trace, "conditions": summarise_conditions(per_trace),
            "groups": groups, "targets": targets(groups), "repeat": repeat,
            "sim_to_real": sim_to_real(reps, off, args.task)}


def _mean_run(ms: list[dict]) -> dict:
    """One (trace, condition)'s repeats as one run: metrics averaged, unstable if any was, ok if all were."""
    if len(ms) == 1:
        return dict(ms[0])
    out = dict(ms[0])
    out["ok"] = all(m.get("ok") for m in ms)
    out["unstable"] = any(m.get("unstable") for m in ms)
    for k in ("pos_rms", "F_rms", "xdot_rms", "F_err", "xdot_err", "drift", "generated"):
        vals = [m[k] for m in ms if m.get("ok") and isinstance(m.get(k), float)]
        out[k] = float(np.mean(vals)) if vals else math.nan
    return out


def sim_to_real(reps: dict, off: dict, task: str) -> dict:
    """How far the daemons on real sockets are from the simulator on the same trace and condition.

    ``gap``: the mean over the cost's metrics (pos_rms, F_rms, xdot_rms) of online / offline - 1 (the
    online value the mean over repeats); ``spread``: the mean over those metrics of (max - min) / mean over
    the repeats. Issue 10's targets: |gap| <= 10 % and spread <= 5 % on a quiet machine (20 % under the
    contention benchmark). Only a single task compares like with like (the online runs use one task)."""
    if task == "all":
        return {"note": "needs --task wall, free or cycle: the online runs use one task, the offline cost the mean "
                        "over three"}
    rows, gaps, spreads = {}, [], []
    for name, conds in reps.items():
        for cond, ms in conds.items():
            offm = off["per_trace"][name].get(cond, {})
            good = [m for m in ms if m.get("ok")]
            if not good or not offm:
                rows[f"{name}/{cond}"] = {"gap": None, "spread": None, "runs": len(ms), "ok": len(good)}
                continue
            ratio = [float(np.mean([m[k] for m in good])) / max(float(offm[k]), 1e-12) - 1.0 for k in COST_KEYS]
            gap = float(np.mean(ratio))
            spread = (float(np.mean([(max(m[k] for m in good) - min(m[k] for m in good))
                                     / max(float(np.mean([m[k] for m in good])), 1e-12) for k in COST_KEYS]))
                      if len(good) > 1 else None)
            per_metric = dict(zip(COST_KEYS, (round(x, 4) for x in ratio), strict=True))
            rows[f"{name}/{cond}"] = {"gap": round(gap, 4), "per_metric": per_metric,
                                      "spread": None if spread is None else round(spread, 4), "runs": len(ms),
                                      "ok": len(good)}
            gaps.append(abs(gap))
            if spread is not None:
                spreads.append(spread)
    return {"task": task, "per_run": rows, "max_abs_gap": max(gaps) if gaps else None,
            "max_spread": max(spreads) if spreads else None,
            "targets": {"gap_quiet": 0.10, "spread": 0.05, "gap_contention": 0.20}}


def _one_online(d: Path, csv: Path, rp, cond: str, best: dict, task: str, mode: str, args, run_pair) -> dict:
    from common.io.logmetrics import causal_error
    from common.io.mcaplog import read_log
    from probe.netem import NetemSpec

    spec = NetemSpec(trace=str(csv), loss=args.loss)
    lead_in = NetemSpec(delay_ms=float(rp.oneway_s[0] * 1e3), loss=args.loss)

    def start_replay(ctx) -> None:
        for inj in ctx.injectors:
            inj.set(spec)

    res = run_pair(d, Path(args.table), args.duration, mode=mode, step_to_ms=None, spec=lead_in,
                   emulate=f"trace:{csv},step={rp.step_s}s", extra_master=master_args(cond, best, task),
                   extra_slave=["--task", task], during=start_replay if mode == "netns" else None)
    m: dict = {"ok": False, "returncodes": res.returncodes}
    nan = {k: math.nan for k in ("pos_rms", "F_rms", "xdot_rms", "F_err", "xdot_err", "drift", "generated")}
    if res.t_up_ns is None:
        m.update(nan, unstable=True, error="link never came up: " + " | ".join(v[-300:] for v in res.stderr.values()))
        return m
    ms, ss = read_log(res.master_log).channels["/master/state"], read_log(res.slave_log).channels["/slave/state"]
    t_to = res.t_up_ns + int(args.duration * 1e9)

    def win(a):
        t = a["t_ns"].astype(np.int64)
        return a[(t >= res.t_up_ns) & (t <= t_to)]

    mw, sw = win(ms), win(ss)
    f, v, x = causal_error(mw, ss, "f"), causal_error(sw, ms, "xdot"), causal_error(sw, ms, "x")
    # the passivity observers logged by both ports: generated = the largest deficit of the balance
    gen = (float(max(0.0, -np.min(mw["balance"])) + max(0.0, -np.min(sw["balance"])))
           if len(mw) and len(sw) else math.nan)
    fmax = float(max(np.max(np.abs(mw["f"])), np.max(np.abs(sw["f"])))) if len(mw) else math.nan
    unstable = not math.isfinite(fmax) or fmax > 20 * float(np.max(np.abs(mw["f_h"]))) + 1.0

    def num(y):
        return math.nan if y is None else float(y)

    m.update({"ok": True, "pos_rms": num(x["rms"]), "F_rms": num(f["rms"]), "xdot_rms": num(v["rms"]),
              "F_err": num(f["max_abs"]), "xdot_err": num(v["max_abs"]),
              "drift": float(abs(sw["x"][-1] - mw["x"][-1])) if len(mw) and len(sw) else math.nan,
              "generated": gen, "unstable": bool(unstable), "b_range": [float(mw["b"].min()), float(mw["b"].max())],
              "sigma_max": float(mw["sigma"].max()), "logs": [str(res.master_log), str(res.slave_log)]})
    return m


# ------------------------------------------------------------------------------------- report

def _fmt(x, nd=4) -> str:
    if isinstance(x, bool):
        return str(x)
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{nd}g}"


def _table(conds: dict) -> list[str]:
    lines = ["| condition | cost (plain = 1) | pos_rms mm | F_rms N | ẋ_rms m/s | F_err N | unstable | traces won |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    if not conds:
        return lines + ["| (none) | | | | | | | |"]
    best = min(conds, key=lambda c: (conds[c]["unstable"], conds[c]["cost"]))
    for c in CONDITIONS:
        m = conds[c]
        name = f"**{c}**" if c == best else c
        lines.append(f"| {name} | {m['cost']:.4f} | {_fmt(m['pos_rms'] * 1e3)} | {_fmt(m['F_rms'])} | "
                     f"{_fmt(m['xdot_rms'])} | {_fmt(m['F_err'])} | {m['unstable']}/{m['runs']} | {m['wins']} |")
    return lines


def markdown(r: dict) -> str:
    bf = r["best_fixed"]
    out = [f"Table {r['table']} (objective {r['objective']['name']} v{r['objective']['version']}); task {r['task']}; "
           f"loss {r['loss']:g} per direction; {r['duration_s']:g} s per run; best fixed (b, σ) = "
           f"({bf['b']:g} N s/m, {bf['sigma']:g} 1/s), picked on these traces over the table's grid.", ""]
    out.append("Replays: " + "; ".join(
        f"{n}: {i['samples']} samples, one per {i['step_s'] * 1e3:.0f} ms, T {i['oneway_ms']['min']:.1f}-"
        f"{i['oneway_ms']['max']:.1f} ms{' (volatile)' if i['volatile'] else ''}" for n, i in r["replays"].items()))
    out.append("")
    sec = r.get("online") or r["offline"]
    for key in ("offline", "online"):
        if key not in r:
            continue
        s = r[key]
        title = "Offline (simulator)" if key == "offline" else f"Online ({s['note']})"
        out += [f"**{title}**, all {len(s['per_trace'])} traces:", "", *_table(s["conditions"]), ""]
        for g in ("volatile", "steady"):
            if s["groups"].get(g):
                out += [f"{title}, {g} paths:", "", *_table(s["groups"][g]), ""]
    s2r = (r.get("online") or {}).get("sim_to_real")
    if s2r and "per_run" in s2r:
        n = r["online"].get("repeat", 1)
        out += [f"**Sim-to-real** (task {s2r['task']}, {n} run(s) each): online / offline - 1, "
                "mean over pos_rms, F_rms, ẋ_rms; spread over the repeats (issue 10: |gap| <= 10 %, spread <= 5 % "
                "on a quiet machine)", "", "| trace/condition | gap | spread | runs ok |", "|---|---:|---:|---:|"]
        for k, v in s2r["per_run"].items():
            out.append(f"| {k} | {_fmt(v['gap'], 3)} | {_fmt(v['spread'], 3)} | {v['ok']}/{v['runs']} |")
        out += ["", f"Largest |gap| {_fmt(s2r['max_abs_gap'], 3)}, largest spread {_fmt(s2r['max_spread'], 3)}.", ""]
    elif s2r:
        out += [f"Sim-to-real: {s2r['note']}.", ""]
    out.append("Targets (issue 15): " + "; ".join(
        f"{k}: {'met' if v['ok'] else 'NOT met'} ({', '.join(f'{a}={_fmt(b, 3)}' for a, b in v.items() if a != 'ok')})"
        for k, v in sec["targets"].items()))
    return "\n".join(out) + "\n"


def plot(r: dict, replays, path: Path) -> None:
    """Cost per condition (offline, per group) and the first volatile trace's delay with its b and σ paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    off = r["offline"]
    fig, axes = plt.subplots(1, 3, figsize=(18, 4.6))
    x = np.arange(len(CONDITIONS))
    groups = [g for g in ("volatile", "steady") if off["groups"].get(g)] or []
    w = 0.8 / max(len(groups), 1)
    for i, g in enumerate(groups):
        axes[0].bar(x + i * w, [off["groups"][g][c]["cost"] for c in CONDITIONS], w, label=f"{g} paths")
    axes[0].axhline(1.0, color="k", lw=0.8)
    axes[0].set_xticks(x + w * (len(groups) - 1) / 2, [LABELS[c] for c in CONDITIONS], rotation=15, fontsize=8)
    axes[0].set_ylabel("cost (plain = 1)")
    axes[0].set_title("cost per condition, offline", fontsize=10)
    axes[0].legend(fontsize=8)
    rp = next((q for q in replays if is_volatile(q)), replays[0])
    t = np.arange(rp.oneway_s.size) * rp.step_s
    for ax, k, lab in ((axes[1], 1, "b (N s/m)"), (axes[2], 2, "σ (1/s)")):
        ax.plot(t, rp.oneway_s * 1e3, color="0.6", lw=1, label=f"T = RTT/2 ({rp.name})")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("one-way delay (ms)")
        ax.set_xlim(0, r["duration_s"])
        ax2 = ax.twinx()
        for cond, style in (("scheduled", "-"), ("oracle", "--"), ("sigma_path", ":")):
            sch = off["schedules"].get(f"{rp.name}/{cond}", [])
            if sch:
                ts = [a[0] for a in sch] + [r["duration_s"]]
                vs = [a[k] for a in sch] + [sch[-1][k]]
                ax2.step(ts, vs, where="post", ls=style, label=cond)
        bf = r["best_fixed"]["b" if k == 1 else "sigma"]
        ax2.axhline(bf, color="g", lw=0.8, label="best fixed")
        ax2.set_ylabel(lab)
        ax2.legend(fontsize=7, loc="upper right")
        ax.legend(fontsize=7, loc="upper left")
        ax.set_title(f"delay replay and scheduled {lab.split()[0]}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["add_arguments", "run"]
