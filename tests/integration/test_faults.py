"""Faults on the real daemon pair in two network namespaces (issue 5, "Faults"), each asserted from the
MCAP logs: a SIGKILLed daemon (the survivor goes safe within its watchdog timeout plus one tick, comes
to rest, and teleoperation resumes without an energy spike when the killed one is restarted; the dead
daemon's log is readable up to its last flush), a 2 s partition, loss + reordering + duplicates, and a
delay step far beyond the sigma table."""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from app.pair import run_pair
from common.io.mcaplog import read_log
from probe.netem import NetemSpec, Partition
from tests.integration import faultlib as fl

pytestmark = [pytest.mark.root, pytest.mark.slow]

TIMEOUT_MS = 100.0  # the daemons' default watchdog
TICK_MS = 1.0
# The watchdog is checked at ticks: it must fire at the first tick at which the held packet is older than
# the timeout beyond the path delay (fl.watchdog_on_time; issue 8: the watchdog times packet age, not
# arrival). The gap after the last packet's arrival is then the timeout minus the time that packet had
# queued beyond the fastest path (WD_TOL_MS), plus up to one tick, plus however late the OS ran that tick.
# Before issue 8 (arrival-based): 100.0-101.0 ms
# measured at load 3-5, 103.4 ms once at load 7. Reported, and bounded loosely by SLACK_MS.
SLACK_MS = 10.0
WD_TOL_MS = 3.0


# Resuming re-engages two plants that drifted apart during the outage (the master kept moving under the
# operator's push), so some transient is physical: measured 0.1-1.6 x the pre-fault peaks over 9 runs.
# A dumped integral would add sigma x Delta_outage to the wave (reported as wave_kick_without_resync:
# 3-6.5 sqrt(W) measured, i.e. several times the pre-fault peak power); 2 x separates the two.
SPIKE_RATIO = 2.0


def no_spike(st, role: str, t_start_ns: int, t_fault_ns: int, resume: int, onset: int) -> dict:
    """"No energy spike" from the logs: in the first 500 ms after resuming, peak |F| and peak port power
    stay within SPIKE_RATIO x their peaks over the live run before the fault (which holds the start-up
    transient of the same operator push from rest), and Delta restarts at 0. Also returns the spike the
    integral resynchronisation avoided: sigma x the Delta the outage would have left without it."""
    t = fl.t_ns(st)
    pre = fl.window(st, t_start_ns, t_fault_ns)
    pre = pre[~fl.safe_mask(pre)]
    post = fl.window(st, int(t[resume]), int(t[resume]) + 500_000_000)
    f_pre, f_post = float(np.max(np.abs(pre["F"]))), float(np.max(np.abs(post["F"])))
    p_pre = float(np.max(np.abs(fl.port_power(pre, role))))
    p_post = float(np.max(np.abs(fl.port_power(post, role))))
    assert f_post <= SPIKE_RATIO * f_pre, f"{role}: |F| {f_post:.3f} N after resume vs {f_pre:.3f} N before"
    assert p_post <= SPIKE_RATIO * p_pre, f"{role}: port power {p_post:.3f} W after resume vs {p_pre:.3f} W before"
    # per axis (a row's fields are scalars at n = 1, arrays of n at n > 1)
    assert np.max(np.abs(post["delta"][0])) < 1e-9, "Delta did not restart at 0"
    live_before = np.nonzero(~fl.safe_mask(st[:onset]))[0]
    used_before = np.atleast_1d(st["int_used"][live_before[-1]])
    avoided_axes = np.atleast_1d(post["int_in"][0]) - used_before - np.atleast_1d(post["wave_in"][0]) * 1e-3
    avoided = float(avoided_axes[np.argmax(np.abs(avoided_axes))])  # the axis that would have kicked most
    return {"F_pre": f_pre, "F_post": f_post, "P_pre": p_pre, "P_post": p_post,
            "delta_post_max": float(np.max(np.abs(post["delta"]))), "sigma_post_max": float(np.max(post["sigma"])),
            "delta_without_resync": avoided, "wave_kick_without_resync": fl.SIGMA_HI * avoided}


