"""``teleop log``: inspect MCAP logs (info, export, plot, metrics). Works on truncated/killed files.

- ``info FILE|DIR... [--json]``: what ``ros2 bag info`` shows (files, size, storage, duration, start/end
  dates, message count, compression, per topic type/count/serialization) plus our rates, loop timing, drops
  by reason, the clock estimate, attachments and metadata. A directory means every ``*.mcap`` under it.
  ``summary`` is the old name of ``info``.
- ``export FILE --csv DIR``: one CSV per channel, events as JSON lines; attachments as files.
- ``--pieces`` (export, plot, metrics): a log that rotated (``NAME.1.mcap``, ``NAME.2.mcap``, ..., then
  ``NAME.mcap``) is read as one, joining the earlier pieces of the same run (not an earlier run's files).
- ``plot FILE [SLAVE] --out PNG``: positions, forces, waves, sigma and delays over time (units on every axis,
  safe/resume marked); with a master and a slave log, both hosts on the master's time axis.
- ``metrics MASTER.mcap SLAVE.mcap [--json]``: the force and velocity errors of eqs. (6)-(7) across the two
  hosts, aligned causally through packet sequence numbers (no clock needed): for each master tick holding
  slave packet k, F_m(t) - F_s(slave tick that sent k); for each slave tick holding master packet j,
  xdot_s(t) - xdot_m(master tick that sent j). Ticks before the first packet are skipped. Plus the two hosts'
  clock offset (from the packets' stamps in the two logs, NTP style, with drift; cross-checked with the
  daemons' own ``/net/clock`` estimates), the one-way delays it implies, and how far the wall clocks differ.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import math
from pathlib import Path

import numpy as np

from common.errors import UserError
from common.io import logschema
from common.io.mcaplog import LogData, read_log, read_run
from common.io.plotting import robust_ylim

NON_DROP = ("t_ns", "rx_ok", "tx", "log_dropped")
_WALL_MIN_NS = 946_684_800 * 10**9  # 2000-01-01: log_times below this are a monotonic clock (older files)
# events drawn on every plot: safe state entered (red) and left (green)
SAFE_KINDS = ("safe", "safe_state", "watchdog", "peer_bye", "peer_gone")
RESUME_KINDS = ("resume", "peer_alive")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="log_cmd", metavar="ACTION", required=True)
    for name in ("info", "summary"):
        p = sub.add_parser(name, help="what `ros2 bag info` shows plus rates, loop timing, drops, clock, "
                           "attachments (files or directories; truncated files too)" if name == "info"
                           else "the old name of `info`")
        p.add_argument("paths", nargs="+", type=Path, metavar="FILE|DIR")
        p.add_argument("--json", action="store_true", help="machine-readable output")
    pieces_help = ("also read the earlier pieces of the same run (NAME.N.mcap, written when the log rotated: "
                   "run.log_max_s/log_max_mb) before each FILE, as one log")
    p = sub.add_parser("export", help="write every channel as CSV (events as JSON lines, attachments as files)")
    p.add_argument("file", type=Path)
    p.add_argument("--csv", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument("--pieces", action="store_true", help=pieces_help)
    p = sub.add_parser("plot", help="plot state, sigma and delays to a PNG (two logs: both hosts aligned)")
    p.add_argument("file", type=Path)
    p.add_argument("slave", type=Path, nargs="?", help="the slave's log of the same run (optional)")
    p.add_argument("--out", type=Path, required=True, metavar="PNG")
    p.add_argument("--pieces", action="store_true", help=pieces_help)
    p = sub.add_parser("recover", help="write a valid, indexed copy of a log cut off by a crash (SIGKILL, power "
                       "loss): every intact record, readable by the standard mcap readers and Foxglove")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, help="where to write it (default FILE.recovered.mcap; never overwritten)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p = sub.add_parser("metrics", help="force/velocity errors (eqs. 6-7), clock offset and one-way delays "
                       "from a master and a slave log")
    p.add_argument("master", type=Path)
    p.add_argument("slave", type=Path)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--pieces", action="store_true", help=pieces_help)


def _reader(args: argparse.Namespace):
    return read_run if getattr(args, "pieces", False) else read_log


def run(args: argparse.Namespace) -> int:
    if args.log_cmd in ("info", "summary"):
        files = expand_paths(args.paths)
        infos = [summarise_log(read_log(f)) for f in files]
        if args.json:
            print(json.dumps(infos[0] if len(infos) == 1 and not args.paths[0].is_dir() else
                             {"files": infos, "total": totals(infos)}, indent=1))
        else:
            print("\n\n".join(format_summary(s) for s in infos))
            if len(infos) > 1:
                t = totals(infos)
                print(f"\n{t['files']} files, {_size(t['size_bytes'])}, {t['messages']} messages"
                      + (f", {t['truncated']} truncated" if t["truncated"] else ""))
        return 0
    if args.log_cmd == "export":
        files = export_csv(_reader(args)(args.file), args.csv)
        print(f"wrote {len(files)} files to {args.csv}")
        return 0
    if args.log_cmd == "plot":
        _check_png(args.out)
        d = _reader(args)(args.file)
        if args.slave is not None:
            plot_pair(d, _reader(args)(args.slave), args.out)
        else:
            plot(d, args.out)
        print(f"wrote {args.out}")
        return 0
    if args.log_cmd == "recover":
        from common.io.mcaplog import recover

        out = args.out or args.file.with_name(args.file.stem + ".recovered.mcap")
        r = recover(args.file, out)
        if args.json:
            print(json.dumps(r, indent=1))
        else:
            print(f"{r['out']}: {r['messages']} messages on {r['channels']} channels, {r['attachments']} "
                  f"attachments, {r['metadata']} metadata records"
                  + (f"; the source ended in a broken record ({r['stopped_at']})" if r["stopped_at"] else ""))
        return 0
    if args.log_cmd == "metrics":
        m = metrics(_reader(args)(args.master), _reader(args)(args.slave))
        print(json.dumps(m, indent=1) if args.json else format_metrics(m))
        return 0
    raise UserError(f"unknown action {args.log_cmd}")


def expand_paths(paths: list[Path]) -> list[Path]:
    """Files as given; a directory -> its ``*.mcap`` files (recursively, sorted). Refuses what does not exist."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.mcap") if q.is_file())
            if not found:
                raise UserError(f"{p}: no .mcap files in this directory")
            out += found
        elif p.exists():
            out.append(p)
        else:
            raise UserError(f"no such log file or directory: {p}")
    return out


