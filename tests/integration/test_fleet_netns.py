"""Issue 16: a fleet of N = 10 operator/robot pairs on one ``teleop router`` (mutual TLS, the per-pair ACL of
app/router.py), every master in one namespace, every slave in another, no route between them. Each pair
teleoperates, alone on its keys; a robot whose operator is away cannot be driven by another pair's station
that takes its session name (the ACL drops it at the router) nor by one holding its operator's certificate
but not its key (the slave's HMAC check refuses every packet); and clients outside the ACL subscribe to a
pair's keys and get nothing, while the pair's own certificate gets the samples (so the check can fail).
The daemons run at 100 Hz: 20 real daemons at 1 kHz do not fit on 2 shared cores (bench/bench_router.py
measures the router at 1 kHz)."""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import pytest

from app.fleet import run_fleet
from app.pair import write_key
from common.io.mcaplog import read_log
from tests.integration import faultlib as fl

pytestmark = [pytest.mark.root, pytest.mark.slow]

N = 10
RATE = 100.0
VICTIM = N  # an 11th pair in the ACL: its robot runs, its operator does not
AUTH = ("length", "magic", "version", "reserved", "bad_tag")  # /net/counters: refused unauthenticated


def refused(c: dict) -> int:
    return sum(c.get(k, 0) for k in AUTH)


