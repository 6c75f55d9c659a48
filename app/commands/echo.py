"""``teleop echo-server``: answer UDP echo probes until interrupted (or ``--duration``)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from app.commands.probe import read_key
from common.errors import UserError
from common.units import duration_arg, nonneg
from probe.prober import ProberError
from probe.udpecho import DEFAULT_PORT, EchoServer, parse_hostport


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bind", default=f"0.0.0.0:{DEFAULT_PORT}", metavar="HOST:PORT",
                   help=f"address to listen on (default 0.0.0.0:{DEFAULT_PORT})")
    p.add_argument("--key-file", type=Path, default=None, metavar="F", help="HMAC key file (clients need it)")
    p.add_argument("--rate-limit", type=nonneg(positive=True), default=2000.0, metavar="PPS",
                   help="requests per second per source (0 = unlimited; default 2000)")
    p.add_argument("--duration", type=duration_arg(allow_zero=False), default=None, metavar="T",
                   help="stop after this long, e.g. 30s")
    p.add_argument("--json", action="store_true", help="print the final counters as JSON")


def run(args: argparse.Namespace) -> int:
    try:
        bind = parse_hostport(args.bind)
    except ValueError as e:
        raise UserError(str(e)) from None
    if args.rate_limit < 0:
        raise UserError("--rate-limit must be >= 0")
    try:
        srv = EchoServer(bind, read_key(args.key_file), args.rate_limit or None)
    except ProberError as e:
        raise UserError(str(e)) from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    timer = None
    if args.duration is not None:
        # a daemon thread, cancelled at the end: a pending non-daemon Timer kept the process alive for the
        # rest of --duration after SIGTERM (found by tests/app/test_one_key_file.py)
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    print(f"echo-server listening on {srv.address[0]}:{srv.address[1]}", file=sys.stderr, flush=True)
    try:
        stats = srv.serve(stop).as_dict()
    finally:
        srv.close()
        if timer is not None:
            timer.cancel()
    print(json.dumps(stats) if args.json else f"answered {stats['answered']}, dropped {stats['dropped']}")
    return 0