def _check_png(out: Path) -> None:
    if out.suffix.lower() != ".png":
        raise UserError(f"{out}: the plot is a PNG; give a path ending in .png")
    if out.is_dir():
        raise UserError(f"{out}: is a directory")


# -- info -------------------------------------------------------------------------------------------------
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


def chunk_stats(path: Path) -> dict:
    """Compression of the chunks (without decompressing), read up to a break in a truncated file."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    comp: dict[str, int] = {}
    n, unc, stored = 0, 0, 0
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False, emit_chunks=True).records:
                if isinstance(rec, Chunk):
                    c = rec.compression or "none"
                    comp[c] = comp.get(c, 0) + 1
                    n += 1
                    unc += rec.uncompressed_size
                    stored += len(rec.data)
        except Exception:  # noqa: BLE001 -- truncated: count what was readable
            pass
    return {"chunks": n, "compression": comp, "uncompressed_bytes": unc, "compressed_bytes": stored}


def _iso(ns: int | None) -> str | None:
    if ns is None or ns < _WALL_MIN_NS:
        return None
    return _dt.datetime.fromtimestamp(ns / 1e9, _dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def summarise_log(d: LogData) -> dict:
    chans = {}
    t_min, t_max, total = None, None, 0
    for topic in sorted(set(d.channels) | ({"/events"} if "/events" in d.encodings else set())):
        lt = d.log_times.get(topic, np.zeros(0, np.int64))
        n = len(d.events) if topic == "/events" else len(d.channels[topic])
        total += n
        enc = d.encodings.get(topic, ("", ""))
        info = {"schema": d.schemas.get(topic, ""), "count": n, "serialization": enc[0], "schema_encoding": enc[1]}
        if len(lt):
            t0, t1 = int(lt.min()), int(lt.max())
            t_min = t0 if t_min is None else min(t_min, t0)
            t_max = t1 if t_max is None else max(t_max, t1)
            info["duration_s"] = (t1 - t0) / 1e9
            info["rate_hz"] = (len(lt) - 1) / ((t1 - t0) / 1e9) if t1 > t0 else None
        if topic == "/events":
            kinds: dict[str, int] = {}
            for e in d.events:
                kinds[str(e.get("kind"))] = kinds.get(str(e.get("kind")), 0) + 1
            info["kinds"] = kinds
        chans[topic] = info
    total += sum(d.other.values())
    wall = t_min is not None and t_min >= _WALL_MIN_NS
    size = d.path.stat().st_size if d.path.exists() else 0
    out = {"file": str(d.path), "size_bytes": size, "storage": "mcap", **d.header,
           "truncated": d.truncated, "error": d.error,
           "duration_s": (t_max - t_min) / 1e9 if t_min is not None else 0.0,
           "start_ns": t_min, "end_ns": t_max, "start": _iso(t_min) if wall else None,
           "end": _iso(t_max) if wall else None,
           "clock": "wall" if wall else ("monotonic (file from before log_time was the wall clock)"
                                         if t_min is not None else None),
           "messages": total, **chunk_stats(d.path), "channels": chans,
           "attachments": [{"name": a["name"], "media_type": a["media_type"], "size_bytes": len(a["data"])}
                           for a in d.attachments],
           "metadata": {k: v for k, v in d.metadata.items() if k != "config"}}
    if "config" in d.metadata:
        out["metadata"]["config"] = f"{len(d.metadata['config'])} keys (teleop log export writes them)"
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
    ck = d.channels.get(logschema.NET_CLOCK)
    if ck is not None and len(ck) and ck["valid"].any():
        v = ck[ck["valid"] == 1]
        best = v[int(np.argmin(v["rtt_ns"]))]
        out["peer_clock"] = {"offset_ms": float(best["offset_ns"]) / 1e6,
                             "uncertainty_ms": float(best["uncertainty_ns"]) / 1e6,
                             "estimates": int(len(v))}
    if d.other:
        out["undecoded"] = d.other
    return _clean(out)


def totals(infos: list[dict]) -> dict:
    return {"files": len(infos), "size_bytes": sum(i["size_bytes"] for i in infos),
            "messages": sum(i["messages"] for i in infos), "truncated": sum(bool(i["truncated"]) for i in infos)}


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def format_summary(s: dict) -> str:
    def row(k, v):
        return f"{k + ':':<19}{v}"

    lines = [row("Files", s["file"]), row("Bag size", _size(s["size_bytes"])), row("Storage id", s["storage"]),
             row("Duration", f"{s['duration_s']:.3f} s")]
    for k, key in (("Start", "start"), ("End", "end")):
        ns = s.get(f"{key}_ns")
        if s.get(key):
            lines.append(row(k, f"{s[key]} ({ns / 1e9:.3f})"))
        elif ns is not None:
            lines.append(row(k, f"{ns / 1e9:.3f} s on a monotonic clock (no date in this older file)"))
    lines.append(row("Messages", s["messages"]))
    comp = ", ".join(f"{k} x{v}" for k, v in s["compression"].items()) or "none"
    lines.append(row("Compression", f"{comp} ({s['chunks']} chunks, {_size(s['uncompressed_bytes'])} "
                                    f"uncompressed -> {_size(s['compressed_bytes'])})"))
    if s["truncated"]:
        lines.append(row("TRUNCATED", f"read up to the break ({s['error']}); `teleop log recover FILE` writes "
                                      "a finished copy the standard readers open"))
    lines.append("Topic information:")
    w = max((len(t) for t in s["channels"]), default=10)
    for topic, c in s["channels"].items():
        rate = c.get("rate_hz")
        rate_s = f"{rate:8.1f} Hz" if isinstance(rate, (int, float)) else f"{'-':>8}   "
        extra = "  " + ", ".join(f"{k}={v}" for k, v in c["kinds"].items()) if c.get("kinds") else ""
        lines.append(f"  {topic:<{w}} | Count: {c['count']:>7} | {rate_s} | {c['serialization'] or '-'}"
                     f"/{c['schema_encoding'] or '-'} | Type: {c['schema']}{extra}")
    if s["attachments"]:
        lines.append(row("Attachments", ", ".join(f"{a['name']} ({a['media_type']}, {_size(a['size_bytes'])})"
                                                 for a in s["attachments"])))
    if s["metadata"]:
        run = s["metadata"].get("run", {})
        lines.append(row("Metadata", ", ".join(s["metadata"]) + (
            f"  [{', '.join(f'{k}={v}' for k, v in run.items() if k != 'table_sha256')}]" if run else "")))
    if "loop" in s:
        lp = s["loop"]
        lines.append(row("Loop", ", ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}"
                                           for k, v in lp.items())))
    if "net" in s:
        lines.append(row("Net", ", ".join(f"{k}={v}" for k, v in s["net"].items())))
        nz = {k: v for k, v in s["drops"].items() if v}
        lines.append(row("Drops", ", ".join(f"{k}={v}" for k, v in nz.items()) if nz else "none"))
    if "peer_clock" in s:
        pc = s["peer_clock"]
        lines.append(row("Peer clock", f"offset {pc['offset_ms']:+.3f} ms +- {pc['uncertainty_ms']:.3f} ms "
                                       f"(peer monotonic minus ours; {pc['estimates']} estimates)"))
    return "\n".join(lines)


# -- export -----------------------------------------------------------------------------------------------
def export_csv(d: LogData, out_dir: Path) -> list[Path]:
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--csv {out_dir}: exists and is not a directory")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--csv {out_dir}: cannot create the directory ({e.strerror})") from None
    files = []
    try:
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
        if d.metadata:
            p = out_dir / "metadata.json"
            p.write_text(json.dumps(d.metadata, indent=1))
            files.append(p)
        for a in d.attachments:
            p = out_dir / ("attachment_" + Path(a["name"]).name)
            p.write_bytes(a["data"])
            files.append(p)
    except OSError as e:
        raise UserError(f"--csv {out_dir}: cannot write {e.filename or ''} ({e.strerror})") from None
    return files


# -- plot -------------------------------------------------------------------------------------------------
def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UserError("plots need matplotlib: pip install 'waveteleop[plot]'") from None
    return plt


def _field(arr: np.ndarray, name: str):
    """A column by today's name or its legacy spelling (None if neither)."""
    fl = arr.dtype.fields or {}
    for n in (name, *(old for old, new in logschema.LEGACY.items() if new == name)):
        if n in fl:
            return arr[n]
    return None


