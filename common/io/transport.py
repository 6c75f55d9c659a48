"""The thin Zenoh adapter: one session, one publisher, one polled subscriber, liveliness. No control logic.

``with ZenohTransport(cfg, role="master") as t: t.send(b); t.poll() -> list[bytes]; t.poll_liveliness()``.

Settings and why (zenoh-python 1.10, see ../shared/guides/zenoh-mcap.md, re-checked where noted):

- peer mode with explicit ``listen``/``connect`` endpoints, multicast and gossip scouting off: the two
  daemons find each other only where told (udp/ by default; tcp/; tls/ and quic/ with cert/key/CA).
- ``mode = "client"`` (issue 16): both daemons connect to a Zenoh router instead of each other (sites that
  cannot reach each other, fleets). Measured on 1.10: a client opens one link, to the first router endpoint
  that answers (no udp/+tcp/ pair), fails ``zenoh.open`` at once when no router answers (so we keep dialing
  for ``router_wait_ms``, 10 s, through Zenoh's ``connect/timeout_ms``), and after the
  router restarts re-dials it (``connect/retry``) and re-declares its subscriber and liveliness token
  itself, ~0.5 s after the router is back. ``mode = "router"`` is ``teleop router`` (app/router.py).
- ``transport/link/tx/lease`` (ms) on both sides: a silently dead or hung peer is detected after *its own*
  lease (measured: ~1.0 x its lease_ms), so each daemon's lease is what the other side's liveliness waits for.
- publisher ``express=True``, ``Priority.REAL_TIME``, ``CongestionControl.DROP``: never batch, never block
  the loop (BLOCK stalled ``put()`` for seconds with a hung peer); DROP+express loses messages with the
  default 2-slot real-time queue under load, so ``transport/link/tx/queue/size/real_time`` is raised (16).
- subscriber with a ``RingChannel`` polled by ``try_recv()`` from the loop: no Python callback thread
  competing for the GIL on the hot path; the ring keeps the newest samples (the link wants the newest).
- liveliness: a token ``teleop/<session>/alive/<role>`` and a polled subscriber on the peer's token
  (history on), so each side sees the other appear (PUT) and vanish (DELETE), and appear again.

User Zenoh config (``zenoh_config``: a JSON5 file for routers, TLS, access control, ...) is the base.
Precedence: the endpoints/TLS paths given explicitly in ``TransportConfig`` > keys the user's file sets >
our real-time defaults above > Zenoh's defaults. "Sets" means differs from Zenoh's default value (a key the
user sets *to* Zenoh's default gets our value; that only matters for scouting, which we turn off).

Pitfalls handled: the session is closed on ``close()``/``__exit__`` (an unclosed session hangs the process at
exit); an object opened in one process refuses to be used in a forked child (zenoh hangs after fork).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import UserError
from common.wire.packet import ROLES


@dataclass(frozen=True)
class TransportConfig:
    """Where to listen/connect and how; all optional except the session name."""

    session: str = "default"  # key expressions teleop/<session>/...
    # "peer": the daemons reach each other directly (the slave listens, the master connects); "client":
    # both connect to a Zenoh router (different sites, fleets: `teleop router`); "router": the router itself
    mode: str = field(default="peer", metadata={"choices": ("peer", "client", "router")})
    listen: tuple[str, ...] = ()  # e.g. ("udp/0.0.0.0:7447",)
    connect: tuple[str, ...] = ()  # e.g. ("udp/192.168.1.10:7447",)
    # upper bounds (issue 8): a lease of 2^63-1 ms meant a dead peer's session was never closed; a ring
    # of 2e9 aborted inside Zenoh's Rust allocator with a 69-line backtrace
    lease_ms: int = field(default=1000, metadata={"min": 100, "max": 600_000})
    keep_alive: int = field(default=4, metadata={"min": 1, "max": 100})
    rt_queue: int = field(default=16, metadata={"min": 1, "max": 256})
    ring: int = field(default=64, metadata={"min": 1, "max": 65_536})
    zenoh_config: Path | None = None  # the user's JSON5 file, passed through
    tls_cert: Path | None = None  # our certificate (used both when listening and connecting)
    tls_key: Path | None = None
    tls_ca: Path | None = None  # CA that signed the peer's certificate
    # Mutual TLS (issue 8): each side presents its certificate and requires the peer's, so a client with
    # only the CA, or with another CA's certificate, cannot join. None (the default): on whenever an
    # endpoint is tls/ or quic/; false: plain TLS, any client that trusts our certificate may join.
    mtls: bool | None = None
    # Pair every udp/ endpoint with a tcp/ one on the same host:port: Zenoh then keeps two links per
    # peer and routes by reliability -- declarations (subscriptions, liveliness) over TCP, our
    # best-effort samples over UDP. On a udp/-only link a lost or reordered declaration is never
    # repeated, and the peer never learns of the subscriber (seen under injected jitter).
    tcp_control: bool = True
    # how long one connection attempt may take (ms): > 3 RTTs of the path, short enough to re-dial a
    # restarted peer quickly (Zenoh's default is 10 s)
    open_timeout_ms: int = field(default=2500, metadata={"min": 100, "max": 600_000})
    # The listener's side (issue 8, TCP listener exhaustion): an accepted link that has not finished the
    # Zenoh handshake within accept_timeout_ms is dropped (Zenoh's default is 10 s), and at most
    # accept_pending such links are held; beyond that new connections -- a restarted genuine peer's
    # included -- are refused. Idle connections renewed faster than the timeout still fill the slots:
    # the firewall rules in deploy/README.md limit connections per source; mTLS keeps strangers out.
    accept_timeout_ms: int = field(default=2500, metadata={"min": 100, "max": 600_000})
    # client mode: how long zenoh.open keeps dialing the router (every 0.1-1 s) before the daemon gives up
    # with one line (Zenoh's client default: one attempt). Measured: 20 daemons of a fleet opening their
    # TLS links at once on 2 loaded cores, one attempt of open_timeout_ms was not always enough.
    router_wait_ms: int = field(default=10_000, metadata={"min": 0, "max": 600_000})
    accept_pending: int = field(default=100, metadata={"min": 1, "max": 10_000})
    max_sessions: int = field(default=1000, metadata={"min": 1, "max": 10_000})
    # The data path's Zenoh options (issue 10, measured in bench/bench_transport.py, docs/benchmarks.md):
    # lowlatency: Zenoh's low-latency unicast transport (no tx queue, no batching; needs QoS off, so the
    # REAL_TIME priority is ignored); express: the publisher skips the batching window; batching: the tx
    # queue may batch messages (only under backpressure, and not express ones).
    lowlatency: bool = False
    express: bool = True
    batching: bool = True

    def __post_init__(self):
        if not self.session or any(c in self.session for c in "/*$?#"):
            raise ValueError(f"session {self.session!r} must be a non-empty key-expression chunk")
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode {self.mode!r}: expected peer, client or router")
        if self.mode == "client":
            if not self.connect and self.zenoh_config is None:
                raise ValueError("mode client: give the router's endpoint in connect, e.g. tls/ROUTER:7447")
            for ep in self.connect:
                # measured (zenoh 1.10): a client opens ONE link, to the first router endpoint that answers,
                # so the udp/+tcp/ pairing below cannot happen; a udp/-only link would carry the
                # declarations (subscriptions, liveliness) unrepeated, and one lost datagram would leave the
                # peer never subscribed. Through a router the link is TCP (tcp/ or tls/).
                if ep.split("/", 1)[0] in ("udp", "quic"):
                    raise ValueError(f"connect {ep}: in client mode use tcp/ or tls/ (a Zenoh client opens one "
                                     "link to the router; over udp/ its declarations are never repeated)")
        if self.mode == "router" and not self.listen and self.zenoh_config is None:
            raise ValueError("mode router: give the endpoints to listen on, e.g. tls/0.0.0.0:7447")
        if self.zenoh_config is None:  # a user's file may carry the TLS keys itself
            for ep in self.listen:
                if ep.split("/", 1)[0] in ("tls", "quic") and self.tls_cert is None:
                    raise ValueError(f"listen {ep}: needs tls_cert and tls_key")
            for ep in self.connect:
                if ep.split("/", 1)[0] in ("tls", "quic") and self.tls_ca is None:
                    raise ValueError(f"connect {ep}: needs tls_ca (the CA that signed the listener's cert)")
            if self.mtls_on and (self.tls_ca is None or self.tls_cert is None):
                raise ValueError("mtls (on by default with tls/ and quic/ endpoints) needs tls_ca, tls_cert and "
                                 "tls_key on both hosts (`teleop certs` makes them); mtls = false admits "
                                 "clients without a certificate")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together")

    @property
    def mtls_on(self) -> bool:
        """Mutual TLS in effect: ``mtls`` if set, else whether any endpoint is tls/ or quic/."""
        if self.mtls is not None:
            return self.mtls
        return any(ep.split("/", 1)[0] in ("tls", "quic") for ep in (*self.listen, *self.connect))


def key_exprs(session: str) -> dict[str, str]:
    base = f"teleop/{session}"
    return {"m2s": f"{base}/m2s", "s2m": f"{base}/s2m", "alive/master": f"{base}/alive/master",
            "alive/slave": f"{base}/alive/slave"}


def with_tcp_control(endpoints: tuple[str, ...], cfg: TransportConfig) -> list[str]:
    """``udp/H:P`` -> ``[tcp/H:P?rel=1, udp/H:P?rel=0]`` when ``cfg.tcp_control`` (see TransportConfig)."""
    out: list[str] = []
    for ep in endpoints:
        if cfg.tcp_control and cfg.mode != "client" and ep.startswith("udp/") and "?" not in ep and "#" not in ep:
            out += [f"tcp/{ep[4:]}?rel=1", f"{ep}?rel=0"]
        else:
            out.append(ep)
    return out


def build_zenoh_config(cfg: TransportConfig):
    """The ``zenoh.Config`` we open (exposed for tests and ``--print-config`` style debugging)."""
    import zenoh

    default = zenoh.Config()
    if cfg.zenoh_config is not None:
        p = Path(cfg.zenoh_config)
        if not p.is_file():
            raise UserError(f"zenoh config file not found: {p}")
        try:
            c = zenoh.Config.from_file(str(p))
        except Exception as e:  # noqa: BLE001 -- zenoh raises its own error types
            raise UserError(f"{p}: invalid Zenoh config: {e}") from None
    else:
        c = zenoh.Config()

    def put(key: str, value, force: bool = False) -> None:
        if not force and c.get_json(key) != default.get_json(key):
            return  # the user's file set it: keep theirs
        try:
            c.insert_json5(key, json.dumps(value))
        except Exception as e:  # noqa: BLE001
            raise UserError(f"zenoh config {key}={value!r}: {e}") from None

    put("mode", cfg.mode, force=cfg.mode != "peer")
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", False)
    put("transport/link/tx/lease", cfg.lease_ms)
    put("transport/link/tx/keep_alive", cfg.keep_alive)
    put("transport/link/tx/queue/size/real_time", cfg.rt_queue)
    if cfg.lowlatency:
        put("transport/unicast/lowlatency", True)
        put("transport/unicast/qos/enabled", False)  # Zenoh refuses lowlatency with QoS on
    if not cfg.batching:
        put("transport/link/tx/queue/batching/enabled", False)
    listen, connect = with_tcp_control(cfg.listen, cfg), with_tcp_control(cfg.connect, cfg)
    if cfg.tcp_control and any("?rel=" in e for e in (*listen, *connect)):
        put("transport/unicast/max_links", 2)
    if cfg.mode == "client":
        # a client does not listen (the master's loopback listener is a peer-mode workaround)
        put("listen/endpoints", [], force=True)
        put("connect/timeout_ms", cfg.router_wait_ms)
    elif cfg.listen:
        put("listen/endpoints", listen, force=True)
    elif c.get_json("listen/endpoints") == default.get_json("listen/endpoints"):
        put("listen/endpoints", [], force=True)  # do not open the default tcp/[::]:0 listener
    if cfg.connect:
        put("connect/endpoints", connect, force=True)
    # Zenoh's default reconnect back-off grows to many seconds: a daemon started before its peer (or a
    # peer restarted after a crash) would wait that long. Retry every 100 ms .. 1 s instead.
    put("connect/retry", {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2})
    # One connection attempt waits open_timeout (Zenoh default 10 s) for the handshake: a connector whose
    # peer died and restarted would sit out those 10 s after one lost InitSyn (measured: a slave restarted
    # 2 s after a SIGKILL was not reconnected within 4.6 s). The handshake itself takes ~3 RTTs (TCP +
    # Init/Open), so the bound must stay above that: 500 ms never connected over a 300 ms RTT.
    put("transport/unicast/open_timeout", cfg.open_timeout_ms)
    put("transport/unicast/accept_timeout", cfg.accept_timeout_ms)
    put("transport/unicast/accept_pending", cfg.accept_pending)
    put("transport/unicast/max_sessions", cfg.max_sessions)
    tls = {}
    if cfg.tls_ca is not None:
        tls["root_ca_certificate"] = str(cfg.tls_ca)
    if cfg.tls_cert is not None:
        tls.update(listen_certificate=str(cfg.tls_cert), listen_private_key=str(cfg.tls_key))
        if cfg.mtls_on:
            tls.update(connect_certificate=str(cfg.tls_cert), connect_private_key=str(cfg.tls_key))
    if cfg.mtls_on:
        tls["enable_mtls"] = True
    for k, v in tls.items():
        if k != "enable_mtls" and not Path(v).is_file():
            raise UserError(f"TLS file not found: {v}")
        put(f"transport/link/tls/{k}", v, force=True)
    return c


@dataclass(frozen=True)
class LivelinessEvent:
    alive: bool  # True: the peer appeared (PUT); False: it vanished (DELETE)
    key: str
    t_ns: int  # our monotonic clock when polled


class ZenohTransport:
    """One daemon's Zenoh session: ``role`` publishes its direction and receives the other."""

    def __init__(self, cfg: TransportConfig, role: str):
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, not {role!r}")
        import zenoh

        self.cfg, self.role = cfg, role
        peer = "slave" if role == "master" else "master"
        ke = key_exprs(cfg.session)
        self.tx_key = ke["m2s" if role == "master" else "s2m"]
        self.rx_key = ke["s2m" if role == "master" else "m2s"]
        self.alive_key, self.peer_alive_key = ke[f"alive/{role}"], ke[f"alive/{peer}"]
        zc = build_zenoh_config(cfg)
        self._pid = os.getpid()
        try:
            self.session = zenoh.open(zc)
        except Exception as e:  # noqa: BLE001
            raise UserError(f"cannot open Zenoh session ({role}): {str(e).splitlines()[0]}") from None
        self._closed = False
        try:
            self._pub = self.session.declare_publisher(
                self.tx_key, priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP, express=cfg.express,
                reliability=zenoh.Reliability.BEST_EFFORT)
            self._sub = self.session.declare_subscriber(self.rx_key, zenoh.handlers.RingChannel(cfg.ring))
            self._token = self.session.liveliness().declare_token(self.alive_key)
            self._live = self.session.liveliness().declare_subscriber(
                self.peer_alive_key, zenoh.handlers.RingChannel(64), history=True)
        except BaseException:
            self.session.close()
            raise
        self._put_kind = zenoh.SampleKind.PUT
        self.peer_alive: bool | None = None  # None until the first liveliness event is polled
        self.sent = 0
        self.send_errors = 0
        self.received = 0

    def _check_pid(self) -> None:
        if os.getpid() != self._pid:
            raise RuntimeError("ZenohTransport used in a forked child: open a new one after fork "
                               "(use multiprocessing's 'spawn' context)")

    def send(self, data: bytes) -> bool:
        """Publish one datagram; False (counted) if Zenoh refused it. Never blocks (DROP), never raises."""
        if self._closed:
            self.send_errors += 1
            return False
        try:
            self._pub.put(data)
        except Exception:  # noqa: BLE001 -- a transport error must not kill the control loop
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def poll(self, limit: int = 1024) -> list[bytes]:
        """Every datagram received since the last poll (oldest first), without blocking."""
        out: list[bytes] = []
        if self._closed:
            return out
        sub = self._sub
        while len(out) < limit:
            s = sub.try_recv()
            if s is None:
                break
            out.append(s.payload.to_bytes())
        self.received += len(out)
        return out

    def poll_liveliness(self, now_ns: int | None = None) -> list[LivelinessEvent]:
        """Peer appear/vanish events since the last poll; updates ``peer_alive``."""
        out: list[LivelinessEvent] = []
        if self._closed:
            return out
        t = time.monotonic_ns() if now_ns is None else now_ns
        while (s := self._live.try_recv()) is not None:
            alive = s.kind == self._put_kind
            self.peer_alive = alive
            out.append(LivelinessEvent(alive, str(s.key_expr), t))
        return out

    def links(self) -> list[str]:
        """Open links as ``src -> dst`` strings (diagnostics)."""
        try:
            return [f"{lk.src} -> {lk.dst}" for lk in self.session.info.links()]
        except BaseException:  # noqa: BLE001 -- PanicException with lowlatency is a BaseException
            return []

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent; the process can exit afterwards."""
        if self._closed:
            return
        self._closed = True
        self.close_error: str | None = None
        if os.getpid() != self._pid:
            return  # a forked child must not touch the parent's session
        for ent in (self._live, self._token, self._sub, self._pub):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.session.close()
        except Exception as e:  # noqa: BLE001 -- zenoh's own error types
            # measured under 30 % loss: close() waits for the peer over the lossy link and gives up
            # ("operation timed out"); the session is gone either way, and the daemon must still exit
            # cleanly with its log closed
            self.close_error = str(e)
            print(f"zenoh: session close: {e}", file=sys.stderr)

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
