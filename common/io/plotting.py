"""Small matplotlib helpers every PNG of ``teleop`` shares (matplotlib is imported by the callers, lazily)."""

from __future__ import annotations

import numpy as np


def robust_ylim(ax, *ys, lo_pct: float = 0.5, hi_pct: float = 99.5, factor: float = 4.0) -> int:
    """Clip the y range to the percentiles (+15 % margin) when the full range is more than ``factor`` times
    that: one 2.3 s spike then no longer squashes a 20 ms trace into a flat line. The points left outside are
    counted in a note on the axes.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axes.
    *ys : array_like
        The series drawn (None and empty ones are skipped).
    lo_pct, hi_pct : float
        The percentiles kept (%).
    factor : float
        How much wider than that range the full range must be to clip.

    Returns
    -------
    int
        How many points were clipped (0: untouched).
    """
    arrs = [np.asarray(y, float) for y in ys if y is not None and len(y)]
    v = np.concatenate([a[np.isfinite(a)] for a in arrs]) if arrs else np.zeros(0)
    if v.size < 20:
        return 0
    lo, hi = np.percentile(v, [lo_pct, hi_pct])
    if not hi > lo or v.max() - v.min() <= factor * (hi - lo):
        return 0
    pad = 0.15 * (hi - lo)
    ax.set_ylim(lo - pad, hi + pad)
    n = int(((v < lo - pad) | (v > hi + pad)).sum())
    ax.text(0.995, 0.02, f"y axis clipped: {n} points outside (max {v.max():.4g})", transform=ax.transAxes,
            ha="right", va="bottom", fontsize=7, color="dimgray")
    return n


def tick_stride(n: int, most: int = 10) -> int:
    """Label every k-th of ``n`` categorical ticks so that at most ``most`` labels show (all of a short axis).

    Parameters
    ----------
    n : int
        Number of ticks.
    most : int
        Labels shown at most.

    Returns
    -------
    int
        k.
    """
    return max(1, -(-n // most))