def _label(topic: str, name: str, what: str = "") -> str:
    u = logschema.unit(topic, name)
    return f"{what or name} [{u}]" if u else (what or name)


def _markers(ax_list, events: list[dict], t_ref: int, shift_ns: int = 0, label: bool = True) -> None:
    first = {"safe": label, "resume": label}
    for e in events:
        k, t = e.get("kind"), e.get("t_ns")
        if t is None:
            continue
        x = (t - shift_ns - t_ref) / 1e9
        for kind, kinds, color in (("safe", SAFE_KINDS, "tab:red"), ("resume", RESUME_KINDS, "tab:green")):
            if k in kinds:
                for i, ax in enumerate(ax_list):
                    ax.axvline(x, color=color, lw=0.8, alpha=0.6, ls="--",
                               label=(f"{kind} ({k})" if first[kind] and i == 0 else None))
                first[kind] = False


def _finish(fig, axes, out: Path, title: str) -> None:
    plt = _plt()
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=7, frameon=False)
    axes[-1].set_xlabel("time since the first tick [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    except OSError as e:
        raise UserError(f"cannot write {out}: {e.strerror}") from None
    finally:
        plt.close(fig)


def _state_panels(s: np.ndarray, topic: str, t: np.ndarray, tag: str = "") -> list:
    f_names = ("f", "f_h") if topic == "/master/state" else ("f", "f_env")
    out = [("position [m]", [(t, _field(s, "x"), f"x{tag}")]),
           ("velocity [m/s]", [(t, _field(s, "xdot"), f"xdot{tag}")]),
           ("force [N]", [(t, _field(s, k), f"{k}{tag}") for k in f_names]),
           ("wave [sqrt(W)]", [(t, _field(s, k), f"{k}{tag}") for k in ("wave_out", "wave_in", "wave_used")]),
           ("sigma [1/s], Delta [sqrt(W) s]", [(t, _field(s, k), f"{k}{tag}") for k in ("sigma", "delta")])]
    return [(title, [x for x in series if x[1] is not None]) for title, series in out]


def plot(d: LogData, out: Path) -> None:
    plt = _plt()
    state_topic = next((t for t in ("/master/state", "/slave/state") if t in d.channels), None)
    panels = []
    if state_topic is not None and len(d.channels[state_topic]):
        s = d.channels[state_topic]
        t_ref = int(s["t_ns"][0])
        t = (s["t_ns"].astype(np.int64) - t_ref) / 1e9
        panels += _state_panels(s, state_topic, t)
    else:
        t_ref = min((int(a["t_ns"][0]) for a in d.channels.values() if len(a) and "t_ns" in a.dtype.names),
                    default=0)
    dl = d.channels.get("/master/delay")
    if dl is not None and len(dl):
        t = (dl["t_ns"].astype(np.int64) - t_ref) / 1e9
        panels.append(("delay [ms]", [(t, dl[k], k) for k in ("rtt_ms", "inband_rtt_ms", "forecast_oneway_ms")
                                      if k in dl.dtype.names]))
    pr = d.channels.get("/probe/rtt")
    if pr is not None and len(pr) and not (dl is not None and len(dl)):
        tp = (pr["t_ns"].astype(np.int64) - t_ref) / 1e9
        panels.append(("probe RTT [ms]", [(tp, pr["rtt_ms"], "rtt_ms")]))
    panels = [p for p in panels if p[1]]
    if not panels:
        raise UserError(f"{d.path}: nothing to plot (no state, delay or probe channel)")
    fig, axes = _panels(plt, panels, robust=("delay", "probe"))
    _markers(axes, d.events, t_ref)
    _finish(fig, axes, out, d.path.name + ("  [TRUNCATED]" if d.truncated else ""))


def _panels(plt, panels: list, robust: tuple[str, ...]):
    """One axis per (ylabel, [(t, y, label), ...]) panel on a shared time axis; panels whose label starts
    with one of ``robust`` get a y range that ignores outliers (delay spikes)."""
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(11, 1.9 * len(panels) + 1), squeeze=False)
    axes = list(axes[:, 0])
    for ax, (ylabel, series) in zip(axes, panels, strict=True):
        for t, y, label in series:
            if np.ndim(y) == 2:  # a multi-DOF field: one line per axis, labelled as Foxglove paths are (x[0])
                for i in range(y.shape[1]):
                    ax.plot(t, y[:, i], lw=0.8, label=f"{label}[{i}]")
            else:
                ax.plot(t, y, lw=0.8, label=label)
        ax.set_ylabel(ylabel, fontsize=8)
        if ylabel.startswith(robust):
            robust_ylim(ax, *[y for _, y, _ in series])
    return fig, axes