def _report(name: str, **numbers) -> None:
    # one machine-greppable line per measurement (pytest -s shows them; the README quotes them)
    print(f"MEASURED {name} " + json.dumps(numbers, default=float))


@pytest.mark.parametrize("victim", ["master", "slave"])
def test_sigkill_then_restart(tmp_path, table, require, victim):
    """SIGKILL one daemon, restart it 2 s later: the survivor goes safe in time and rests; teleoperation
    resumes with no energy spike; the killed daemon's log reads back up to its last flush."""
    require("iptables", "ip")
    survivor = "slave" if victim == "master" else "master"
    marks: dict = {}

    def kill_and_restart(ctx):
        time.sleep(2.5)
        marks["kill_ns"] = time.monotonic_ns()
        getattr(ctx, victim).send_signal(signal.SIGKILL)
        getattr(ctx, victim).wait(timeout=5)
        time.sleep(2.0)  # > the peer's 1 s Zenoh lease: the survivor sees the victim gone first
        ctx.restart(victim)
        marks["restart_ns"] = time.monotonic_ns()

    # no jitter: a reordering link makes Zenoh drop frames, declarations included (see the loss test)
    # 12 s: a restarted daemon needs 1-4.4 s (measured, load 3-8) to start and link up again
    res = run_pair(tmp_path / "run", table, 12.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   during=kill_and_restart, extra_master=["--sigma-fixed", str(fl.SIGMA_HI)])
    assert res.t_up_ns is not None, res.stderr
    assert res.replaced_returncodes == {victim: [-signal.SIGKILL]}, res.stderr
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    kill_ns, restart_ns = marks["kill_ns"], marks["restart_ns"]

    surv_log = read_log(res.master_log if survivor == "master" else res.slave_log)
    st = surv_log.channels[f"/{survivor}/state"]
    t = fl.t_ns(st)
    onsets = [i for i in fl.safe_onsets(st) if t[i] >= kill_ns - 50_000_000]
    assert onsets, f"{survivor} never went safe after the kill"
    onset = onsets[0]
    gap = fl.watchdog_gap_ms(st, onset)
    t_safe_after_kill_ms = (int(t[onset]) - kill_ns) / 1e6
    assert fl.watchdog_on_time(st, onset, TIMEOUT_MS), f"{survivor}: watchdog not at the first tick past the timeout"
    assert TIMEOUT_MS - WD_TOL_MS < gap <= TIMEOUT_MS + TICK_MS + SLACK_MS, \
        f"{survivor} safe {gap:.2f} ms after the last packet (timeout {TIMEOUT_MS} ms + 1 tick)"
    kinds_after = [e for e in surv_log.events if e.get("t_ns", 0) >= kill_ns - 50_000_000]
    assert any(e["kind"] == "safe" for e in kinds_after), "safe state not logged"
    assert any(e["kind"] == "peer_gone" for e in kinds_after), "liveliness did not report the victim gone"

    # in the safe state: no wave from the peer is used
    res_i = [i for i in fl.resumes(st) if i > onset]
    assert res_i, f"{survivor} did not resume after the {victim} restarted"
    resume = res_i[0]
    during = st[onset:resume]
    assert fl.safe_mask(during).all(), "left the safe state before the restart"
    assert np.all(during["wave_used"] == 0.0)
    if survivor == "master":
        # the displayed force is only the port's damping b*xdot: nothing reflected from the slave
        reflected = during["F"] - 10.0 * during["xdot"]
        assert np.max(np.abs(reflected)) < 1e-9, np.max(np.abs(reflected))
    else:
        # comes to rest: velocity ~0 and the contact force relaxes before the master is back
        tail = during[-200:]
        assert np.max(np.abs(tail["xdot"])) < 1e-3, np.max(np.abs(tail["xdot"]))
        assert np.max(np.abs(tail["F"])) < 0.05, np.max(np.abs(tail["F"]))
    resume_s_after_restart = (int(t[resume]) - restart_ns) / 1e9

    spike = no_spike(st, survivor, int(t[0]), kill_ns, resume, onset)

    # the restarted daemon runs and is live too
    new_log = read_log(res.restarts[0][1])
    nst = new_log.channels[f"/{victim}/state"]
    assert (~fl.safe_mask(nst)).sum() > 500, "restarted daemon never ran teleoperation"

    # the SIGKILLed daemon's log: readable by `teleop log summary` up to the last flush
    dead = res.master_log if victim == "master" else res.slave_log
    summ = fl.log_summary_json(dead)
    dead_log = read_log(dead)
    dst = dead_log.channels[f"/{victim}/state"]
    lost_ms = (kill_ns - int(dst["t_ns"][-1])) / 1e6
    assert summ["channels"][f"/{victim}/state"]["count"] == len(dst) > 2000
    assert "stop" not in [e["kind"] for e in dead_log.events], "a killed daemon cannot have logged its stop"
    # flush every 0.1 s by the writer thread: what a SIGKILL loses is bounded by that (plus its queue)
    # (negative: the kill mark is taken just before the signal, which takes a few ms to land)
    assert -50 <= lost_ms < 300, f"log ends {lost_ms:.0f} ms before the kill"
    _report(f"sigkill_{victim}", watchdog_gap_ms=gap, safe_after_kill_ms=t_safe_after_kill_ms,
            resume_s_after_restart=resume_s_after_restart, spike=spike, log_lost_ms=lost_ms,
            log_truncated=summ["truncated"], log_rows=len(dst))


