"""Many operator/robot pairs through one ``teleop router``, for the fleet test and benchmark (issue 16).

``run_fleet(out, n, ...)`` builds three network namespaces (``probe.netns.NetnsLab(router=True)``): every
master in ``a`` (the operators' site), every slave in ``b`` (the robots' site), the router in ``r``; no
route between ``a`` and ``b``. One CA signs the router's certificate (valid for both its addresses) and one
per daemon (``teleop certs``: CN ``m<i>``/``s<i>``); the router runs with mutual TLS and the ACL of
``app.router`` built from a generated ``router.toml`` (the pairs' sessions ``pair<i>`` and common names).
Each pair has its own session, key file and key-expression prefix ``teleop/pair<i>/``. The daemons are
the real ``teleop master``/``teleop slave`` processes at ``rate_hz`` (the 2 shared cores cannot run 20
daemons at 1 kHz; the router's own capacity at 1 kHz is measured by bench/bench_router.py).

``during(ctx)`` runs once every pair is up; ``ctx`` has ``lab``, ``files`` (certificates), ``config(...)``
(a TOML for one more daemon), ``spawn(role, args)`` (one more process in its site's namespace) and
``t_up``. Everything started is stopped and every namespace deleted, whatever happens.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

from app.pair import RT, _start_router, teleop_cmd, write_key

PORT = 7447


@dataclass
class FleetResult:
    out: Path
    n: int
    logs: dict = field(default_factory=dict)  # (role, i) -> Path
    returncodes: dict = field(default_factory=dict)  # name -> exit code
    stderr: dict = field(default_factory=dict)
    t_up_ns: int | None = None
    router_cpu_s: float | None = None


def _daemon_toml(path: Path, session: str, role: str, connect: str, cert: str, key: str, ca: str,
                 key_file: Path, log: Path, rate_hz: float, timeout_ms: float) -> Path:
    path.write_text(
        f'session = "{session}"\n[control]\nrate_hz = {rate_hz:g}\ntimeout_ms = {timeout_ms:g}\n'
        f'[transport]\nmode = "client"\nconnect = ["{connect}"]\n'
        f'tls_cert = "{cert}"\ntls_key = "{key}"\ntls_ca = "{ca}"\nmtls = true\n'
        f'[link]\nkey_file = "{key_file}"\n[run]\nlog = "{log}"\nspin_us = 0\n')
    return path


def _proc_cpu_s(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def run_fleet(out: Path, n: int, table: Path, duration: float, *, rate_hz: float = 100.0, timeout_ms: float = 300.0,
              during=None,
              startup_timeout: float = 90.0, extra_cns: tuple[str, ...] = (),
              extra_pairs: tuple[int, ...] = ()) -> FleetResult:
    """N pairs for ``duration`` s after every daemon reported its link up (see the module's docstring).
    ``timeout_ms``: the daemons' watchdog (300 ms by default, not 100: measured with 25 processes starting
    on 2 shared cores, loops stalled 125-145 ms again and again, and a pair whose two daemons kept stalling
    from the start refused every packet as late for 85 s; the fleet tests isolation, not the watchdog).
    ``extra_cns``: more certificates to make (e.g. an outsider's, in the operators' site), found in
    ``ctx.files``; ``extra_pairs``: indices of pairs put in the ACL (certificates ``m<i>``, ``s<i>``) whose
    daemons are not started (``during`` may start them)."""
    from app.commands.certs import make_certs
    from probe.netns import NetnsLab

    out.mkdir(parents=True, exist_ok=True)
    res = FleetResult(out, n)
    base = teleop_cmd()
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    procs: dict[str, subprocess.Popen] = {}
    lines: dict[str, list] = {}
    up: dict[str, float] = {}
    readers: list = []
    router_box: list = []

    def reader(name: str, stream) -> None:
        for line in stream:
            lines[name].append(line)
            if line.startswith('{"event": "link_up"'):
                up.setdefault(name, time.monotonic())

    with ExitStack() as stack:
        lab = stack.enter_context(NetnsLab(router=True))
        ra, rb = lab.r.addr_to("a"), lab.r.addr_to("b")
        hosts = [("router", [ra, rb])] + [(f"{r}{i}", [lab.a.addr if r == "m" else lab.b.addr])
                                          for i in (*range(n), *extra_pairs) for r in "ms"]
        hosts += [(cn, [lab.a.addr]) for cn in extra_cns]
        files = {k: str(v) for k, v in make_certs(out / "tls", hosts).items()}
        ca = files["ca.crt"]
        rt = out / "router.toml"
        rt.write_text("status_s = 0.5\n[transport]\n"
                      f'listen = ["tls/0.0.0.0:{PORT}"]\ntls_cert = "{files["router.crt"]}"\n'
                      f'tls_key = "{files["router.key"]}"\ntls_ca = "{ca}"\nmtls = true\n'
                      "[acl]\nenabled = true\n"
                      + "".join(f'[[acl.pair]]\nsession = "pair{i}"\nmaster = ["m{i}"]\nslave = ["s{i}"]\n'
                                for i in (*range(n), *extra_pairs)))
        r_cmd = ["ip", "netns", "exec", lab.r.ns, *base, "router", "--json", "--config", str(rt)]
        lines["router"] = []
        plist: list = []
        try:
            router_box.append(_start_router(r_cmd, env, lines["router"], plist, readers, startup_timeout))
            procs["router"] = router_box[0]

            def spawn(name: str, site: str, args: list[str]) -> subprocess.Popen:
                ns = lab.a.ns if site == "a" else lab.b.ns
                p = subprocess.Popen(["ip", "netns", "exec", ns, *base, *args], env=env,
                                     stderr=subprocess.PIPE, text=True)
                procs[name] = p
                lines[name] = []
                t = threading.Thread(target=reader, args=(name, p.stderr), daemon=True)
                t.start()
                readers.append(t)
                return p

            def config(name: str, session: str, role: str, cn: str, key_file: Path) -> Path:
                log = out / f"{name}.mcap"
                return _daemon_toml(out / f"{name}.toml", session, role,
                                    f"tls/{ra if role == 'master' else rb}:{PORT}", files[f"{cn}.crt"],
                                    files[f"{cn}.key"], ca, key_file, log, rate_hz, timeout_ms)

            for i in range(n):
                key = write_key(out / f"pair{i}.key")
                for role, cn in (("slave", f"s{i}"), ("master", f"m{i}")):
                    name = f"{role}{i}"
                    cfg = config(name, f"pair{i}", role, cn, key)
                    res.logs[(role, i)] = out / f"{name}.mcap"
                    # real-time loops as in app.pair (root here): on 2 shared cores, 20+ processes starting
                    # (imports, TLS handshakes) stalled every SCHED_OTHER loop for 40-110 ms at once
                    # (measured: all 20 daemons safe at the same moments)
                    args = [role, "--json", "--config", str(cfg), *RT,
                            "--duration", f"{duration + startup_timeout + 30:g}"]
                    args += (["--gains-fixed", "10,0", "--probe", "none"] if role == "master"
                             else ["--echo-bind", ""])
                    spawn(name, "a" if role == "master" else "b", args)
            want = {f"{r}{i}" for i in range(n) for r in ("master", "slave")}
            t0 = time.monotonic()
            while not want <= set(up) and time.monotonic() - t0 < startup_timeout:
                if any(procs[w].poll() is not None for w in want):
                    break
                time.sleep(0.05)
            if want <= set(up):
                t_up = max(up[w] for w in want)
                res.t_up_ns = time.monotonic_ns() - int((time.monotonic() - t_up) * 1e9)
                cpu0 = _proc_cpu_s(router_box[0].pid)
                ctx = type("FleetCtx", (), {})()
                ctx.lab, ctx.files, ctx.t_up, ctx.out = lab, files, t_up, out
                ctx.spawn, ctx.config, ctx.procs, ctx.lines, ctx.router_addr = spawn, config, procs, lines, (ra, rb)

                def wait_event(name: str, event: str, timeout: float = 60.0) -> bool:
                    """Until process ``name`` printed the JSON status line ``event`` (e.g. "start": its loop runs)."""
                    t_end = time.monotonic() + timeout
                    tag = f'{{"event": "{event}"'
                    while time.monotonic() < t_end:
                        if any(ln.startswith(tag) for ln in lines.get(name, ())):
                            return True
                        if procs[name].poll() is not None:
                            return False
                        time.sleep(0.02)
                    return False

                ctx.wait_event = wait_event
                if during is not None:
                    during(ctx)
                while time.monotonic() - t_up < duration:
                    time.sleep(0.05)
                cpu1 = _proc_cpu_s(router_box[0].pid)
                if cpu0 is not None and cpu1 is not None:
                    res.router_cpu_s = cpu1 - cpu0
            daemons = [k for k in procs if k != "router"]
            for k in daemons:
                if procs[k].poll() is None:
                    procs[k].send_signal(signal.SIGTERM)
            for k in daemons + ["router"]:
                if k == "router" and procs[k].poll() is None:
                    procs[k].send_signal(signal.SIGTERM)
                try:
                    procs[k].wait(timeout=20)
                except subprocess.TimeoutExpired:
                    procs[k].kill()
                    procs[k].wait()
                res.returncodes[k] = procs[k].returncode
            for t in readers:
                t.join(timeout=5)
            res.stderr = {k: "".join(v) for k, v in lines.items()}
            for k, v in res.stderr.items():  # beside the logs, for a failure's post-mortem
                (out / f"{k}.stderr").write_text(v)
        finally:
            for p in [*procs.values(), *plist]:
                if p.poll() is None:
                    p.kill()
                    p.wait()
    return res
