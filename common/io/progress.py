"""A minimal progress bar on stderr for long sweeps (silent when stderr is not a terminal unless forced)."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, "table") as p: p.update(n)``. Draws at most 10 times a second.

    Parameters
    ----------
    total : int
        Steps to 100 % (at least 1).
    label : str
        Shown before the bar.
    enabled : bool, optional
        Draw (default: when the stream is a terminal).
    stream : file, optional
        Where to draw (default stderr).
    """

    def __init__(self, total: int, label: str = "", enabled: bool | None = None, stream=None):
        self.total = max(int(total), 1)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.done = 0
        self._t0 = time.monotonic()
        self._last = 0.0

    def update(self, n: int = 1) -> None:
        """Count steps done (capped at the total) and redraw if 0.1 s have passed or the total is reached.

        Parameters
        ----------
        n : int
            Steps done since the previous call.
        """
        self.done = min(self.done + n, self.total)
        now = time.monotonic()
        if self.enabled and (now - self._last > 0.1 or self.done == self.total):
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        frac = self.done / self.total
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        el = now - self._t0
        eta = el / frac - el if frac > 0 else 0.0
        self.stream.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}% {el:5.1f}s eta {eta:5.1f}s")
        self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