def _observers(lab, files: dict, who: dict, seconds: float, ra: str) -> dict:
    """Raw Zenoh clients, one per ``who`` entry ``name: (certificate CN, key expression)``, all subscribed at
    once through the router for ``seconds`` (one subprocess in the operators' namespace, so that Zenoh's
    threads start there): ``{name: samples received}``."""
    tls = {name: {"root_ca_certificate": files["ca.crt"], "enable_mtls": True,
                  "connect_certificate": files[f"{cn}.crt"], "connect_private_key": files[f"{cn}.key"]}
           for name, (cn, _) in who.items()}
    keys = {name: ke for name, (_, ke) in who.items()}
    code = (
        "import json, time, zenoh\n"
        "subs = {}\n"
        f"for name, tls in {tls!r}.items():\n"
        "    c = zenoh.Config()\n"
        "    c.insert_json5('mode', '\"client\"'); c.insert_json5('scouting/multicast/enabled', 'false')\n"
        f"    c.insert_json5('connect/endpoints', json.dumps(['tls/{ra}:7447']))\n"
        "    for k, v in tls.items(): c.insert_json5('transport/link/tls/' + k, json.dumps(v))\n"
        "    s = zenoh.open(c)\n"
        f"    subs[name] = (s, s.declare_subscriber({keys!r}[name], zenoh.handlers.RingChannel(100000)))\n"
        f"time.sleep({seconds})\n"
        "out = {}\n"
        "for name, (s, sub) in subs.items():\n"
        "    n = 0\n"
        "    while sub.try_recv() is not None: n += 1\n"
        "    out[name] = n\n"
        "    s.close()\n"
        "print(json.dumps(out))\n")
    r = lab.a.run([sys.executable, "-c", code], check=False, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_ten_pairs_on_one_router_each_isolated(tmp_path, require):
    require("iptables", "ip", "openssl")
    import signal

    table = fl.write_table(tmp_path / "table.json")
    marks: dict = {}
    dur = 9.0

    def during(ctx):
        lab, files = ctx.lab, ctx.files
        ra, rb = ctx.router_addr
        # the victim robot (pair VICTIM, in the ACL) waits for its operator
        vkey = write_key(ctx.out / "victim.key")
        vcfg = ctx.config("victim_slave", f"pair{VICTIM}", "slave", f"s{VICTIM}", vkey)
        ctx.spawn("victim_slave", "b", ["slave", "--json", "--realtime", "--config", str(vcfg), "--echo-bind", "",
                                        "--duration", "60"])
        assert ctx.wait_event("victim_slave", "start"), ctx.lines["victim_slave"]  # safe: no master
        common = ["--json", "--realtime", "--gains-fixed", "10,0", "--probe", "none", "--duration", "60"]
        # 1. pair 3's operator station, configured with the victim's session name (its own key and
        #    certificate): the ACL confines m3 to teleop/pair3/**, so nothing reaches the victim
        icfg = ctx.config("intruder_acl", f"pair{VICTIM}", "master", "m3", ctx.out / "pair3.key")
        marks["acl_t0"] = time.monotonic_ns()
        p = ctx.spawn("intruder_acl", "a", ["master", "--config", str(icfg), *common])
        assert ctx.wait_event("intruder_acl", "start"), ctx.lines["intruder_acl"]
        # meanwhile: subscribers outside the ACL, and the control with the pair's own certificate
        marks["observers"] = _observers(lab, files, {
            "outsider": ("outsider", "teleop/pair0/m2s"), "outsider_all": ("outsider", "teleop/**"),
            "other_pair": ("m1", "teleop/pair0/m2s"), "own_cert": ("s0", "teleop/pair0/m2s")}, 2.0, ra)
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=20)
        marks["acl_t1"] = time.monotonic_ns()
        time.sleep(1.0)  # the victim's counters row after the first intruder is logged (every 1 s at 100 Hz)
        # 2. the victim's operator certificate (the ACL lets it in) but not the victim's key
        wrong = write_key(ctx.out / "wrong.key")
        hcfg = ctx.config("intruder_key", f"pair{VICTIM}", "master", f"m{VICTIM}", wrong)
        marks["key_t0"] = time.monotonic_ns()
        ctx.spawn("intruder_key", "a", ["master", "--config", str(hcfg), *common])
        assert ctx.wait_event("intruder_key", "start"), ctx.lines["intruder_key"]
        # from the victim's first refusal on (its "auth_fail" line), not from the intruder's start: the
        # intruder's TLS session to the router took more than 3 s once in CI (26 processes on 2 cores)
        assert ctx.wait_event("victim_slave", "auth_fail", timeout=60.0), ctx.lines["victim_slave"]
        time.sleep(3.0)
        marks["key_t1"] = time.monotonic_ns()

    t0 = time.monotonic()
    res = run_fleet(tmp_path / "fleet", N, table, dur, rate_hz=RATE, during=during, extra_cns=("outsider",),
                    extra_pairs=(VICTIM,), startup_timeout=240.0)  # 20+ daemons start (twice the processes
    # with run.log_process): ~20 s quiet; with the load average at 16 not one had printed a line in 120 s
    wall = time.monotonic() - t0
    if res.t_up_ns is None:  # name the daemons that never came up, with their last words
        down = {k: (res.returncodes.get(k), v[-300:]) for k, v in res.stderr.items() if '"link_up"' not in v}
        pytest.fail(f"not every pair came up: {down}")
    for k, rc in res.returncodes.items():
        assert rc == 0, (k, rc, res.stderr.get(k, "")[-600:])
    up = res.t_up_ns
    rates, safe_frac = [], []
    for i in range(N):
        m, s = read_log(res.logs[("master", i)]), read_log(res.logs[("slave", i)])
        for log, role in ((m, "master"), (s, "slave")):
            st = log.channels[f"/{role}/state"]
            w = fl.window(st, up, up + int(dur * 1e9) - 500_000_000)
            rate = fl.ticks_per_wall(st, up, up + int(dur * 1e9) - 500_000_000) * 1000 / RATE
            rates.append(rate)
            assert rate >= 0.97, (role, i, rate)
            # teleoperating, and only with its own peer: no refusals of any kind. (Not "never safe": 25
            # processes start on 2 shared cores during the run, and a stall of 100 ms trips the watchdog,
            # as it should; measured without SCHED_FIFO: every pair safe at the same moments.)
            live = ~fl.safe_mask(w[w["t_ns"].astype(np.int64) > up + 500_000_000])
            safe_frac.append(1 - live.mean())
            assert live.mean() > 0.9, (role, i, live.mean())
            kinds = {e["kind"] for e in log.events}
            assert not kinds & {"auth_fail", "second_peer", "foreign_session", "replay"}, (role, i, kinds)
            c = fl.counters_at(log, up + int(dur * 1e9))
            assert refused(c) == 0 and c["session"] == 0 and c["rx_ok"] > 0.5 * RATE * dur, (role, i, c)
        # its master drove it (the simulated hand moves the master; at 100 Hz the default task's tracking
        # is poor, so only "it moved" is asserted; the victim below stays exactly at rest)
        assert np.ptp(s.channels["/slave/state"]["x"]) > 1e-3, i

    v = read_log(res.out / "victim_slave.mcap")
    vs = v.channels["/slave/state"]
    assert len(vs) > 5 * RATE
    assert fl.safe_mask(vs).all(), "the victim robot left its safe state"
    assert np.max(np.abs(vs["x"])) < 1e-9 and np.max(np.abs(vs["xdot"])) < 1e-9, "the victim robot moved"
    # the first intruder never reached it (ACL); the second did and was refused by the HMAC
    c_acl = fl.counters_at(v, marks["acl_t1"] + 900_000_000)
    c_key = fl.counters_at(v, marks["key_t1"])
    assert refused(c_acl) == 0 and c_acl["rx_ok"] == 0, c_acl
    assert c_key["bad_tag"] > 0.5 * RATE * 2, c_key  # ~RATE per second for ~3 s
    assert c_key["rx_ok"] == 0, c_key
    # subscribers outside the ACL get nothing; the pair's own certificate gets the samples
    obs = marks["observers"]
    assert obs["outsider"] == 0 and obs["outsider_all"] == 0 and obs["other_pair"] == 0, obs
    assert obs["own_cert"] > 0.5 * RATE * 2.0, obs
    print(json.dumps({"fleet_test": {"pairs": N, "rate_hz": RATE, "wall_s": round(wall, 1),
                                     "min_rate": round(min(rates), 4),
                                     "max_safe_frac": round(max(safe_frac), 4), "router_cpu_s": res.router_cpu_s,
                                     "victim": {"acl": refused(c_acl), "key": refused(c_key)}, "observers": obs}}))
