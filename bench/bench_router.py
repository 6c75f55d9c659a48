"""Issue 16: what a Zenoh router (``teleop router``) costs, and how many pairs one router carries at 1 kHz.

Two "site" processes stand in for the operators' and the robots' hosts: each holds one Zenoh session per
pair (``common.io.transport.ZenohTransport``, the daemons' own adapter and settings, its own session name
``pair<i>``) and runs one loop that, every 1 ms, publishes a 128-byte packet per pair (the daemons' packet
size; a sequence number and the send stamp, no HMAC: the router's cost is measured, not Python's) and
drains every pair's subscriber. One-way latency = receive time - send stamp (the processes share
CLOCK_MONOTONIC, namespaces included); delivery = distinct packets received / sent in the measured window.

1. **Overhead** (loopback, same run, interleaved repeats): one pair, the receiver polling every 50 us:
   direct peer ``udp/`` (the daemons' default), direct ``tcp/``, through the router over ``tcp/``, and
   through the router over ``tls/`` with mutual TLS and the per-pair ACL (the deployment).
2. **Fleet** (root: three namespaces, the sites with no route to each other; else loopback): N pairs
   through one router with mTLS + ACL, each site polling once per 1 ms tick as the daemons do; per pair
   and direction the delivery and latency, the sites' loop lateness (one loop serves all N pairs of a
   site) and the router's CPU. "Sustained" = every pair, both directions, sent >= 99 % of 1000/s and
   delivered >= 99 %. The site loops run SCHED_FIFO when root (as the daemons do); the router does not
   (``BENCH_ROUTER_RT=1``: measured worse, see RT_ROUTER).

The machine is shared (2 cores): the figures are this machine's, ratios against the same run.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAYLOAD = 128
OVERHEAD_S = float(os.environ.get("BENCH_ROUTER_S", "3"))
REPEATS = int(os.environ.get("BENCH_ROUTER_REPEATS", "2"))
FLEET_N = [int(x) for x in os.environ.get("BENCH_FLEET_N", "1,2,5,10,20").split(",")]
FLEET_S = float(os.environ.get("BENCH_FLEET_S", "4"))
# measured: the router under SCHED_FIFO (chrt, every thread) used 72 % of a core for 5 pairs against 33 %
# without, the same delivery; the site loops under SCHED_FIFO held their deadlines (p99 late 32 vs 1127 us)
RT_ROUTER = os.environ.get("BENCH_ROUTER_RT", "0") == "1"
RT_SITES = os.environ.get("BENCH_SITES_RT", "1") == "1"


# ---------------------------------------------------------------- the site process
def site(spec: dict) -> None:
    """One site: ``spec`` = role, pairs [{session, cert, key}], transport keywords, ca, window (w0, w1 ns),
    poll_us, rt. Prints ``ready`` once every session is open, runs on ``go`` (stdin), prints a JSON result."""
    from common.io.transport import TransportConfig, ZenohTransport

    role = spec["role"]
    trs = []
    for p in spec["pairs"]:
        kw = dict(spec["transport"])
        for k in ("listen", "connect"):
            kw[k] = tuple(kw.get(k, ()))
        if p.get("cert"):
            kw.update(tls_cert=Path(p["cert"]), tls_key=Path(p["key"]), tls_ca=Path(spec["ca"]), mtls=True)
        trs.append(ZenohTransport(TransportConfig(session=p["session"], **kw), role))
    # the peers' subscriptions must have reached us before the window: wait for each peer's token
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and not all(t.peer_alive for t in trs):
        for t in trs:
            t.poll_liveliness()
        time.sleep(0.01)
    print("ready" if all(t.peer_alive for t in trs) else "no-peer", flush=True)
    w0, w1 = (int(x) for x in sys.stdin.readline().split())
    rt = {}
    if spec.get("rt"):
        from common.io.rtloop import try_realtime

        rt = try_realtime(30)
    n = len(trs)
    pad = bytes(PAYLOAD - 16)
    sent = np.zeros(n, np.int64)
    got: list[dict] = [{} for _ in range(n)]  # seq -> latency ns (distinct packets)
    late: list[int] = []
    period, poll_ns = 1_000_000, int(spec["poll_us"] * 1000)
    clock = time.monotonic_ns
    cpu0 = os.times()
    nxt = max(clock(), w0 - 1_000_000_000)
    seq = 0
    stop = w1 + 300_000_000
    while True:
        now = clock()
        if now >= stop:
            break
        if now >= nxt:
            if w0 <= nxt < w1:
                late.append(now - nxt)
            for i, t in enumerate(trs):
                ts = clock()
                t.send(struct.pack("<QQ", seq, ts) + pad)
                if w0 <= ts < w1:
                    sent[i] += 1
            seq += 1
            nxt += period
            if nxt < now:  # overrun: skip the missed deadlines (counted as late above only once)
                nxt = now + period - (now - nxt) % period
        for i, t in enumerate(trs):
            for d in t.poll():
                s_, ts = struct.unpack_from("<QQ", d)
                if w0 <= ts < w1:
                    got[i].setdefault(s_, clock() - ts)
        rest = min(nxt, now + poll_ns) - clock()
        if rest > 0:
            time.sleep(rest / 1e9)
    cpu1 = os.times()
    lat = [np.fromiter(g.values(), np.int64, len(g)) / 1000.0 for g in got]
    res = {"role": role, "sent": sent.tolist(), "recv": [len(g) for g in got],
           "lat_p50": [float(np.median(x)) if x.size else None for x in lat],
           "lat_p99": [float(np.percentile(x, 99)) if x.size else None for x in lat],
           "loop_p50_us": float(np.median(late)) / 1000 if late else None,
           "loop_p99_us": float(np.percentile(late, 99)) / 1000 if late else None,
           "cpu_s": (cpu1.user + cpu1.system) - (cpu0.user + cpu0.system), "rt": rt.get("policy")}
    for t in trs:
        t.close()
    print(json.dumps(res), flush=True)


# ---------------------------------------------------------------- orchestration
def _py(ns: str | None, chrt: bool = False) -> list[str]:
    pre = ["ip", "netns", "exec", ns] if ns else []
    if chrt and RT_ROUTER and os.geteuid() == 0 and shutil.which("chrt"):
        pre += ["chrt", "-f", "20"]
    return [*pre, sys.executable]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


class Router:
    """``teleop router --json`` as a subprocess; ``cpu_s()`` its CPU so far (from /proc)."""

    def __init__(self, args: list[str], ns: str | None = None):
        cmd = [*_py(ns, chrt=True), "-c", "import sys; sys.argv[0]='teleop'; from app.cli import console; console()",
               "router", "--json", *args]
        self.p = subprocess.Popen(cmd, env=_env(), stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        ready = threading.Event()

        def read():
            for ln in self.p.stderr:
                self.lines.append(ln)
                if ln.startswith('{"event": "ready"'):
                    ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(30):
            self.close()
            raise RuntimeError(f"router did not start: {''.join(self.lines)[-300:]}")

    def cpu_s(self) -> float:
        pids = [self.p.pid] + [int(x) for x in subprocess.run(["pgrep", "-P", str(self.p.pid)], capture_output=True,
                                                              text=True).stdout.split()]
        tot = 0.0
        for pid in pids:  # ip netns exec / chrt exec into the router, so its pid is the router's
            try:
                f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                tot += (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
            except (OSError, IndexError, ValueError):
                pass
        return tot

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()


def run_sites(specs: list[tuple[dict, str | None]], warm_s: float, measure_s: float, router: Router | None = None):
    """Start both sites, wait for both ``ready``, send the common window, return (results, router CPU s)."""
    procs = []
    try:
        for spec, ns in specs:
            code = f"import json, sys; from bench.bench_router import site; site(json.loads({json.dumps(spec)!r}))"
            procs.append(subprocess.Popen([*_py(ns), "-c", code], env=_env(), stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        for p in procs:
            line = p.stdout.readline().strip()
            if line != "ready":
                err = p.stderr.read()[-400:] if p.poll() is not None else ""
                raise RuntimeError(f"site not ready ({line!r}): {err}")
        w0 = time.monotonic_ns() + int(warm_s * 1e9)
        w1 = w0 + int(measure_s * 1e9)
        for p in procs:
            p.stdin.write(f"{w0} {w1}\n")
            p.stdin.flush()
        cpu = None
        if router is not None:
            time.sleep(max(0.0, (w0 - time.monotonic_ns()) / 1e9))
            c0 = router.cpu_s()
            time.sleep(measure_s)
            cpu = (router.cpu_s() - c0) / measure_s
        out = []
        for p in procs:
            o, e = p.communicate(timeout=60 + measure_s)
            if p.returncode != 0:
                raise RuntimeError(f"site failed: {e[-400:]}")
            out.append(json.loads(o.strip().splitlines()[-1]))
        return out, cpu
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _certs(d: Path, names: list[tuple[str, list[str]]]) -> dict:
    from app.commands.certs import make_certs

    return {k: str(v) for k, v in make_certs(d, names, force=True).items()}


def _acl_toml(path: Path, listen: str, files: dict, n: int) -> Path:
    base = os.environ.get("BENCH_ROUTER_ZENOH")  # a Zenoh JSON5 base for the router (experiments)
    path.write_text("[transport]\n" + (f'zenoh_config = "{base}"\n' if base else "") +
                    f'listen = ["{listen}"]\ntls_cert = "{files["router.crt"]}"\ntls_key = "{files["router.key"]}"\n'
                    f'tls_ca = "{files["ca.crt"]}"\nmtls = true\nmax_sessions = {max(1000, 4 * n)}\n'
                    "[acl]\nenabled = true\n"
                    + "".join(f'[[acl.pair]]\nsession = "pair{i}"\nmaster = ["m{i}"]\nslave = ["s{i}"]\n'
                              for i in range(n)))
    return path


def _pairs(n: int, files: dict | None, role: str) -> list[dict]:
    r = "m" if role == "master" else "s"
    return [{"session": f"pair{i}", **({"cert": files[f"{r}{i}.crt"], "key": files[f"{r}{i}.key"]} if files else {})}
            for i in range(n)]


def _summ(res: list[dict]) -> dict:
    """m2s: the slave site's receptions of the master site's packets, s2m the other way."""
    by = {r["role"]: r for r in res}
    m, s = by["master"], by["slave"]
    out = {}
    for name, tx, rx in (("m2s", m, s), ("s2m", s, m)):
        deliv = [rcv / max(snt, 1) for snt, rcv in zip(tx["sent"], rx["recv"], strict=True)]
        p50 = [x for x in rx["lat_p50"] if x is not None]
        p99 = [x for x in rx["lat_p99"] if x is not None]
        out[name] = {"sent_min": min(tx["sent"]), "deliv_min": min(deliv), "p50_med": float(np.median(p50)) if p50
                     else float("nan"), "p99_max": max(p99) if p99 else float("nan")}
    out["loop_p99_us"] = max(m["loop_p99_us"] or 0, s["loop_p99_us"] or 0)
    out["site_cpu"] = [m["cpu_s"], s["cpu_s"]]
    return out


def overhead(tmp: Path) -> dict:
    files = _certs(tmp / "tls1", [("router", ["127.0.0.1"]), ("m0", ["127.0.0.1"]), ("s0", ["127.0.0.1"])])
    rows: dict[str, list] = {}
    for _ in range(REPEATS):
        for case in ("direct udp/", "direct tcp/", "router tcp/", "router tls/ mTLS+ACL"):
            port = _free_port()
            router = None
            try:
                if case.startswith("direct"):
                    proto = case.split()[1][:-1]
                    ms = {"connect": [f"{proto}/127.0.0.1:{port}"]}
                    ss = {"listen": [f"{proto}/127.0.0.1:{port}"]}
                    fl = None
                elif "tls" in case:
                    router = Router(["--config", str(_acl_toml(tmp / "r1.toml", f"tls/127.0.0.1:{port}", files, 1))])
                    ms = ss = {"mode": "client", "connect": [f"tls/127.0.0.1:{port}"]}
                    fl = files
                else:
                    router = Router(["--listen", f"tcp/127.0.0.1:{port}"])
                    ms = ss = {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"]}
                    fl = None
                specs = [({"role": "slave", "pairs": _pairs(1, fl, "slave"), "transport": ss, "ca": files["ca.crt"],
                           "poll_us": 50, "rt": False}, None),
                         ({"role": "master", "pairs": _pairs(1, fl, "master"), "transport": ms, "ca": files["ca.crt"],
                           "poll_us": 50, "rt": False}, None)]
                res, _ = run_sites(specs, 1.0, OVERHEAD_S)
                rows.setdefault(case, []).append(_summ(res))
            finally:
                if router is not None:
                    router.close()
    return rows


def fleet(tmp: Path) -> list[dict]:
    from probe.netns import NetnsLab

    use_ns = os.geteuid() == 0 and shutil.which("ip") is not None
    out = []
    nmax = max(FLEET_N)
    with NetnsLab(router=True) if use_ns else _nolab() as lab:
        ra = lab.r.addr_to("a") if lab else "127.0.0.1"
        rb = lab.r.addr_to("b") if lab else "127.0.0.1"
        hosts = [("router", sorted({ra, rb}))] + [(f"{r}{i}", ["127.0.0.1"]) for i in range(nmax) for r in "ms"]
        files = _certs(tmp / "tls2", hosts)
        for n in FLEET_N:
            port = 7447 if lab else _free_port()
            router = Router(["--config", str(_acl_toml(tmp / f"r{n}.toml", f"tls/0.0.0.0:{port}", files, n))],
                            lab.r.ns if lab else None)
            try:
                specs = [({"role": role, "pairs": _pairs(n, files, role), "ca": files["ca.crt"], "poll_us": 1000,
                           "rt": use_ns and RT_SITES,
                           "transport": {"mode": "client", "connect": [f"tls/{addr}:{port}"]}},
                          host.ns if lab else None)
                         for role, addr, host in (("slave", rb, lab.b if lab else None),
                                                  ("master", ra, lab.a if lab else None))]
                res, cpu = run_sites(specs, 1.5, FLEET_S, router)
                s = _summ(res)
                s.update(n=n, router_cpu=cpu,
                         ok=all(s[d]["sent_min"] >= 0.99 * 1000 * FLEET_S and s[d]["deliv_min"] >= 0.99
                                for d in ("m2s", "s2m")))
                out.append(s)
                print(f"  N={n:3d}: delivery min m2s {100 * s['m2s']['deliv_min']:6.2f} % s2m "
                      f"{100 * s['s2m']['deliv_min']:6.2f} %, sent min {s['m2s']['sent_min'] / FLEET_S:6.0f}/"
                      f"{s['s2m']['sent_min'] / FLEET_S:.0f} per s, latency median {s['m2s']['p50_med']:6.0f}/"
                      f"{s['s2m']['p50_med']:.0f} us, p99 worst pair {s['m2s']['p99_max']:7.0f}/"
                      f"{s['s2m']['p99_max']:.0f} us, site loop p99 late {s['loop_p99_us']:6.0f} us, router CPU "
                      f"{100 * (cpu or 0):4.0f} % of a core, sites {s['site_cpu'][0] / FLEET_S:.0%}/"
                      f"{s['site_cpu'][1] / FLEET_S:.0%}: {'sustained' if s['ok'] else 'NOT sustained'}", flush=True)
            finally:
                router.close()
    return out


class _nolab:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def _both(r: dict, key: str) -> float:
    """The mean of a run's two directions (master->slave, slave->master) of ``key`` (us)."""
    return float(np.mean([r["m2s"][key], r["s2m"][key]]))


