"""UDP floods of 50 k/s from a third namespace at the slave's echo port and at its Zenoh port, with the
firewall rules of ``deploy/firewall/waveteleop-firewall.sh`` loaded in the slave's namespace (issue 8,
"Isolation"). With the master's address given (``up MASTER``, the form recommended for udp/ endpoints):
the slave's 1 kHz loop keeps its tick lateness (p99 within 2x the quiet windows of the same run), >= 95 %
of the master's packets reach the slave and the master's probes are still answered. With the per-source
limits only (``up``), the same holds for the echo flood; the Zenoh flood is measured (what the few
thousand junk datagrams per second let through cost Zenoh's delivery) and reported.

The flood generator (``tests.integration.attacker flood``) sends in sendmmsg batches every millisecond;
echo floods carry a tag, so a keyed responder would compute an HMAC for each. Tick lateness is read from
the slave's state rows: the loop runs tick ``seq`` at ``t0 + seq * 1 ms`` (``faultlib.tick_lateness_us``).

Without the rules the same run shows what they buy (``python -m tests.integration.test_floods none``,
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

FIREWALL = fl.REPO / "deploy" / "firewall" / "waveteleop-firewall.sh"
RATE = 50_000.0  # datagrams/s, the target
ON_S, OFF_S, CYCLES = 1.5, 1.5, 3  # per port: flood, silence, flood, ... (quiet and flood windows interleaved)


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
            key = f"{w[2]} " + " ".join(w[9:])
            out[key[:90]] = out.get(key[:90], 0) + int(w[0])
    return out


def flood_run(tmp_path: Path, rules: str | None, ports: tuple = (("echo", 7450, "echo"), ("zenoh", 7447, "junk")),
              rate: float = RATE) -> dict:
    """The pair with UDP probing; per port CYCLES floods of ON_S s with OFF_S s of silence between (and
    before the first): the tick lateness, delivery and probes of every flood window and of the quiet ones
    between them. ``rules``: "allowlist" (the script's ``up MASTER_ADDR``), "per-source" (``up``) or None."""
    table = fl.write_table(tmp_path / "table.json")
    marks: dict = {}

    def setup(lab):
        if rules:
            r = lab.b.run(["sh", str(FIREWALL), "up", *([lab.a.addr] if rules == "allowlist" else [])], check=False)
            assert r.returncode == 0, r.stderr
        # the attacker reaches the slave's address on the master link through the slave's host
        lab.c.run(["ip", "route", "add", lab.a.addr.rsplit(".", 1)[0] + ".0/24", "via", lab.b.addr_to("c")])
        return [], []

    def floods(ctx):
        b, c = ctx.lab.b, ctx.lab.c
        time.sleep(1.0)
        for name, port, kind in ports:
            marks[name] = _attacker(c, "flood", b.addr, "--port", port, "--kind", kind, "--rate", rate,
                                    "--duration", ON_S, "--cycles", CYCLES, "--off", OFF_S)
            time.sleep(OFF_S)
        marks["fw_drops"] = _drops(b) if rules else {}

    dur = 1.0 + len(ports) * (CYCLES * (ON_S + OFF_S) + 3.0) + 2.0
    res = run_pair(tmp_path / "run", table, dur, delay_ms=20, step_to_ms=None, jitter_frac=0.0, mode="netns",
                   attacker=True, before_start=setup, during=floods)
    assert res.t_up_ns is not None, res.stderr
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    from common.io.mcaplog import read_log

    m, s = read_log(res.master_log), read_log(res.slave_log)
    ss, pr = s.channels["/slave/state"], m.channels["/probe/rtt"]
    final = next(json.loads(x) for x in reversed(res.stderr["slave"].splitlines()) if x.startswith('{"role"'))
    out: dict = {"rules": rules, "echo_stats": final.get("echo"), "fw_drops": marks.get("fw_drops")}

    def window(a: int, b: int) -> dict:
        late = fl.tick_lateness_us(fl.window(ss, a, b))
        c0, c1 = fl.counters_at(s, a), fl.counters_at(s, b)
        m0, m1 = fl.counters_at(m, a), fl.counters_at(m, b)
        p = pr[(pr["t_ns"].astype(np.int64) >= a) & (pr["t_ns"].astype(np.int64) < b)]
        return {"p99_us": float(np.percentile(late, 99)) if len(late) else float("nan"), "ticks": len(late),
                "rx": c1["rx_ok"] - c0["rx_ok"], "tx": m1["tx"] - m0["tx"], "probes": len(p),
                "answered": int(np.isfinite(p["rtt_ms"]).sum()),
                "live": float((~fl.safe_mask(fl.window(ss, a, b))).mean())}

    def summary(ws: list[dict]) -> dict:
        return {"p99_us": [w["p99_us"] for w in ws], "p99_median_us": float(np.median([w["p99_us"] for w in ws])),
                "delivered": sum(w["rx"] for w in ws) / max(1, sum(w["tx"] for w in ws)),
                "probes_answered": sum(w["answered"] for w in ws) / max(1, sum(w["probes"] for w in ws)),
                "live": float(np.mean([w["live"] for w in ws]))}

    for name, _, _ in ports:
        f = marks[name]
        on = [window(a + 100_000_000, b) for a, b in f["on_ns"]]  # the counters rows come every 100 ms
        ends = [f["on_ns"][0][0] - int(OFF_S * 1e9)] + [b for _, b in f["on_ns"]]
        starts = [a for a, _ in f["on_ns"]] + [f["on_ns"][-1][1] + int(OFF_S * 1e9)]
        off = [window(e + 200_000_000, st_) for e, st_ in zip(ends, starts, strict=True)]
        out[name] = {"flood": summary(on), "quiet": summary(off), "rate": f["rate"], "sent": f["sent"]}
    return out


def _base_p99(quiet: dict) -> float:
    """The quiet windows' median p99, floored at the loop's 250 us spin margin: on the shared VM the p99 of
    a quiet second ranged from 0.1 us to 10 ms over the day, and below the margin a ratio measures the
    machine, not the floods."""
    return max(250.0, quiet["p99_median_us"])


def test_floods_with_the_masters_address_allowed(tmp_path, require):
    require("iptables", "ip")
    out = flood_run(tmp_path, "allowlist")
    print("MEASURED floods_allowlist " + json.dumps(out, default=float))
    for name in ("echo", "zenoh"):
        f, q = out[name]["flood"], out[name]["quiet"]
        assert out[name]["rate"] > 0.6 * RATE, f"the generator reached only {out[name]['rate']:.0f}/s"
        assert f["p99_median_us"] <= 2.0 * _base_p99(q), (name, f, q)
        assert f["delivered"] >= 0.95, (name, f, q)
        assert f["probes_answered"] >= 0.9, (name, f)
    # the rules did the work: the floods were dropped in the kernel, the echo responder saw none of them
    assert sum(out["fw_drops"].values()) >= 0.99 * (out["echo"]["sent"] + out["zenoh"]["sent"]), out["fw_drops"]
    assert sum(out["echo_stats"]["dropped"].values()) == 0, out["echo_stats"]


if __name__ == "__main__":  # python -m tests.integration.test_floods [allowlist|per-source|none] (root)
    import tempfile

    which = sys.argv[1] if len(sys.argv) > 1 else "none"
    with tempfile.TemporaryDirectory() as d:
        print(json.dumps(flood_run(Path(d), None if which == "none" else which), default=float, indent=1))
