"""``teleop probe TARGET --icmp|--udp``: measure the RTT, print min/median/p95/max and loss, write a trace."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from app.cli import check_output
from common.errors import UserError
from common.io.progress import Progress
from common.units import duration_arg, nonneg, port_arg
from common.wire.packet import load_key
from probe.prober import ProberError, Sample


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", metavar="TARGET", help="host name or address (UDP: HOST[:PORT])")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--icmp", action="store_true", help="ICMP echo (raw socket as root, else ping socket)")
    g.add_argument("--udp", action="store_true", help="our UDP echo protocol (needs `teleop echo-server`)")
    p.add_argument("--port", type=port_arg, default=None, help="UDP echo port (default 7450, the slave's echo.bind)")
    p.add_argument("--rate", type=nonneg(positive=True), default=10.0, metavar="HZ", help="probes per second (1..1000)")
    p.add_argument("--count", type=nonneg(int, positive=True), default=100, metavar="N",
                   help="number of probes (default 100)")
    p.add_argument("--timeout", type=duration_arg(allow_zero=False), default=1.0, metavar="T",
                   help="when a probe counts as lost, e.g. 500ms (default 1s)")
    p.add_argument("--out", type=Path, default=None, metavar="trace.csv", help="write a trace CSV")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--key-file", type=Path, default=None, metavar="F",
                   help="HMAC key file for --udp (a slave with a link key answers only probes signed with it, "
                   "unless its echo.key_file says otherwise)")


def read_key(path: Path | None) -> bytes | None:
    """The echo key from a key file, read exactly as the daemons read theirs (``common.wire.packet.load_key``:
    hex, owner-only permissions), so one file gives ``teleop echo-server``, ``teleop probe`` and the
    slave's ``echo.key_file`` the same key. None: no key (unauthenticated echo)."""
    return None if path is None else load_key(path)


def summarise_rtts(samples: list[Sample]) -> dict:
    """min/median/p95/max of the answered probes (ms) and the loss fraction."""
    rtt = np.array([s.rtt_ms for s in samples if not s.lost], float)
    n = len(samples)
    out = {"sent": n, "received": int(len(rtt)), "loss": (n - len(rtt)) / n if n else 0.0}
    for k, f in (("min", np.min), ("median", np.median), ("max", np.max)):
        out[k] = float(f(rtt)) if len(rtt) else None
    out["p95"] = float(np.percentile(rtt, 95)) if len(rtt) else None
    offs = [s.offset_ms for s in samples if not math.isnan(s.offset_ms)]
    if offs:
        out["offset_ms"] = float(np.median(offs))
    return out


def write_canonical(path: Path, samples: list[Sample]) -> None:
    # Local stand-in for common.wire.trace.write_trace (owned by the predictor engineer, not merged yet).
    if not samples:
        raise UserError("no samples to write")
    t0 = samples[0].sent_ns
    lines = ["t_s,rtt_ms"]
    for s in samples:
        lines.append(f"{(s.sent_ns - t0) / 1e9:.6f}," + ("" if s.lost else f"{s.rtt_ms:.4f}"))
    try:
        path.write_text("\n".join(lines) + "\n")
    except OSError as e:
        raise UserError(f"cannot write {path}: {e.strerror}") from None


def run(args: argparse.Namespace) -> int:
    if args.out:
        check_output(args.out, "--out")
    if not 1 <= args.rate <= 1000:
        raise UserError("--rate must be between 1 and 1000 Hz")
    if args.count < 1:
        raise UserError("--count must be at least 1")
    if not 0 < args.timeout <= 60:
        raise UserError("--timeout must be within (0, 60] s")
    try:
        if args.icmp:
            if args.key_file:
                raise UserError("--key-file applies to --udp only")
            from probe.icmp import IcmpProber

            prober = IcmpProber(args.target, timeout_s=args.timeout)
        else:
            from probe.udpecho import UdpEchoProber

            key = read_key(args.key_file)
            prober = UdpEchoProber(args.target, args.port, timeout_s=args.timeout, key=key)
    except (ProberError, ValueError) as e:
        raise UserError(str(e)) from None
    with prober, Progress(args.count, f"probe {args.target}") as bar:
        samples = prober.run(args.count, args.rate, on_sample=lambda s: bar.update(1))
        stats = prober.stats.as_dict()
    summary = summarise_rtts(samples)
    summary.update(target=args.target, method="icmp" if args.icmp else "udp", rate_hz=args.rate,
                   late=stats["late"], duplicate=stats["duplicate"], stray=stats["stray"],
                   malformed=stats["malformed"], send_errors=stats["send_errors"])
    if args.out:
        write_canonical(args.out, samples)
        summary["out"] = str(args.out)
    if args.json:
        print(json.dumps(summary))
    else:
        def f(v):
            return "-" if v is None else f"{v:.3f}"

        print(f"{summary['method']} {args.target}: {summary['sent']} sent, {summary['received']} received, "
              f"loss {100 * summary['loss']:.1f}%")
        print(f"rtt min/median/p95/max = {f(summary['min'])}/{f(summary['median'])}/{f(summary['p95'])}/"
              f"{f(summary['max'])} ms")
        if "offset_ms" in summary:
            print(f"clock offset (server - client) {summary['offset_ms']:.3f} ms")
    if summary["received"] == 0:  # like ping: no answer at all is a failure (exit 1), with what to check
        print(f"teleop probe: error: {no_answer_hint(args, prober)}", file=sys.stderr)
        return 1
    return 0


def no_answer_hint(args: argparse.Namespace, prober) -> str:
    if args.icmp:
        return (f"no ICMP echo reply from {args.target}: the host is down, unreachable or filters ICMP "
                "(try --udp against the slave's echo responder)")
    addr = getattr(prober, "target", None)
    where = f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else args.target
    stats = prober.stats.as_dict()
    extra = f"; {stats['malformed']} malformed replies (a key mismatch?)" if stats.get("malformed") else ""
    return (f"no UDP echo reply from {where}: check that the slave (echo.bind, default its listen address, "
            "port 7450) or "
            f"`teleop echo-server` runs there, that UDP port {where.rsplit(':', 1)[-1]} is open on its host, and "
            f"that --key-file matches the responder's key (a keyed responder drops untagged probes){extra}")
