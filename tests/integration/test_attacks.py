"""Attacks from a third namespace on the real daemon pair (issue 5, "Attacks and bad input"), asserted
from the MCAP logs and the daemons' own reports: raw junk at the slave's Zenoh UDP port and its echo
port, then a rogue Zenoh peer publishing forged, malformed and replayed packets on the master's key.
Everything that reaches our decoder is refused and counted by reason; every tick the slave ran was
driven by a genuine master packet; the loop keeps 1 kHz. And Zenoh over mutual TLS between the two
namespaces works while a peer with a certificate from another CA cannot join."""

from __future__ import annotations

import json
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

N = 2000  # datagrams per kind; the attacker also stops any phase after 10 s
RATE = 5000.0  # per second


def _report(name: str, **numbers) -> None:
    print(f"MEASURED {name} " + json.dumps(numbers, default=float))


def _udp_snmp(host) -> dict:
    """The namespace's kernel UDP counters (/proc/net/snmp): RcvbufErrors counts datagrams dropped
    because a socket's receive buffer was full -- they never reach any decoder."""
    lines = [ln.split() for ln in host.run(["cat", "/proc/net/snmp"]).stdout.splitlines() if ln.startswith("Udp:")]
    return dict(zip(lines[0][1:], map(int, lines[1][1:]), strict=True))


def _last_json(text: str, role: str) -> dict:
    for line in reversed(text.splitlines()):
        if line.startswith('{"role": "' + role + '"'):
            return json.loads(line)
    raise AssertionError(f"no final report from the {role}: {text[-2000:]}")


