"""`teleop log recover`: a daemon SIGKILLed mid-run leaves an MCAP without summary or footer, which the
standard reader cannot use; the recovered copy opens in `mcap.reader.make_reader` and holds the log up to
<= 200 ms before the kill (the writer flushes a chunk every 100 ms)."""

import json
import os
import signal
import subprocess
import time

import pytest

from app.cli import main
from app.pair import teleop_cmd


def _killed_slave_log(tmp_path) -> tuple:
    log = tmp_path / "slave.mcap"
    env = dict(os.environ, TELEOP_KEY="")
    p = subprocess.Popen([*teleop_cmd(), "slave", "--insecure", "--echo-bind", "", "--listen",
                          "udp/127.0.0.1:0", "--duration", "30", "--log", str(log)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 20_000):
            time.sleep(0.1)
        time.sleep(1.5)
        kill_wall_ns = time.time_ns()
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == -signal.SIGKILL, p.stderr.read().decode()[-2000:]
    return log, kill_wall_ns


def test_recover_a_sigkilled_daemon_log(tmp_path, capsys):
    from mcap.reader import make_reader

    log, kill_ns = _killed_slave_log(tmp_path)
    out = tmp_path / "rec.mcap"
    assert main(["log", "recover", str(log), "--out", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["messages"] > 1000 and r["channels"] >= 3
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == r["messages"]
        last = max(m.log_time for _, _, m in reader.iter_messages())
    # everything up to 200 ms before the kill is in the recovered file (log_time is the wall clock)
    assert kill_ns - last <= 200_000_000, (kill_ns - last) / 1e6
    # never overwrites
    assert main(["log", "recover", str(log), "--out", str(out)]) == 2
    assert "never overwrites" in capsys.readouterr().err


@pytest.mark.parametrize("content,match", [(b"", "not an MCAP"), (b"hello world", "not an MCAP")])
def test_recover_refuses_what_is_not_mcap(tmp_path, capsys, content, match):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    assert main(["log", "recover", str(f)]) == 2
    assert match in capsys.readouterr().err
    assert main(["log", "recover", str(tmp_path / "missing.mcap")]) == 2


def test_a_log_is_never_overwritten(tmp_path):
    from common.io.mcaplog import McapLog, read_log

    p = tmp_path / "m.mcap"
    for i in range(3):
        log = McapLog(p)
        log.event(i, "run", n=i)
        log.close()
    runs = sorted(tmp_path.glob("m*.mcap"))
    assert [r.name for r in runs] == ["m.1.mcap", "m.2.mcap", "m.mcap"]
    assert [read_log(r).events[0]["n"] for r in runs] == [0, 1, 2]  # the newest keeps the configured name