def plot_pair(master: LogData, slave: LogData, out: Path) -> None:
    """Both hosts on the master's monotonic time axis (slave stamps shifted by the estimated clock offset)."""
    plt = _plt()
    m, s = _states(master, slave)
    off = clock_offset(m, s)
    shift = (off["offset_ns_at"](s["t_ns"].astype(np.int64) - off["offset_ns"]).astype(np.int64) if off["valid"]
             else np.zeros(len(s), np.int64))
    t_ref = int(m["t_ns"][0])
    tm = (m["t_ns"].astype(np.int64) - t_ref) / 1e9
    ts = (s["t_ns"].astype(np.int64) - shift - t_ref) / 1e9
    panels = [("position [m]", [(tm, _field(m, "x"), "x master"), (ts, _field(s, "x"), "x slave")]),
              ("velocity [m/s]", [(tm, _field(m, "xdot"), "xdot master"), (ts, _field(s, "xdot"), "xdot slave")]),
              ("force [N]", [(tm, _field(m, "f"), "f master (reflected)"), (tm, _field(m, "f_h"), "f_h operator"),
                             (ts, _field(s, "f"), "f slave (PD)"), (ts, _field(s, "f_env"), "f_env wall")]),
              ("sigma [1/s]", [(tm, _field(m, "sigma"), "sigma master"), (ts, _field(s, "sigma"), "sigma slave")])]
    if off["valid"]:
        ow = one_way(m, s, off)
        panels.append(("one-way delay [ms]", [((ow["m2s_t"] - t_ref) / 1e9, ow["m2s_ms"], "master -> slave"),
                                              ((ow["s2m_t"] - t_ref) / 1e9, ow["s2m_ms"], "slave -> master")]))
    panels = [(t, [x for x in ser if x[1] is not None]) for t, ser in panels]
    fig, axes = _panels(plt, panels, robust=("one-way",))
    _markers(axes, master.events, t_ref)
    if off["valid"]:
        _markers(axes, slave.events, t_ref, int(off["offset_ns"]), label=False)
    how = (f"slave clock offset {off['offset_ns'] / 1e6:+.3f} ms +- {off['uncertainty_ns'] / 1e6:.3f} ms "
           f"({off['source']})" if off["valid"] else "no clock offset estimate: slave not shifted")
    _finish(fig, axes, out, f"{master.path.name} + {slave.path.name}: {how}")