def test_attacks_from_a_third_namespace(tmp_path, table, require):
    require("iptables", "ip", "tcpdump")
    marks: dict = {}
    pcap = tmp_path / "capture.pcap"

    def attack(ctx):
        # the attacker reaches the slave's address on the master link through the slave's host, and
        # captures genuine master->slave traffic on the wire
        b, c = fl.capture_master_stream(ctx.lab, pcap)
        marks["snmp0"] = _udp_snmp(b)
        marks["raw0"] = time.monotonic_ns()
        marks["raw"] = fl.attacker(c, "raw", b.addr, "--replay", pcap, "--n", N, "--rate", 4 * RATE)
        marks["raw1"] = time.monotonic_ns()
        time.sleep(0.3)
        marks["snmp1"] = _udp_snmp(b)
        marks["z0"] = time.monotonic_ns()
        marks["zenoh"] = fl.attacker(c, "zenoh", b.addr, "--replay", pcap, "--n", N, "--rate", RATE)
        marks["z1"] = time.monotonic_ns()

    res = run_pair(tmp_path / "run", table, 14.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   attacker=True, during=attack)
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    raw, zen = marks["raw"], marks["zenoh"]
    assert raw["replay_packets"] > 100 and raw["replay_frames"] > 100, raw
    m, s = read_log(res.master_log), read_log(res.slave_log)
    ms, ss = m.channels["/master/state"], s.channels["/slave/state"]

    # 1. raw datagrams at the Zenoh port: Zenoh refuses them (no session from that address); none
    #    reaches our decoder, and the link is not disturbed
    c0, c1 = fl.counters_at(s, marks["raw0"]), fl.counters_at(s, marks["raw1"] + 150_000_000)
    refusals = ("length", "magic", "version", "reserved", "bad_tag", "session", "direction", "non_finite",
                "bad_gain", "duplicate", "too_old", "stale", "epoch", "old_epoch", "unproven", "second_peer", "late")
    # ("late" is left out: it counts *genuine* packets the network or the loaded machine held longer than
    # the watchdog timeout -- refused since issue 8, where they used to reach the plant -- not the attacker's)
    raw_reached = {k: c1[k] - c0[k] for k in refusals if c1[k] != c0[k] and k != "late"}
    late_during_raw = c1["late"] - c0["late"]
    assert raw_reached == {}, f"raw junk reached the decoder: {raw_reached}"
    sent_raw_zenoh = sum(v for k, v in raw["sent"].items() if k.startswith("zenoh/") and "error" not in k)
    sent_raw_echo = sum(v for k, v in raw["sent"].items() if k.startswith("echo/") and "error" not in k)
    assert sent_raw_zenoh >= 4 * N * 0.9 and sent_raw_echo >= 3 * N * 0.9, raw

    # 2. the rogue Zenoh peer: joined, and everything it published that reached us is refused by reason
    assert zen["joined"], "the rogue peer could not join the slave's udp/ session (then it tests nothing)"
    z0, z1 = fl.counters_at(s, marks["z0"]), fl.counters_at(s, marks["z1"] + 300_000_000)
    got = {k: z1[k] - z0[k] for k in (*refusals, "rx_ok")}
    sent = zen["sent"]
    forged = sent.get("wrong_key", 0) + sent.get("no_key", 0)
    malformed_len = sent.get("truncated", 0) + sent.get("oversized", 0)
    replays = sent.get("replay", 0)
    # Zenoh delivers what the rogue peer publishes (BLOCK on its side, no reordering on this link); when
    # the loaded machine stalls the slave's loop, its 64-slot receive ring overflows and loses some (94 %
    # arrived in one run at load 7); never more arrivals than were sent
    for reason, n_sent in (("bad_tag", forged), ("length", malformed_len), ("magic", sent.get("random", 0))):
        assert 0.8 * n_sent <= got[reason] <= n_sent, (reason, got[reason], n_sent, got)
    replay_refused = got["duplicate"] + got["too_old"] + got["stale"]
    assert 0.8 * replays <= replay_refused <= replays, (replay_refused, replays, got)
    for reason in ("version", "reserved", "session", "direction", "non_finite", "epoch", "old_epoch", "second_peer"):
        assert got[reason] == 0, got
    # visibility (issue 8): the wrong-key traffic produced an /events entry (rate-limited: one a second)
    # and a stderr line, within 1 s of the first forged packet counted
    nc = s.channels["/net/counters"]
    tc = nc["t_ns"].astype(np.int64)
    bad_rows = np.nonzero((nc["bad_tag"].astype(np.int64) > z0["bad_tag"]) & (tc >= marks["z0"]))[0]
    assert bad_rows.size, "no bad_tag counted"
    t_first_row = int(tc[bad_rows[0]])
    auth = [e for e in s.events if e["kind"] == "auth_fail" and e["t_ns"] >= marks["z0"]]
    assert auth, "no auth_fail event"
    auth_delay_ms = (auth[0]["t_ns"] - t_first_row) / 1e6
    assert auth_delay_ms <= 1000.0, f"auth_fail event {auth_delay_ms:.0f} ms after the first bad_tag row"
    span_s = (marks["z1"] - marks["z0"]) / 1e9
    assert len(auth) <= span_s + 3, f"{len(auth)} auth_fail events in {span_s:.1f} s: not rate-limited"
    assert '"event": "auth_fail"' in res.stderr["slave"]  # the stderr line (JSON under app.pair)

    # 3. the slave did not move because of them: every packet it held came from the master, unchanged
    mseq = ms["seq"].astype(np.int64)
    order = np.argsort(mseq)
    held = ss[ss["has_peer"].astype(bool)]
    pos = np.searchsorted(mseq[order], held["peer_seq"].astype(np.int64))
    pos = np.minimum(pos, len(order) - 1)
    idx = order[pos]
    genuine = (mseq[idx] == held["peer_seq"].astype(np.int64)) & \
              (ms["t_ns"][idx] == held["peer_send_ns"]) & (ms["wave_out"][idx] == held["wave_in"])
    # the master's log may end a flush earlier than the slave's: only the ticks it covers are checked
    covered = held["peer_seq"].astype(np.int64) <= mseq.max()
    assert covered.sum() > 5000 and genuine[covered].all(), f"{(~genuine[covered]).sum()} ticks held a foreign packet"
    w = fl.window(ss, marks["raw0"], marks["z1"])
    live_frac = float(np.mean(~fl.safe_mask(w)))
    # late packets on the loaded machine (attacker included) trip the watchdog now and then: 96.6 % live
    # measured at load ~7, 100 % at load ~3
    assert live_frac > 0.9, f"slave live only {live_frac:.1%} of the attack"

    # 4. the loop kept 1 kHz through the attacks: ticks within 1 % of wall time -- or, when the shared
    #    machine itself costs ticks (0.978 once at load ~7), no worse than after the attacks
    rate_s = fl.ticks_per_wall(ss, marks["raw0"], marks["z1"])
    rate_m = fl.ticks_per_wall(ms, marks["raw0"], marks["z1"])
    end = min(int(ss["t_ns"][-1]), int(ms["t_ns"][-1])) - 300_000_000
    if end - marks["z1"] > 1_300_000_000:
        base_s = fl.ticks_per_wall(ss, marks["z1"] + 300_000_000, end)
        base_m = fl.ticks_per_wall(ms, marks["z1"] + 300_000_000, end)
    else:  # the attacks ran into the end of the run (slow start-up under load): no baseline, 1 % it is
        base_s = base_m = 1.0
    assert rate_s >= min(0.99, base_s - 0.01) and rate_m >= min(0.99, base_m - 0.01), (rate_s, rate_m, base_s, base_m)

    # 5. the echo port: junk dropped by reason, the request flood rate-limited, the prober still served
    echo = _last_json(res.stderr["slave"], "slave")["echo"]
    dropped = echo["dropped"]
    # every junk datagram is either counted by the echo decoder or was dropped by the kernel because the
    # server's buffer was full (its thread is not real-time: under load it falls behind a 20 kHz flood)
    junk = sum(raw["sent"].get(f"echo/{k}", 0) for k in ("truncated", "oversized", "random"))
    echo_counted = sum(dropped.get(k, 0) for k in ("short", "bad_magic", "bad_version", "bad_kind", "bad_length"))
    rcvbuf = marks["snmp1"]["RcvbufErrors"] - marks["snmp0"]["RcvbufErrors"]
    assert echo_counted <= junk and echo_counted + rcvbuf >= 0.9 * junk, (dropped, rcvbuf, junk)
    # the per-source bucket (2000/s, burst 2000) must bite when the flood outruns it; on a loaded machine
    # the attacker itself may not (then it is only reported)
    flood_rate = raw["sent"].get("echo/request_flood", 0) / max(raw["spans_s"].get("echo/request_flood", 1.0), 1e-3)
    flood_excess = raw["sent"].get("echo/request_flood", 0) - 2000 - 2000 * raw["spans_s"].get("echo/request_flood", 0)
    if flood_excess > 1000:
        # the echo is keyed with the link key by default (issue 8): the flood's untagged requests are
        # refused before the bucket; an unkeyed echo would rate-limit them
        assert dropped.get("rate_limited", 0) + dropped.get("untagged", 0) > 0, (dropped, flood_rate)
    probe = m.channels["/probe/rtt"]
    pw = probe[(probe["t_ns"].astype(np.int64) >= marks["raw0"]) & (probe["t_ns"].astype(np.int64) <= marks["raw1"])]
    assert len(pw) and np.isfinite(pw["rtt_ms"]).mean() > 0.9, "the master's probes were starved by the flood"
    _report("attacks", raw_sent=raw["sent"], raw_reached_decoder=raw_reached, raw_s=raw["elapsed_s"],
            echo=echo, echo_answers_to_attacker=raw["echo_answers"], zenoh_sent=sent, zenoh_s=zen["elapsed_s"],
            slave_counted=got, ticks_per_ms_slave=rate_s, ticks_per_ms_master=rate_m, after_attack=(base_s, base_m),
            live=live_frac, echo_flood_rate=flood_rate, kernel_rcvbuf_drops=rcvbuf,
            late_genuine_during_raw=late_during_raw, auth_fail_events=len(auth),
            auth_fail_first_ms_vs_counter_row=auth_delay_ms,
            genuine_ticks=int(covered.sum()))


