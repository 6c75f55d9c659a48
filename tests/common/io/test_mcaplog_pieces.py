"""McapLog pieces (rotation by size and time, retention), the disk-full path (drop and count, retry,
resume, the file whole again) and the packed chunk indexes that bound the writer's memory. Real files;
the disk-full cases replace the writer's os.write with one that refuses (ENOSPC) while a flag is set,
the netns/tmpfs version runs the real daemons (tests/integration/test_disk_full.py)."""

from __future__ import annotations

import errno
import json
import os
import time

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from common.errors import EXIT_NO_SPACE, NoSpaceError
from common.io import logschema
from common.io.mcaplog import McapLog, list_pieces, next_piece_path, read_log


def _fill(log: McapLog, n: int, t0: int = 0, dt_s: float = 0.0, every: int = 1) -> None:
    """``n`` state rows, sleeping ``dt_s`` after every ``every`` of them."""
    ch = logschema.open_channels(log, ["/slave/state"])["/slave/state"]
    for i in range(n):
        log.write(ch, t0 + i, logschema.row("/slave/state", t_ns=t0 + i, seq=t0 + i, x=i * 1e-3))
        if dt_s and i % every == every - 1:
            time.sleep(dt_s)


def _wait(cond, timeout: float = 10.0) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(0.01)


def _std_read(path) -> tuple:
    """(summary, {topic: decoded values}) with the mcap library's own reader and Foxglove's ROS 2 decoder."""
    with open(path, "rb") as fh:
        r = make_reader(fh, decoder_factories=[DecoderFactory()])
        summ = r.get_summary()
        out: dict = {}
        for _sch, ch, msg in r.iter_messages():
            if ch.message_encoding == "json":
                out.setdefault(ch.topic, []).append(json.loads(msg.data))
        fh.seek(0)
        r = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _s, ch, _m, dec in r.iter_decoded_messages(topics=["/slave/state"]):
            out.setdefault(ch.topic, []).append(dec.seq)
        fh.seek(0)
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        atts = sorted(a.name for a in r.iter_attachments())
    return summ, out, meta, atts