def _fleet_verdict(fl: list[dict]) -> str:
    """The fleet's one-line verdict: every N sustained up to the first that was not (and any larger that was)."""
    first_bad = next((r["n"] for r in fl if not r["ok"]), None)
    upto = max([r["n"] for r in fl if first_bad is None or r["n"] < first_bad], default=0)
    also = [r["n"] for r in fl if r["ok"] and first_bad is not None and r["n"] > first_bad]
    return (f"bench_router: one router sustained every N up to {upto} pairs at 1 kHz with >= 99 % delivery "
            f"(every pair, both directions){'' if first_bad is None else f'; not {first_bad}'}"
            f"{f' (but {also} did)' if also else ''}, on this shared 2-core machine (router and both sites on it)")


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = overhead(tmp)
        print(f"overhead, loopback, 1 pair at 1 kHz, receiver polling every 50 us, {REPEATS} interleaved repeats "
              f"of {OVERHEAD_S:g} s (one-way us, master->slave / slave->master):")
        base = rows["direct udp/"]
        for case, rs in rows.items():
            p50 = [_both(r, "p50_med") for r in rs]
            p99 = [_both(r, "p99_max") for r in rs]
            ratio = [a / _both(b, "p50_med") for a, b in zip(p50, base, strict=True)]
            dl = min(min(r["m2s"]["deliv_min"], r["s2m"]["deliv_min"]) for r in rs)
            print(f"  {case:<22} median {min(p50):6.0f}-{max(p50):6.0f} us, p99 {min(p99):6.0f}-{max(p99):6.0f} us, "
                  f"x{min(ratio):.2f}-{max(ratio):.2f} the direct udp/ median, delivery >= {100 * dl:.2f} %")
        r_tcp = [_both(a, "p50_med") - _both(b, "p50_med")
                 for a, b in zip(rows["router tcp/"], rows["direct tcp/"], strict=True)]
        print(f"bench_router: the router adds {min(r_tcp):.0f}-{max(r_tcp):.0f} us to the one-way median "
              "(router tcp/ - direct tcp/, same runs)")
        print(f"fleet: N pairs through one router at 1 kHz, mTLS + ACL, "
              f"{'three namespaces' if os.geteuid() == 0 else 'loopback'}, {FLEET_S:g} s each:", flush=True)
        print(_fleet_verdict(fleet(tmp)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
