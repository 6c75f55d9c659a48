"""common.io.progress: the bar draws on a terminal only (unless forced), at most 10 times a second, and
ends on its last update at 100 %."""

from __future__ import annotations

import io
import time

from common.io.progress import Progress


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_silent_off_a_terminal_unless_forced():
    s = io.StringIO()
    with Progress(10, "t", stream=s) as p:
        p.update(10)
    assert s.getvalue() == "" and p.done == 10
    with Progress(10, "t", stream=s, enabled=True) as p:
        p.update(10)
    assert "t [" in s.getvalue() and s.getvalue().endswith("\n")


def test_draws_at_most_ten_times_a_second_and_always_the_end():
    s = Tty()
    t0 = time.monotonic()
    with Progress(1000, "table", stream=s) as p:
        for _ in range(999):
            p.update()
        mid, elapsed = s.getvalue().count("\r"), time.monotonic() - t0
        p.update(5)  # past the total: capped
    frames = s.getvalue().split("\r")[1:]
    assert mid <= 1 + 10 * elapsed + 1  # a fast loop is not slowed by drawing every step
    assert p.done == 1000 and frames[-1].startswith("table [" + "#" * 30 + "] 100.0%")


def test_a_zero_total_is_one_step():
    s = Tty()
    with Progress(0, stream=s) as p:
        p.update()
    assert p.total == 1 and "100.0%" in s.getvalue()
