"""``teleop log``: inspect MCAP logs (summary, export, plot, metrics). Works on truncated/killed files.

- ``summary FILE [--json]``: channels, message counts, rates, duration, loop timing, drops by reason.
- ``export FILE --csv DIR``: one CSV per channel, events as JSON lines.
- ``plot FILE --out PNG``: positions, forces, waves, sigma and delays over time.
- ``metrics MASTER.mcap SLAVE.mcap [--json]``: the force and velocity errors of eqs. (6)-(7) across the two
  hosts, aligned causally through packet sequence numbers (no clock synchronisation needed): for each
  master tick holding slave packet k, F_m(t) - F_s(slave tick that sent k); for each slave tick holding
  master packet j, xdot_s(t) - xdot_m(master tick that sent j). Ticks before the first packet are skipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from common import logschema
from common.cli import UserError
from common.mcaplog import LogData, read_log

NON_DROP = ("t_ns", "rx_ok", "tx", "log_dropped")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="log_cmd", metavar="ACTION", required=True)
    p = sub.add_parser("summary", help="channels, counts, rates, loop timing, drops (truncated files too)")
    p.add_argument("file", type=Path)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p = sub.add_parser("export", help="write every channel as CSV (events as JSON lines)")
    p.add_argument("file", type=Path)
    p.add_argument("--csv", type=Path, required=True, metavar="DIR", help="output directory")
    p = sub.add_parser("plot", help="plot state, sigma and delays to a PNG")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, required=True, metavar="PNG")
    p = sub.add_parser("metrics", help="force/velocity errors (eqs. 6-7) from a master and a slave log")
    p.add_argument("master", type=Path)
    p.add_argument("slave", type=Path)
    p.add_argument("--json", action="store_true", help="machine-readable output")


def run(args: argparse.Namespace) -> int:
    if args.log_cmd == "summary":
        s = summarize(read_log(args.file))
        print(json.dumps(s, indent=1) if args.json else format_summary(s))
        return 0
    if args.log_cmd == "export":
        files = export_csv(read_log(args.file), args.csv)
        print(f"wrote {len(files)} files to {args.csv}")
        return 0
    if args.log_cmd == "plot":
        plot(read_log(args.file), args.out)
        print(f"wrote {args.out}")
        return 0
    if args.log_cmd == "metrics":
        m = metrics(read_log(args.master), read_log(args.slave))
        print(json.dumps(m, indent=1) if args.json else format_metrics(m))
        return 0
    raise UserError(f"unknown action {args.log_cmd}")


# -- summary ----------------------------------------------------------------------------------------------
def _clean(x):
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def summarize(d: LogData) -> dict:
    chans = {}
    t_min, t_max = None, None
    for topic, arr in sorted(d.channels.items()):
        lt = d.log_times.get(topic, np.zeros(0, np.int64))
        n = len(arr)
        info = {"schema": d.schemas.get(topic, ""), "count": n}
        if n:
            t0, t1 = int(lt.min()), int(lt.max())
            t_min = t0 if t_min is None else min(t_min, t0)
            t_max = t1 if t_max is None else max(t_max, t1)
            info["duration_s"] = (t1 - t0) / 1e9
            info["rate_hz"] = (n - 1) / ((t1 - t0) / 1e9) if t1 > t0 else None
        chans[topic] = info
    if d.events:
        ts = [e.get("t_ns", 0) for e in d.events]
        t_min = min(ts) if t_min is None else min(t_min, min(ts))
        t_max = max(ts) if t_max is None else max(t_max, max(ts))
    kinds: dict[str, int] = {}
    for e in d.events:
        kinds[str(e.get("kind"))] = kinds.get(str(e.get("kind")), 0) + 1
    chans["/events"] = {"schema": "json", "count": len(d.events), "kinds": kinds}
    out = {"file": str(d.path), "truncated": d.truncated, "error": d.error,
           "duration_s": (t_max - t_min) / 1e9 if t_min is not None else 0.0, "channels": chans}
    lt = d.channels.get(logschema.LOOP_TIMING)
    if lt is not None and len(lt):
        last = lt[-1]
        out["loop"] = {k: last[k].item() for k in lt.dtype.names if k != "t_ns"}
        out["loop"]["worst_p99_us"] = float(lt["p99_us"].max()) if "p99_us" in lt.dtype.names else None
        out["loop"]["worst_max_us"] = float(lt["max_us"].max()) if "max_us" in lt.dtype.names else None
    nc = d.channels.get(logschema.NET_COUNTERS)
    if nc is not None and len(nc):
        last = nc[-1]
        out["net"] = {k: int(last[k]) for k in nc.dtype.names if k in ("rx_ok", "tx", "log_dropped")}
        out["drops"] = {k: int(last[k]) for k in nc.dtype.names if k not in NON_DROP}
    if d.other:
        out["undecoded"] = d.other
    return _clean(out)


def format_summary(s: dict) -> str:
    lines = [f"{s['file']}: {s['duration_s']:.3f} s"]
    if s["truncated"]:
        lines.append(f"  TRUNCATED: read up to the break ({s['error']})")
    lines.append(f"  {'channel':<18} {'count':>8} {'rate Hz':>9}  schema")
    for topic, c in s["channels"].items():
        rate = c.get("rate_hz")
        rate_s = f"{rate:9.1f}" if isinstance(rate, (int, float)) else f"{'-':>9}"
        extra = "  " + ", ".join(f"{k}={v}" for k, v in c["kinds"].items()) if c.get("kinds") else ""
        lines.append(f"  {topic:<18} {c['count']:>8} {rate_s}  {c['schema']}{extra}")
    if "loop" in s:
        lp = s["loop"]
        lines.append("  loop: " + ", ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}"
                                           for k, v in lp.items()))
    if "net" in s:
        lines.append("  net: " + ", ".join(f"{k}={v}" for k, v in s["net"].items()))
        nz = {k: v for k, v in s["drops"].items() if v}
        lines.append("  drops: " + (", ".join(f"{k}={v}" for k, v in nz.items()) if nz else "none"))
    return "\n".join(lines)


# -- export -----------------------------------------------------------------------------------------------
def export_csv(d: LogData, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for topic, arr in d.channels.items():
        p = out_dir / (topic.strip("/").replace("/", "_") + ".csv")
        with p.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(arr.dtype.names)
            for r in arr.tolist():
                w.writerow([repr(v) if isinstance(v, float) else v for v in r])
        files.append(p)
    p = out_dir / "events.jsonl"
    p.write_text("".join(json.dumps(e) + "\n" for e in d.events))
    files.append(p)
    return files


# -- plot -------------------------------------------------------------------------------------------------
def plot(d: LogData, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state_topic = next((t for t in ("/master/state", "/slave/state") if t in d.channels), None)
    panels = []
    if state_topic is not None and len(d.channels[state_topic]):
        s = d.channels[state_topic]
        t = (s["t_ns"].astype(np.int64) - int(s["t_ns"][0])) / 1e9
        panels.append(("position", [(t, s[k], k) for k in ("x",) if k in s.dtype.names]))
        panels.append(("velocity", [(t, s[k], k) for k in ("xdot",) if k in s.dtype.names]))
        panels.append(("force", [(t, s[k], k) for k in ("F", "F_h", "F_env") if k in s.dtype.names]))
        waves = ("wave_out", "wave_in", "wave_used")
        panels.append(("waves", [(t, s[k], k) for k in waves if k in s.dtype.names]))
        panels.append(("sigma / delta", [(t, s[k], k) for k in ("sigma", "delta") if k in s.dtype.names]))
        t_ref = int(s["t_ns"][0])
    else:
        t_ref = min((int(a["t_ns"][0]) for a in d.channels.values() if len(a) and "t_ns" in a.dtype.names),
                    default=0)
    dl = d.channels.get("/master/delay")
    if dl is not None and len(dl):
        t = (dl["t_ns"].astype(np.int64) - t_ref) / 1e9
        delays = ("rtt_ms", "inband_rtt_ms", "forecast_oneway_ms")
        panels.append(("delay (ms)", [(t, dl[k], k) for k in delays if k in dl.dtype.names]))
    pr = d.channels.get("/probe/rtt")
    if pr is not None and len(pr) and not (dl is not None and len(dl)):
        tp = (pr["t_ns"].astype(np.int64) - t_ref) / 1e9
        panels.append(("probe rtt (ms)", [(tp, pr["rtt_ms"], "rtt_ms")]))
    panels = [p for p in panels if p[1]]
    if not panels:
        raise UserError(f"{d.path}: nothing to plot (no state, delay or probe channel)")
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(10, 2.0 * len(panels) + 1), squeeze=False)
    for ax, (title, series) in zip(axes[:, 0], panels, strict=True):
        for t, y, label in series:
            ax.plot(t, y, lw=0.8, label=label)
        ax.set_ylabel(title)
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    title = d.path.name + ("  [TRUNCATED]" if d.truncated else "")
    fig.suptitle(title)
    for e in d.events:
        if e.get("kind") in ("safe_state", "watchdog", "sigma_zero", "peer_lost"):
            for ax in axes[:, 0]:
                ax.axvline((e["t_ns"] - t_ref) / 1e9, color="r", lw=0.5, alpha=0.5)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


# -- metrics (eqs. 6-7) -----------------------------------------------------------------------------------
def _held(arr: np.ndarray) -> np.ndarray:
    """Rows that held a peer packet this tick."""
    names = arr.dtype.names
    if "has_peer" in names:
        return arr["has_peer"].astype(bool)
    return arr["peer_send_ns"] > 0


def causal_error(rx: np.ndarray, tx: np.ndarray, field: str) -> dict:
    """For each ``rx`` tick holding a packet from ``tx``: rx[field] - tx[field] at the tick that sent it."""
    for a, n in ((rx, "receiver"), (tx, "sender")):
        missing = {"seq", "peer_seq", field} - set(a.dtype.names or ())
        if missing:
            raise UserError(f"{n} state lacks fields {sorted(missing)}")
    held = _held(rx)
    seqs = tx["seq"].astype(np.uint64)
    order = np.argsort(seqs, kind="stable")
    sorted_seqs = seqs[order]
    want = rx["peer_seq"][held].astype(np.uint64)
    pos = np.searchsorted(sorted_seqs, want)
    pos_c = np.minimum(pos, len(sorted_seqs) - 1) if len(sorted_seqs) else pos
    found = (pos < len(sorted_seqs)) & (sorted_seqs[pos_c] == want) if len(sorted_seqs) else np.zeros(0, bool)
    rx_vals = rx[field][held][found].astype(float)
    tx_vals = tx[field][order[pos_c[found]]].astype(float) if len(sorted_seqs) else np.zeros(0)
    err = rx_vals - tx_vals
    out = {"ticks": int(len(rx)), "held": int(held.sum()), "matched": int(found.sum()),
           "unmatched": int(held.sum() - found.sum())}
    if len(err):
        out.update(max_abs=float(np.max(np.abs(err))), rms=float(np.sqrt(np.mean(err ** 2))),
                   mean=float(np.mean(err)))
    else:
        out.update(max_abs=None, rms=None, mean=None)
    return out


def metrics(master: LogData, slave: LogData) -> dict:
    for d, t in ((master, "/master/state"), (slave, "/slave/state")):
        if t not in d.channels or not len(d.channels[t]):
            raise UserError(f"{d.path}: no {t} messages")
    m, s = master["/master/state"], slave["/slave/state"]
    f = causal_error(m, s, "F")
    v = causal_error(s, m, "xdot")
    return _clean({"master": str(master.path), "slave": str(slave.path),
                   "truncated": {"master": master.truncated, "slave": slave.truncated},
                   "F_err": f["max_abs"], "F_rms": f["rms"], "xdot_err": v["max_abs"], "xdot_rms": v["rms"],
                   "force": f, "velocity": v})


def format_metrics(r: dict) -> str:
    def g(x):
        return "n/a" if x is None else f"{x:.6g}"

    f, v = r["force"], r["velocity"]
    lines = [f"force error    (eq. 6): max |F_m - F_s| = {g(r['F_err'])} N, rms = {g(r['F_rms'])} N "
             f"({f['matched']} master ticks matched, {f['ticks'] - f['held']} before any packet, "
             f"{f['unmatched']} unmatched)",
             f"velocity error (eq. 7): max |xd_s - xd_m| = {g(r['xdot_err'])} m/s, "
             f"rms = {g(r['xdot_rms'])} m/s "
             f"({v['matched']} slave ticks matched, {v['ticks'] - v['held']} before any packet, "
             f"{v['unmatched']} unmatched)"]
    for side, tr in r["truncated"].items():
        if tr:
            lines.append(f"note: the {side} log is truncated (read up to the break)")
    return "\n".join(lines)