# -- clock alignment between the two hosts ----------------------------------------------------------------
def _first_holds(rx: np.ndarray) -> np.ndarray:
    """Rows where a new peer packet was first held (its arrival tick)."""
    held = held_rows(rx)
    ps = rx["peer_seq"].astype(np.int64)
    new = np.ones(len(rx), bool)
    new[1:] = ps[1:] != ps[:-1]
    return held & new & (rx["peer_send_ns"] > 0)


def _one_way_raw(rx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(receiver time, receiver time - sender's stamp) for each packet at its first held tick: the one-way
    delay plus the tick's wait minus the clock offset (sender clock minus receiver clock)."""
    k = _first_holds(rx)
    t = rx["t_ns"][k].astype(np.int64)
    return t, t - rx["peer_send_ns"][k].astype(np.int64)


def clock_offset(m: np.ndarray, s: np.ndarray, windows: int = 8) -> dict:
    """The slave's monotonic clock minus the master's, from both logs' packet stamps (NTP's assumption:
    the fastest packets took equally long each way). In each of up to ``windows`` time windows the minima
    of the two directions' raw one-way samples give an offset, a line through them gives the drift.
    ``uncertainty_ns``: half the smallest sum of the two minima (the fastest round trip), as NTP's bound."""
    tm, a = _one_way_raw(m)  # a = d_s2m - theta   (theta = slave - master)
    ts, b = _one_way_raw(s)  # b = d_m2s + theta   (on the slave clock)
    out = {"valid": False, "source": "packets"}
    if len(a) < 2 or len(b) < 2:
        return out
    # the two monotonic clocks may differ by hours (boot times): a first estimate from the global minima
    # puts the slave's stamps on the master's axis for the windowing
    ts = ts - (int(b.min()) - int(a.min())) // 2
    lo, hi = min(tm.min(), ts.min()), max(tm.max(), ts.max())
    edges = np.linspace(lo, hi + 1, windows + 1)
    mids, thetas, rtts = [], [], []
    for i in range(windows):
        ia = (tm >= edges[i]) & (tm < edges[i + 1])
        ib = (ts >= edges[i]) & (ts < edges[i + 1])
        if ia.sum() and ib.sum():
            ma, mb = a[ia].min(), b[ib].min()
            mids.append((edges[i] + edges[i + 1]) / 2)
            thetas.append((mb - ma) / 2)
            rtts.append(ma + mb)
    if not thetas:
        return out
    mids_a, th = np.asarray(mids, float), np.asarray(thetas, float)
    drift = 0.0
    if len(th) >= 4:
        # a drift is kept only if the line explains the windows' offsets beyond their scatter (3 standard
        # errors) and is a crystal's (< 200 ppm): over a 10 s run a few ms of queueing asymmetry between
        # windows would otherwise read as hundreds of ppm
        x = mids_a - mids_a[0]
        slope, icpt = np.polyfit(x, th, 1)
        resid = th - (slope * x + icpt)
        se = math.sqrt(float(np.sum(resid ** 2)) / (len(th) - 2) / max(float(np.sum((x - x.mean()) ** 2)), 1e-30))
        if abs(slope) > 3 * se and abs(slope) < 200e-6:
            drift = float(slope)
    t0 = float(mids_a[0])
    base = float(np.median(th - drift * (mids_a - t0)))
    best_rtt = float(min(rtts))
    out.update(valid=True, offset_ns=base + drift * (float(np.median(mids_a)) - t0), drift_ppm=drift * 1e6,
               uncertainty_ns=max(best_rtt, 0.0) / 2, windows=len(th),
               offset_ns_at=lambda t: base + drift * (np.asarray(t, float) - t0))
    return out


def one_way(m: np.ndarray, s: np.ndarray, off: dict) -> dict:
    """Per packet one-way delays (ms, arrival tick - send stamp on one clock) in both directions."""
    tm, a = _one_way_raw(m)
    ts, b = _one_way_raw(s)
    theta_m = off["offset_ns_at"](tm)
    theta_s = off["offset_ns_at"](ts - off["offset_ns"])  # the drift line runs on the master's clock
    return {"s2m_t": tm, "s2m_ms": (a + theta_m) / 1e6, "m2s_t": ts - theta_s, "m2s_ms": (b - theta_s) / 1e6}


def _net_clock(d: LogData) -> dict | None:
    ck = d.channels.get(logschema.NET_CLOCK)
    if ck is None or not len(ck) or not ck["valid"].any():
        return None
    v = ck[ck["valid"] == 1]
    best = v[int(np.argmin(v["rtt_ns"]))]
    return {"offset_ns": int(best["offset_ns"]), "uncertainty_ns": int(best["uncertainty_ns"]), "rows": int(len(v))}


def _stats_ms(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    if not len(x):
        return {"n": 0, "p50": None, "p95": None, "max": None, "min": None}
    return {"n": int(len(x)), "min": float(x.min()), "p50": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "max": float(x.max())}


# -- metrics (eqs. 6-7) -----------------------------------------------------------------------------------
from common.io.logmetrics import causal_error, held_rows  # noqa: E402  (re-exported: `teleop log metrics` and tests)


def _states(master: LogData, slave: LogData) -> tuple[np.ndarray, np.ndarray]:
    for d, t in ((master, "/master/state"), (slave, "/slave/state")):
        if t not in d.channels or not len(d.channels[t]):
            other = "/slave/state" if t == "/master/state" else "/master/state"
            hint = " (the two files are swapped: master first)" if other in d.channels else ""
            raise UserError(f"{d.path}: no {t} messages{hint}")
    return master["/master/state"], slave["/slave/state"]


def metrics(master: LogData, slave: LogData) -> dict:
    m, s = _states(master, slave)
    try:
        f = causal_error(m, s, "f")
        v = causal_error(s, m, "xdot")
        x = causal_error(s, m, "x")  # position tracking |x_s(t) - x_m(t - T(t))|
    except ValueError as e:
        raise UserError(str(e)) from None
    clock: dict = {"valid": False}
    off = clock_offset(m, s)
    if off["valid"]:
        ow = one_way(m, s, off)
        clock = {"valid": True, "source": "packet stamps in both logs", "slave_minus_master_ms": off["offset_ns"] / 1e6,
                 "uncertainty_ms": off["uncertainty_ns"] / 1e6, "drift_ppm": off["drift_ppm"],
                 "windows": off["windows"],
                 "one_way_ms": {"master_to_slave": _stats_ms(ow["m2s_ms"]), "slave_to_master": _stats_ms(ow["s2m_ms"])}}
    # the daemons' own running estimates (ClockSync on /net/clock), if the logs have them
    nm, ns = _net_clock(master), _net_clock(slave)
    if nm is not None:
        clock["master_estimate_ms"] = {"offset": nm["offset_ns"] / 1e6, "uncertainty": nm["uncertainty_ns"] / 1e6}
    if ns is not None:  # the slave estimates master minus slave
        clock["slave_estimate_ms"] = {"offset": -ns["offset_ns"] / 1e6, "uncertainty": ns["uncertainty_ns"] / 1e6}
    # wall clocks: log_time = t_ns + W on each host, so wall_s - wall_m = theta + W_s - W_m at one instant
    wm, ws = master.wall_offset_ns, slave.wall_offset_ns
    if clock.get("valid") and wm is not None and ws is not None:
        clock["wall_clock_difference_ms"] = (off["offset_ns"] + ws - wm) / 1e6
    return _clean({"master": str(master.path), "slave": str(slave.path),
                   "truncated": {"master": master.truncated, "slave": slave.truncated},
                   "F_err": f["max_abs"], "F_rms": f["rms"], "xdot_err": v["max_abs"], "xdot_rms": v["rms"],
                   "pos_err": x["max_abs"], "pos_rms": x["rms"],
                   "force": f, "velocity": v, "position": x, "clock": clock})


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
             f"{v['unmatched']} unmatched)",
             f"position tracking: max |x_s - x_m| = {g(r.get('pos_err'))} m, rms = {g(r.get('pos_rms'))} m "
             "(each slave tick against the master tick that sent the packet it held)"]
    c = r.get("clock", {})
    if c.get("valid"):
        lines.append(f"clocks: slave monotonic - master monotonic = {c['slave_minus_master_ms']:+.3f} ms "
                     f"+- {c['uncertainty_ms']:.3f} ms, drift {c['drift_ppm']:+.1f} ppm (from the packet stamps)")
        for who in ("master", "slave"):
            e = c.get(f"{who}_estimate_ms")
            if e:
                lines.append(f"        the {who}'s own estimate (/net/clock): {e['offset']:+.3f} ms +- "
                             f"{e['uncertainty']:.3f} ms")
        for k, name in (("master_to_slave", "master -> slave"), ("slave_to_master", "slave -> master")):
            o = c["one_way_ms"][k]
            if o["n"]:
                lines.append(f"one-way {name}: p50 {o['p50']:.3f} ms, p95 {o['p95']:.3f} ms, max {o['max']:.3f} ms "
                             f"({o['n']} packets; includes the wait for the receiving tick)")
        if "wall_clock_difference_ms" in c:
            lines.append(f"wall clocks: slave host - master host = {c['wall_clock_difference_ms']:+.3f} ms "
                         "(what log_time alignment alone would be off by)")
    else:
        lines.append("clocks: no offset estimate (too few packets in one of the logs)")
    for side, tr in r["truncated"].items():
        if tr:
            lines.append(f"note: the {side} log is truncated (read up to the break)")
    return "\n".join(lines)
