"""``teleop experiment``: the headline experiment (see master.experiment).

    teleop experiment [--trace FILE...] [--loss P] [--duration S] [--offline] [--json] [--out DIR]
                      [--table T] [--step S|auto] [--offset N] [--mode auto|netns|local]

Always runs the offline comparison first (it names the best fixed sigma, cheaply, from the whole
grid); unless ``--offline`` it then runs the daemon pair once per trace and condition, in two network
namespaces with the trace replayed on the veth by the NFQUEUE injector when root, else on loopback
with the delay emulated in-process (no loss there), and compares the two rankings.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from common.cli import UserError, check_output
from common.progress import Progress
from common.units import duration_arg, loss_arg, nonneg
from master import DEFAULT_TABLE
from master.experiment import (
    CONDITIONS,
    PREDICTORS,
    ExperimentParams,
    compare_rankings,
    conditions_of,
    cost,
    load_replay,
    log_energy,
    ranking,
    replay_info,
    run_offline,
    summarise,
    verdict,
)
from master.table import SigmaTable, TableError

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TRACES = ("ripe-atlas/ripe-13746.csv", "ripe-atlas/ripe-11815.csv",
                  "5g-mmwave/mmWave_delay__ping-cloud-cmWave.txt")
LABELS = {"sigma0": "σ = 0", "best_fixed": "best fixed σ", "scheduled_ar24": "scheduled, AR(24)",
          "scheduled_default": "scheduled, default predictor"}


def rtt_dir() -> Path:
    """../shared/data/rtt from the repo root (one more level up when the repo is a worktree under wt/)."""
    for cand in (ROOT / ".." / "shared" / "data" / "rtt", ROOT / ".." / ".." / "shared" / "data" / "rtt"):
        if cand.is_dir():
            return cand.resolve()
    raise UserError("no --trace given and the default traces (../shared/data/rtt) are not present")


def default_traces() -> list[str]:
    base = rtt_dir()
    return [str(base / t) for t in DEFAULT_TRACES]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trace", nargs="+", metavar="FILE",
                   help="RTT traces (canonical CSV or ping output; default: 2 RIPE + 1 5G trace from "
                        "../shared/data/rtt)")
    p.add_argument("--loss", type=loss_arg(), default=0.02,
                   help="Bernoulli loss per direction: 0.02 or 2%% (default 2%%)")
    p.add_argument("--duration", type=duration_arg(allow_zero=False), default=20.0,
                   help="per run, e.g. 20s (default 20s)")
    p.add_argument("--offline", action="store_true", help="the simulator only (no daemons)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--out", default="experiment-out", help="directory for results.md/json, the PNG and logs")
    p.add_argument("--table", default=str(DEFAULT_TABLE),
                   help="sigma table JSON (default: the table shipped with the package, master/table_default.json)")
    p.add_argument("--step", default="auto",
                   help="replay step per trace sample, e.g. 250ms (default auto: the trace's interval "
                        "up to 1.5 s, else 250 ms, i.e. RIPE compressed 960x)")
    p.add_argument("--time-scale", type=nonneg(positive=True),
                   help="alternative to --step: trace seconds per replay second")
    p.add_argument("--offset", type=nonneg(int), default=0, help="first trace sample to replay (default 0)")
    p.add_argument("--rtt-scale", type=nonneg(positive=True), default=1.0,
                   help="multiply every RTT by this (a synthetic longer path; default 1 = as measured)")
    p.add_argument("--seed", type=nonneg(int), default=0, help="loss/probe randomness (default 0)")
    p.add_argument("--repeat", type=int, default=1,
                   help="online: run every condition this many times (means reported, spread in cost_runs)")
    p.add_argument("--mode", choices=("auto", "netns", "local"), default="auto",
                   help="online: netns (root) or local (loopback, emulated delay); default auto")
    p.add_argument("--plot", metavar="PNG", help="where to draw the figure (default OUT/experiment.png)")
    p.add_argument("--no-plot", action="store_true", help="no PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _step(args) -> float | None:
    if args.step in (None, "auto"):
        return None
    from common.channel import parse_duration

    try:
        s = parse_duration(args.step)
    except ValueError as e:
        raise UserError(f"--step: {e}") from None
    if not s > 0:
        raise UserError("--step must be > 0")
    return s


def run(args: argparse.Namespace) -> int:
    if args.plot and not args.no_plot:
        check_output(args.plot, "--plot")
    if not (0 <= args.loss < 1):
        raise UserError("--loss must be in [0, 1)")
    if not (1 <= args.repeat <= 20):
        raise UserError("--repeat must be in 1..20")
    if not (0 < args.duration <= 3600):
        raise UserError("--duration must be in (0, 3600] s")
    try:
        table = SigmaTable.load(args.table)
    except TableError as e:
        raise UserError(f"sigma table refused: {e}") from None
    traces = args.trace or default_traces()
    step = _step(args)
    replays = []
    for t in traces:
        try:
            s = step
            if args.time_scale is not None:
                if not args.time_scale > 0:
                    raise UserError("--time-scale must be > 0")
                probe = load_replay(t, 1.0, 1.0)
                s = probe.interval_s / args.time_scale
            replays.append(load_replay(t, args.duration, s, args.offset, args.rtt_scale))
        except UserError:
            raise
        except (ValueError, OSError) as e:
            raise UserError(f"trace {t}: {e}") from None
    names = [r.name for r in replays]
    if len(set(names)) != len(names):
        raise UserError(f"traces must have distinct file names, got {names}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    params = ExperimentParams(duration_s=args.duration, loss=args.loss, seed=args.seed)
    n_off = len(replays) * (len(table.sigmas) + 2) * int(round(args.duration / params.base.dt))
    t0 = time.monotonic()
    with Progress(n_off, "offline", enabled=False if args.no_progress else None) as bar:
        off = run_offline(table, replays, params, progress=bar.update)
    off_pt = conditions_of(off["per_trace"])
    result = {"command": " ".join(["teleop", "experiment", *sys.argv[2:]]) if sys.argv[1:2] == ["experiment"]
              else None,
              "table": str(args.table), "rtt_scale": args.rtt_scale, "loss": args.loss, "duration_s": args.duration,
              "best_fixed_sigma": off["best_fixed_sigma"], "best_fixed_costs": off["best_fixed_costs"],
              "replays": {r.name: replay_info(r) for r in replays},
              "offline": {"conditions": summarise(table, off_pt), "per_trace": off_pt,
                          "schedules": off["schedules"], "seconds": time.monotonic() - t0}}
    if args.offline:
        result["conditions"], result["per_trace"] = result["offline"]["conditions"], off_pt
        result["mode"] = "offline"
    else:
        t1 = time.monotonic()
        on = run_online(args, table, replays, off["best_fixed_sigma"], out, off_pt)
        result["online"] = {"conditions": summarise(table, on["per_trace"]), "per_trace": on["per_trace"],
                            "mode": on["mode"], "note": on["note"], "seconds": time.monotonic() - t1}
        result["conditions"], result["per_trace"] = result["online"]["conditions"], on["per_trace"]
        result["mode"] = on["mode"]
        result["repeat"] = on["repeat"]
        result["rankings"] = compare_rankings(result["offline"]["conditions"], result["online"]["conditions"])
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

def master_args(cond: str, best_fixed: float) -> list[str]:
    if cond == "sigma0":
        return ["--sigma-fixed", "0"]
    if cond == "best_fixed":
        return ["--sigma-fixed", f"{best_fixed:g}"]
    return ["--predictor", PREDICTORS[cond]]


def run_online(args, table: SigmaTable, replays, best_fixed: float, out: Path, off_pt: dict) -> dict:
    """One daemon-pair run per trace and condition; metrics from the MCAP logs."""
    from common.mcaplog import read_log
    from common.pair import netns_possible, run_pair

    ok, why = netns_possible()
    mode = args.mode
    if mode == "auto":
        mode = "netns" if ok else "local"
    if mode == "netns" and not ok:
        raise UserError(f"--mode netns needs root and iproute2/iptables: {why}")
    if mode == "netns":
        note = ("netns: daemons in two network namespaces, trace replayed per direction on the veth by the "
                f"NFQUEUE injector (T = RTT/2), loss {args.loss:g} per direction, UDP-echo probes at 20 Hz")
    else:
        note = (f"local ({why or 'requested'}): both daemons on loopback, trace delay emulated in-process at "
                "each receiver, no loss injected, predictor fed by in-band RTT")
    print(f"online mode: {note}", file=sys.stderr)
    runs: dict = {}
    k = args.repeat
    # repeat-major order, so slow drifts of the machine's load spread over all conditions
    jobs = [(i, rp, c) for i in range(k) for rp in replays for c in CONDITIONS]
    with Progress(len(jobs), "online", enabled=False if args.no_progress else None) as bar:
        for i, rp, cond in jobs:
            d = out / "runs" / rp.name / cond / (f"rep{i}" if k > 1 else "")
            d.mkdir(parents=True, exist_ok=True)
            csv = rp.write_csv(d / "replay.csv")
            m = _one_online(d, csv, rp, cond, best_fixed, mode, args, read_log, run_pair)
            runs.setdefault(rp.name, {}).setdefault(cond, []).append(m)
            bar.update(1)
    per_trace = {name: {c: merge_runs(rs) for c, rs in conds.items()} for name, conds in runs.items()}
    for name, conds in per_trace.items():
        ref = conds["sigma0"]
        for c, m in conds.items():
            ok = m.get("ok") and ref.get("ok")
            m["cost"] = cost(table, m["F_rms"], m["xdot_rms"], m["F_err"], m["xdot_err"], ref) if ok else math.nan
            # each run against the mean sigma0 run: the run-to-run spread of the cost
            m["cost_runs"] = [cost(table, r["F_rms"], r["xdot_rms"], r["F_err"], r["xdot_err"], ref)
                              for r in runs[name][c] if r.get("ok")] if ref.get("ok") else []
    return {"mode": mode, "note": note, "per_trace": per_trace, "repeat": k}


def merge_runs(rs: list[dict]) -> dict:
    """Repeats of one condition: numbers averaged over the runs that worked, ``unstable`` counts
    unstable runs (a run that failed counts as unstable), the single runs kept under ``runs``."""
    good = [r for r in rs if r.get("ok")]
    if len(rs) == 1:
        m = dict(rs[0])
        m["unstable"] = int(bool(m["unstable"]))
        m["runs"] = 1
        return m
    m = {"ok": bool(good), "runs": len(rs), "unstable": sum(int(bool(r["unstable"])) for r in rs)}
    for key in ("F_err", "xdot_err", "F_rms", "xdot_rms", "energy_generated", "sigma_mean", "sigma_max"):
        m[key] = float(np.mean([r[key] for r in good])) if good else math.nan
    m["sigma_series"] = good[0].get("sigma_series", []) if good else []
    m["single_runs"] = [{k: v for k, v in r.items() if k != "sigma_series"} for r in rs]
    return m


def _one_online(d: Path, csv: Path, rp, cond: str, best_fixed: float, mode: str, args, read_log, run_pair) -> dict:
    from common.cli_log import causal_error
    from probe.netem import NetemSpec

    spec = NetemSpec(trace=str(csv), loss=args.loss)
    # Until both daemons report the link up the link holds the replay's first sample; then the
    # replay starts from its beginning, so it begins with teleoperation as it does offline at t = 0
    # (the operator starts at the master's first packet, a few ms before that).
    lead_in = NetemSpec(delay_ms=float(rp.oneway_s[0] * 1e3), loss=args.loss)

    def start_replay(ctx) -> None:
        for inj in ctx.injectors:
            inj.set(spec)

    res = run_pair(d, Path(args.table), args.duration, mode=mode, step_to_ms=None, spec=lead_in,
                   emulate=f"trace:{csv},step={rp.step_s}s", extra_master=master_args(cond, best_fixed),
                   during=start_replay if mode == "netns" else None)
    m: dict = {"ok": False, "returncodes": res.returncodes, "injector": res.injector}
    if res.t_up_ns is None:
        m["error"] = "link never came up: " + " | ".join(v[-300:] for v in res.stderr.values())
        for k in ("F_err", "xdot_err", "F_rms", "xdot_rms", "energy_generated", "sigma_mean"):
            m[k] = math.nan
        m["unstable"] = True
        return m
    ml, sl = read_log(res.master_log), read_log(res.slave_log)
    ms, ss = ml["/master/state"], sl["/slave/state"]
    t_to = res.t_up_ns + int(args.duration * 1e9)
    e = log_energy(ms, ss, t_from_ns=res.t_up_ns, t_to_ns=t_to)
    bad, why = verdict(e)

    def in_window(a):
        t = a["t_ns"].astype(np.int64)
        return (t >= res.t_up_ns) & (t <= t_to)

    win = in_window(ms)
    # eqs. (6)-(7) as `teleop log metrics` aligns them, over the same window as the energy (each
    # receiver tick in the window against the peer's tick that sent the packet it held)
    f = causal_error(ms[win], ss, "F")
    v = causal_error(ss[in_window(ss)], ms, "xdot")
    def num(x):
        return math.nan if x is None else float(x)

    m.update({"ok": True, "F_err": num(f["max_abs"]), "xdot_err": num(v["max_abs"]), "F_rms": num(f["rms"]),
              "xdot_rms": num(v["rms"]), "energy_generated": e["energy_generated"],
              "energy_through": e["energy_through"], "unstable": bad, "verdict": why,
              "sigma_mean": float(np.mean(ms["sigma"][win])) if win.any() else math.nan,
              "sigma_max": float(np.max(ms["sigma"][win])) if win.any() else math.nan,
              "master_ticks": int(win.sum()), "logs": [str(res.master_log), str(res.slave_log)]})
    # sigma in force at the master, every 50 ms of the window (for the figure)
    tw = (ms["t_ns"][win].astype(np.int64) - res.t_up_ns) / 1e9
    sw = ms["sigma"][win]
    m["sigma_series"] = [[round(float(a), 3), float(b)] for a, b in zip(tw[::50], sw[::50])]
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
    lines = ["| condition | F_err N (mean of max) | F_rms N | ẋ_err m/s | ẋ_rms m/s | unstable | energy generated J "
             "| mean σ | cost (vs σ=0) | traces won |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    best = min(conds, key=lambda c: (conds[c]["unstable"], conds[c]["cost"]))
    for c in CONDITIONS:
        m = conds[c]
        name = f"**{c}**" if c == best else c
        lines.append(f"| {name} | {_fmt(m['F_err'])} | {_fmt(m['F_rms'])} | {_fmt(m['xdot_err'])} | "
                     f"{_fmt(m['xdot_rms'])} | {m['unstable']}/{m['runs']} | {_fmt(m['energy_generated'])} | "
                     f"{_fmt(m['sigma_mean'], 3)} | {m['cost']:.4f} | {m['wins']} |")
    return lines


def _per_trace(pt: dict) -> list[str]:
    lines = ["| trace | " + " | ".join(CONDITIONS) + " |", "|---|" + "---:|" * len(CONDITIONS)]
    for t, conds in pt.items():
        cells = []
        for c in CONDITIONS:
            m = conds[c]
            flag = f" ({int(m['unstable'])} unstable)" if m.get("unstable") else ""
            cr = m.get("cost_runs") or []
            spread = f" [{min(cr):.3f}-{max(cr):.3f}]" if len(cr) > 1 else ""
            cells.append(f"{_fmt(m['F_rms'])} / {_fmt(m['xdot_rms'])} / {m['cost']:.4f}{spread}{flag}")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return lines


def markdown(r: dict) -> str:
    out = [f"Table {r['table']}; loss {r['loss']:g} per direction; {r['duration_s']:g} s per run; "
           f"best fixed σ = {r['best_fixed_sigma']:g} 1/s (picked offline over the table's grid).", ""]
    out.append("Replays: " + "; ".join(
        f"{n}: {i['samples']} samples, one per {i['step_s'] * 1e3:.0f} ms ({i['compression']:.3g}x compressed), "
        f"T {i['oneway_ms']['min']:.1f}-{i['oneway_ms']['max']:.1f} ms"
        for n, i in r["replays"].items()))
    out.append("")
    spread_note = " [single runs' min-max]" if r.get("repeat", 1) > 1 else ""
    for key in ("offline", "online"):
        if key not in r:
            continue
        sec = r[key]
        title = "Offline (simulator)" if key == "offline" else f"Online ({sec['note']})"
        out += [f"**{title}**, overall over {len(sec['per_trace'])} traces:", "", *_table(sec["conditions"]), "",
                f"Per trace, F_rms N / ẋ_rms m/s / cost{spread_note if key == 'online' else ''}:", "",
                *_per_trace(sec["per_trace"]), ""]
    if "rankings" in r:
        rk = r["rankings"]
        out.append(f"Ranking offline: {rk['ranking_a_text']}; online: {rk['ranking_b_text']}. "
                   f"Pairwise (costs within {rk['tolerance'] * 100:g} % tie): "
                   f"{'agree' if rk['agree'] else 'DISAGREE'}; "
                   f"opposite: {rk['disagreeing_pairs'] or 'none'}; "
                   f"tied in one mode only: {rk['tied_in_one'] or 'none'}; "
                   f"ordered the same way in both: {rk['ordered_in_both'] or 'none'}"
                   + (" (so the agreement is vacuous)." if not rk["ordered_in_both"] else "."))
    return "\n".join(out) + "\n"


def plot(r: dict, replays, path: Path) -> None:
    """Errors and cost per condition (offline and online), and the first trace's delay and sigma(t)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = [k for k in ("offline", "online") if k in r]
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.4))
    x = np.arange(len(CONDITIONS))
    w = 0.8 / len(modes)
    for i, mkey in enumerate(modes):
        conds = r[mkey]["conditions"]
        for ax, k in ((axes[0], "F_rms"), (axes[1], "xdot_rms"), (axes[2], "cost")):
            ax.bar(x + i * w, [conds[c][k] for c in CONDITIONS], w, label=mkey)
    for ax, title in ((axes[0], "F_rms (N), mean over traces"), (axes[1], "ẋ_rms (m/s), mean over traces"),
                      (axes[2], "cost vs σ = 0 (table objective), mean")):
        ax.set_xticks(x + w * (len(modes) - 1) / 2, [LABELS[c] for c in CONDITIONS], rotation=15, fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
    lo = min(r[k]["conditions"][c]["cost"] for k in modes for c in CONDITIONS)
    hi = max(r[k]["conditions"][c]["cost"] for k in modes for c in CONDITIONS)
    axes[2].set_ylim(max(0.0, lo - 0.1), hi + 0.05)
    ax = axes[3]
    rp = replays[0]
    t = np.arange(rp.oneway_s.size) * rp.step_s
    ax.step(t, rp.oneway_s * 1e3, where="post", color="k", label=f"T = RTT/2 ({rp.name})")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("one-way delay (ms)")
    ax.set_xlim(0, r["duration_s"])
    ax2 = ax.twinx()
    top = r["best_fixed_sigma"]
    for cond, style in (("scheduled_ar24", "--"), ("scheduled_default", ":")):
        sch = r["offline"]["schedules"].get(f"{rp.name}/{cond}", [])
        ts = [0.0] + [a for a, _ in sch] + [r["duration_s"]]
        ss = [0.0] + [b for _, b in sch] + [sch[-1][1] if sch else 0.0]
        ax2.step(ts, ss, where="post", ls=style, label=f"σ offline, {cond}")
        top = max(top, max(ss))
        if "online" in r:
            ser = r["online"]["per_trace"][rp.name][cond].get("sigma_series") or []
            if ser:
                ax2.plot([a for a, _ in ser], [b for _, b in ser], lw=0.8, alpha=0.7, label=f"σ online, {cond}")
                top = max(top, max(b for _, b in ser))
    ax2.axhline(r["best_fixed_sigma"], color="g", lw=0.8, label="best fixed σ")
    ax2.set_ylabel("σ (1/s)")
    ax2.set_ylim(-0.05 * max(top, 1.0), 1.1 * max(top, 1.0))
    ax.set_title("delay replay and scheduled σ", fontsize=10)
    ax2.legend(fontsize=7, loc="upper right")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["add_arguments", "run", "ranking"]