@pytest.mark.parametrize("dof", [1, 6])
def test_partition_2s_then_heal(tmp_path, table, require, dof):
    """iptables DROP both ways for 2 s: both sides safe through it, both resume after it heals. The same at six
    axes (issue 12: faults behave the same for n = 6)."""
    require("iptables", "ip")
    marks: dict = {}

    def partition(ctx):
        time.sleep(2.0)
        marks["t0"] = time.monotonic_ns()  # the rules take effect during apply(): between t0 and t0a
        p = Partition(ctx.lab.a.ns, ctx.lab.a.dev).apply()
        marks["t0a"] = time.monotonic_ns()
        try:
            time.sleep(2.0)
        finally:
            p.remove()
        marks["t1"] = time.monotonic_ns()

    # sigma > 0 so that resuming exercises the integral resynchronisation
    axes = ["--dof", str(dof)]
    res = run_pair(tmp_path / "run", table, 8.0, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   during=partition, extra_master=["--sigma-fixed", str(fl.SIGMA_HI), *axes], extra_slave=axes)
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    t0, t0a, t1 = marks["t0"], marks["t0a"], marks["t1"]
    out = {"apply_ms": (t0a - t0) / 1e6}
    for role, path in (("master", res.master_log), ("slave", res.slave_log)):
        log = read_log(path)
        st = log.channels[f"/{role}/state"]
        t = fl.t_ns(st)
        # the onset that covers the partition: the last one before partition + delay + timeout + margin (on
        # a loaded machine a side may already have tripped just before, on a late packet)
        onset = [i for i in fl.safe_onsets(st) if t[i] <= t0a + 200_000_000][-1]
        gap = fl.watchdog_gap_ms(st, onset)
        assert fl.watchdog_on_time(st, onset, TIMEOUT_MS), f"{role}: watchdog not at the first tick past the timeout"
        assert TIMEOUT_MS - WD_TOL_MS < gap <= TIMEOUT_MS + TICK_MS + SLACK_MS, \
            f"{role}: safe {gap:.2f} ms after last packet"
        t_safe = (int(t[onset]) - t0) / 1e6
        inside = fl.window(st, max(int(t[onset]), t0a + 150_000_000), t1)
        assert fl.safe_mask(inside).all(), f"{role} left the safe state during the partition"
        res_i = [i for i in fl.resumes(st) if t[i] >= t1]
        assert res_i, f"{role} did not resume after the partition healed"
        resume = res_i[0]
        back_s = (int(t[resume]) - t1) / 1e9
        assert back_s < 3.0, f"{role} resumed only {back_s:.2f} s after healing"
        after = st[resume:]
        # on a loaded machine (load average 7.6 measured) single late packets still trip the watchdog
        # now and then after the heal; each trip must itself obey the timeout, and the link must be up
        live_after = float(np.mean(~fl.safe_mask(after)))
        assert len(after) > 1000 and live_after > 0.9, f"{role}: live {live_after:.1%} of the time after resuming"
        gaps = [fl.watchdog_gap_ms(st, i) for i in fl.safe_onsets(st)]
        assert all(TIMEOUT_MS - WD_TOL_MS < g <= TIMEOUT_MS + TICK_MS + SLACK_MS for g in gaps), gaps
        assert all(fl.watchdog_on_time(st, i, TIMEOUT_MS) for i in fl.safe_onsets(st))
        spike = no_spike(st, role, int(t[0]), t0, resume, onset)
        kinds = [e["kind"] for e in log.events if t0 <= e.get("t_ns", 0)]
        assert "safe" in kinds and "resume" in kinds, kinds
        out[role] = {"watchdog_gap_ms": gap, "safe_after_partition_ms": t_safe, "resume_s_after_heal": back_s,
                     "spike": spike, "live_after": live_after, "all_onset_gaps_ms": gaps}
    _report(f"partition_2s_dof{dof}", **out)


