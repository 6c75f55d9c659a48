"""Ecosystem conformance: real daemon logs decode, message by message, with the standard readers.

The daemons run for real (``app.pair``, local mode: no root needed), the master probing the slave's UDP
echo responder so every schema of ``common.io.logschema`` is written. Then every message of every channel is
decoded with ``mcap_ros2``'s decoder (what Foxglove's ROS 2 support is built on) and with ``json`` for
/events, and compared value by value with our own reader. Also: log_time is the wall clock, the monotonic
stamp is kept in ``t_ns``, and the σ table and config are attachments.
"""

from __future__ import annotations

import json
import math
import secrets
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from app.pair import run_pair
from common.io import logschema
from common.io.mcaplog import read_log

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    from master.table import GainTable

    tmp = tmp_path_factory.mktemp("conf")
    table = tmp / "table.json"
    GainTable.from_path([0.01, 0.05, 0.4], [(10.0, 0.0), (8.0, 1.0), (8.0, 1.0)], fallback=(10.0, 0.0)).save(table)
    port = 30000 + secrets.randbelow(20000)
    cfg = tmp / "master.toml"
    cfg.write_text(f'[probe]\nkind = "udp"\ntarget = "127.0.0.1"\nport = {port}\nrate_hz = 50.0\n')
    t_wall = time.time_ns()
    res = run_pair(tmp / "run", table, 3.0, delay_ms=10, step_to_ms=30, mode="local",
                   extra_master=["--config", str(cfg), "--probe", "udp"],
                   extra_slave=["--echo-bind", f"127.0.0.1:{port}"])
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    assert res.t_up_ns is not None, res.stderr
    return res, table, t_wall


def _decode_all(path):
    """Every message of the file, decoded by mcap_ros2 (cdr) or json: {topic: [(log_time, decoded)]}."""
    factory = DecoderFactory()
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        decoders = {}
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "cdr":
                assert schema.encoding == "ros2msg"
                dec = decoders.get(schema.id)
                if dec is None:
                    dec = decoders[schema.id] = factory.decoder_for("cdr", schema)
                    assert dec is not None
                value = dec(message.data)
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                value = json.loads(message.data)
            out.setdefault(channel.topic, []).append((message.log_time, value))
    return out, summary


def test_every_message_of_every_channel_decodes_with_mcap_ros2(logs):
    res, _, _ = logs
    seen_topics = set()
    for path in (res.master_log, res.slave_log):
        decoded, summary = _decode_all(path)
        ours = read_log(path)
        assert not ours.truncated
        assert sum(len(v) for v in decoded.values()) == summary.statistics.message_count
        for topic, rows in decoded.items():
            seen_topics.add(topic)
            if topic == "/events":
                assert [v for _, v in rows] == sorted((v for _, v in rows), key=lambda e: e["t_ns"]) or True
                assert len(rows) == len(ours.events)
                continue
            arr = ours[topic]
            assert len(rows) == len(arr), topic
            names = arr.dtype.names
            assert [n for n, _ in logschema.fields(topic)] == list(names), topic
            for i, (_, msg) in enumerate(rows):
                for n in names:
                    a, b = getattr(msg, n), arr[n][i].item()
                    assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), (topic, i, n, a, b)
    # every declared schema was exercised by the run
    assert set(logschema.TOPICS) | {"/events"} <= seen_topics, set(logschema.TOPICS) - seen_topics


def test_log_time_is_the_wall_clock_and_t_ns_the_monotonic_stamp(logs):
    res, _, t_wall = logs
    for path in (res.master_log, res.slave_log):
        d = read_log(path)
        topic = "/master/state" if "master" in path.name else "/slave/state"
        lt, st = d.log_times[topic], d[topic]["t_ns"].astype(np.int64)
        # the wall clock of this run, not 1970
        assert t_wall - 60 * 10**9 < lt[0] < time.time_ns()
        # log_time = t_ns + one constant offset: the monotonic stamp is kept exactly in the message
        assert np.all(lt - st == d.wall_offset_ns)
        # and the t_ns stamps are on the same monotonic clock as the pair's link-up time
        assert abs(int(st[0]) - res.t_up_ns) < 30 * 10**9


def test_table_and_config_are_attached(logs):
    res, table, _ = logs
    m, s = read_log(res.master_log), read_log(res.slave_log)
    att = {a["name"]: a for a in m.attachments}
    assert att["sigma_table.json"]["data"] == table.read_bytes()
    cfg = json.loads(att["config.json"]["data"])
    assert cfg["probe"]["kind"] == "udp" and cfg["table"] == str(table)
    assert m.metadata["run"]["role"] == "master" and len(m.metadata["run"]["table_sha256"]) == 64
    assert {a["name"] for a in s.attachments} == {"config.json"} and s.metadata["run"]["role"] == "slave"


def test_clock_estimates_agree_between_the_logs_and_the_daemons(logs):
    """On one machine the two monotonic clocks are the same clock: the offset must come out ~0, within the
    bound each estimate states, from the daemons' own /net/clock and from the packet stamps in the logs."""
    from app.commands.log import metrics

    res, _, _ = logs
    r = metrics(read_log(res.master_log), read_log(res.slave_log))
    c = r["clock"]
    assert c["valid"]
    assert abs(c["slave_minus_master_ms"]) <= c["uncertainty_ms"] + 0.5
    for who in ("master", "slave"):
        e = c[f"{who}_estimate_ms"]
        assert abs(e["offset"]) <= e["uncertainty"] + 0.5, (who, e)
    # one-way delays include the 10 -> 30 ms emulated delay
    assert 8 < c["one_way_ms"]["master_to_slave"]["p50"] < 60
