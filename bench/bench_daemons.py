"""Both daemons and the prober at 1 kHz on this machine, with the bare-loop floor measured in the same run.

As root: two network namespaces, 20 ms one-way delay injected on the link, UDP-echo probing at 20 Hz,
SCHED_FIFO (what `teleop demo` does); otherwise loopback with emulated delay. Prints per daemon the
miss rate (ticks run a period or more late, plus skipped), p50/p99/max lateness and its CPU share, then
the same for a bare sleep+spin loop run alone just before, as the floor; ratio = daemon p99 / floor p99.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from app.pair import run_pair
from bench.bench_loop import bare_spin
from common.io.mcaplog import read_log

DURATION = float(os.environ.get("BENCH_DAEMON_S", "10"))


def main() -> int:
    floor = bare_spin()
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as d:
        res = run_pair(Path(d) / "run", root / "master" / "table_default.json", DURATION, delay_ms=20,
                       step_to_ms=None, jitter_frac=0.1)
        if res.returncodes != {"master": 0, "slave": 0}:
            print(f"daemon pair failed: {res.returncodes}")
            return 1
        print(f"mode {res.mode}: {DURATION:g} s of teleoperation, 20 ms one-way, probe "
              f"{'udp 20 Hz' if res.mode == 'netns' else 'in-band'}")
        print(f"bare sleep+spin floor (alone): miss {100 * floor['miss']:.2f} %, p50 {floor['p50']:.0f} us, "
              f"p99 {floor['p99']:.0f} us, max {floor['max']:.0f} us")
        for role, path in (("master", res.master_log), ("slave", res.slave_log)):
            log = read_log(path)
            stop = [e for e in log.events if e.get("kind") == "stop"][-1]
            lp, cpu = stop["loop"], stop.get("cpu", {})
            st = log.channels[f"/{role}/state"]
            sel = st["t_ns"].astype(np.int64) >= (res.t_up_ns or 0)
            span = (int(st["t_ns"][sel][-1]) - int(st["t_ns"][sel][0])) / 1e9
            miss = (lp.get("late", 0) + lp["overruns"]) / max(lp["ticks"] + lp["overruns"], 1)
            print(f"{role}: {sel.sum()} ticks in {span:.2f} s ({sel.sum() / span:.1f} Hz), miss {100 * miss:.2f} %, "
                  f"p50 {lp['p50_us']:.0f} us, p99 {lp['p99_us']:.0f} us, max {lp['max_us']:.0f} us, "
                  f"CPU {100 * cpu.get('cpu_fraction', float('nan')):.0f} % of a core; "
                  f"p99 vs floor {lp['p99_us'] / max(floor['p99'], 1e-9):.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
