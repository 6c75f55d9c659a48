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


def netns_possible() -> tuple[bool, str]:
    if os.geteuid() != 0:
        return False, "not root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return False, f"{tool} missing"
    return True, ""


def teleop_cmd() -> list[str]:
    return [sys.executable, "-m", "common.cli"]


def write_key(path: Path) -> Path:
    path.write_text(secrets.token_hex(32) + "\n")
    path.chmod(0o600)
    return path


def run_pair(out: Path, table: Path, duration: float, *, delay_ms: float = 20.0, step_to_ms: float | None = 150.0,
             step_at: float | None = None, jitter_frac: float = 0.1, loss: float = 0.0, mode: str = "auto",
             extra_master: list[str] | None = None, extra_slave: list[str] | None = None,
             during=None, settle: float = 1.5) -> PairResult:
    """Run both daemons for ``duration`` s of teleoperation with the one-way delay stepping from
    ``delay_ms`` to ``step_to_ms`` at ``step_at`` (default: half-way). ``during(ctx)`` is called once
    both run (tests kill or partition there); ``ctx`` has ``master``, ``slave`` (Popen), ``lab``,
    ``injectors``."""
    out.mkdir(parents=True, exist_ok=True)
    ok, why = netns_possible()
    if mode == "auto":
        mode = "netns" if ok else "local"
    if mode == "netns" and not ok:
        raise RuntimeError(f"netns mode needs root and iproute2/iptables: {why}")
    key = write_key(out / "key.hex")
    mlog, slog = out / "master.mcap", out / "slave.mcap"
    step_at = duration / 2 if step_at is None else step_at
    base = teleop_cmd()
    total = duration + settle
    m_args = ["master", "--table", str(table), "--key-file", str(key), "--log", str(mlog), "--duration", f"{total:g}",
              *(extra_master or [])]
    s_args = ["slave", "--key-file", str(key), "--log", str(slog), "--duration", f"{total + 0.5:g}",
              *(extra_slave or [])]
    res = PairResult(mode, out, mlog, slog)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    with ExitStack() as stack:
        ctx = type("Ctx", (), {})()
        ctx.lab, ctx.injectors = None, []
        if mode == "netns":
            from probe.netem import Injector, NetemSpec
            from probe.netns import NetnsLab

            lab = stack.enter_context(NetnsLab())
            ctx.lab = lab
            spec = NetemSpec(delay_ms=delay_ms, jitter_ms=jitter_frac * delay_ms, loss=loss)
            # one injector per direction: egress of each end of the veth
            for host in (lab.a, lab.b):
                inj = Injector(host.ns, host.dev, spec, "egress", seed=hash(host.ns) & 0xFFFF)
                stack.enter_context(inj)
                ctx.injectors.append(inj)
            port = 7447
            s_args += ["--listen", f"udp/{lab.b.addr}:{port}", "--echo-bind", f"{lab.b.addr}:7450"]
            m_args += ["--connect", f"udp/{lab.b.addr}:{port}", "--probe", "udp", "--probe-target", lab.b.addr]
            slave = subprocess.Popen(["ip", "netns", "exec", lab.b.ns, *base, *s_args],
                                     env=env, stderr=subprocess.PIPE, text=True)
            time.sleep(0.3)
            master = subprocess.Popen(["ip", "netns", "exec", lab.a.ns, *base, *m_args],
                                      env=env, stderr=subprocess.PIPE, text=True)
        else:
            port = 17000 + secrets.randbelow(20000)
            def spec_str(d):
                return f"normal:{d:g}ms,{jitter_frac * d:g}ms"
            if step_to_ms is not None:
                emu = (f"steps:{delay_ms:g}ms@0s,{step_to_ms:g}ms@{step_at + settle:g}s,"
                       f"std={jitter_frac * delay_ms:g}ms")
            else:
                emu = spec_str(delay_ms)
            s_args += ["--listen", f"udp/127.0.0.1:{port}", "--echo-bind", "", "--emulate-delay", emu]
            m_args += ["--connect", f"udp/127.0.0.1:{port}", "--listen", f"udp/127.0.0.1:{port + 1}",
                       "--probe", "inband", "--emulate-delay", emu]
            slave = subprocess.Popen(base + s_args, env=env, stderr=subprocess.PIPE, text=True)
            time.sleep(0.3)
            master = subprocess.Popen(base + m_args, env=env, stderr=subprocess.PIPE, text=True)
        ctx.master, ctx.slave = master, slave
        try:
            t0 = time.monotonic()
            stepped = mode != "netns" or step_to_ms is None
            called = during is None
            while master.poll() is None or slave.poll() is None:
                el = time.monotonic() - t0
                if not stepped and el >= step_at + settle:
                    from probe.netem import NetemSpec

                    for inj in ctx.injectors:
                        inj.set(NetemSpec(delay_ms=step_to_ms, jitter_ms=jitter_frac * step_to_ms, loss=loss))
                    stepped = True
                if not called and el >= settle:
                    during(ctx)
                    called = True
                if el > total + 30:
                    for p in (master, slave):
                        if p.poll() is None:
                            p.send_signal(signal.SIGTERM)
                    break
                time.sleep(0.02)
            for name, p in (("master", master), ("slave", slave)):
                try:
                    _, err = p.communicate(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    _, err = p.communicate()
                res.returncodes[name] = p.returncode
                res.stderr[name] = err
            res.injector = {f"{i}": inj.stats() for i, inj in enumerate(ctx.injectors)}
        finally:
            for p in (master, slave):
                if p.poll() is None:
                    p.kill()
    return res
