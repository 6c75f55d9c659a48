"""``teleop synth KIND``: write a synthetic volatile RTT trace (probe.synthetic) as a canonical CSV."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from app.cli import check_output
from common.errors import UserError
from common.units import duration_arg, nonneg
from common.wire.trace import TraceError, write_trace
from probe.synthetic import KINDS, synthetic_trace


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("kind", choices=KINDS, help="path model (see probe/synthetic.py)")
    parser.add_argument("--duration", type=duration_arg(allow_zero=False), default=300.0,
                        help="trace length (default 300s)")
    parser.add_argument("--interval", type=duration_arg(allow_zero=False), default=0.2,
                        help="probe interval (default 200ms)")
    parser.add_argument("--seed", type=nonneg(int), default=0)
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.csv")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def run(args: argparse.Namespace) -> int:
    check_output(args.out, "--out")
    try:
        tr = synthetic_trace(args.kind, args.duration, args.interval, args.seed)
        write_trace(args.out, tr)
    except (ValueError, TraceError) as e:
        raise UserError(str(e)) from None
    r = tr.rtt_ms[np.isfinite(tr.rtt_ms)]
    summary = {"out": str(args.out), "kind": args.kind, "samples": len(tr), "loss": tr.loss_fraction,
               "rtt_ms": {q: float(np.percentile(r, p)) for q, p in (("p5", 5), ("p50", 50), ("p95", 95))}}
    print(json.dumps(summary) if args.json else
          f"{args.out}: {len(tr)} samples, loss {tr.loss_fraction:.1%}, RTT p5/p50/p95 "
          f"{summary['rtt_ms']['p5']:.0f}/{summary['rtt_ms']['p50']:.0f}/{summary['rtt_ms']['p95']:.0f} ms")
    return 0
