"""Fresh sessions on the real daemon pair (issue 8, item 1): genuine master->slave traffic captured on the
wire is replayed by a rogue Zenoh peer from a third namespace while the master is dead, and again after a
restarted master has linked up. The master is restarted in a time namespace whose CLOCK_MONOTONIC is
~5 s, as after a reboot (``unshare --time``, the issue's reproduction), so its sequence numbers are far
*below* the captured ones: on main the capture drove the slave and the genuine master was dropped as
too_old. Nothing of it may be accepted, the restarted master must not be locked out, and liveliness plays
no part (the slave no longer resets anything on it). Asserted from the logs."""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from app.pair import run_pair
from common.io.mcaplog import read_log
from tests.integration import faultlib as fl

pytestmark = [pytest.mark.root, pytest.mark.slow]


def test_replay_of_a_captured_stream_after_a_master_restart_is_never_accepted(tmp_path, table, require):
    require("iptables", "ip", "tcpdump", "unshare")
    marks: dict = {}
    pcap = tmp_path / "capture.pcap"

    def scenario(ctx):
        b, c = fl.capture_master_stream(ctx.lab, pcap)
        marks["kill_ns"] = time.monotonic_ns()
        ctx.master.send_signal(signal.SIGKILL)
        ctx.master.wait(timeout=5)
        # phase A: the master is dead; the capture is all the slave gets
        marks["a0"] = time.monotonic_ns()
        marks["a"] = fl.attacker(c, "zenoh", b.addr, "--replay", pcap, "--n", 1500, "--rate", 2000, "--kinds", "replay")
        marks["a1"] = time.monotonic_ns()
        ctx.restart("master", wrap=["unshare", "--time", f"--monotonic=-{int(time.monotonic()) - 5}"])
        marks["restart_ns"] = time.monotonic_ns()
        # the new master is up (0.9-4.4 s after its restart at load 3-8), and the slave has resumed with it
        assert ctx.wait_link_up("master", 60.0), "the restarted master never linked up"
        time.sleep(0.5)
        # phase B: the new master is up; the old capture again, interleaved with its genuine packets
        marks["b0"] = time.monotonic_ns()
        marks["b"] = fl.attacker(c, "zenoh", b.addr, "--replay", pcap, "--n", 3000, "--rate", 2000, "--kinds", "replay")
        marks["b1"] = time.monotonic_ns()

    res = run_pair(tmp_path / "run", table, 16.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   attacker=True, during=scenario, extra_master=["--sigma-fixed", "0"])
    assert res.t_up_ns is not None, res.stderr
    assert res.replaced_returncodes == {"master": [-signal.SIGKILL]}, res.stderr
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    ra, rb = marks["a"], marks["b"]
    assert ra["joined"] and rb["joined"] and ra["replay_packets"] > 100, (ra, rb)
    s = read_log(res.slave_log)
    ss = s.channels["/slave/state"]
    m1 = read_log(res.master_log).channels["/master/state"]
    m2 = read_log(res.restarts[0][1]).channels["/master/state"]

    # phase A: the master is dead, so anything accepted would be a replay: nothing is
    # (from a counters row 150 ms after the kill: the master's last genuine packets have landed by then,
    # and the rogue peer needs > 0.5 s to join and publish)
    ca0, ca1 = fl.counters_at(s, marks["kill_ns"] + 150_000_000), fl.counters_at(s, marks["a1"] + 300_000_000)
    assert fl.counters_at(s, marks["kill_ns"] + 150_000_000)["t_ns"] > marks["kill_ns"] + 40_000_000
    got_a = {k: ca1[k] - ca0[k] for k in ca1 if k != "t_ns" and ca1[k] != ca0[k]}
    sent_a = ra["sent"].get("replay", 0)
    assert got_a.get("rx_ok", 0) == 0, f"replayed packets accepted with the master dead: {got_a}"
    refused_a = got_a.get("duplicate", 0) + got_a.get("too_old", 0) + got_a.get("old_epoch", 0)
    assert 0.8 * sent_a <= refused_a <= sent_a, (got_a, sent_a)
    wa = fl.window(ss, marks["kill_ns"] + 150_000_000, marks["a1"])  # after the watchdog fired
    assert fl.safe_mask(wa).all() and np.all(wa["wave_used"] == 0.0), "the slave left its safe state in phase A"

    # the restarted master proved its new epoch and was accepted (no liveliness reset needed)
    ep = [e for e in s.events if e["kind"] == "peer_epoch"]
    assert len(ep) == 2 and ep[1]["previous"] == ep[0]["epoch"], ep
    resumes = [i for i in fl.resumes(ss) if int(ss["t_ns"][i]) > marks["restart_ns"]]
    assert resumes, "the slave never resumed with the restarted master"
    resume_s = (int(ss["t_ns"][resumes[0]]) - marks["restart_ns"]) / 1e9
    # the "rebooted" master's clock (and so its seqs) restarted near 0: below everything captured
    assert int(m2["seq"].max()) < int(m1["seq"].min()), (int(m2["seq"].max()), int(m1["seq"].min()))
    # from the new epoch's acceptance (the first packet of the new master that echoed the slave) to the resume
    resume_after_epoch_ms = (int(ss["t_ns"][resumes[0]]) - int(ep[1]["t_ns"])) / 1e6
    unproven_before = fl.counters_at(s, int(ep[1]["t_ns"]) + 100_000_000)["unproven"]
    # at once: the packet that proved the epoch is taken (measured 49 ms before the clock estimate was reset
    # per incarnation: the rebooted clock made the first 64 packets look 1400 s old)
    assert resume_after_epoch_ms <= 10.0, resume_after_epoch_ms

    # phase B: every replayed packet that reached the decoder is refused as a retired epoch
    cb0, cb1 = fl.counters_at(s, marks["b0"]), fl.counters_at(s, marks["b1"] + 300_000_000)
    got_b = {k: cb1[k] - cb0[k] for k in cb1 if k != "t_ns" and cb1[k] != cb0[k]}
    sent_b = rb["sent"].get("replay", 0)
    assert 0.8 * sent_b <= got_b.get("old_epoch", 0) <= sent_b, (got_b, sent_b)
    # ... and the slave was driven by the new master only: each held packet is one the new master logged
    wb = fl.window(ss, marks["b0"], marks["b1"])
    live_b = float(np.mean(~fl.safe_mask(wb)))
    assert live_b > 0.9, f"the genuine master was locked out: live {live_b:.1%} during the replay"
    held = wb[wb["has_peer"].astype(bool)]
    mseq = m2["seq"].astype(np.int64)
    order = np.argsort(mseq)
    pos = np.minimum(np.searchsorted(mseq[order], held["peer_seq"].astype(np.int64)), len(order) - 1)
    idx = order[pos]
    genuine = (mseq[idx] == held["peer_seq"].astype(np.int64)) & (m2["t_ns"][idx] == held["peer_send_ns"])
    assert len(held) > 1000 and genuine.all(), f"{(~genuine).sum()} ticks held a packet the new master did not send"
    # nothing from the first master's log (the capture) was ever held after the kill
    after = ss[fl.t_ns(ss) > marks["kill_ns"] + 200_000_000]
    old_pairs = set(zip(m1["seq"].astype(np.int64).tolist(), m1["t_ns"].astype(np.int64).tolist()))
    held_after = set(zip(after["peer_seq"].astype(np.int64).tolist(), after["peer_send_ns"].astype(np.int64).tolist()))
    reheld = {p for p in held_after & old_pairs if p[1] > 0}
    # the dead master's last packet (held, safe, until the resume): the one held 200 ms after the kill, when
    # its packets in flight (20 ms path) have landed -- the master's log holds them too, written up to the kill
    # by its writer process
    held_at = fl.t_ns(ss) <= marks["kill_ns"] + 200_000_000
    last_of_dead = (int(ss["peer_seq"][held_at][-1]), int(ss["peer_send_ns"][held_at][-1]))
    reheld.discard(last_of_dead)
    assert not reheld, f"{len(reheld)} packets of the dead master were taken again after its death"
    print("MEASURED replay_after_restart " + json.dumps({
        "phase_a": {"sent": sent_a, "counted": got_a}, "phase_b": {"sent": sent_b, "counted": got_b},
        "resume_s_after_restart": resume_s, "unproven_total_at_accept": unproven_before,
        "m2_seq_max": int(m2["seq"].max()), "m1_seq_min": int(m1["seq"].min()),
        "resume_ms_after_epoch_accepted": resume_after_epoch_ms, "live_during_replay": live_b,
        "genuine_ticks_b": int(len(held))}, default=float))


