"""Sweep throughput: the default gain table batched vs one configuration at a time, same code.

Prints configuration-steps per second for (a) one vectorised batch in one process, (b) the same
batch split over the CPU's processes (what ``teleop table`` does), (c) a loop over configurations
one by one (a sample of the grid, spread across it), and the table's wall time against its 10 s target
(issue 15: the default grid on this 2-core machine).
"""

from __future__ import annotations

import os
import time

from bench import ratio
from common.science.sim import simulate_batch, simulate_many
from master.table import TableSpec, build_table


def main() -> int:
    spec = TableSpec()
    grid, plain = spec.scenarios()
    scs = grid + plain
    steps = scs[0].steps
    total = len(scs) * steps

    t0 = time.perf_counter()
    simulate_batch(scs)
    t_batch = time.perf_counter() - t0

    workers = os.cpu_count() or 1
    t0 = time.perf_counter()
    simulate_many(scs, workers=workers)
    t_par = time.perf_counter() - t0

    sample = scs[:: max(len(scs) // 12, 1)][:12]
    t0 = time.perf_counter()
    for sc in sample:
        simulate_batch([sc])
    t_single = time.perf_counter() - t0

    t0 = time.perf_counter()
    build_table(spec, workers=workers)
    t_table = time.perf_counter() - t0

    r_batch = total / t_batch
    r_par = total / t_par
    r_single = len(sample) * steps / t_single
    dims = f"{len(spec.tasks)} tasks x {len(spec.delays_s)} delays x {len(spec.bs)} b x {len(spec.sigmas)} sigmas"
    print(f"per-config loop ({len(sample)} configs of the grid, 1 process): {r_single:,.0f} config-steps/s "
          f"(the baseline: {ratio(r_single, r_single)})")
    print(f"batched ({len(scs)} configs x {steps} steps, 1 process): {r_batch:,.0f} config-steps/s "
          f"in {t_batch:.2f} s, {ratio(r_batch, r_single)} the per-config loop")
    print(f"sweep batched vs per-config: {r_batch:,.0f} vs {r_single:,.0f} config-steps/s, {ratio(r_batch, r_single)}")
    print(f"sweep batched x{workers} processes vs per-config: {r_par:,.0f} vs {r_single:,.0f} config-steps/s, "
          f"{ratio(r_par, r_single)}")
    print(f"default table {dims} x {spec.seeds} seeds (+ plain references), {scs[0].duration:g} s at "
          f"{1 / scs[0].dt:g} Hz: {t_table:.2f} s wall (target <= 10 s, target/actual {ratio(10.0, t_table)}); "
          f"vs the per-config loop's time for the same configs {ratio(total / r_single, t_table)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
