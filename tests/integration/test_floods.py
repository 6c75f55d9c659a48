"""UDP floods of 50 k/s from a third namespace at the slave's echo port and at its Zenoh port, with the
firewall rules ``deploy/firewall/waveteleop-slave.rules`` loaded in the slave's namespace (issue 8,
"Isolation"): the slave's 1 kHz loop keeps its tick lateness (p99 within 2x the quiet windows of the same
run), >= 95 % of the master's packets reach the slave and the master's probes are still answered.

The flood generator (``tests.integration.attacker flood``) sends in sendmmsg batches every millisecond;
echo floods carry a tag, so a keyed responder would compute an HMAC for each. Tick lateness is read from
the slave's state rows: the loop runs tick ``seq`` at ``t0 + seq * 1 ms`` (``faultlib.tick_lateness_us``).

Without the rules the same run shows what they buy (``python -m tests.integration.test_floods --no-rules``,
figures in docs/reliability.md)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.pair import run_pair
from tests.integration import faultlib as fl

pytestmark = [pytest.mark.root, pytest.mark.slow]

RULES = fl.REPO / "deploy" / "firewall" / "waveteleop-slave.rules"
RATE = 50_000.0  # datagrams/s, the target
FLOOD_S = 3.0
QUIET_S = 2.5


def _attacker(host, *args, timeout=60.0) -> dict:
    r = host.run(["env", f"PYTHONPATH={fl.REPO}", sys.executable, "-m", "tests.integration.attacker",
                  *map(str, args)], timeout=timeout, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _drops(host) -> dict:
    """Packets the WAVETELEOP chain dropped, per rule (iptables -L -v -x)."""
    r = host.run(["iptables", "-L", "WAVETELEOP", "-v", "-x", "-n"], check=False)
    out = {}
    for line in r.stdout.splitlines()[2:]:
        w = line.split()
        if len(w) > 3 and w[2] in ("DROP", "REJECT"):
            key = " ".join(x for x in w[9:] if x.startswith(("dpt:", "limit:")) or "limit" in x)[:60]
            out[f"{w[2]} {key}".strip()] = out.get(f"{w[2]} {key}".strip(), 0) + int(w[0])
    return out


def flood_run(tmp_path: Path, rules: bool) -> dict:
    """The pair with UDP probing; quiet, echo flood, quiet, Zenoh flood, quiet; figures per window."""
    table = fl.write_table(tmp_path / "table.json")
    marks: dict = {}

    def setup(lab):
        if rules:
            r = lab.b.run(["iptables-restore", "--noflush"], input=RULES.read_text(), check=False)
            assert r.returncode == 0, r.stderr
        # the attacker reaches the slave's address on the master link through the slave's host
        lab.c.run(["ip", "route", "add", lab.a.addr.rsplit(".", 1)[0] + ".0/24", "via", lab.b.addr_to("c")])
        return [], []

    def floods(ctx):
        b, c = ctx.lab.b, ctx.lab.c
        time.sleep(1.0)
        for name, port, kind in (("echo", 7450, "echo"), ("zenoh", 7447, "junk")):
            marks[f"q_{name}"] = time.monotonic_ns()
            time.sleep(QUIET_S)
            marks[f"{name}0"] = time.monotonic_ns()
            marks[name] = _attacker(c, "flood", b.addr, "--port", port, "--kind", kind, "--rate", RATE,
                                    "--duration", FLOOD_S)
            marks[f"{name}1"] = time.monotonic_ns()
        time.sleep(0.3)
        marks["q_end0"] = time.monotonic_ns()
        time.sleep(QUIET_S)
        marks["q_end1"] = time.monotonic_ns()
        marks["fw_drops"] = _drops(b) if rules else {}

    dur = 1.0 + 3 * QUIET_S + 2 * FLOOD_S + 4.0
    res = run_pair(tmp_path / "run", table, dur, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   attacker=True, before_start=setup, during=floods)
    assert res.t_up_ns is not None, res.stderr
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    from common.io.mcaplog import read_log

    m, s = read_log(res.master_log), read_log(res.slave_log)
    ss, pr = s.channels["/slave/state"], m.channels["/probe/rtt"]
    final = next(json.loads(x) for x in reversed(res.stderr["slave"].splitlines()) if x.startswith('{"role"'))
    out: dict = {"rules": rules, "echo_stats": final.get("echo"), "fw_drops": marks.get("fw_drops")}

    def window(a: int, b: int, flood: dict | None = None) -> dict:
        late = fl.tick_lateness_us(fl.window(ss, a, b))
        c0, c1 = fl.counters_at(s, a), fl.counters_at(s, b)
        m0, m1 = fl.counters_at(m, a), fl.counters_at(m, b)
        sent = m1["tx"] - m0["tx"]
        p = pr[(pr["t_ns"].astype(np.int64) >= a) & (pr["t_ns"].astype(np.int64) < b)]
        w = {"p99_us": float(np.percentile(late, 99)), "p50_us": float(np.percentile(late, 50)),
             "ticks": len(late), "delivered": (c1["rx_ok"] - c0["rx_ok"]) / max(sent, 1), "master_sent": sent,
             "probes": len(p), "probes_answered": float(np.isfinite(p["rtt_ms"]).mean()) if len(p) else float("nan"),
             "slave_live": float((~fl.safe_mask(fl.window(ss, a, b))).mean())}
        if flood:
            w["flood_rate"] = flood["rate"]
            w["flood_sent"] = flood["sent"]
        return w

    for name in ("echo", "zenoh"):
        out[f"quiet_before_{name}"] = window(marks[f"q_{name}"] + 300_000_000, marks[f"{name}0"])
        out[name] = window(marks[f"{name}0"] + 100_000_000, marks[f"{name}1"], marks[name])
    out["quiet_end"] = window(marks["q_end0"], marks["q_end1"])
    return out


def test_floods_at_the_echo_and_zenoh_ports_with_the_shipped_rules(tmp_path, require):
    require("iptables", "ip")
    out = flood_run(tmp_path, rules=True)
    print("MEASURED floods " + json.dumps(out, default=float))
    quiet = [out["quiet_before_echo"], out["quiet_before_zenoh"], out["quiet_end"]]
    base_p99 = float(np.median([q["p99_us"] for q in quiet]))
    for name in ("echo", "zenoh"):
        f = out[name]
        assert f["flood_rate"] > 0.6 * RATE, f"the generator reached only {f['flood_rate']:.0f}/s"
        assert f["p99_us"] <= 2.0 * base_p99, (name, f["p99_us"], base_p99)
        assert f["delivered"] >= 0.95, (name, f["delivered"])
        assert f["probes_answered"] >= 0.9, (name, f["probes_answered"])
    # the rules did the work: the flood was dropped in the kernel, the responder saw at most its share
    drops = sum(out["fw_drops"].values())
    assert drops > 0.5 * (out["echo"]["flood_sent"] + out["zenoh"]["flood_sent"]), out["fw_drops"]


if __name__ == "__main__":  # the same run without the rules, for the record (root)
    import tempfile

    rules = "--no-rules" not in sys.argv
    with tempfile.TemporaryDirectory() as d:
        print(json.dumps(flood_run(Path(d), rules=rules), default=float, indent=1))
