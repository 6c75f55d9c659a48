"""A table of bad inputs across every subcommand: each is one line on stderr naming the problem, a nonzero
exit, and never a traceback. Run as real processes (the console script), as a user would meet them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TELEOP = str(Path(sys.executable).parent / "teleop")
TABLE = str(ROOT / "master" / "table_default.json")
TINY = ["--delays", "10ms", "--sigmas", "0", "--seeds", "1", "--duration", "0.1s", "--no-progress"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "junk.mcap").write_bytes(b"not an mcap file at all")
    (d / "empty.mcap").write_bytes(b"")
    (d / "badkey.hex").write_text("nothex\n")
    (d / "short.hex").write_text("abcd\n")
    (d / "bad.toml").write_text("[control\n")
    (d / "unknown.toml").write_text("[control]\nnope = 1\n")
    (d / "neg.toml").write_text('[control]\ntimeout_ms = "-5ms"\n')
    (d / "nan.toml").write_text("[control]\nb = nan\n")
    (d / "table.json").write_text('{"schema_version": 1}')
    (d / "trace.csv").write_text("t_s,rtt_ms\n0,abc\n")
    (d / "file").write_text("x")
    (d / "c.pem").write_text("bogus\n")
    (d / "tls.toml").write_text(f'[transport]\nlisten = ["tls/127.0.0.1:1"]\ntls_cert = "{d}/c.pem"\n'
                                f'tls_key = "{d}/c.pem"\ntls_ca = "{d}/c.pem"\n')
    # issue 8: values that disabled safety or made no sense, each a one-line refusal
    for name, text in {"huge_timeout": "[control]\ntimeout_ms = 1e300\n",
                       "big_timeout": '[control]\ntimeout_ms = "1min"\n',
                       "huge_lease": "[transport]\nlease_ms = 9223372036854775807\n",
                       "neg_spin": "[run]\nspin_us = -1000\n",
                       "long_spin": "[run]\nspin_us = 1000\n",
                       "rt_prio": "[run]\nrt_priority = 1000\n",
                       "cpu": "[run]\ncpu = 99\n",
                       "neg_duration": "[run]\nduration_s = -5\n",
                       "neg_rate": "[echo]\nrate_limit = -5\n",
                       "ring": "[transport]\nring = 2000000000\n",
                       "port": "[probe]\nport = 70000\n"}.items():
        (d / f"{name}.toml").write_text(text)
    (d / "zero.hex").write_text("00" * 16 + "\n")
    (d / "zero.hex").chmod(0o600)
    (d / "open.hex").write_text(os.urandom(32).hex() + "\n")
    (d / "open.hex").chmod(0o644)
    (d / "gw.hex").write_text(os.urandom(32).hex() + "\n")
    (d / "gw.hex").chmod(0o620)
    (d / "logdir").mkdir()
    nompl = d / "nompl" / "matplotlib"
    nompl.mkdir(parents=True)
    (nompl / "__init__.py").write_text("raise ImportError('matplotlib hidden by the test')\n")
    return d


# (argv, expected text in the one stderr line); {d} is the fixture directory, {t} the default table
CASES = [
    # files and paths
    (["log", "info", "{d}/nope.mcap"], "no such log file"),
    (["log", "info", "{d}/junk.mcap"], "not an MCAP file"),
    (["log", "info", "{d}/empty.mcap"], "not an MCAP file (empty)"),
    (["log", "export", "{d}/junk.mcap", "--csv", "{d}/out"], "not an MCAP file"),
    (["log", "metrics", "{d}/junk.mcap", "{d}/junk.mcap"], "not an MCAP file"),
    (["log", "plot", "{d}/junk.mcap", "--out", "{d}/x.png"], "not an MCAP file"),
    (["log", "plot", "{d}/junk.mcap", "--out", "{d}/x.txt"], "give a path ending in .png"),
    (["sim", "--plot", "/proc/x.png", "--duration", "0.1s"], "--plot /proc/x.png"),
    (["sim", "--plot", "{d}/nodir/x.png", "--duration", "0.1s"], "does not exist"),
    (["table", "--out", "/proc/t.json", *TINY], "--out /proc/t.json"),
    (["table", "--out", "{d}", *TINY], "is a directory"),
    (["sweep-b", "--out", "/proc/s.json"], "--out /proc/s.json"),
    (["synth", "steady", "--out", "/proc/x.csv"], "--out /proc/x.csv"),
    (["predict", "{d}/nope.csv"], "No such file"),
    (["predict", "{d}/trace.csv"], "trace.csv"),
    (["experiment", "--trace", "{d}/nope.csv", "--offline"], "nope.csv"),
    (["experiment", "--table", "{d}/table.json", "--offline"], "gain table refused"),
    (["master", "--table", "{d}/table.json", "--insecure"], "gain table refused"),
    (["master", "--table", "{d}/nope.json", "--insecure"], "cannot read"),
    (["master", "--table", "{t}", "--insecure", "--log", "/proc/nope/m.mcap", "--duration", "1s"], "/proc/nope"),
    # configs and keys
    (["slave", "--config", "{d}/nope.toml"], "config file not found"),
    (["slave", "--config", "{d}/bad.toml"], "invalid TOML"),
    (["slave", "--config", "{d}/unknown.toml"], "control.nope: unknown key"),
    (["slave", "--config", "{d}/neg.toml"], "control.timeout_ms: negative duration"),
    (["master", "--config", "{d}/nan.toml", "--table", "{t}", "--insecure"], "got nan"),
    (["master", "--table", "{t}", "--key-file", "{d}/badkey.hex", "--duration", "1s"], "hex"),
    (["master", "--table", "{t}", "--key-file", "{d}/short.hex", "--duration", "1s"], "key"),
    (["master", "--table", "{t}", "--key-file", "{d}/nope.hex", "--duration", "1s"], "nope.hex"),
    (["master"], "no packet key"),
    (["master", "--insecure"], "give a gain table"),
    (["slave", "--insecure", "--config", "{d}/tls.toml", "--duration", "1s", "--log", "{d}/tls.mcap"], "TLS"),
    (["slave", "--insecure", "--listen", "bogus", "--duration", "1s", "--log", "{d}/b.mcap"], "bogus"),
    (["slave", "--session", "a/b", "--insecure"], "session"),
    # safety and timing bounds (issue 8)
    (["slave", "--insecure", "--config", "{d}/huge_timeout.toml"], "control.timeout_ms: 1e+300 is above the maximum"),
    (["slave", "--insecure", "--config", "{d}/big_timeout.toml"], "control.timeout_ms: 60000 is above the maximum"),
    (["slave", "--insecure", "--config", "{d}/huge_lease.toml"], "transport.lease_ms"),
    (["slave", "--insecure", "--config", "{d}/neg_spin.toml"], "run.spin_us: -1000 is below the minimum 0"),
    (["slave", "--insecure", "--config", "{d}/long_spin.toml"], "run.spin_us: 1000 us is not shorter than one tick"),
    (["slave", "--insecure", "--config", "{d}/rt_prio.toml"], "run.rt_priority: 1000 is above the maximum 99"),
    (["slave", "--insecure", "--config", "{d}/cpu.toml"], "run.cpu: 99 is not a CPU this process may use"),
    (["slave", "--insecure", "--config", "{d}/neg_duration.toml"], "run.duration_s"),
    (["slave", "--insecure", "--config", "{d}/neg_rate.toml"], "echo.rate_limit: -5.0 is below the minimum"),
    (["slave", "--insecure", "--config", "{d}/ring.toml"], "transport.ring: 2000000000 is above the maximum"),
    (["master", "--insecure", "--config", "{d}/port.toml", "--table", "{t}"], "probe.port: 70000 is above the maximum"),
    (["slave", "--key-file", "{d}/zero.hex", "--duration", "1s"], "weak key"),
    (["slave", "--key-file", "{d}/open.hex", "--duration", "1s"], "readable by others (mode 0644): chmod 600"),
    (["slave", "--key-file", "{d}/gw.hex", "--duration", "1s"], "writable by others than its owner"),
    (["slave", "--insecure", "--log", "{d}/logdir", "--duration", "1s", "--echo-bind", ""], "is a directory"),
    # specs and values
    (["sim", "--delay", "bogus:1"], "bad delay spec"),
    (["sim", "--delay", "steps:20ms@-1s"], "negative duration"),
    (["sim", "--delay", "const:fast"], "not a duration"),
    (["sim", "--loss", "2.5"], "did you mean 2.5%"),
    (["sim", "--loss", "150%"], "outside 0..1"),
    (["sim", "--dt", "0"], "must be > 0"),
    (["sim", "--b", "0"], "must be > 0"),
    (["table", "--delays", "lin:1:2"], "lin:A:B:N"),
    (["table", "--seeds", "-1"], "must be > 0"),
    (["demo", "--delay", "-5ms"], "negative duration '-5ms'"),
    (["demo", "--duration", "0"], "must be > 0"),
    (["master", "--duration", "-1"], "negative duration"),
    (["master", "--timeout", "fast"], "not a duration"),
    (["experiment", "--loss", "-1%"], "outside 0..1"),
    (["synth", "steady", "--interval", "-200ms", "--out", "{d}/s.csv"], "negative duration"),
    (["netem", "--dev", "lo", "--duration", "-1"], "negative duration"),
    (["netem", "--dev", "lo", "--loss", "lots"], "not a loss"),
    (["netem", "--dev", "nosuch0"], "nosuch0"),
    (["netem", "--dev", "lo", "--netns", "nosuchns"], "nosuchns"),
    # ports
    (["echo-server", "--bind", "127.0.0.1:99999"], "port"),
    (["echo-server", "--bind", "127.0.0.1:notaport"], "port"),
    (["probe", "127.0.0.1", "--udp", "--port", "0"], "outside 1..65535"),
    (["probe", "127.0.0.1", "--udp", "--port", "70000"], "outside 1..65535"),
    (["probe", "no.such.host.invalid", "--udp"], "cannot resolve"),
    (["probe", "127.0.0.1", "--udp", "--key-file", "{d}/nope.hex"], "cannot read key file"),
    (["probe", "127.0.0.1", "--icmp", "--count", "0"], "must be > 0"),
    # usage
    (["nosuchcommand"], "invalid choice"),
    (["sim", "--nosuchflag"], "unrecognized arguments"),
    (["log"], "required"),
]


def _run(argv, env=None, timeout=60):
    return subprocess.run([TELEOP, *argv], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})}, cwd=ROOT)


def _check(r, want):
    err = r.stderr.strip()
    assert r.returncode not in (0, 70), (r.returncode, err)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    assert "internal error" not in err, err  # a bug, not a user error
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert "error:" in lines[0] and want in lines[0], (want, lines[0])


@pytest.mark.parametrize("argv, want", CASES, ids=[" ".join(a)[:60] for a, _ in CASES])
def test_bad_input_is_one_line_and_nonzero(argv, want, files):
    argv = [a.replace("{d}", str(files)).replace("{t}", TABLE) for a in argv]
    _check(_run(argv), want.replace("{d}", str(files)))


def test_plot_without_matplotlib_names_the_extra(files, tmp_path):
    """`log plot` and `sim --plot` without matplotlib say which extra to install."""
    from common.io import logschema
    from common.io.mcaplog import McapLog

    log = tmp_path / "m.mcap"
    with McapLog(log) as ml:
        ch = logschema.open_channels(ml, ["/master/state"])["/master/state"]
        for i in range(10):
            ml.write(ch, i, logschema.row("/master/state", t_ns=i, seq=i))
    env = {"PYTHONPATH": f"{files}/nompl" + os.pathsep + os.environ.get("PYTHONPATH", "")}
    for argv in (["log", "plot", str(log), "--out", str(tmp_path / "p.png")],
                 ["sim", "--duration", "0.1s", "--plot", str(tmp_path / "s.png")]):
        _check(_run(argv, env), "pip install 'waveteleop[plot]'")


def test_probe_with_total_loss_exits_1_with_a_hint():
    """Like ping: no answer at all is exit 1, and the message says what to check (port, key)."""
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))  # a port that answers nothing
    port = s.getsockname()[1]
    try:
        r = _run(["probe", "127.0.0.1", "--udp", "--port", str(port), "--count", "3", "--rate", "50",
                  "--timeout", "200ms"])
    finally:
        s.close()
    assert r.returncode == 1 and "Traceback" not in r.stderr
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and f"127.0.0.1:{port}" in err[0] and "--key-file" in err[0] and "open" in err[0]
    assert "loss 100.0%" in r.stdout
