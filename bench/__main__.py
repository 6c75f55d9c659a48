"""Run every bench/bench_*.py module in turn (or the ones named on the command line)."""

from __future__ import annotations

import importlib
import pkgutil
import sys
import time

import bench


def main(argv: list[str]) -> int:
    names = sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if m.name.startswith("bench_"))
    if argv:
        names = [n for n in names if any(a in n for a in argv)]
    failed = 0
    for name in names:
        t0 = time.monotonic()
        print(f"== {name}", flush=True)
        try:
            rc = importlib.import_module(f"bench.{name}").main() or 0
        except Exception as e:  # a broken benchmark must not hide the others
            print(f"{name}: FAILED: {e!r}")
            rc = 1
        failed += bool(rc)
        print(f"   ({time.monotonic() - t0:.1f} s)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
