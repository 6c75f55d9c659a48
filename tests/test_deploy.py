"""deploy/: the Foxglove layout plots fields the daemons really log; the systemd units are valid and hardened."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from common.errors import EXIT_NO_SPACE
from common.io import logschema

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"


def _paths(layout: dict) -> list[str]:
    out = []
    for cfg in layout["configById"].values():
        out += [p["value"] for p in cfg.get("paths", [])]
        if "topicPath" in cfg:
            out.append(cfg["topicPath"])
    return out


def _panel_ids(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panel_ids(node["first"]) + _panel_ids(node["second"])


def test_foxglove_layout_references_logged_fields():
    layout = json.loads((DEPLOY / "foxglove" / "waveteleop-layout.json").read_text())
    assert sorted(_panel_ids(layout["layout"])) == sorted(layout["configById"])
    paths = _paths(layout)
    assert len(paths) > 10
    for p in paths:
        topic, _, field = p.partition(".")
        if topic == "/events":
            continue
        assert topic in logschema.TOPICS, p
        assert field in {f.name for f in logschema.TOPICS[topic].fields}, p
    for pid, cfg in layout["configById"].items():
        if pid.startswith("Plot!"):  # every plot says its unit
            assert re.search(r"\[.+\]|\(0/1\)", cfg["title"]), cfg["title"]


UNITS = sorted(DEPLOY.glob("systemd/*.service"))


@pytest.mark.parametrize("unit", UNITS, ids=[u.name for u in UNITS])
def test_systemd_units_are_hardened_and_notify(unit):
    text = unit.read_text()
    keys = dict(re.findall(r"^(\w+)=(.*)$", text, re.M))
    assert keys["Type"] == "notify" and keys["User"] == "waveteleop"
    for k, v in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                 ("PrivateTmp", "yes")):
        assert keys[k] == v, k
    caps = keys["AmbientCapabilities"]
    if unit.name == "waveteleop-router.service":
        # the router needs no capability (unprivileged port, no real-time priority)
        assert caps == "" and keys["CapabilityBoundingSet"] == "" and keys["RestrictRealtime"] == "yes"
        assert "teleop router --config /etc/waveteleop/router.toml" in keys["ExecStart"]
    else:
        assert "CAP_SYS_NICE" in caps and keys["CapabilityBoundingSet"] == caps
        assert "RestrictRealtime" not in keys  # it would forbid SCHED_FIFO
        # a full disk at start exits with its own code, and systemd must not restart into it every RestartSec
        assert keys["Restart"] == "on-failure" and str(EXIT_NO_SPACE) in keys["RestartPreventExitStatus"].split()
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed")
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    problems = [ln for ln in r.stderr.splitlines() if ln.strip() and "ExecStart" not in ln
                and "/opt/waveteleop" not in ln]
    assert not problems, problems
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)], capture_output=True, text=True)
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", r.stdout + r.stderr)
    if m is None:
        pytest.skip("this systemd-analyze has no offline security report")
    assert float(m.group(1)) < 5.0, r.stdout[-500:]


def test_router_toml_parses_and_has_tls_and_an_acl():
    from app.router import load_router_config

    cfg = load_router_config(DEPLOY / "router.toml", {})
    t = cfg.transport
    assert t.mode == "router" and t.mtls and all(ep.startswith("tls/") for ep in t.listen)
    assert cfg.acl.enabled and len(cfg.acl.pair) >= 2
    assert len({cn for p in cfg.acl.pair for cn in (*p.master, *p.slave)}) == 2 * len(cfg.acl.pair)


def test_router_json5_is_the_toml_in_zenoh_form():
    """deploy/zenoh/router.json5 (for zenohd) parses as a Zenoh config and carries exactly the ACL, TLS files and
    endpoints that deploy/router.toml makes `teleop router` build."""
    zenoh = pytest.importorskip("zenoh")
    from app.router import fleet_acl, load_router_config

    cfg = load_router_config(DEPLOY / "router.toml", {})
    z = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    assert json.loads(z.get_json("mode")) == "router"
    assert json.loads(z.get_json("listen/endpoints")) == list(cfg.transport.listen)
    tls = json.loads(z.get_json("transport/link/tls"))
    t = cfg.transport
    assert (tls["root_ca_certificate"], tls["listen_certificate"], tls["listen_private_key"], tls["enable_mtls"]) == \
        (str(t.tls_ca), str(t.tls_cert), str(t.tls_key), True)
    got = json.loads(z.get_json("access_control"))
    want = fleet_acl(cfg.acl.pair)
    assert got["enabled"] and got["default_permission"] == "deny"
    for k in ("rules", "subjects", "policies"):  # Zenoh fills in the optional fields it knows: compare ours
        assert [{f: x[f] for f in w} for x, w in zip(got[k], want[k], strict=True)] == want[k], k


@pytest.mark.parametrize("name", ["peer-udp.json5", "tls-peer.json5", "router.json5"])
def test_zenoh_configs_parse(name):
    zenoh = pytest.importorskip("zenoh")
    zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))


def test_the_readme_device_driver_example_drives_a_zenoh_device():
    """deploy/examples/device_driver.py, run as a user runs it, is a device a daemon's ZenohDevice can drive:
    a commanded force moves its mass along that axis only."""
    import subprocess
    import sys
    import time

    import numpy as np

    from common.io.zdevice import DeviceLinkConfig, ZenohDevice

    dev = ZenohDevice(DeviceLinkConfig(session="readme-example", role="slave", dof=3))
    proc = subprocess.Popen([sys.executable, str(ROOT / "deploy" / "examples" / "device_driver.py"), "--session",
                             "readme-example", "--seconds", "20"], cwd=ROOT)
    try:
        dev.set_safe(time.monotonic_ns(), False)
        st, t_end = None, time.monotonic() + 15.0
        while time.monotonic() < t_end:
            now = time.monotonic_ns()
            dev.command(now, np.array([1.0, 0.0, 0.0]), 0.0)
            st = dev.read(now)
            if st is not None and st.x[0] > 0.01:
                break
            time.sleep(0.001)
        assert st is not None, "the example never published a state"
        assert st.x[0] > 0.01 and st.x[1] == 0.0 and st.x[2] == 0.0, st
        assert np.isnan(st.f_ext).all()  # it does not measure the external force, and says so
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        dev.close()