def test_a_backlog_written_in_one_go_still_rotates_near_the_size_limit(tmp_path):
    # no clock flush during the run (flush_s = 60 s): the size bound alone must cut the pieces, as when a
    # loaded machine lets the logger thread work off a backlog between two of its clock flushes
    p = tmp_path / "slave.mcap"
    log = McapLog(p, max_bytes=30_000, flush_s=60.0, compression="none")
    n = 4000
    _fill(log, n, t0=1)
    log.close()
    assert log.errors == 0 and log.dropped == 0
    pieces = list_pieces(p)
    assert len(pieces) >= 4
    assert all(f.stat().st_size < 30_000 + 30_000 // 8 + 4096 for f in pieces)
    seqs = []
    for f in [*pieces, p]:
        seqs += _std_read(f)[1].get("/slave/state", [])
    assert seqs == list(range(1, n + 1))


def test_rotation_by_size_gives_standalone_pieces_with_the_same_schemas_metadata_and_attachments(tmp_path):
    p = tmp_path / "slave.mcap"
    log = McapLog(p, max_bytes=30_000, flush_s=0.02)
    log.metadata("run", {"role": "slave"})
    log.attach("config.json", b'{"a": 1}', "application/json")
    n = 6000
    _fill(log, n, t0=1, dt_s=2e-3, every=200)
    log.event(n + 1, "last")
    log.close()
    assert log.errors == 0 and log.dropped == 0 and log.last_error is None
    pieces = list_pieces(p)
    assert len(pieces) >= 2 and pieces == log.pieces
    assert [x.name for x in pieces] == [f"slave.{i}.mcap" for i in range(1, len(pieces) + 1)]
    seqs, schemas = [], None
    for i, f in enumerate([*pieces, p]):
        summ, msgs, meta, atts = _std_read(f)
        names = sorted((s.name, s.encoding) for s in summ.schemas.values())
        topics = sorted(c.topic for c in summ.channels.values())
        if schemas is None:
            schemas, first_topics = names, topics
        assert names == schemas and topics == first_topics, f.name  # every piece declares every channel
        assert {"clock", "run", "piece"} <= set(meta) and meta["run"] == {"role": "slave"}
        assert meta["piece"]["index"] == str(i) and meta["clock"]["wall_minus_monotonic_ns"] == str(log.wall_offset_ns)
        assert meta["piece"]["previous"] == (pieces[i - 1].name if i else "")
        assert atts == ["config.json"]
        seqs += msgs.get("/slave/state", [])
        if i:
            assert any(e["kind"] == "log_rotated" and e["previous"] == pieces[i - 1].name for e in msgs["/events"])
        assert not read_log(f).truncated
    assert seqs == list(range(1, n + 1))  # nothing lost or repeated across the pieces
    # a size-limited piece stops near the limit (it is checked at each flush)
    assert all(f.stat().st_size < 30_000 + 30_000 for f in pieces)


def test_rotation_by_time_and_retention_across_runs(tmp_path):
    p = tmp_path / "m.mcap"
    with McapLog(p) as first:  # an earlier run: moved to m.1.mcap by the next start
        _fill(first, 10)
    log = McapLog(p, max_s=0.1, keep=2, flush_s=0.02)
    assert log.kept == tmp_path / "m.1.mcap"
    _fill(log, 800, t0=100, dt_s=5e-3, every=5)
    log.close()
    left = list_pieces(p)
    assert len(left) == 2, left  # the newest two finished pieces, plus the active m.mcap
    nums = [int(x.name.split(".")[1]) for x in left]
    assert nums == sorted(nums) and nums[0] >= 3 and (tmp_path / "m.1.mcap") in log.deleted
    assert next_piece_path(p).name == f"m.{nums[-1] + 1}.mcap"  # numbers keep counting up after deletions
    for f in [*left, p]:
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary().statistics.message_count > 0
    assert any(k == "log_rotated" and f.get("deleted") for k, f in log.notices)


class Refuser:
    """os.write that fails with ENOSPC while ``full`` is set (after writing ``partial`` bytes once, as a
    filesystem that runs out mid-write does)."""

    def __init__(self):
        self.full = False
        self.partial = 0
        self.refused = 0

    def __call__(self, fd, data):
        if self.full:
            if self.partial:
                n, self.partial = self.partial, 0
                return os.write(fd, bytes(data[:n]))
            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return os.write(fd, data)


def test_disk_full_drops_and_counts_then_resumes_and_the_file_is_whole(tmp_path):
    p = tmp_path / "s.mcap"
    w = Refuser()
    log = McapLog(p, flush_s=0.02, retry_s=0.1, _os_write=w)
    ch = logschema.open_channels(log, ["/slave/state"])["/slave/state"]
    ok = []
    for i in range(1, 3001):
        if i == 1000:
            w.partial, w.full = 7, True  # the next flush writes 7 bytes of a chunk, then ENOSPC
        if i == 1200:
            _wait(lambda: log.full)
        if i == 2000:
            w.full = False
            _wait(lambda: not log.full)
        ok.append(log.write(ch, i, logschema.row("/slave/state", t_ns=i, seq=i)))
        time.sleep(2e-4)
    log.close()
    kinds = [k for k, _ in log.notices]
    assert kinds.count("log_full") == 1 and kinds.count("log_resumed") == 1, kinds
    resumed = dict(log.notices)["log_resumed"]
    assert w.refused >= 1
    # drop and count while full: refused by write(), or taken off the queue and dropped by the thread
    assert 500 < sum(not o for o in ok) <= log.dropped == resumed["dropped"]
    with open(p, "rb") as fh:  # the whole file again: the refused bytes were written after the space came back
        summ = make_reader(fh).get_summary()
    d = read_log(p)
    assert not d.truncated and d.error is None
    seq = d["/slave/state"]["seq"].astype(int)
    assert summ.statistics.message_count == len(seq) + len(d.events)
    assert seq[0] == 1 and seq[-1] == 3000 and len(seq) == 3000 - log.dropped
    gap = [int(a) for a, b in zip(seq[:-1], seq[1:], strict=True) if b - a != 1]
    assert len(gap) == 1 and 900 <= gap[0] < 1200, gap  # one hole: what came while the disk was full
    ev = {e["kind"]: e for e in d.events}
    assert ev["log_full"]["error"] and ev["log_resumed"]["dropped"] == log.dropped


def test_disk_still_full_at_close_leaves_a_readable_file(tmp_path):
    p = tmp_path / "s.mcap"
    w = Refuser()
    log = McapLog(p, flush_s=0.02, retry_s=0.05, _os_write=w)
    _fill(log, 500)
    _wait(lambda: log.queued == 0)
    time.sleep(0.1)
    w.full = True
    _fill(log, 500, t0=1000)
    _wait(lambda: log.full)
    log.close()
    assert "log_failed" in [k for k, _ in log.notices] and "disk was full" in log.last_error
    d = read_log(p)
    assert d.truncated and len(d["/slave/state"]) >= 400  # what was written before stays readable


def test_start_on_a_full_disk_is_one_error_with_its_own_exit_code_and_leaves_nothing(tmp_path):
    p = tmp_path / "s.mcap"
    p.write_bytes(b"previous run")
    with pytest.raises(NoSpaceError, match="free on its filesystem") as e:
        McapLog(p, min_free_bytes=10**18)
    assert e.value.exit_code == EXIT_NO_SPACE == 73
    assert p.read_bytes() == b"previous run" and sorted(x.name for x in tmp_path.iterdir()) == ["s.mcap"]
    w = Refuser()
    w.full = True  # enough space by statvfs, yet the header write is refused
    with pytest.raises(NoSpaceError, match="No space left"):
        McapLog(p, _os_write=w)
    assert p.read_bytes() == b"previous run" and sorted(x.name for x in tmp_path.iterdir()) == ["s.mcap"]


def test_chunk_indexes_are_packed_and_the_summary_still_indexes_every_chunk(tmp_path):
    p = tmp_path / "i.mcap"
    log = McapLog(p, flush_s=0.001)
    assert log.packed_indexes, "the mcap Writer's chunk-index list was not found (mcap version changed?)"
    ch = logschema.open_channels(log, ["/slave/state"])["/slave/state"]
    for i in range(1500):
        log.write(ch, i, logschema.row("/slave/state", t_ns=i, seq=i))
        if i % 5 == 0:
            time.sleep(0.002)
    _wait(lambda: log.queued == 0)
    store = log._w._Writer__chunk_indices
    n, nbytes = len(store), store.nbytes
    log.close()
    assert n > 100 and nbytes / n < 200  # ~100 B per chunk here (one data channel) instead of ~950 B objects
    with open(p, "rb") as fh:
        r = make_reader(fh)
        summ = r.get_summary()
        assert len(summ.chunk_indexes) >= n
        seqs = [int.from_bytes(m.data[12:20], "little") for _, _, m in r.iter_messages(topics=["/slave/state"])]
    assert seqs == list(range(1500))


def test_read_run_joins_the_pieces_of_one_run_and_not_an_earlier_run(tmp_path):
    from common.io.mcaplog import read_run, run_pieces

    p = tmp_path / "s.mcap"
    with McapLog(p) as earlier:
        _fill(earlier, 50, t0=10**6)
    log = McapLog(p, max_bytes=20_000, flush_s=0.01)
    _fill(log, 3000, t0=1, dt_s=2e-3, every=200)
    log.close()
    assert len(list_pieces(p)) == len(log.pieces) + 1  # the earlier run's file is a piece by name only
    assert run_pieces(p) == [*log.pieces, p]
    seq = read_run(p)["/slave/state"]["seq"].astype(int)
    assert list(seq) == list(range(1, 3001))