def _certs(d, lab) -> dict:
    """A CA, master and slave certificates from it (the slave's for its address on the link), and a
    rogue CA with its own client certificate."""
    d.mkdir(parents=True, exist_ok=True)

    def run(*cmd):
        subprocess.run(cmd, cwd=d, check=True, capture_output=True, timeout=60)

    for ca in ("ca", "rogue-ca"):
        run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem",
            "-days", "2", "-subj", f"/CN={ca}")
    for name, ca, ip in (("slave", "ca", lab.b.addr), ("master", "ca", lab.a.addr), ("rogue", "rogue-ca", "")):
        run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
            "-subj", f"/CN={name}")
        san = f"DNS:{name}" + (f",IP:{ip}" if ip else "")
        (d / f"{name}.ext").write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
                                       "keyUsage=digitalSignature,keyEncipherment\n"
                                       "extendedKeyUsage=serverAuth,clientAuth\n")
        run("openssl", "x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
    return {n: d / n for n in ("ca.pem", "slave.pem", "slave.key", "master.pem", "master.key", "rogue.pem",
                                "rogue.key")}


def test_zenoh_mutual_tls_between_namespaces(tmp_path, table, require):
    """tls/ endpoints with certificates made in the test: the pair runs at 1 kHz over it; a peer with a
    certificate from another CA cannot join (and one with a genuine certificate can, so the check bites)."""
    require("iptables", "ip", "openssl")
    files: dict = {}

    def before_start(lab):
        f = _certs(tmp_path / "certs", lab)
        files.update(f)
        out = []
        for role in ("master", "slave"):
            t = tmp_path / f"{role}-tls.toml"
            t.write_text("[transport]\n"
                         f'tls_cert = "{f[role + ".pem"]}"\ntls_key = "{f[role + ".key"]}"\n'
                         f'tls_ca = "{f["ca.pem"]}"\n')  # mutual TLS: the default with tls/ endpoints
            out.append(["--config", str(t)])
        return out[0], out[1]

    marks: dict = {}

    def intruders(ctx):
        lab = ctx.lab
        lab.c.run(["ip", "route", "add", lab.a.addr.rsplit(".", 1)[0] + ".0/24", "via", lab.b.addr_to("c")])
        time.sleep(0.5)
        marks["tcp"] = lab.b.run(["ss", "-Htln", f"src {lab.b.addr}:7447"]).stdout
        marks["udp"] = lab.b.run(["ss", "-Huan", f"src {lab.b.addr}:7447"]).stdout
        marks["rogue"] = fl.attacker(lab.c, "tls", lab.b.addr, "--ca", files["ca.pem"], "--cert", files["rogue.pem"],
                                   "--key", files["rogue.key"])
        marks["genuine"] = fl.attacker(lab.c, "tls", lab.b.addr, "--ca", files["ca.pem"], "--cert",
                                     files["master.pem"], "--key", files["master.key"])

    res = run_pair(tmp_path / "run", table, 8.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   proto="tls", before_start=before_start, attacker=True, during=intruders)
    assert res.t_up_ns is not None, res.stderr
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    m, s = read_log(res.master_log), read_log(res.slave_log)
    ms, ss = m.channels["/master/state"], s.channels["/slave/state"]
    for st in (ms, ss):
        live = st[~fl.safe_mask(st)]
        assert len(live) > 5000, "teleoperation over TLS did not run"
    rate = fl.ticks_per_wall(ss, res.t_up_ns, res.t_up_ns + 7_000_000_000)
    assert rate >= 0.99, rate
    # the daemons really talk TLS (over TCP): the slave listens on TCP 7447 and has no UDP socket there
    assert "7447" in marks["tcp"] and marks["udp"].strip() == "", (marks["tcp"], marks["udp"])
    assert not marks["rogue"]["joined"], "a peer with a certificate from another CA joined the session"
    assert marks["genuine"]["joined"], "a peer with a genuine certificate could not join: the check tests nothing"
    _report("tls", ticks_per_ms=rate, rogue=marks["rogue"], genuine=marks["genuine"])


@pytest.mark.parametrize("accept_timeout_ms", [None, 10_000], ids=["ours-2.5s", "zenoh-default-10s"])
def test_tcp_listener_exhaustion_does_not_lock_out_a_restarted_master(tmp_path, table, require, accept_timeout_ms):
    """Issue 8, item 4: 150 idle TCP connections to the slave's Zenoh TCP control listener, renewed every
    7 s, while the master is killed and restarted. With Zenoh's 10 s accept timeout the pending slots
    (100) stay full and the restarted master cannot connect; with transport.accept_timeout_ms = 2500 each
    idle connection is dropped after 2.5 s, so slots free up within every renewal period."""
    require("iptables", "ip")
    marks: dict = {}
    extra = []
    if accept_timeout_ms is not None:
        cfg = tmp_path / "slave.toml"
        cfg.write_text(f"[transport]\naccept_timeout_ms = {accept_timeout_ms}\n")
        extra = ["--config", str(cfg)]

    def attack(ctx):
        lab = ctx.lab
        a, b, c = lab.a, lab.b, lab.c
        c.run(["ip", "route", "add", a.addr.rsplit(".", 1)[0] + ".0/24", "via", b.addr_to("c")])
        time.sleep(0.5)
        p = c.popen(["env", f"PYTHONPATH={fl.REPO}", sys.executable, "-m", "tests.integration.attacker", "tcphold",
                     b.addr, "--zenoh-port", "7447", "--n", "150", "--renew", "7", "--duration", "16"],
                    stdout=subprocess.PIPE, text=True)
        try:
            time.sleep(1.5)  # the connections are open and pending
            marks["kill_ns"] = time.monotonic_ns()
            ctx.master.send_signal(signal.SIGKILL)
            ctx.master.wait(timeout=5)
            time.sleep(1.5)
            ctx.restart("master")
            marks["restart_ns"] = time.monotonic_ns()
            out, _ = p.communicate(timeout=40)
            marks["hold"] = json.loads(out.strip().splitlines()[-1])
        finally:
            if p.poll() is None:  # the test failed before the attacker ended: leave nothing behind
                p.kill()
                p.wait(timeout=5)

    res = run_pair(tmp_path / "run", table, 20.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   attacker=True, during=attack, extra_slave=extra)
    assert res.t_up_ns is not None, res.stderr
    hold = marks["hold"]
    assert hold["opened"] >= 150, hold
    s = read_log(res.slave_log)
    ss = s.channels["/slave/state"]
    back = [i for i in fl.resumes(ss) if int(ss["t_ns"][i]) > marks["restart_ns"]]
    reconnect_s = (int(ss["t_ns"][back[0]]) - marks["restart_ns"]) / 1e9 if back else None
    _report("tcp_exhaustion", accept_timeout_ms=accept_timeout_ms or 2500, hold=hold, reconnect_s=reconnect_s)
    if accept_timeout_ms is None:
        # the master's process start-up and Zenoh open take 0.9-4.4 s under load; the renewal period is 7 s
        assert reconnect_s is not None and reconnect_s < 7.0, f"restarted master reconnected after {reconnect_s} s"
