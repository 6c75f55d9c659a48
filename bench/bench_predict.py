"""Per-update cost of every rolling RTT predictor: ``update`` + ``forecast(1)`` + ``forecast_upper(0.95)``,
what the master daemon does per probe result. Fed a synthetic volatile path (cellular bufferbloat
bursts at 20 Hz, with losses) and, when the shared traces are present, a real 5G trace; process CPU
time, best of interleaved rounds; the ratio is against the ``last`` predictor (the cheapest possible
predictor, same interface, same run). Target (issue 14): the default predictor <= 20 us per update.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench import ratio

ROUNDS = 3
TARGET_US = 20.0


def _traces() -> list[tuple[str, np.ndarray]]:
    from probe.synthetic import synthetic_trace

    out = [("synthetic cellular 20 Hz", synthetic_trace("cellular", 150.0, 0.05, seed=1).rtt_ms)]
    root = Path(__file__).resolve().parents[1]
    for base in (root / ".." / "shared", root / ".." / ".." / "shared"):
        f = base / "data" / "rtt" / "5g-mmwave" / "mmWave_delay__ping-cloud-cmWave.txt"
        if f.is_file():
            from common.wire.trace import load_trace

            out.append(("5G cloud-cmWave", load_trace(f).rtt_ms))
            break
    return out


def _cost_us(name: str, x: np.ndarray) -> float:
    from probe.predictors import make_predictor

    p = make_predictor(name)
    up, fc, fu = p.update, p.forecast, p.forecast_upper
    t0 = time.process_time_ns()
    for v in x:
        up(v)
        fc(1)
        fu(0.95)
    return (time.process_time_ns() - t0) / x.size / 1e3


def main() -> int:
    from probe.predictors import DEFAULT_PREDICTOR, PREDICTOR_NAMES

    rc = 0
    for label, x in _traces():
        best = {n: np.inf for n in PREDICTOR_NAMES}
        for _ in range(ROUNDS):
            for n in PREDICTOR_NAMES:
                best[n] = min(best[n], _cost_us(n, x))
        base = best["last"]
        cells = ", ".join(f"{n} {best[n]:.1f} ({ratio(best[n], base)})" for n in PREDICTOR_NAMES)
        d = best[DEFAULT_PREDICTOR]
        status = "met" if d <= TARGET_US else "MISSED"
        print(f"bench_predict: {label}, {x.size} updates, us/update (ratio to last): {cells}; "
              f"default {DEFAULT_PREDICTOR} {d:.1f} us ({ratio(d, base)} last), target {TARGET_US:.0f} us {status}")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
