"""Soak: run the real daemon pair in two network namespaces for a long time and measure how their memory
grows, whether the log dropped anything and whether the watchdog tripped. Not a test (it runs for
minutes to hours); run it by hand, as root, in the background:

    .venv/bin/python -m tests.integration.soak --minutes 60 --out runs/soak-1h [--rotate-s 600] \
        [-- EXTRA DAEMON ARGS]

Every ``--every`` seconds it samples VmRSS of both daemon processes (``/proc/PID/status``; ``ip netns exec``
execs the daemon, so the Popen pid is the daemon itself) and of their helper processes (log writer, echo
responder, prober: ``/proc/PID/task/PID/children``), each summarised on its own. At the end it writes
``OUT/soak.json``: the samples, per daemon the RSS slope (MB/min, a least-squares line over the samples after
``--warmup`` s), the growth from the end of the warm-up to the end, the log pieces and their sizes, the log's
drop counter (``log_dropped`` on the last ``/net/counters`` row) and the safe/stall events after the link came
up.
Prints one JSON line with the summary.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tests.integration import faultlib as fl


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def children(pid: int) -> dict[str, int]:
    """The daemon's helper processes by what they are (``writer``, ``echo``, ``prober``): their pids."""
    out: dict[str, int] = {}
    try:
        kids = [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return out
    for c in kids:
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        kinds = (("logproc", "writer"), ("udpecho", "echo"), ("sidecar", "prober"))
        name = next((n for k, n in kinds if k in cmd), f"child{c}")
        out[name] = c
    return out


def slope_mb_per_min(ts: np.ndarray, mb: np.ndarray) -> float:
    if len(ts) < 3:
        return float("nan")
    return float(np.polyfit(ts / 60.0, mb, 1)[0])


def pieces(log: Path) -> list[Path]:
    """The log pieces of ``log`` in the order they were written: ``STEM.N.mcap`` by N, then ``STEM.mcap``."""
    def number(p: Path) -> int | None:
        mid = p.name[len(log.stem) + 1: -len(log.suffix)]
        return int(mid) if mid.isdigit() else None

    done = sorted((p for p in log.parent.glob(f"{log.stem}.*{log.suffix}") if number(p) is not None), key=number)
    return done + ([log] if log.exists() else [])


def log_report(log: Path, role: str, t_up_ns: int | None) -> dict:
    from mcap.reader import make_reader

    out: dict = {"pieces": [], "log_dropped": None, "safe_events": 0, "stall_events": 0, "messages": 0}
    for p in pieces(log):
        entry = {"file": p.name, "bytes": p.stat().st_size}
        try:
            with open(p, "rb") as fh:
                r = make_reader(fh)
                summ = r.get_summary()
                entry["messages"] = summ.statistics.message_count if summ and summ.statistics else None
                for _s, _ch, msg in r.iter_messages(topics=["/events"]):
                    ev = json.loads(msg.data)
                    if t_up_ns is not None and ev.get("t_ns", 0) < t_up_ns:
                        continue
                    out["safe_events"] += ev.get("kind") == "safe"
                    out["stall_events"] += ev.get("kind") == "stall"
        except Exception as e:  # noqa: BLE001 -- report what could not be read
            entry["error"] = f"{type(e).__name__}: {e}"
        out["messages"] += entry.get("messages") or 0
        out["pieces"].append(entry)
    last = pieces(log)[-1:] or []
    if last:
        from common.io.mcaplog import read_log

        d = read_log(last[0])
        nc = d.channels.get("/net/counters")
        if nc is not None and len(nc):
            out["log_dropped"] = int(nc["log_dropped"][-1])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--every", type=float, default=10.0, help="RSS sample period, s")
    ap.add_argument("--warmup", type=float, default=60.0, help="s after link-up left out of the slope")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--rotate-s", help="run.log_max_s for both daemons (e.g. 600s; default: the daemons' own)")
    ap.add_argument("extra", nargs="*", help="after --: extra arguments for both daemons")
    a = ap.parse_args()
    from app.pair import run_pair

    a.out.mkdir(parents=True, exist_ok=True)
    table = fl.write_table(a.out / "table.json")
    samples: list[dict] = []

    def sample(ctx):
        t0 = time.monotonic()
        end = t0 + a.minutes * 60.0
        while time.monotonic() < end:
            row = {"t_s": time.monotonic() - t0}
            for role in ("master", "slave"):
                p = getattr(ctx, role)
                row[role] = rss_mb(p.pid) if p.poll() is None else None
                if row[role] is not None:  # its helper processes (the log writer, the echo, the prober)
                    for name, c in children(p.pid).items():
                        row[f"{role}.{name}"] = rss_mb(c)
            samples.append(row)
            with open(a.out / "samples.jsonl", "a") as fh:
                fh.write(json.dumps(row) + "\n")
            if any(row[r] is None for r in ("master", "slave")):
                break
            time.sleep(max(0.0, min(a.every, end - time.monotonic())))

    extra = list(a.extra)
    if a.rotate_s:
        extra += ["--log-max-s", a.rotate_s]
    res = run_pair(a.out / "run", table, a.minutes * 60.0 + 1.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0,
                   mode="netns", during=sample, extra_master=extra, extra_slave=extra)
    summary: dict = {"minutes": a.minutes, "returncodes": res.returncodes, "extra": extra, "daemons": {}}
    def rss_summary(key: str) -> dict:
        ts = np.array([s["t_s"] for s in samples if s.get(key) is not None])
        mb = np.array([s[key] for s in samples if s.get(key) is not None])
        keep = ts >= a.warmup
        return {"rss_first_mb": float(mb[0]) if len(mb) else None, "rss_last_mb": float(mb[-1]) if len(mb) else None,
                "slope_mb_per_min": slope_mb_per_min(ts[keep], mb[keep]),
                "growth_after_warmup_mb": float(mb[keep][-1] - mb[keep][0]) if keep.sum() >= 2 else None,
                "max_mb": float(mb.max()) if len(mb) else None}

    for role, log in (("master", res.master_log), ("slave", res.slave_log)):
        d = rss_summary(role)
        helpers = sorted({k for s in samples for k in s if k.startswith(role + ".")})
        d["helpers"] = {k.split(".", 1)[1]: rss_summary(k) for k in helpers}
        d.update(log_report(log, role, res.t_up_ns))
        summary["daemons"][role] = d
    (a.out / "soak.json").write_text(json.dumps({"summary": summary, "samples": samples}, indent=1))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
