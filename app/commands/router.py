"""``teleop router``: the Zenoh router between sites, with per-pair access control (app/router.py).

    teleop router --config router.toml              # deploy/router.toml: TLS, mTLS, the ACL's pairs
    teleop router --listen tcp/0.0.0.0:7447         # plain, no ACL (trying it out)
    teleop router --config router.toml --print-zenoh-config > router.json5   # the same for zenohd

Runs until SIGINT/SIGTERM. Status lines on stderr (``--json``: one JSON object per line): ``ready`` once the
session listens (and sd_notify READY=1), ``clients`` when the number of connected clients changes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from app.commands import SignalStop
from common.errors import UserError
from common.units import duration_arg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, metavar="TOML", help="router config (see deploy/router.toml)")
    p.add_argument("--listen", action="append", help="endpoint to listen on, e.g. tls/0.0.0.0:7447 (repeatable)")
    p.add_argument("--tls-cert", type=Path, help="the router's certificate (subjectAltName: the addresses "
                   "clients dial)")
    p.add_argument("--tls-key", type=Path, help="its private key")
    p.add_argument("--tls-ca", type=Path, help="the CA that signed the clients' certificates (mutual TLS)")
    p.add_argument("--mtls", action="store_true", default=None, help="require client certificates")
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 file as the base (e.g. with your own "
                   "access_control)")
    p.add_argument("--duration", type=duration_arg(allow_zero=False), help="stop after this long, e.g. 60s (tests)")
    p.add_argument("--print-zenoh-config", action="store_true",
                   help="print the effective Zenoh config as JSON and exit (zenohd -c takes it)")
    p.add_argument("--json", action="store_true", help="status lines as JSON objects")


def _say(as_json: bool, event: str, text: str, **data) -> None:
    line = json.dumps({"event": event, "role": "router", **data}) if as_json else f"router: {text}"
    print(line, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from app.router import build_router_config, load_router_config, zenoh_json
    from common.io.sdnotify import notify

    ov = {"transport.listen": args.listen, "transport.tls_cert": args.tls_cert, "transport.tls_key": args.tls_key,
          "transport.tls_ca": args.tls_ca, "transport.mtls": args.mtls, "transport.zenoh_config": args.zenoh_config}
    cfg = load_router_config(args.config, ov)
    if args.print_zenoh_config:
        print(json.dumps(zenoh_json(cfg), indent=1))
        return 0
    import zenoh

    zc = build_router_config(cfg)
    try:
        session = zenoh.open(zc)
    except Exception as e:  # noqa: BLE001
        raise UserError(f"cannot open the router session: {str(e).splitlines()[0]}") from None
    sig = SignalStop()
    stop = sig.stop
    try:
        eps = cfg.transport.listen
        acl = f", ACL: {len(cfg.acl.pair)} pairs" if cfg.acl.enabled else ", no ACL"
        _say(args.json, "ready", f"listening on {', '.join(eps)}{acl}", listen=list(eps),
             pairs=[p.session for p in cfg.acl.pair] if cfg.acl.enabled else None, zid=str(session.zid()))
        notify(f"READY=1\nSTATUS=router: listening{acl}")
        t_end = None if args.duration is None else time.monotonic() + args.duration
        last = -1
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            try:
                n = len(list(session.info.transports()))
            except BaseException:  # noqa: BLE001 -- diagnostics only (PanicException is a BaseException)
                n = last
            if n != last:
                _say(args.json, "clients", f"{n} clients connected", clients=n)
                notify(f"STATUS=router: {n} clients connected{acl}")
                last = n
            stop.wait(cfg.status_s)
    finally:
        notify("STOPPING=1")
        sig.restore()
        try:
            session.close()
        except Exception as e:  # noqa: BLE001
            print(f"router: session close: {e}", file=sys.stderr)
    _say(args.json, "stop", f"stopped ({sig.reason})", reason=sig.reason)
    return 0
