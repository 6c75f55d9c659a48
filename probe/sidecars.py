"""The master's RTT prober as a helper process beside its loop (common.io.sidecar). (The slave's echo
responder has its own child process, probe.udpecho.EchoProcess, which binds in the parent.)

    python -m probe.sidecars '{"role": "prober", "kind": "udp", "target": "10.0.0.2", "port": 7450, ...}'

Keys travel as a key-file path (or the name of an environment variable holding the key), never in argv,
which any user can read in ``/proc``. The prober emits one line per result, ``{"t": sent_ns, "seq": n,
"rtt_ms": x}`` (NaN: lost; the monotonic clock is the machine's, shared with the loop).
"""

from __future__ import annotations

import math
import threading
import time

from common.io.sidecar import emit, run_child


def _key(args: dict) -> bytes | None:
    from common.wire.packet import load_key

    if args.get("key_file"):
        return load_key(args["key_file"])
    if args.get("key_env"):
        return load_key(None, env=args["key_env"])
    return None


def prober(args: dict, stop: threading.Event) -> dict:
    """Probe ``target`` at ``rate_hz`` (udp: our echo at ``port``; icmp) until ``stop``."""
    try:
        key = _key(args)
        if args["kind"] == "udp":
            from probe.udpecho import UdpEchoProber

            p = UdpEchoProber(args["target"], args["port"], args["timeout_s"], key)
        else:
            from probe.icmp import IcmpProber

            p = IcmpProber(args["target"], args["timeout_s"])
    except Exception as e:  # noqa: BLE001 -- ProberError, UserError (key), socket errors: one line
        emit({"error": f"probe: {e}"})
        return None
    emit({"ready": True})
    period = 1.0 / args["rate_hz"]
    sent = answered = 0
    nxt = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            if now >= nxt:
                p.send()
                sent += 1
                nxt += period
                if nxt < now:
                    nxt = now + period
            for s in p.poll():
                answered += int(math.isfinite(s.rtt_ms))
                emit({"t": s.sent_ns, "seq": s.seq, "rtt_ms": s.rtt_ms})
            stop.wait(min(max(nxt - time.monotonic(), 0.0), 0.005))
    finally:
        p.close()
    return {"sent": sent, "answered": answered}


if __name__ == "__main__":
    import json
    import sys

    run_child({"prober": prober}[json.loads(sys.argv[1])["role"]])
