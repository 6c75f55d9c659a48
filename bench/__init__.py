"""Benchmarks (``make bench``); every line gives a ratio against a baseline measured in the same run."""


def ratio(value: float, base: float, digits: int = 1) -> str:
    """``value / base`` as ``"N.Nx"``; ``"n/a (baseline 0)"`` unless the baseline is a positive number.

    Why: a ratio against a zero (or NaN) baseline is no measurement -- bench_daemons once printed
    "p99 vs floor 831.5x" by dividing by a sub-microsecond floor clamped to 1e-9. Baselines must be
    measured with the same resolution as the value (see bench_daemons' Ticker floor).
    """
    if not (isinstance(base, (int, float)) and base > 0) or value != value:
        return f"n/a (baseline {base:g})" if isinstance(base, (int, float)) else "n/a"
    return f"{value / base:.{digits}f}x"
