"""``teleop netem``: impair one direction of an interface until interrupted; ``teleop netem clear``."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from common.cli import UserError
from probe.netem import Injector, InjectorError, NetemSpec, clear, parse_fraction, parse_ms


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", nargs="?", choices=["apply", "clear"], default="apply",
                   help="apply (default: run until Ctrl-C / --duration) or clear leftovers")
    p.add_argument("--netns", default=None, metavar="NS", help="network namespace (default: current)")
    p.add_argument("--dev", required=True, metavar="DEV", help="interface inside the namespace")
    p.add_argument("--direction", choices=["egress", "ingress"], default="egress")
    p.add_argument("--delay", default="0ms", help="mean one-way delay, e.g. 50ms")
    p.add_argument("--jitter", default="0ms", help="normal jitter std dev (truncated at 0 delay)")
    p.add_argument("--loss", default="0%", help="Bernoulli loss, e.g. 1%%")
    p.add_argument("--duplicate", default="0%", help="duplication probability, e.g. 1%%")
    p.add_argument("--trace", default=None, metavar="FILE.csv",
                   help="replay an RTT trace: one-way delay = RTT/2, advancing with wall time")
    p.add_argument("--backend", choices=["auto", "netem", "nfqueue"], default="auto")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="remove after S seconds")
    p.add_argument("--seed", type=int, default=None, help="random seed of the delay law")
    p.add_argument("--json", action="store_true", help="print the final counters as JSON")


def run(args: argparse.Namespace) -> int:
    if args.action == "clear":
        removed = clear(args.netns, args.dev)
        print(json.dumps({"removed": removed}) if args.json else
              ("removed: " + ", ".join(removed) if removed else "nothing to remove"))
        return 0
    try:
        spec = NetemSpec(parse_ms(args.delay), parse_ms(args.jitter), parse_fraction(args.loss),
                         parse_fraction(args.duplicate), args.trace)
        if args.trace:
            from common.trace import TraceError, load_trace

            try:
                load_trace(args.trace)
            except TraceError as e:
                raise UserError(str(e)) from None
    except ValueError as e:
        raise UserError(str(e)) from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    inj = Injector(args.netns, args.dev, spec, args.direction, args.backend, args.seed)
    try:
        inj.start()
    except InjectorError as e:
        raise UserError(str(e)) from None
    try:
        print(f"netem: {args.direction} {args.dev} in {args.netns or 'current namespace'} via {inj.backend}: "
              f"{spec.to_json()} (Ctrl-C to remove)", file=sys.stderr, flush=True)
        end = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and (end is None or time.monotonic() < end):
            stop.wait(0.2 if end is None else max(min(0.2, end - time.monotonic()), 0))
    finally:
        final = inj.stop()
    final["backend"] = final.get("backend", "nfqueue" if "seen" in final else "netem")
    print(json.dumps(final) if args.json else
          " ".join(f"{k}={v}" for k, v in final.items() if k in ("seen", "delayed", "dropped", "duplicated",
                                                                 "backend")))
    return 0
