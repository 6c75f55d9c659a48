"""``teleop netem``: impair one direction of an interface until interrupted; ``teleop netem clear``."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from common.errors import UserError
from common.units import duration_arg, loss_arg, nonneg
from probe.netem import Injector, InjectorError, NetemSpec, clear


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", nargs="?", choices=["apply", "clear"], default="apply",
                   help="apply (default: run until Ctrl-C / --duration) or clear leftovers")
    p.add_argument("--netns", default=None, metavar="NS", help="network namespace (default: current)")
    p.add_argument("--dev", required=True, metavar="DEV", help="interface inside the namespace")
    p.add_argument("--direction", choices=["egress", "ingress"], default="egress")
    p.add_argument("--delay", type=duration_arg(unit="ms"), default=0.0, help="mean one-way delay, e.g. 50ms")
    p.add_argument("--jitter", type=duration_arg(unit="ms"), default=0.0,
                   help="normal jitter std dev (truncated at 0 delay)")
    p.add_argument("--loss", type=loss_arg(), default=0.0, help="Bernoulli loss, e.g. 1%% or 0.01")
    p.add_argument("--duplicate", type=loss_arg(), default=0.0, help="duplication probability, e.g. 1%% or 0.01")
    p.add_argument("--trace", default=None, metavar="FILE.csv",
                   help="replay an RTT trace: one-way delay = RTT/2, advancing with wall time")
    p.add_argument("--backend", choices=["auto", "netem", "nfqueue"], default="auto")
    p.add_argument("--duration", type=duration_arg(allow_zero=False), default=None, metavar="T",
                   help="remove after this long, e.g. 30s")
    p.add_argument("--seed", type=nonneg(int), default=None, help="random seed of the delay law")
    p.add_argument("--json", action="store_true", help="print the final counters as JSON")


def _check_device(netns: str | None, dev: str) -> None:
    """A missing namespace or device is a one-line error (it used to install nothing and exit 0)."""
    import shutil
    import subprocess

    if shutil.which("ip") is None:
        raise UserError("netem needs the `ip` command (Debian package iproute2)")
    cmd = ["ip", *(["-n", netns] if netns else []), "link", "show", "dev", dev]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        where = f"network namespace {netns!r}" if netns else "this network namespace"
        msg = (r.stderr.strip().splitlines() or ["not found"])[-1]
        raise UserError(f"no device {dev!r} in {where} ({msg})")


def run(args: argparse.Namespace) -> int:
    if args.action == "clear":
        removed = clear(args.netns, args.dev)
        print(json.dumps({"removed": removed}) if args.json else
              ("removed: " + ", ".join(removed) if removed else "nothing to remove"))
        return 0
    _check_device(args.netns, args.dev)
    try:
        spec = NetemSpec(args.delay, args.jitter, args.loss, args.duplicate, args.trace)
        if args.trace:
            from common.wire.trace import TraceError, load_trace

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
