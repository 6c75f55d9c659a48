"""The headline experiment: sigma schedules in the simulator, the offline pipeline, the CLI, one short
online run across two network namespaces."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from common.channel import ChannelSpec, DelayModel, realise
from common.cli import main
from common.sim import Scenario, simulate, simulate_batch
from master.experiment import (
    CONDITIONS,
    ExperimentParams,
    compare_rankings,
    load_replay,
    log_energy,
    offline_scenarios,
    offline_schedule,
    probe_samples,
    run_offline,
)
from master.scheduler import SchedulerParams
from master.table import SigmaTable
from tests.shared_data import rtt_data as rtt_dir

ROOT = Path(__file__).resolve().parents[2]
TABLE = ROOT / "master" / "table_default.json"
M_KEYS = {"F_err", "xdot_err", "F_rms", "xdot_rms", "unstable", "energy_generated"}


@pytest.fixture(scope="module")
def table() -> SigmaTable:
    return SigmaTable.load(TABLE)


def write_csv(path: Path, rtt_ms: list[float], interval: float = 1.0) -> Path:
    lines = ["t_s,rtt_ms"] + [f"{i * interval:.3f},{r:.3f}" for i, r in enumerate(rtt_ms)]
    path.write_text("\n".join(lines) + "\n")
    return path


LOSSY = ChannelSpec(DelayModel("normal", mean=0.1, std=0.03), loss=0.05)


# ------------------------------------------------------------------------- the schedule in the simulator

def test_sigma_at_is_step_hold():
    sc = Scenario(sigma=0.5, sigma_schedule=((1.0, 2.0), (2.0, 0.0)))
    got = sc.sigma_at(np.array([0.0, 0.999, 1.0, 1.5, 2.0, 9.0]))
    assert got.tolist() == [0.5, 0.5, 2.0, 2.0, 0.0, 0.0]
    assert Scenario(sigma=3.0).sigma_at(np.array([0.0, 5.0])).tolist() == [3.0, 3.0]


@pytest.mark.parametrize("bad", [((1.0, 1.0), (0.5, 1.0)), ((0.0, -1.0),), ((0.0, float("nan")),),
                                 ((0.0, 1.0, 2.0),), (("x", 1.0),)])
def test_bad_schedule_refused(bad):
    with pytest.raises(ValueError, match="sigma_schedule"):
        Scenario(sigma_schedule=bad)


def test_constant_schedule_equals_fixed_sigma():
    fixed = Scenario(sigma=4.0, m2s=LOSSY, duration=1.5)
    sched = replace(fixed, sigma=0.0, sigma_schedule=((0.0, 4.0),))
    a, _ = simulate(fixed, record=False)
    b, _ = simulate(sched, record=False)
    assert a.as_dict() == b.as_dict()


def test_schedule_batch_equals_single_bit_identical():
    scs = [Scenario(sigma=0.0, m2s=LOSSY, duration=1.5, sigma_schedule=((0.5, 8.0), (1.0, 1.0))),
           Scenario(sigma=2.0, m2s=LOSSY, duration=1.5),
           Scenario(sigma=0.0, m2s=LOSSY, duration=1.5, seed=3, sigma_schedule=((0.2, 30.0),))]
    batch = simulate_batch(scs)
    for i, sc in enumerate(scs):
        alone, _ = simulate(sc, record=False)
        assert batch.run(i).as_dict() == alone.as_dict()


def test_schedule_acts_only_from_its_first_step():
    # lossy jittery channel: Delta != 0, so sigma matters; identical up to 0.6 s, different after
    base = Scenario(sigma=0.0, m2s=LOSSY, duration=1.5)
    late = replace(base, sigma_schedule=((0.6, 20.0),))
    _, r0 = simulate(base)
    _, r1 = simulate(late)
    k = 600
    assert np.array_equal(r0.series["F_m"][:k], r1.series["F_m"][:k])
    assert not np.array_equal(r0.series["F_m"][k + 200:], r1.series["F_m"][k + 200:])
    assert r1.series["sigma"][k - 1, 0] == 0.0 and r1.series["sigma"][k, 0] == 20.0


# ------------------------------------------------------------------------- offline schedule from probes

def test_schedule_follows_the_table_for_a_known_delay_trace(table):
    # one-way 370 ms (sigma-path > 0 there), then 50 ms (path 0), then 370 ms again
    hi, lo = 0.37, 0.05  # mid-interval: both neighbouring grid delays have the same path value
    assert table.lookup(hi)[0] > 0 and table.lookup(lo)[0] == 0
    model = DelayModel("trace", mean=0.2, trace_s=(hi,) * 8 + (lo,) * 8 + (hi,) * 8, step=0.5)
    arrive, rtt = probe_samples(model, 12.0, 20.0)
    params = SchedulerParams(rate=20.0)
    sched = offline_schedule(table, "adaptive", arrive, rtt, 12.0, params=params)
    sc = Scenario(duration=12.0, sigma_schedule=sched)
    t = np.arange(12000) * 0.001
    sig = sc.sigma_at(t)
    want = table.lookup(hi)[0]
    # settled on the table's value while the delay is high (after probe RTT + predictor + ramp)...
    assert np.allclose(sig[(t > 2.5) & (t < 4.0)], want)
    # ...back to 0 after the drop to 50 ms, up again after the rise
    assert np.all(sig[(t > 6.0) & (t < 8.0)] == 0.0)
    assert np.allclose(sig[(t > 10.5)], want)
    # nothing before the first probe came back, and never faster than the scheduler's rate limit
    assert np.all(sig[t < 2 * hi] == 0.0)
    assert np.max(np.abs(np.diff(sig))) <= params.rate * 0.001 + 1e-9


def test_probes_see_both_one_way_delays_and_loss():
    model = DelayModel("trace", mean=0.1, trace_s=(0.1, 0.3), step=1.0)
    arrive, rtt = probe_samples(model, 2.0, 10.0, loss=0.0)
    assert np.all(np.diff(arrive) >= 0)
    # a probe sent at 0.8 s leaves with 100 ms and its echo (at 0.9 s) comes back with 100 ms;
    # one sent at 0.95 s leaves with 100 ms and returns at 1.05 s with 300 ms
    i = np.argmin(np.abs(arrive - 1.0))
    assert rtt[i] == pytest.approx(200.0)
    assert 400.0 in np.round(rtt, 6)
    _, lossy = probe_samples(model, 20.0, 20.0, loss=0.3)
    assert 0.4 < np.mean(np.isnan(lossy)) < 0.6  # 1 - 0.7^2 = 0.51 lost one way or the other


# ------------------------------------------------------------------------- the offline experiment

def test_conditions_run_on_identical_delay_sequences(tmp_path, table):
    rp = load_replay(write_csv(tmp_path / "syn.csv", [100, 300, 700, 200, 650, 800]), 3.0, 0.5)
    scs, keys, _ = offline_scenarios(table, [rp], ExperimentParams(duration_s=3.0, loss=0.05))
    assert {k[1] for k in keys} >= {("fixed", 0.0), "scheduled_ar24", "scheduled_default"}
    assert len({(s.m2s, s.channel_s2m, s.seed) for s in scs}) == 1
    n = scs[0].steps
    ref = [realise(scs[0].m2s, n, 0.001, scs[0].seed, d) for d in (0, 1)]
    for s in scs[1:]:
        for d, ch in ((0, s.m2s), (1, s.channel_s2m)):
            assert np.array_equal(realise(ch, n, 0.001, s.seed, d), ref[d])
    # and the simulator really replays the trace: the held packet's age follows RTT/2
    _, rec = simulate(scs[0])
    age = rec.series["delay_m2s"][:, 0]
    assert np.nanmedian(age[600:900]) == pytest.approx(0.15, abs=0.01)
    # packets sent from 1.0 s on (350 ms) arrive from 1.35 s on; before that the 150 ms ones are held
    assert np.nanmedian(age[1400:1500]) == pytest.approx(0.35, abs=0.002)


def test_offline_synthetic_cli_json(tmp_path, capsys):
    # one-way 150-400 ms: part of it where the table schedules sigma > 0
    f = write_csv(tmp_path / "long.csv", [300, 700, 800, 690, 300, 760, 500, 800])
    rc = main(["experiment", "--trace", str(f), "--offline", "--json", "--duration", "4", "--step", "500ms",
               "--out", str(tmp_path / "out"), "--no-progress"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert set(r["conditions"]) == set(CONDITIONS)
    for m in r["conditions"].values():
        assert M_KEYS <= set(m)
        assert isinstance(m["unstable"], int)
    assert set(r["per_trace"]) == {"long"}
    assert set(r["per_trace"]["long"]) == set(CONDITIONS)
    assert r["best_fixed_sigma"] in SigmaTable.load(TABLE).sigmas
    sched = r["per_trace"]["long"]["scheduled_default"]
    assert sched["sigma_mean"] > 0  # the table turns sigma on in this delay range
    assert r["per_trace"]["long"]["sigma0"]["sigma_mean"] == 0
    assert (tmp_path / "out" / "results.md").read_text().count("| sigma0") >= 1
    assert (tmp_path / "out" / "experiment.png").stat().st_size > 10_000


def test_offline_real_traces(table):
    base = rtt_dir()
    rps = [load_replay(base / "ripe-atlas" / "ripe-13746.csv", 3.0),
           load_replay(base / "5g-mmwave" / "mmWave_delay__ping-cloud-cmWave.txt", 3.0)]
    assert rps[0].step_s == 0.25 and rps[0].compression == 960.0
    assert rps[1].compression == 1.0
    out = run_offline(table, rps, ExperimentParams(duration_s=3.0, loss=0.02))
    assert set(out["per_trace"]) == {"ripe-13746", "ping-cloud-cmWave"}
    flat = {rp.name: all(table.lookup(d)[0] == 0 for d in rp.oneway_s) for rp in rps}
    assert flat["ripe-13746"]  # 147-148 ms one-way over these 3 s: between two grid delays, path 0
    for rp in rps:
        conds = out["per_trace"][rp.name]
        assert not conds["sigma0"]["unstable"]
        # the schedule is the table's sigma-path at these delays; where it is 0 throughout, the
        # scheduled runs must be the sigma = 0 run exactly
        if flat[rp.name]:
            for c in ("scheduled_ar24", "scheduled_default"):
                assert conds[c]["sigma_mean"] == 0
                assert conds[c]["F_rms"] == conds["sigma0"]["F_rms"]
                assert conds[c]["xdot_err"] == conds["sigma0"]["xdot_err"]
    assert all(np.isfinite(v) for v in out["best_fixed_costs"].values())


def test_bad_inputs_give_clear_errors(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,rtt_ms\n0,abc\n")
    assert main(["experiment", "--trace", str(bad), "--offline", "--out", str(tmp_path)]) == 2
    assert "bad.csv" in capsys.readouterr().err
    assert main(["experiment", "--trace", str(tmp_path / "missing.csv"), "--offline", "--out", str(tmp_path)]) == 2
    assert "missing.csv" in capsys.readouterr().err
    f = write_csv(tmp_path / "ok.csv", [100, 200])
    assert main(["experiment", "--trace", str(f), "--offline", "--loss", "1.5", "--out", str(tmp_path)]) == 2
    assert main(["experiment", "--trace", str(f), "--offline", "--table", str(bad), "--out", str(tmp_path)]) == 2
    assert "table" in capsys.readouterr().err


def test_compare_rankings():
    def m(cost, unstable=0):
        return {"cost": cost, "unstable": unstable}

    a = {"sigma0": m(1.0), "best_fixed": m(0.9), "scheduled_ar24": m(0.8), "scheduled_default": m(0.805)}
    b = {"sigma0": m(1.0), "best_fixed": m(0.95), "scheduled_ar24": m(0.7), "scheduled_default": m(1.2, 1)}
    r = compare_rankings(a, b)
    assert not r["agree"]
    assert ["scheduled_default", "sigma0"] not in r["disagreeing_pairs"]
    assert ["sigma0", "scheduled_default"] in r["disagreeing_pairs"]
    assert ["scheduled_ar24", "scheduled_default"] in r["tied_in_one"]
    assert r["ranking_a_text"].startswith("scheduled_ar24 = scheduled_default > best_fixed")
    assert compare_rankings(a, a)["agree"]


def test_log_energy_of_a_passive_and_an_active_channel():
    n = 1000
    t = np.arange(n, dtype=np.int64) * 1_000_000
    dt_ = [("t_ns", "i8"), ("wave_out", "f8"), ("wave_used", "f8"), ("F", "f8"), ("F_h", "f8")]
    u = np.sin(np.arange(n) * 0.01)
    m = np.zeros(n, dt_)
    s = np.zeros(n, dt_[:4])
    m["t_ns"], s["t_ns"] = t, t
    m["wave_out"], m["F_h"] = u, 1.0
    # slave uses the master's wave 5 ticks late and sends nothing back: the channel stores energy
    s["wave_used"][5:] = u[:-5]
    e = log_energy(m, s)
    assert e["energy_generated"] == 0.0 and e["energy_through"] > 0
    # a slave that takes out more than went in: the channel generates energy
    s["wave_used"] = 1.5 * u
    e = log_energy(m, s)
    assert e["energy_generated"] > 0.1


# ------------------------------------------------------------------------- online, two namespaces

@pytest.mark.root
@pytest.mark.slow
def test_online_short_run_netns(tmp_path, capsys, require):
    require("iptables")
    f = write_csv(tmp_path / "syn.csv", [60, 80, 120, 70], interval=0.5)
    rc = main(["experiment", "--trace", str(f), "--duration", "2", "--json", "--out", str(tmp_path / "out"),
               "--mode", "netns", "--loss", "0.01", "--no-progress", "--no-plot"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert r["mode"] == "netns"
    assert set(r["conditions"]) == set(CONDITIONS)
    for c, m in r["per_trace"]["syn"].items():
        assert m["ok"], (c, m.get("error"))
        assert M_KEYS <= set(m)
        assert m["master_ticks"] > 1500  # ~2 s of a 1 kHz loop, inside the window
        assert m["returncodes"] == {"master": 0, "slave": 0}
        assert np.isfinite(m["F_rms"]) and m["F_rms"] > 0
        # the injector replayed the trace and lost about 1 %
        inj = m["injector"]["0"]
        assert inj["delayed"] > 1000 and inj["dropped"] > 0
    assert r["per_trace"]["syn"]["sigma0"]["sigma_mean"] == 0
    assert "rankings" in r and set(r["rankings"]["ranking_b"]) == set(CONDITIONS)
