"""Issue 16: master and slave as Zenoh clients of a ``teleop router``, in three network namespaces. The
daemons' namespaces are each linked only to the router's, which does not forward IP: they have no route
to each other (checked), and everything they exchange crosses the Zenoh router. Delay is injected on each
daemon's egress towards the router (different per direction), and the master's predictor is fed by the
packets' own (in-band) RTT, the only probe that crosses a router. Everything is read back from the logs."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from app.pair import run_pair
from common.io.mcaplog import read_log
from tests.integration import faultlib as fl

pytestmark = [pytest.mark.root, pytest.mark.slow]

M2S_MS, S2M_MS = 30.0, 10.0  # master->router and slave->router (the router's own legs add ~0)


@pytest.fixture
def table(tmp_path):
    return fl.write_table(tmp_path / "table.json")


def _oneway_ms(st: np.ndarray, t0: int, t1: int) -> np.ndarray:
    """Per new peer packet taken in [t0, t1): arrival tick - its send stamp (ms). The namespaces share
    CLOCK_MONOTONIC, so this is the true one-way delay plus up to one tick of polling."""
    k = fl.new_packet_ticks(st)
    t = fl.t_ns(st)
    k = k[(t[k] >= t0) & (t[k] < t1)]
    return (t[k] - st["peer_send_ns"].astype(np.int64)[k]) / 1e6


def test_through_router_no_route_inband_rtt_and_router_restart(tmp_path, table, require):
    require("iptables", "ip", "ping")
    from probe.netem import NetemSpec

    spec = (NetemSpec(delay_ms=M2S_MS, jitter_ms=1.0), NetemSpec(delay_ms=S2M_MS, jitter_ms=0.5))
    marks: dict = {}

    def during(ctx):
        lab = ctx.lab
        # no route between the sites: the slave's address is unreachable from the master's namespace
        # (and the router's is reachable, so the check can fail)
        marks["to_slave"] = lab.a.run(["ping", "-c", "1", "-W", "1", lab.b.addr], check=False)
        marks["to_router"] = lab.a.run(["ping", "-c", "1", "-W", "1", lab.r.addr_to("a")], check=False)
        time.sleep(4.0)
        marks["kill_ns"] = time.monotonic_ns()
        ctx.router.send_signal(signal.SIGKILL)
        ctx.router.wait(timeout=5)
        time.sleep(1.0)
        marks["restart_ns"] = time.monotonic_ns()
        ctx.restart("router")

    res = run_pair(tmp_path / "run", table, 10.0, spec=spec, step_to_ms=None, mode="netns", router=True,
                   during=during, extra_master=["--timeout-ms", "300"], extra_slave=["--timeout-ms", "300"],
                   startup_timeout=90.0)  # measured: > 30 s for a daemon to start with the load average at 28
    assert res.t_up_ns is not None, res.stderr
    assert res.returncodes == {"master": 0, "slave": 0, "router": 0}, res.stderr
    assert marks["to_router"].returncode == 0, marks["to_router"].stdout + marks["to_router"].stderr
    assert marks["to_slave"].returncode != 0 and "unreachable" in marks["to_slave"].stderr.lower(), \
        marks["to_slave"].stdout + marks["to_slave"].stderr
    m, s = read_log(res.master_log), read_log(res.slave_log)
    ms, ss = m.channels["/master/state"], s.channels["/slave/state"]
    up, kill, back = res.t_up_ns, marks["kill_ns"], marks["restart_ns"]

    # before the kill: full rate, teleoperating, each direction delayed as injected. (Not "never safe":
    # measured with another job's real-time daemons on the 2 cores, a stall past the 300 ms timeout happens;
    # the watchdog doing its job is not the router's fault.)
    for st in (ms, ss):
        assert fl.ticks_per_wall(st, up, kill) >= 0.99
        assert fl.safe_mask(fl.window(st, up + 500_000_000, kill)).mean() < 0.02
    m2s = _oneway_ms(ss, up + 500_000_000, kill)
    s2m = _oneway_ms(ms, up + 500_000_000, kill)
    # lower bounds tight (nothing arrives before its injected delay), upper ones loose: the injector and
    # the daemons share 2 busy cores (measured quiet: medians 31.0 and 11.0 ms; loaded: up to 44.5 ms)
    assert M2S_MS - 1 < np.median(m2s) < M2S_MS + 20, np.median(m2s)
    assert S2M_MS - 1 < np.median(s2m) < S2M_MS + 20, np.median(s2m)
    # the in-band RTT crosses the router twice: RTT/2 is the mean of the two directions, not either one
    dl = m.channels["/master/delay"]
    td = dl["t_ns"].astype(np.int64)
    rtt = dl["inband_rtt_ms"][(td > up + 1_000_000_000) & (td < kill)]
    rtt = rtt[np.isfinite(rtt)]
    assert rtt.size > 20
    half = np.median(rtt) / 2
    true_mean = (np.median(m2s) + np.median(s2m)) / 2
    assert abs(half - true_mean) < 2.0 + 0.1 * true_mean, (half, true_mean)
    assert half < np.median(m2s) - 5 and half > np.median(s2m) + 5
    fc = dl["forecast_oneway_ms"][(td > up + 2_000_000_000) & (td < kill)]
    assert abs(np.median(fc) - true_mean) < 4.0, np.median(fc)

    # the router killed: both sides go safe (the watchdog, not a hang), and resume once it is back
    report = {"m2s_ms": float(np.median(m2s)), "s2m_ms": float(np.median(s2m)), "rtt_half_ms": float(half),
              "forecast_ms": float(np.median(fc))}
    for role, st in (("master", ms), ("slave", ss)):
        onsets = [i for i in fl.safe_onsets(st) if kill <= int(st["t_ns"][i]) < back + 500_000_000]
        assert onsets, "no safe state after the router died"
        assert (int(st["t_ns"][onsets[0]]) - kill) / 1e6 < 300 + M2S_MS + 50
        again = [i for i in fl.resumes(st) if int(st["t_ns"][i]) > back]
        assert again, "no resume after the router restarted"
        resume_s = (int(st["t_ns"][again[0]]) - back) / 1e9
        assert resume_s < 4.0, resume_s
        report[f"{role}_safe_after_kill_ms"] = (int(st["t_ns"][onsets[0]]) - kill) / 1e6
        report[f"{role}_resume_after_restart_s"] = resume_s
        end = int(st["t_ns"][-1])
        tail = fl.window(st, int(st["t_ns"][again[0]]) + 500_000_000, end - 200_000_000)
        assert len(tail) > 1000 and not fl.safe_mask(tail).any(), "not teleoperating after the restart"
    assert "ready" in res.stderr["router"]
    import json

    print(json.dumps({"router_netns": report}))


def _client(host, ep: str, key_expr: str, tls: dict, seconds: float) -> dict:
    """A Zenoh client in ``host``'s namespace subscribing to ``key_expr`` through the router at ``ep``:
    {"opened": bool, "samples": n} (a subprocess: the namespace must be in place before Zenoh's threads)."""
    code = (
        "import json, sys, time, zenoh\n"
        "c = zenoh.Config()\n"
        "c.insert_json5('mode', '\"client\"'); c.insert_json5('scouting/multicast/enabled', 'false')\n"
        f"c.insert_json5('connect/endpoints', json.dumps([{ep!r}]))\n"
        f"for k, v in {tls!r}.items(): c.insert_json5('transport/link/tls/' + k, json.dumps(v))\n"
        "try:\n"
        "    s = zenoh.open(c)\n"
        "except Exception as e:\n"
        "    print(json.dumps({'opened': False, 'error': str(e)[:200]})); sys.exit(0)\n"
        f"sub = s.declare_subscriber({key_expr!r}, zenoh.handlers.RingChannel(4096))\n"
        f"time.sleep({seconds})\n"
        "n = 0\n"
        "while sub.try_recv() is not None: n += 1\n"
        "s.close()\n"
        "print(json.dumps({'opened': True, 'samples': n}))\n")
    import json

    r = host.run([sys.executable, "-c", code], check=False, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_mtls_to_the_router_and_the_watchdog_through_it(tmp_path, table, require):
    """TLS with mutual authentication between each daemon and the router (certificates by ``teleop certs``,
    the router's valid for both its addresses); a client without a certificate is refused while one with
    the slave's certificate subscribes (so the refusal is the certificate's doing); then the master is
    killed and the slave's watchdog puts it safe within the timeout of the master's last packet."""
    require("iptables", "ip", "openssl")
    from app.commands.certs import make_certs

    files: dict = {}

    def before_start(lab):
        f = make_certs(tmp_path / "tls", [("router", [lab.r.addr_to("a"), lab.r.addr_to("b")]),
                                          ("master", [lab.a.addr]), ("slave", [lab.b.addr])])
        files.update({k: str(v) for k, v in f.items()})
        out = []
        for role in ("master", "slave"):
            t = tmp_path / f"{role}.toml"
            router_addr = lab.r.addr_to("a" if role == "master" else "b")
            t.write_text(f'[transport]\nmode = "client"\nconnect = ["tls/{router_addr}:7447"]\n'
                         f'tls_cert = "{f[role + ".crt"]}"\ntls_key = "{f[role + ".key"]}"\n'
                         f'tls_ca = "{f["ca.crt"]}"\nmtls = true\n')
            out.append(["--config", str(t)])
        return out[0], out[1], ["--tls-cert", files["router.crt"], "--tls-key", files["router.key"],
                                "--tls-ca", files["ca.crt"], "--mtls"]

    marks: dict = {}

    def during(ctx):
        lab = ctx.lab
        ep = f"tls/{lab.r.addr_to('a')}:7447"
        marks["nocert"] = _client(lab.a, ep, "teleop/default/m2s", {"root_ca_certificate": files["ca.crt"]}, 1.0)
        marks["slavecert"] = _client(lab.a, ep, "teleop/default/m2s", {
            "root_ca_certificate": files["ca.crt"], "enable_mtls": True,
            "connect_certificate": files["slave.crt"], "connect_private_key": files["slave.key"]}, 1.5)
        marks["kill_ns"] = time.monotonic_ns()
        ctx.master.send_signal(signal.SIGKILL)
        ctx.master.wait(timeout=5)
        time.sleep(2.0)  # the slave comes to rest (safe: damping only)

    res = run_pair(tmp_path / "run", table, 5.0, delay_ms=10, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   router=True, proto="tls", before_start=before_start, during=during, startup_timeout=90.0)
    assert res.t_up_ns is not None, res.stderr
    assert res.returncodes["master"] == -signal.SIGKILL and res.returncodes["slave"] == 0, res.stderr
    assert not marks["nocert"]["opened"], marks["nocert"]
    # the control: the same client with a certificate gets the master's samples (> 20 in 1.5 s; 1500 when
    # quiet, 94 in 1 s measured with the load average at 18)
    assert marks["slavecert"]["opened"] and marks["slavecert"]["samples"] > 20, marks["slavecert"]
    s = read_log(res.slave_log)
    st = s.channels["/slave/state"]
    live = st[~fl.safe_mask(st)]
    assert len(live) > 1000, "teleoperation over mTLS through the router never ran"
    t = fl.t_ns(st)
    # the last tick the slave was live (as in the direct test): never later than the timeout after the
    # master's death, plus the path's delay and a margin for a late tick; then safe to the end
    live_idx = np.nonzero(~fl.safe_mask(st))[0]
    first_safe = int(live_idx[-1]) + 1
    assert first_safe < len(st), "the slave did not go safe after the master died"
    assert (int(t[first_safe]) - marks["kill_ns"]) / 1e6 < 100.0 + 10.0 + 50.0, "live too long after the kill"
    if int(t[first_safe - 1]) > marks["kill_ns"]:  # it was live when the master died: the watchdog on time
        # tol 10 ms, not the direct case's 3: the slave's own age baseline is half its smallest in-band RTT
        # (two router hops each way, over TCP); measured under a load average of 28: the safe tick at an age
        # of 117 ms after a 14 ms loop stall, which 3 ms calls late
        gap_ms = (int(t[first_safe]) - int(t[first_safe - 1])) / 1e6
        assert fl.watchdog_on_time(st, first_safe, 100.0, tol_ms=10.0), \
            (fl.held_age_ms(st, first_safe), fl.held_age_ms(st, first_safe - 1), gap_ms)
    assert abs(st["xdot"][-1]) < 1e-3


def test_client_mode_refuses_udp_in_one_line():
    r = subprocess.run([sys.executable, "-m", "app.cli", "slave", "--zenoh-mode", "client", "--connect",
                        "udp/10.0.0.1:7447", "--insecure", "--duration", "1"], capture_output=True, text=True,
                       timeout=60, cwd=fl.REPO)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "tcp/ or tls/" in r.stderr
