"""Issue 16 without root: client mode's config, the router's TOML, the per-pair ACL, and a real router on
loopback with mutual TLS where the ACL keeps a pair's keys to its own certificates."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.router import AclConfig, PairAcl, RouterConfig, fleet_acl, load_router_config, role_keys
from common.errors import UserError
from common.io.transport import TransportConfig, build_zenoh_config, with_tcp_control

REPO = Path(__file__).resolve().parents[2]


def test_client_mode_connects_one_tcp_link_and_does_not_listen():
    cfg = TransportConfig(mode="client", connect=("tcp/10.0.0.9:7447",), listen=("udp/127.0.0.1:7448",))
    c = build_zenoh_config(cfg)
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("listen/endpoints")) == []
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/10.0.0.9:7447"]  # no udp/ sibling
    assert with_tcp_control(("udp/1.2.3.4:7447",), TransportConfig()) == ["tcp/1.2.3.4:7447?rel=1",
                                                                          "udp/1.2.3.4:7447?rel=0"]


@pytest.mark.parametrize("kw, msg", [
    ({"mode": "client"}, "connect"),
    ({"mode": "client", "connect": ("udp/10.0.0.9:7447",)}, "tcp/ or tls/"),
    ({"mode": "router"}, "listen"),
    ({"mode": "relay"}, "mode"),
])
def test_transport_mode_refusals(kw, msg):
    with pytest.raises(ValueError, match=msg):
        TransportConfig(**kw)


def test_fleet_acl_gives_each_role_only_its_own_traffic():
    acl = fleet_acl([PairAcl("a", ("ma",), ("sa",)), PairAcl("b", ("mb",), ("sb",))])
    assert acl["default_permission"] == "deny" and acl["enabled"]
    rules = {r["id"]: r for r in acl["rules"]}
    pol = {p["id"]: p for p in acl["policies"]}
    subj = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subj == {"a/master": ["ma"], "a/slave": ["sa"], "b/master": ["mb"], "b/slave": ["sb"]}
    ingress_put = {pid: [k for rid in p["rules"] for k in rules[rid]["key_exprs"]
                         if rules[rid]["flows"] == ["ingress"] and "put" in rules[rid]["messages"]]
                   for pid, p in pol.items()}
    # the master may publish only its direction, the slave only the other; nobody another pair's keys
    assert ingress_put == {"a/master": ["teleop/a/m2s"], "a/slave": ["teleop/a/s2m"],
                           "b/master": ["teleop/b/m2s"], "b/slave": ["teleop/b/s2m"]}
    for pid, p in pol.items():
        session = pid.split("/")[0]
        for rid in p["rules"]:
            assert all(k.startswith(f"teleop/{session}/") for k in rules[rid]["key_exprs"]), rid
    assert role_keys("a", "slave")["tx"] == "teleop/a/s2m"


@pytest.mark.parametrize("kw, msg", [
    ({"pair": (PairAcl("a", ("x",), ("y",)), PairAcl("a", ("z",), ("w",)))}, "twice"),
    ({"pair": (PairAcl("a", ("x",), ("y",)), PairAcl("b", ("x",), ("w",)))}, "'x' is in pairs"),
    ({"enabled": True}, "without any"),
])
def test_acl_config_refusals(kw, msg):
    with pytest.raises(ValueError, match=msg):
        AclConfig(**kw)


def test_acl_needs_mtls_and_a_pair_needs_both_roles():
    with pytest.raises(ValueError, match="mtls"):
        RouterConfig(transport=TransportConfig(mode="router", listen=("tcp/0.0.0.0:7447",)),
                     acl=AclConfig(enabled=True, pair=(PairAcl("a", ("x",), ("y",)),)))
    with pytest.raises(ValueError, match="slave"):
        PairAcl("a", ("x",), ())
    with pytest.raises(ValueError, match="key-expression"):
        PairAcl("a/b", ("x",), ("y",))


def test_router_toml_errors_are_one_line(tmp_path):
    bad = tmp_path / "r.toml"
    bad.write_text('[transport]\nlisten = ["tcp/0.0.0.0:7447"]\n[acl]\nenabled = true\n'
                   '[[acl.pair]]\nsession = "a"\nmaster = ["m"]\nslave = ["s"]\ncolour = "red"\n')
    with pytest.raises(UserError, match="colour: unknown key"):
        load_router_config(bad, {})
    r = subprocess.run([sys.executable, "-m", "app.cli", "router", "--config", str(bad)], capture_output=True,
                       text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def _client(files, cn, key_expr=None):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{files['port']}"]))
    for k, v in {"root_ca_certificate": files["ca.crt"], "enable_mtls": True,
                 "connect_certificate": files[f"{cn}.crt"], "connect_private_key": files[f"{cn}.key"]}.items():
        c.insert_json5("transport/link/tls/" + k, json.dumps(v))
    s = zenoh.open(c)
    return s, (s.declare_subscriber(key_expr, zenoh.handlers.RingChannel(10_000)) if key_expr else None)


def test_real_router_on_loopback_keeps_each_pair_to_its_keys(tmp_path, require):
    """A Python router session with the generated ACL and mTLS: pair a's master reaches its slave; pair b's
    master, configured with pair a's session, reaches nobody; an outsider's and pair b's subscriptions to
    pair a's keys stay empty while pair a's own slave certificate receives them (the control)."""
    require("openssl")
    import socket

    import zenoh

    from app.commands.certs import make_certs
    from app.router import build_router_config
    from common.io.transport import ZenohTransport

    f = {k: str(v) for k, v in make_certs(tmp_path / "tls", [(n, ["127.0.0.1"]) for n in
                                                           ("router", "ma", "sa", "mb", "sb", "outsider")]).items()}
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        f["port"] = sk.getsockname()[1]
    tls = {"tls_ca": Path(f["ca.crt"]), "mtls": True}
    rc = RouterConfig(transport=TransportConfig(mode="router", listen=(f"tls/127.0.0.1:{f['port']}",),
                                                tls_cert=Path(f["router.crt"]), tls_key=Path(f["router.key"]), **tls),
                      acl=AclConfig(enabled=True, pair=(PairAcl("a", ("ma",), ("sa",)),
                                                        PairAcl("b", ("mb",), ("sb",)))))
    router = zenoh.open(build_router_config(rc))
    opened = []
    try:
        def daemon(session, cn, role):
            ep = f"tls/127.0.0.1:{f['port']}"
            cert, key = Path(f[f"{cn}.crt"]), Path(f[f"{cn}.key"])
            t = ZenohTransport(TransportConfig(session=session, mode="client", connect=(ep,), tls_cert=cert,
                                               tls_key=key, **tls), role)
            opened.append(t)
            return t

        ma, sa, intruder = daemon("a", "ma", "master"), daemon("a", "sa", "slave"), daemon("a", "mb", "master")
        obs = {cn: _client(f, cn, "teleop/a/m2s") for cn in ("outsider", "mb", "sa")}
        time.sleep(0.5)
        got = {"genuine": 0, "intruder": 0, "to_master": 0}
        for _ in range(300):
            ma.send(b"G" * 64)
            intruder.send(b"X" * 64)
            sa.send(b"S" * 64)
            for d in sa.poll():
                got["genuine" if d[:1] == b"G" else "intruder"] += 1
            got["to_master"] += len(ma.poll())
            time.sleep(0.002)
        time.sleep(0.2)
        for d in sa.poll():
            got["genuine" if d[:1] == b"G" else "intruder"] += 1
        counts = {}
        for cn, (s, sub) in obs.items():
            n = 0
            while sub.try_recv() is not None:
                n += 1
            counts[cn] = n
            s.close()
    finally:
        for t in opened:
            t.close()
        router.close()
    assert got["genuine"] > 250 and got["to_master"] > 250, got
    assert got["intruder"] == 0, got
    assert counts["outsider"] == 0 and counts["mb"] == 0, counts
    assert counts["sa"] > 250, counts


def test_print_zenoh_config_carries_the_acl(tmp_path, require):
    """`teleop router --print-zenoh-config` (the zenohd route): the JSON holds the TOML's ACL and TLS files."""
    require("openssl")
    from app.commands.certs import make_certs

    f = make_certs(tmp_path / "tls", [("router", ["127.0.0.1"])])
    toml = tmp_path / "r.toml"
    toml.write_text(f'[transport]\nlisten = ["tls/0.0.0.0:7447"]\ntls_cert = "{f["router.crt"]}"\n'
                    f'tls_key = "{f["router.key"]}"\ntls_ca = "{f["ca.crt"]}"\nmtls = true\n[acl]\nenabled = true\n'
                    '[[acl.pair]]\nsession = "c1"\nmaster = ["op1"]\nslave = ["rb1"]\n')
    r = subprocess.run([sys.executable, "-m", "app.cli", "router", "--config", str(toml), "--print-zenoh-config"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stderr
    z = json.loads(r.stdout)
    assert z["mode"] == "router" and z["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert z["transport"]["link"]["tls"]["listen_certificate"] == str(f["router.crt"])
    want = fleet_acl([PairAcl("c1", ("op1",), ("rb1",))])
    assert [x["id"] for x in z["access_control"]["policies"]] == [x["id"] for x in want["policies"]]
    assert z["access_control"]["default_permission"] == "deny" and z["access_control"]["enabled"]