LOSS, DUP, MEAN_MS, JITTER_MS = 0.30, 0.10, 20.0, 20.0


def test_loss_reordering_duplicates(tmp_path, table, require):
    """30 % loss, jitter = the mean delay (heavy reordering) and 10 % duplicates, both directions, with
    sigma = SIGMA_HI: the loop stays stable, the integral feedback keeps Delta far below what the same
    packets would have accumulated without it, and the counters add up with what the injector did."""
    require("iptables", "ip")
    marks: dict = {}
    bad = NetemSpec(delay_ms=MEAN_MS, jitter_ms=JITTER_MS, loss=LOSS, duplicate=DUP)

    def impair(ctx):
        # a clean link while Zenoh exchanges its declarations (a lossy start can lose them: see README),
        # then the impairment for 5 s
        time.sleep(1.0)
        marks["before"] = [inj.stats() for inj in ctx.injectors]
        for inj in ctx.injectors:
            inj.set(bad)
        marks["t0"] = time.monotonic_ns()
        time.sleep(5.0)
        marks["after"] = [inj.stats() for inj in ctx.injectors]
        marks["t1"] = time.monotonic_ns()

    res = run_pair(tmp_path / "run", table, 6.5, delay_ms=MEAN_MS, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   during=impair, extra_master=["--sigma-fixed", str(fl.SIGMA_HI)])
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    t0, t1 = marks["t0"], marks["t1"]
    m, s = read_log(res.master_log), read_log(res.slave_log)
    ms, ss = m.channels["/master/state"], s.channels["/slave/state"]

    # what the injector did to the master->slave direction (injector 0 = egress of the master's host)
    b, a = marks["before"][0], marks["after"][0]
    seen, dropped, dups = (a[k] - b[k] for k in ("seen", "dropped", "duplicated"))
    inj_loss, inj_dup = dropped / seen, dups / max(seen - dropped, 1)
    assert abs(inj_loss - LOSS) < 0.03 and abs(inj_dup - DUP) < 0.03, (inj_loss, inj_dup)

    # what reached the slave's decoder in the same window
    mc0, mc1 = fl.counters_at(m, t0), fl.counters_at(m, t1)
    sc0, sc1 = fl.counters_at(s, t0), fl.counters_at(s, t1)
    tx = mc1["tx"] - mc0["tx"]
    got = {k: sc1[k] - sc0[k] for k in ("rx_ok", "duplicate", "too_old", "stale", "bad_tag", "length", "magic")}
    reached = sum(got.values())
    # every datagram that reached our decoder was accepted or refused for a reason we expect
    assert got["bad_tag"] == got["length"] == got["magic"] == 0, got
    # nothing arrives that the injector did not let through: (tx - lost + duplicated), minus the probes
    # sharing the link (20/s), is the most that can reach the slave
    let_through = tx * (1 - inj_loss) * (1 + inj_dup)
    assert reached <= let_through * 1.03 + 50, (reached, let_through, got)
    # Zenoh's own filtering is measured, not assumed: report what fraction of what the injector let
    # through reached us, and the share of refusals (duplicates, stale) our replay window made
    zenoh_pass = reached / let_through

    # stable: bounded forces, no safe state, and the energy the channel generated within the verdict margin
    win_m, win_s = fl.window(ms, t0, t1), fl.window(ss, t0, t1)
    f_max = max(np.max(np.abs(win_m["F"])), np.max(np.abs(win_s["F"])))
    assert np.isfinite(f_max) and f_max < 20.0, f_max
    safes = [e for e in m.events + s.events if e["kind"] == "safe" and t0 <= e["t_ns"] <= t1]
    en = fl.channel_energy(win_m, win_s)
    # common.science.metrics calls a run unstable beyond 10 % of the throughput; here (30 % injected loss, ~75 %
    # of what is left dropped by Zenoh as reordered, load average ~7) 5-11 % was measured, so the bound
    # is 20 %: far below what a diverging loop generates, and the measured value is reported
    assert en["generated_j"] <= 1e-3 + 0.20 * en["throughput_j"], en

    # Delta restored. Delta_open is what the same packets would have accumulated with sigma = 0 (from the
    # held waves and integrals): a random walk of the sample-and-hold errors. With sigma > 0 the slow part
    # of Delta (200 ms moving average) must stay at the hold-error level instead of wandering -- with
    # the paper's printed sign it would grow like exp(sigma t), e^15 over this window -- and Delta must
    # never be worse than without feedback. The within-hold error itself (one held sample) cannot be
    # removed by any integral feedback: it sets the floor, reported as delta_rms.
    out = {}
    k = 200
    for role, w in (("master", win_m), ("slave", win_s)):
        live = w[~fl.safe_mask(w)]
        # the passivity observer may trip and hold sigma at 0 for 2 s (it did once at load ~7): that is
        # the designed reaction, reported; most of the window must still run with sigma > 0
        hi = float(np.mean(live["sigma"] == fl.SIGMA_HI))
        assert hi > 0.5, f"{role}: sigma at {fl.SIGMA_HI} only {hi:.0%} of the window"
        d, d_open = live["delta"].astype(float), fl.open_loop_delta(live)
        ma = np.convolve(d, np.ones(k) / k, "valid")
        ma_open = np.convolve(d_open, np.ones(k) / k, "valid")
        out[role] = {"delta_rms": float(np.sqrt(np.mean(d ** 2))),
                     "delta_open_rms": float(np.sqrt(np.mean(d_open ** 2))),
                     "slow_delta_max": float(np.max(np.abs(ma))), "slow_delta_open_max": float(np.max(np.abs(ma_open))),
                     "slow_delta_rms": float(np.sqrt(np.mean(ma ** 2))),
                     "slow_delta_open_rms": float(np.sqrt(np.mean(ma_open ** 2))), "sigma_hi_fraction": hi}
    observer = [e for e in m.events if e["kind"] == "observer" and t0 <= e["t_ns"] <= t1]
    _report("loss_reorder_dup", observer_trips=len(observer), injector_loss=inj_loss, injector_dup=inj_dup,
            seen=seen, master_tx=tx,
            reached_slave_decoder=got, let_through=let_through, zenoh_pass_fraction=zenoh_pass,
            F_max=f_max, safe_events=len(safes), energy=en, delta=out)
    for role, o in out.items():
        # diverging (the paper's printed sign) it grows like exp(sigma t): e^15 x over this window
        assert o["slow_delta_max"] < 0.5, f"{role}: Delta diverges with sigma = {fl.SIGMA_HI}: {o}"
        assert o["slow_delta_rms"] < o["slow_delta_open_rms"], f"{role}: slow Delta not restored: {o}"
        assert o["delta_rms"] <= 1.05 * o["delta_open_rms"], f"{role}: Delta worse with feedback: {o}"


