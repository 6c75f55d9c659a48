"""Run a master + slave daemon pair on this machine, for `teleop demo` and the integration tests.

Two ways: ``netns`` (root): two network namespaces joined by a veth pair, real delay injected on the
link by probe.netem (netem where the kernel has it, else NFQUEUE), UDP-echo probing across it; and
``local`` (no root): both daemons on loopback, the delay emulated in-process at each receiver, the
predictor fed by the packets' in-band RTT. The daemons run as separate processes (``teleop master`` /
``teleop slave``), exactly as a user launches them.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class PairResult:
    mode: str
    out: Path
    master_log: Path
    slave_log: Path
    returncodes: dict = field(default_factory=dict)
    injector: dict = field(default_factory=dict)
    stderr: dict = field(default_factory=dict)
    t_up_ns: int | None = None
    link_up: dict = field(default_factory=dict)
    # daemons started again by ``ctx.restart(role)``: (role, log path, monotonic s when started), and the
    # exit codes of the processes they replaced ("master", "slave" in ``returncodes`` are the last ones)
    restarts: list = field(default_factory=list)
    replaced_returncodes: dict = field(default_factory=dict)


RT = [] if os.environ.get("WAVETELEOP_NO_RT") else ["--realtime"]


def netns_possible() -> tuple[bool, str]:
    if os.geteuid() != 0:
        return False, "not root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return False, f"{tool} missing"
    return True, ""


def teleop_cmd() -> list[str]:
    # ``-c`` rather than ``-m app.cli`` so that argparse's program name (argv[0]) reads ``teleop``
    return [sys.executable, "-c", "import sys; sys.argv[0] = 'teleop'; from app.cli import console; console()"]


def write_key(path: Path) -> Path:
    path.write_text(secrets.token_hex(32) + "\n")
    path.chmod(0o600)
    return path


def _reader(stream, role: str, sink: list, up: dict) -> None:
    for line in stream:
        sink.append(line)
        if line.startswith('{"event": "link_up"'):
            up.setdefault(role, time.monotonic())


def _start_router(cmd: list[str], env: dict, sink: list, procs: list, readers: list,
                  timeout: float) -> subprocess.Popen:
    """Start ``teleop router --json`` and return once it reported ``ready`` (RuntimeError if it did not)."""
    ready = threading.Event()

    def read(stream):
        for line in stream:
            sink.append(line)
            if line.startswith('{"event": "ready"'):
                ready.set()

    p = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    procs.append(p)
    t = threading.Thread(target=read, args=(p.stderr,), daemon=True)
    t.start()
    readers.append(t)
    t0 = time.monotonic()
    while not ready.wait(0.02):
        if p.poll() is not None or time.monotonic() - t0 > timeout:
            if p.poll() is None:
                p.kill()
            raise RuntimeError(f"the router did not start: {''.join(sink)[-500:]}")
    return p


def run_pair(out: Path, table: Path, duration: float, *, delay_ms: float = 20.0, step_to_ms: float | None = 150.0,
             step_at: float | None = None, jitter_frac: float = 0.1, loss: float = 0.0, mode: str = "auto",
             extra_master: list[str] | None = None, extra_slave: list[str] | None = None,
             during=None, startup_timeout: float = 30.0, spec=None, attacker: bool = False,
             emulate: str | None = None, proto: str | None = None, before_start=None, router: bool = False,
             extra_router: list[str] | None = None) -> PairResult:
    """Run both daemons until ``duration`` s after teleoperation started (both daemons reported their
    link up), with the one-way delay stepping from ``delay_ms`` to ``step_to_ms`` at ``step_at`` s after
    that (default: half-way). ``during(ctx)`` is called once the link is up (tests kill or partition
    there); ``ctx`` has ``master``, ``slave`` (Popen), ``lab``, ``injectors``, ``t_up`` (monotonic s).
    ``spec`` (a probe.netem.NetemSpec, e.g. with ``trace=``) replaces delay_ms/jitter/loss on the netns
    link; ``emulate`` (a delay spec string such as ``trace:FILE.csv``) does so in local mode.
    ``attacker`` adds a third namespace ``ctx.lab.c`` linked to the slave's host.
    ``proto`` is the Zenoh link scheme in netns mode (``udp``, ``tcp``, ``tls``; default udp, tcp via a
    router); ``before_start(lab)`` (netns mode) runs once the namespaces exist and returns ``(extra_master,
    extra_slave)`` argument lists to append (e.g. a TOML config with TLS certificates made for the hosts' addresses).
    ``ctx.restart(role, wrap=None)`` (from ``during``) starts that daemon again with the same arguments (run
    under the ``wrap`` command if given, e.g. ``unshare --time --monotonic=-N``) but its own
    log ``<role>-<n>.mcap`` (after a kill: tests of resumption); later ``ctx.master``/``ctx.slave`` and
    the run's end refer to the new process; ``ctx.wait_link_up(role, timeout)`` waits for the restarted one's
    link-up line.
    ``router`` (issue 16): master and slave are Zenoh clients of a ``teleop router`` (``ctx.router``): in netns
    mode in a third namespace ``ctx.lab.r``, with no route between the daemons' namespaces (``proto`` tcp or
    tls; the delay injected on each daemon's egress towards the router; in-band RTT, since no probe packet
    can reach the slave), in local mode on loopback. ``spec`` may then also be a pair (master->router,
    slave->router) for different delays per direction. ``before_start`` may return a third list, the
    router's extra arguments; ``ctx.restart("router")`` starts a killed router again.
    The result's ``t_up_ns`` is the link-up moment on the monotonic clock (comparable with log stamps)."""
    out.mkdir(parents=True, exist_ok=True)
    if proto is None:  # a Zenoh client reaches its router over one TCP link (common.io.transport)
        proto = "tcp" if router else "udp"
    ok, why = netns_possible()
    if mode == "auto":
        mode = "netns" if ok else "local"
    if mode == "netns" and not ok:
        raise RuntimeError(f"netns mode needs root and iproute2/iptables: {why}")
    key = write_key(out / "key.hex")
    mlog, slog = out / "master.mcap", out / "slave.mcap"
    step_at = duration / 2 if step_at is None else step_at
    base = teleop_cmd()
    # the daemons' own limit is only a backstop: the run is ended by SIGTERM below
    limit = f"{duration + startup_timeout + 30:g}"
    # --json: the status lines are JSON objects (link_up is read below; tests read the final summary)
    m_args = ["master", "--json", "--table", str(table), "--key-file", str(key), "--log", str(mlog),
              "--duration", limit]
    s_args = ["slave", "--json", "--key-file", str(key), "--log", str(slog), "--duration", limit]
    res = PairResult(mode, out, mlog, slog)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    up: dict = {}
    lines: dict = {"master": [], "slave": [], "router": []}
    r_cmd = None
    with ExitStack() as stack:
        ctx = type("Ctx", (), {})()
        ctx.lab, ctx.injectors, ctx.t_up = None, [], None
        if mode == "netns":
            from probe.netem import Injector, NetemSpec
            from probe.netns import NetnsLab

            lab = stack.enter_context(NetnsLab(attacker=attacker, router=router))
            ctx.lab = lab
            if spec is None:
                spec = NetemSpec(delay_ms=delay_ms, jitter_ms=jitter_frac * delay_ms, loss=loss)
            specs = tuple(spec) if isinstance(spec, (tuple, list)) else (spec, spec)
            # one injector per direction: egress of each end of the veth (with a router: each daemon's
            # egress towards it, so master->slave crosses the first, slave->master the second)
            for i, host in enumerate((lab.a, lab.b)):
                inj = Injector(host.ns, host.dev, specs[i], "egress", seed=1234 + i)
                stack.enter_context(inj)
                ctx.injectors.append(inj)
            port = 7447
            if router:
                ra, rb = lab.r.addr_to("a"), lab.r.addr_to("b")
                r_cmd = ["ip", "netns", "exec", lab.r.ns, *base, "router", "--json", "--listen",
                         f"{proto}/0.0.0.0:{port}"]
                s_args += [*RT, "--zenoh-mode", "client", "--connect", f"{proto}/{rb}:{port}", "--echo-bind", ""]
                m_args += [*RT, "--zenoh-mode", "client", "--connect", f"{proto}/{ra}:{port}", "--probe", "inband"]
            else:
                # root here: real-time scheduling measurably holds the 1 kHz deadlines on 2 shared cores
                s_args += [*RT, "--listen", f"{proto}/{lab.b.addr}:{port}", "--echo-bind", f"{lab.b.addr}:7450"]
                m_args += [*RT, "--connect", f"{proto}/{lab.b.addr}:{port}", "--probe", "udp", "--probe-target",
                           lab.b.addr]
            if before_start is not None:
                extra = before_start(lab)
                m_args += list(extra[0])
                s_args += list(extra[1])
                if len(extra) > 2 and r_cmd is not None:
                    r_cmd += list(extra[2])
            s_cmd = ["ip", "netns", "exec", lab.b.ns, *base, *s_args, *(extra_slave or [])]
            m_cmd = ["ip", "netns", "exec", lab.a.ns, *base, *m_args, *(extra_master or [])]
        else:
            port = 17000 + secrets.randbelow(20000)
            if emulate is not None:
                emu = emulate
            elif step_to_ms is not None:
                emu = f"steps:{delay_ms:g}ms@0s,{step_to_ms:g}ms@{step_at:g}s,std={jitter_frac * delay_ms:g}ms"
            else:
                emu = f"normal:{delay_ms:g}ms,{jitter_frac * delay_ms:g}ms"
            if router:
                r_cmd = [*base, "router", "--json", "--listen", f"tcp/127.0.0.1:{port}"]
                s_args += ["--zenoh-mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--echo-bind", "",
                           "--emulate-delay", emu]
                m_args += ["--zenoh-mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--probe", "inband",
                           "--emulate-delay", emu]
            else:
                s_args += ["--listen", f"udp/127.0.0.1:{port}", "--echo-bind", "", "--emulate-delay", emu]
                m_args += ["--connect", f"udp/127.0.0.1:{port}", "--listen", f"udp/127.0.0.1:{port + 1}",
                           "--probe", "inband", "--emulate-delay", emu]
            # the caller's arguments come last, so they override the mode's defaults (e.g. --probe udp)
            s_cmd, m_cmd = [*base, *s_args, *(extra_slave or [])], [*base, *m_args, *(extra_master or [])]
        procs: list = []
        readers: list = []
        ctx.router = None
        if r_cmd is not None:
            # start the router first and wait for "ready": the clients then connect at their first dial
            ctx.router = _start_router(r_cmd, env, lines["router"], procs, readers, startup_timeout)
        slave = subprocess.Popen(s_cmd, env=env, stderr=subprocess.PIPE, text=True)
        master = subprocess.Popen(m_cmd, env=env, stderr=subprocess.PIPE, text=True)
        ctx.master, ctx.slave = master, slave
        new = [threading.Thread(target=_reader, args=(p.stderr, r, lines[r], up), daemon=True)
               for r, p in (("master", master), ("slave", slave))]
        for t in new:
            t.start()
        readers += new
        cmds = {"master": m_cmd, "slave": s_cmd}
        logs = {"master": str(mlog), "slave": str(slog)}
        procs += [master, slave]

        def restart(role: str, wrap: list[str] | None = None) -> subprocess.Popen:
            old = getattr(ctx, role)
            if old.poll() is None:
                raise RuntimeError(f"restart({role!r}): the old {role} is still running")
            res.replaced_returncodes.setdefault(role, []).append(old.returncode)
            if role == "router":
                ctx.router = _start_router(r_cmd, env, lines["router"], procs, readers, startup_timeout)
                res.restarts.append((role, None, time.monotonic()))
                return ctx.router
            n = 1 + sum(1 for r in res.restarts if r[0] == role)
            new_log = out / f"{role}-{n}.mcap"
            cmd = [str(new_log) if a == logs[role] else a for a in cmds[role]]
            if wrap:  # e.g. ["unshare", "--time", "--monotonic=-N"]: a "rebooted" host's clock
                at = 4 if cmd[:3] == ["ip", "netns", "exec"] else 0
                cmd = cmd[:at] + list(wrap) + cmd[at:]
            p = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
            procs.append(p)
            up_again[role] = {}
            t = threading.Thread(target=_reader, args=(p.stderr, role, lines[role], up_again[role]), daemon=True)
            t.start()
            readers.append(t)
            setattr(ctx, role, p)
            res.restarts.append((role, new_log, time.monotonic()))
            return p

        def wait_link_up(role: str, timeout: float = 30.0) -> bool:
            """Until the newest restarted ``role`` daemon reported its link up (False: it exited, or not
            within ``timeout`` s). A restart's start-up and Zenoh open take 0.9-4.4 s (load 3-8), more on a
            loaded CI machine: wait for the line, not for a guess."""
            t_end = time.monotonic() + timeout
            while time.monotonic() < t_end:
                if role in up_again.get(role, {}):
                    return True
                if getattr(ctx, role).poll() is not None:
                    return False
                time.sleep(0.02)
            return False

        up_again: dict[str, dict] = {}
        ctx.restart, ctx.wait_link_up = restart, wait_link_up
        try:
            t_start = time.monotonic()
            while len(up) < 2:
                if master.poll() is not None or slave.poll() is not None:
                    break
                if time.monotonic() - t_start > startup_timeout:
                    break
                time.sleep(0.01)
            if len(up) == 2:
                t_up = max(up.values())
                ctx.t_up = t_up
                res.t_up_ns = time.monotonic_ns() - int((time.monotonic() - t_up) * 1e9)
                if during is not None:
                    during(ctx)
                master, slave = ctx.master, ctx.slave
                stepped = mode != "netns" or step_to_ms is None
                while time.monotonic() - t_up < duration:
                    if not stepped and time.monotonic() - t_up >= step_at:
                        from probe.netem import NetemSpec

                        for inj in ctx.injectors:
                            inj.set(NetemSpec(delay_ms=step_to_ms, jitter_ms=jitter_frac * step_to_ms, loss=loss))
                        stepped = True
                    if master.poll() is not None and slave.poll() is not None:
                        break
                    time.sleep(0.005)
            else:
                res.t_up_ns = None
            for p in (master, slave):
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            ends = [("master", master), ("slave", slave)]
            for name, p in ends:
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
                res.returncodes[name] = p.returncode
            if ctx.router is not None:  # last, so that the daemons' BYEs still crossed it
                if ctx.router.poll() is None:
                    ctx.router.send_signal(signal.SIGTERM)
                try:
                    ctx.router.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    ctx.router.kill()
                    ctx.router.wait()
                res.returncodes["router"] = ctx.router.returncode
            for t in readers:
                t.join(timeout=5)
            res.stderr = {r: "".join(v) for r, v in lines.items()}
            res.link_up = dict(up)
            res.injector = {f"{i}": inj.stats() for i, inj in enumerate(ctx.injectors)}
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
    return res