def test_sigstop_3s_of_either_side_no_stale_command_reaches_the_plant(tmp_path, table, require):
    """Issue 8, item 2: SIGSTOP the slave for 3 s, then later the master. The peer's packets queue in the
    stopped daemon's sockets meanwhile; when it continues, nothing older than the 100 ms timeout may
    drive its plant (on main: commands 2992-3010 ms old, force to 9.6 N within 20 ms)."""
    require("iptables", "ip")
    marks: dict = {}

    def stops(ctx):
        time.sleep(2.5)
        for role in ("slave", "master"):
            p = getattr(ctx, role)
            marks[f"{role}_stop"] = time.monotonic_ns()
            p.send_signal(signal.SIGSTOP)
            time.sleep(3.0)
            p.send_signal(signal.SIGCONT)
            marks[f"{role}_cont"] = time.monotonic_ns()
            time.sleep(3.0)

    # a 5 s Zenoh lease: the session outlives the 3 s stop, so the peer's packets really queue up in the
    # stopped daemon (with the default 1 s lease Zenoh sometimes dropped the session, and once took 6 s to
    # re-link after SIGCONT: nothing queued then, and nothing of ours to test)
    lease = tmp_path / "lease.toml"
    lease.write_text("[transport]\nlease_ms = 5000\n")
    res = run_pair(tmp_path / "run", table, 15.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   during=stops, extra_master=["--sigma-fixed", str(fl.SIGMA_HI), "--config", str(lease)],
                   extra_slave=["--config", str(lease)])
    assert res.t_up_ns is not None, res.stderr
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    out = {}
    for role in ("slave", "master"):
        log = read_log(res.slave_log if role == "slave" else res.master_log)
        st = log.channels[f"/{role}/state"]
        t = fl.t_ns(st)
        stop, cont = marks[f"{role}_stop"], marks[f"{role}_cont"]
        after = (t >= cont) & (t < cont + 2_500_000_000)
        live = ~fl.safe_mask(st)
        acted = after & live
        assert acted.any(), f"{role} never resumed after SIGCONT"
        ages_ms = (t - st["peer_send_ns"].astype(np.int64)) / 1e6
        oldest = float(ages_ms[acted].max())
        first = int(np.nonzero(acted)[0][0])
        stalls = [e for e in log.events if e["kind"] == "stall" and e["t_ns"] >= stop]
        assert stalls and stalls[0]["gap_ms"] > 2500, f"{role}: self-stall not detected: {stalls}"
        first_tick = int(np.nonzero(t >= stop + 2_000_000_000)[0][0])  # the first tick after the stop
        assert fl.safe_mask(st)[first_tick], f"{role}: the first tick after the stall was not safe"
        pre = fl.window(st, res.t_up_ns, marks["slave_stop"])  # the live run before any fault (start-up included)
        pre = pre[~fl.safe_mask(pre)]
        post = fl.window(st, int(t[first]), int(t[first]) + 500_000_000)
        f_pre, f_post = float(np.max(np.abs(pre["F"]))), float(np.max(np.abs(post["F"])))
        out[role] = {"oldest_command_after_resume_ms": oldest, "resume_ms_after_cont": (int(t[first]) - cont) / 1e6,
                     "stall_gap_ms": stalls[0]["gap_ms"], "F_pre": f_pre, "F_post_500ms": f_post,
                     "late_refused": fl.counters_at(log, cont + 2_500_000_000)["late"]
                     - fl.counters_at(log, stop)["late"]}
        # the watchdog's rule: nothing older than the timeout *beyond the path delay* (20 ms here; the waves are
        # passive at any constant delay, and the sigma table goes to 400 ms with a 100 ms timeout). Measured
        # true ages 22-64 ms in 10 runs, once 106 ms (before the resync rule: only packets that would have
        # arrived after SIGCONT)
        assert oldest - 20.0 <= 100.0, f"{role} acted on a command {oldest:.0f} ms old after SIGCONT"
        assert f_post <= 2.0 * f_pre + 0.5, f"{role}: |F| {f_post:.2f} N after resume vs {f_pre:.2f} N before"
    print("MEASURED sigstop_3s " + json.dumps(out, default=float))