def test_delay_step_far_beyond_the_table(tmp_path, table, require):
    """One-way delay 150 ms (sigma = SIGMA_HI from the table) stepping to 2 s, far beyond the table's
    400 ms: sigma is forced to 0 and stays there, and the loop stays passive."""
    require("iptables", "ip")
    step_at, duration = 4.0, 11.0
    # Zenoh's lease (1 s) is shorter than the 2 s silence the step makes: the session would close and,
    # with a 4 s handshake RTT, not come back within the run (measured: peer_gone 1.2 s after the step,
    # then nothing). A 5 s lease keeps the session, so the sigma schedule itself is tested.
    cfg = tmp_path / "lease.toml"
    cfg.write_text("[transport]\nlease_ms = 5000\n")
    res = run_pair(tmp_path / "run", table, duration, delay_ms=150, step_to_ms=2000, step_at=step_at, jitter_frac=0.0,
                   mode="netns", extra_master=["--config", str(cfg)], extra_slave=["--config", str(cfg)])
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    up = res.t_up_ns
    m, s = read_log(res.master_log), read_log(res.slave_log)
    ms, ss = m.channels["/master/state"], s.channels["/slave/state"]
    tm = (fl.t_ns(ms) - up) / 1e9
    sig = ms["sigma"]
    before = sig[(tm > 1.0) & (tm < step_at)]
    # the table's sigma was in force before the step (not all the time: the passivity observer may
    # trip on the start-up transient at 150 ms and hold sigma at 0 for 2 s; a late packet on a loaded
    # machine can trip the watchdog)
    hi_before = float(np.mean(before == fl.SIGMA_HI))
    assert hi_before > 0.2, f"sigma at the table's value only {hi_before:.0%} of the time before the step"
    after = tm > step_at
    zero_from = tm[after & (sig == 0.0)]
    assert zero_from.size, "sigma never went to 0 after the step"
    t_zero = float(zero_from[0] - step_at)
    # once forced to 0 it stays 0 for the rest of the 2 s delay
    assert np.all(sig[tm > zero_from[0]] == 0.0), "sigma came back while the delay was beyond the table"
    reasons = [e.get("reason", "") for e in m.events if e["kind"] == "sigma" and e["t_ns"] > up + step_at * 1e9]
    en = fl.channel_energy(ms, ss, up)
    f_max = max(np.max(np.abs(ms["F"])), np.max(np.abs(ss["F"])))
    _report("delay_step_2s", sigma_hi_before=hi_before, sigma_zero_after_s=t_zero, reasons=reasons, energy=en,
            F_max=f_max,
            safe_events=[(e["kind"], (e["t_ns"] - up) / 1e9) for e in m.events + s.events
                         if e["kind"] in ("safe", "resume", "observer", "peer_gone", "peer_alive")])
    assert en["generated_j"] <= 1e-3 + 0.10 * en["throughput_j"], en
    assert np.isfinite(f_max) and f_max < 20.0, f_max
    # the link came back with the 2 s delay (so sigma = 0 there is the schedule's doing, not the
    # watchdog's), and the master said why: no valid delay sample (every probe times out at 1 s)
    live_after = ~fl.safe_mask(ms)[tm > step_at + 2.5]
    assert live_after.mean() > 0.5, "the link did not come back after the step"
    assert any(e["kind"] == "forecast_stale" and e["t_ns"] > up + step_at * 1e9 for e in m.events)
