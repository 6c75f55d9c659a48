"""master.daemon: the master's config defaults, how its core is built (table, policy, predictor, link) and
what runs beside its loop: a prober whose samples feed the core and are logged, and one that cannot start
refused in one line before any log exists."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace

import pytest

from common.errors import UserError
from common.io.logschema import ProbeRttRow
from common.io.runconfig import LinkConfig, session_id
from master import DEFAULT_TABLE
from master.daemon import MasterConfig, MasterRole, MasterSide, ProbeConfig, build_core
from master.policy import PolicyParams


def test_config_defaults():
    c = MasterConfig()
    assert c.session == "default" and c.table is None and c.probe.kind == "inband"
    assert c.probe.predictor == "jump-ar" and c.probe.port == 7450 and c.probe.rate_hz == 20.0
    # the master connects to the slave and listens on loopback only
    assert c.transport.connect == ("udp/127.0.0.1:7447",) and c.transport.listen == ("udp/127.0.0.1:7448",)
    assert c.control.rate_hz == 1000.0 and c.control.timeout_ms == 100.0 and not c.link.insecure


def test_build_core_wires_table_policy_predictor_and_link():
    cfg = replace(MasterConfig(session="lab1", table=DEFAULT_TABLE), probe=ProbeConfig(rate_hz=20.0))
    core = build_core(cfg, None)
    assert core.link.role == "master" and core.link.session_id == session_id("lab1")
    assert core.policy.table is not None and core.predictor is not None
    assert core.inband_every == 50  # in-band RTT sampled at the probe rate: 1000 Hz / 20 Hz
    assert build_core(replace(cfg, probe=ProbeConfig(kind="udp")), None).inband_every is None
    fixed = build_core(replace(MasterConfig(), policy=PolicyParams(mode="fixed", b=14.0)), None)
    assert fixed.policy.b == 14.0 and fixed.policy.table is None


def test_the_loop_refits_on_the_numpy_path_unless_told_otherwise():
    # numba would put ~110 MB of LLVM into the (mlockall'd) loop process for 20 fits a second
    from probe import arjit

    cfg = replace(MasterConfig(table=DEFAULT_TABLE), probe=ProbeConfig(kind="udp"))
    assert not cfg.probe.compiled_ar and not build_core(cfg, None).predictor._yw.use_jit
    on = build_core(replace(cfg, probe=ProbeConfig(kind="udp", compiled_ar=True)), None)
    assert on.predictor._yw.use_jit == (arjit.kernel() is not None)


@pytest.mark.parametrize("cfg, match", [
    (MasterConfig(), "give a gain table"),
    (MasterConfig(table=DEFAULT_TABLE, probe=ProbeConfig(predictor="crystal-ball")), "probe.predictor: "),
])
def test_build_core_refusals(cfg, match):
    with pytest.raises(UserError, match=match):
        build_core(cfg, None)


def test_bad_table_refused(tmp_path):
    t = tmp_path / "t.json"
    t.write_text(json.dumps({"schema_version": 1}))
    with pytest.raises(UserError, match="gain table refused: "):
        build_core(MasterConfig(table=t), None)


def test_the_probers_samples_feed_the_core_and_are_logged():
    from probe.udpecho import EchoServer

    stop = threading.Event()
    srv = EchoServer(("127.0.0.1", 0), rate_limit=None)
    th = srv.start_thread(stop)
    cfg = MasterConfig(table=DEFAULT_TABLE, probe=ProbeConfig(kind="udp", target="127.0.0.1", port=srv.address[1],
                                                              rate_hz=200.0), link=LinkConfig(insecure=True))
    core = build_core(cfg, None)
    side = MasterSide(cfg, core)
    rows = []
    try:
        side.start()
        deadline = time.monotonic() + 20
        while len(rows) < 5 and time.monotonic() < deadline:
            rows += side.before_tick(time.monotonic_ns())
            time.sleep(0.01)
    finally:
        side.close()
        stop.set()
        th.join(2)
        srv.close()
    assert len(rows) >= 5 and all(t == "/probe/rtt" and isinstance(r, ProbeRttRow) for t, r in rows)
    assert [r.seq for _, r in rows] == sorted(r.seq for _, r in rows)
    assert core.last_rtt_ms == rows[-1][1].rtt_ms and 0 < core.last_rtt_ms < 100
    assert MasterSide.topics == ("/master/delay", "/probe/rtt") and side.summary()["prober"]["sent"] >= 5


def test_a_prober_that_cannot_start_is_one_line_before_any_log(tmp_path, capsys):
    from app.cli import main

    cfg = MasterConfig(table=DEFAULT_TABLE, probe=ProbeConfig(kind="udp", target="no.such.host.invalid"),
                       link=LinkConfig(insecure=True))
    with pytest.raises(UserError, match="probe: .*no.such.host.invalid"):
        MasterSide(cfg, build_core(cfg, None))
    assert MasterSide(MasterConfig(), None).prober is None  # in-band RTT: no thread beside the loop
    log = tmp_path / "m.mcap"
    assert main(["master", "--insecure", "--table", "default", "--probe", "udp", "--probe-target",
                 "no.such.host.invalid", "--duration", "1", "--log", str(log)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "probe: cannot resolve" in err and not log.exists()


def test_role():
    role = MasterRole()
    cfg = MasterConfig(table=DEFAULT_TABLE)
    assert role.name == "master" and role.table(cfg) == DEFAULT_TABLE
    assert role.build_core(cfg, None).link.role == "master"
    assert isinstance(role.open_side(cfg, None), MasterSide)
