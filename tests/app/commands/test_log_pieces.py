"""Log pieces written by the real daemons (``--log-max-s``): every piece a complete MCAP file that the
mcap library and Foxglove's ROS 2 decoder read on its own, with the run's schemas, channels, metadata and
attachments, and the ``teleop log`` commands reading them one by one or, with ``--pieces``, as one log."""

from __future__ import annotations

import json
import subprocess

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from app.pair import run_pair, teleop_cmd
from common.io import logschema
from common.io.mcaplog import read_log, read_run, run_pieces
from tests.integration import faultlib as fl


def _teleop(*args) -> str:
    r = subprocess.run([*teleop_cmd(), *map(str, args)], capture_output=True, text=True, timeout=120, cwd=fl.REPO)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_daemons_rotate_their_logs_into_standalone_pieces(tmp_path):
    table = fl.write_table(tmp_path / "table.json")
    res = run_pair(tmp_path / "run", table, 5.0, delay_ms=10, step_to_ms=None, jitter_frac=0.0, mode="local",
                   extra_master=["--log-max-s", "1.5s"], extra_slave=["--log-max-s", "1.5s"])
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    for role, log in (("master", res.master_log), ("slave", res.slave_log)):
        pieces = run_pieces(log)
        assert len(pieces) >= 3, pieces
        final = next(json.loads(x) for x in reversed(res.stderr[role].splitlines()) if x.startswith('{"role"'))
        assert final["log_pieces"] == [str(p) for p in pieces[:-1]] and final["log_dropped"] == 0
        said = [x for x in res.stderr[role].splitlines() if x.startswith('{"event": "log_rotated"')]
        assert len(said) == len(pieces) - 1  # one status line per piece finished
        first = None
        seqs = []
        for p in pieces:
            with open(p, "rb") as fh:
                r = make_reader(fh, decoder_factories=[DecoderFactory()])
                summ = r.get_summary()
                topics = sorted(c.topic for c in summ.channels.values())
                meta = sorted(m.name for m in r.iter_metadata())
                atts = sorted(a.name for a in r.iter_attachments())
                n = 0
                for _s, _ch, _m, dec in r.iter_decoded_messages(topics=[f"/{role}/state"]):
                    seqs.append(dec.seq)
                    n += 1
            assert n > 0, (p, n)  # the first piece may hold only the start (its clock runs from the open)
            if first is None:
                first = (topics, meta, atts)
            # every piece: the same channels (all registered at start), metadata and attachments
            assert (topics, meta, atts) == first, p
            assert {"clock", "config", "run", "piece"} <= set(meta) and "config.json" in atts
        assert set(logschema.TOPICS) - {"/master/delay", "/probe/rtt", "/master/state", "/slave/state"} \
            <= set(first[0])
        assert np.all(np.diff(seqs) == 1), "rows lost or repeated between pieces"
        joined = read_run(log)
        assert len(joined.channels[f"/{role}/state"]) == len(seqs)
        assert joined.events[0]["kind"] == "start" and joined.events[-1]["kind"] == "stop"
        assert any(e["kind"] == "log_rotated" for e in joined.events)
    # the commands: a directory lists every piece; metrics over the pieces covers the whole run
    info = json.loads(_teleop("log", "info", res.out, "--json"))
    assert info["total"]["files"] == len(run_pieces(res.master_log)) + len(run_pieces(res.slave_log))
    last = json.loads(_teleop("log", "metrics", res.master_log, res.slave_log, "--json"))
    whole = json.loads(_teleop("log", "metrics", res.master_log, res.slave_log, "--json", "--pieces"))
    n_last, n_whole = last["force"]["matched"], whole["force"]["matched"]
    assert n_whole > 2 * n_last, (n_last, n_whole)
    assert n_whole >= 0.8 * len(read_run(res.master_log).channels["/master/state"])
    out = _teleop("log", "export", res.slave_log, "--csv", tmp_path / "csv", "--pieces")
    rows = (tmp_path / "csv" / "slave_state.csv").read_text().count("\n") - 1
    assert rows == len(read_run(res.slave_log).channels["/slave/state"]) > len(read_log(res.slave_log)
                                                                            .channels["/slave/state"]), out
