"""The Zenoh router between sites, and the access control that keeps each teleoperation pair to its own keys.

``teleop router --config router.toml`` opens a Python Zenoh session in ``router`` mode (zenoh-python's own
Rust router; no zenohd: neither PyPI nor Debian carries it, and the wheel routes the same way). Master and
slave run as Zenoh *clients* (``transport.mode = "client"``) that connect to it; they need no route to each
other. Several pairs share one router, each with its own session name (key expressions
``teleop/<session>/...``) and its own packet key (HMAC, ``link.key_file``): the key is what stops a stranger
from driving a robot; the router's access control (ACL) is what stops one from even seeing or reaching a
pair's keys.

The ACL (Zenoh 1.x ``access_control``, default deny) is built from ``[[acl.pair]]`` tables: per pair, the TLS
certificate common names (mutual TLS: ``teleop certs`` puts the host NAME in the CN) allowed to act as its
master and as its slave. Each role gets only the messages its daemon sends and receives, on its pair's keys
(``fleet_acl``): the master may publish ``m2s``, subscribe ``s2m``, hold the ``alive/master`` token and watch
``alive/slave``; the slave the mirror image. Anyone else (another pair's certificate, a certificate of the CA
in no pair) is denied everything: its subscriptions never reach the router's routing, its samples are
dropped. Rules are per exact key (a subscription to ``teleop/**`` matches no rule: measured in the Zenoh
guide, supersets do not match).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

from common.errors import UserError
from common.io.transport import TransportConfig, build_zenoh_config, key_exprs


@dataclass(frozen=True)
class PairAcl:
    """One operator/robot pair: its session name and the certificate common names of its master's and its
    slave's hosts (several names: a spare operator station, a replaced robot computer)."""

    session: str
    master: tuple[str, ...] = ()
    slave: tuple[str, ...] = ()

    def __post_init__(self):
        TransportConfig(session=self.session)  # the same rule for the name as the daemons'
        for role in ("master", "slave"):
            names = getattr(self, role)
            if not names:
                raise ValueError(f"pair {self.session!r}: give the {role}'s certificate common name(s)")
            for n in names:
                if not n or not n.strip() or any(c in n for c in '"\\\n'):
                    raise ValueError(f"pair {self.session!r}: bad {role} common name {n!r}")


@dataclass(frozen=True)
class AclConfig:
    """enabled: build the ACL from ``pair`` (needs transport.mtls: the subjects are certificate names)."""

    enabled: bool = False
    pair: tuple[PairAcl, ...] = ()

    def __post_init__(self):
        sessions = [p.session for p in self.pair]
        dup = sorted({s for s in sessions if sessions.count(s) > 1})
        if dup:
            raise ValueError(f"pair sessions must differ: {', '.join(dup)} appear twice")
        cns = [(cn, p.session) for p in self.pair for cn in (*p.master, *p.slave)]
        seen: dict[str, str] = {}
        for cn, s in cns:
            if cn in seen and seen[cn] != s:
                # one certificate in two pairs would get both pairs' keys: the isolation would be gone
                raise ValueError(f"common name {cn!r} is in pairs {seen[cn]!r} and {s!r}")
            seen[cn] = s
        if self.enabled and not self.pair:
            raise ValueError("acl.enabled without any [[acl.pair]]: every client would be denied")


@dataclass(frozen=True)
class RouterConfig:
    """The router: where it listens and with which TLS files (``[transport]``, mode router), its ACL, and
    ``status_s``: how often (s) it checks the connected clients and reports a change."""

    transport: TransportConfig = field(default_factory=lambda: TransportConfig(
        mode="router", listen=("tcp/0.0.0.0:7447",)))
    acl: AclConfig = field(default_factory=AclConfig)
    status_s: float = field(default=1.0, metadata={"min": 0.05, "max": 3600.0})

    def __post_init__(self):
        if self.transport.mode != "router":
            raise ValueError(f"transport.mode must be \"router\" here, not {self.transport.mode!r}")
        if self.acl.enabled and not self.transport.mtls and self.transport.zenoh_config is None:
            raise ValueError("acl.enabled needs transport.mtls = true (the ACL's subjects are the clients' "
                             "certificate common names)")


# What each role's daemon does on its pair's keys (common.io.transport.ZenohTransport), seen from the router:
# ingress = from that client, egress = to it. (own, peer) stand for the role's and its peer's directions.
_ROLE_RULES = (
    ("ingress", ("put",), "tx"),  # its samples
    ("ingress", ("declare_subscriber",), "rx"),  # its subscription to the peer's samples
    ("ingress", ("liveliness_token",), "alive_own"),
    ("ingress", ("declare_liveliness_subscriber", "liveliness_query"), "alive_peer"),
    ("egress", ("put",), "rx"),  # the peer's samples delivered to it
    ("egress", ("declare_subscriber",), "tx"),  # the peer's subscription (its publisher sends only then)
    ("egress", ("liveliness_token", "reply"), "alive_peer"),  # the peer's token, and the history query's reply
)


def role_keys(session: str, role: str) -> dict[str, str]:
    ke = key_exprs(session)
    peer = "slave" if role == "master" else "master"
    return {"tx": ke["m2s" if role == "master" else "s2m"], "rx": ke["s2m" if role == "master" else "m2s"],
            "alive_own": ke[f"alive/{role}"], "alive_peer": ke[f"alive/{peer}"]}


def fleet_acl(pairs: tuple[PairAcl, ...] | list[PairAcl]) -> dict:
    """Zenoh's ``access_control`` object for ``pairs``: default deny, per pair and role only its own traffic."""
    rules, subjects, policies = [], [], []
    for p in pairs:
        for role in ("master", "slave"):
            keys = role_keys(p.session, role)
            ids = []
            for i, (flow, msgs, which) in enumerate(_ROLE_RULES):
                rid = f"{p.session}/{role}/{i}"
                rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": list(msgs),
                              "key_exprs": [keys[which]]})
                ids.append(rid)
            sid = f"{p.session}/{role}"
            subjects.append({"id": sid, "cert_common_names": list(getattr(p, role))})
            policies.append({"id": sid, "rules": ids, "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def build_router_config(cfg: RouterConfig):
    """The ``zenoh.Config`` the router opens: the transport settings of the daemons (lease, queues, TLS,
    connection limits) in router mode, plus the ACL."""
    c = build_zenoh_config(cfg.transport)
    if cfg.acl.enabled:
        try:
            c.insert_json5("access_control", json.dumps(fleet_acl(cfg.acl.pair)))
        except Exception as e:  # noqa: BLE001 -- zenoh's own error type
            raise UserError(f"acl: Zenoh refused the access control: {e}") from None
    return c


def zenoh_json(cfg: RouterConfig) -> dict:
    """The effective router config as plain JSON (``teleop router --print-zenoh-config``: for zenohd users)."""
    def prune(v):  # Zenoh prints every unset key as null: keep only what is set
        if isinstance(v, dict):
            return {k: prune(x) for k, x in v.items() if x is not None and prune(x) != {}}
        return v

    return prune(json.loads(str(build_router_config(cfg))))


def load_router_config(path: Path | None, overrides: dict) -> RouterConfig:
    from common.io.config import load_config

    # a [transport] table replaces the default one whole (common.io.config): the mode is always ours
    cfg = load_config(RouterConfig, path, {**overrides, "transport.mode": "router"})
    if cfg.transport.session != "default":  # the router carries every session; the name means nothing here
        cfg = replace(cfg, transport=replace(cfg.transport, session="default"))
    return cfg
