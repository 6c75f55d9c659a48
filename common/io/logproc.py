"""The MCAP writer in its own process: :class:`LogProcess` has :class:`~common.io.mcaplog.McapLog`'s
producer API (``channel``, ``write``, ``event``, ``metadata``, ``attach``, ``close``, ``dropped``,
``wall_offset_ns``, ``path``), and the writer runs in a child process fed through a shared-memory ring
(:mod:`common.io.shmring`).

Why (issue 10): in the loop's process the writer thread shared the GIL with the 1 kHz loop; its zstd
compression, disk I/O and garbage collection stalled ticks. Here the loop only packs a row with the
channel's ``struct`` and copies it into the ring (no system call, no lock); the child unpacks it and hands
it to a McapLog, which encodes, compresses and writes.

Crash evidence (issue 8): the child ignores SIGINT/SIGTERM (a terminal's Ctrl-C and systemd's stop reach
the whole process group) and ends only on ``close()`` or when its parent is gone (``getppid`` changes):
then it drains the ring and finishes the file. A SIGKILLed daemon therefore leaves a complete MCAP that
the standard reader opens, holding everything the loop wrote up to the kill.

Records in the ring: one tag byte, then ``R`` (register: JSON topic/schema/fields/text), ``W`` (u16 channel
id, u64 t_ns, packed row), ``E`` (u64 t_ns, JSON kind + fields), ``M`` (metadata JSON), ``A`` (attachment), ``S``
(stop). A record that does not fit (the writer is more than ``ring_mb`` behind) is dropped and counted.
"""

from __future__ import annotations

import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

from common.errors import NoSpaceError, UserError
from common.io.mcaplog import Channel, cdr_layout, flatten_row, has_arrays, parse_ros2msg, registered
from common.io.shmring import ShmRing

_ID = struct.Struct("<H")
_T = struct.Struct("<Q")


class _Notices(deque):
    """The writer's notices as a deque; asking whether there are any reads the writer's pipe (at most
    every 50 ms: the loop asks every tick)."""

    def __init__(self, poll):
        super().__init__(maxlen=64)
        self._poll_fn, self._next = poll, 0.0

    def __bool__(self) -> bool:
        now = time.monotonic()
        if now >= self._next:
            self._next = now + 0.05
            try:
                self._poll_fn()
            except (OSError, ValueError, AttributeError):  # closed, or not yet started
                pass
        return deque.__len__(self) > 0

    def __len__(self) -> int:
        self.__bool__()
        return deque.__len__(self)


class LogProcess:
    """An MCAP log whose writer runs in a child process.

    Parameters
    ----------
    path : str or Path
        The MCAP file (an existing one moves to NAME.N.mcap first: logs are never overwritten).
    profile : str
        The MCAP header's profile.
    ring_mb : float
        Shared-memory ring between the loop and the writer (MiB); at 1 kHz a daemon writes about
        0.15 MB/s, so the default 16 MiB rides out a writer stalled for ~100 s.
    flush_s : float
        The writer's flush interval (s): what a *power* loss can lose (a SIGKILL loses nothing).
    start_timeout_s : float
        How long to wait for the child to open the file.
    **writer : dict
        The writer's own options (``McapLog``'s ``max_bytes``, ``max_s``, ``keep``, ``min_free_bytes``):
        pieces, retention and the disk-full rules run in the child. Its notices (``log_full``,
        ``log_resumed``, ``log_rotated``, ...) arrive in :attr:`notices` as they do from a ``McapLog``.
    """

    def __init__(self, path: str | Path, profile: str = "", *, ring_mb: float = 16.0, flush_s: float = 0.1,
                 start_timeout_s: float = 30.0, **writer):
        self.path = Path(path)
        self.notices = _Notices(self._poll)
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self._ring = ShmRing(int(ring_mb * (1 << 20)))
        self._causes = {"closed": 0, "unencodable": 0, "ring_full": 0}  # records refused here, by cause
        self._channels: dict[str, Channel] = {}
        self._next_id = 1  # 0: the child's /events channel
        self._closed = False
        self.final: dict | None = None
        # A plain subprocess, not multiprocessing: no fork of a parent that may hold Zenoh's threads and
        # locks, and no re-import of the parent's __main__ (the ``teleop`` script) in the child.
        args = json.dumps({"ring": self._ring.name, "path": str(self.path), "profile": profile,
                           "flush_s": flush_s, "wall_offset_ns": self.wall_offset_ns, "parent": os.getpid(),
                           "writer": writer})
        self._proc = subprocess.Popen([sys.executable, "-m", "common.io.logproc", args], stdin=subprocess.DEVNULL,
                                      stdout=subprocess.PIPE, close_fds=True)
        msg = self._reply(start_timeout_s)
        if msg is None or "error" in msg:
            self._abort()
            if msg is None:
                raise OSError(f"{self.path}: the log writer process did not start within {start_timeout_s:g} s")
            if msg.get("type") == "NoSpaceError":
                raise NoSpaceError(msg["error"])
            if msg.get("type") == "UserError":
                raise UserError(msg["error"])
            raise OSError(msg.get("errno", 0), msg["error"], str(self.path))
        self.pid = self._proc.pid
        self.kept = Path(msg["kept"]) if msg.get("kept") else None
        os.set_blocking(self._proc.stdout.fileno(), False)
        self._buf = b""
        self._last_poll = 0.0

    def _reply(self, timeout: float) -> dict | None:
        """The writer's next JSON line on its stdout, or None (timeout, or it died)."""
        r, _, _ = select.select([self._proc.stdout], [], [], timeout)
        if not r:
            return None
        line = self._proc.stdout.readline()
        try:
            return json.loads(line) if line else None
        except ValueError:
            return None

    def _poll(self, wait: float = 0.0) -> list[dict]:
        """The writer's lines since the last call (non-blocking unless ``wait``): its notices go into
        :attr:`notices`; the others (its final counters) are returned."""
        out = []
        fd = self._proc.stdout.fileno()
        while True:
            r, _, _ = select.select([fd], [], [], wait)
            if not r:
                break
            try:
                chunk = os.read(fd, 1 << 16)
            except BlockingIOError:
                break
            if not chunk:
                break
            self._buf += chunk
            wait = 0.0
        *whole, self._buf = self._buf.split(b"\n")
        for line in whole:
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if "notice" in d:
                deque.append(self.notices, (d["notice"], d.get("fields", {})))
            else:
                out.append(d)
        return out

    def _abort(self) -> None:
        self._closed = True
        if self._proc.poll() is None:
            self._proc.kill()
        try:
            self._proc.wait(5)
        except subprocess.TimeoutExpired:  # a writer stuck in the kernel: do not hang the daemon with it
            pass
        self._ring.close()

    # -- producer side (control loop) -------------------------------------------------------------------
    def channel(self, topic: str, schema_name: str, fields, text: str | None = None) -> Channel:
        """Register a CDR channel of numeric ``fields`` [(name, ros2 type)] (see ``McapLog.channel``)."""
        fields = tuple((str(n), str(t)) for n, t in fields)
        old = registered(self._channels, topic, fields)
        if old is not None:
            return old
        if self._closed:
            raise RuntimeError("log is closed")
        if text and parse_ros2msg(text) != list(fields):
            raise ValueError(f"{topic}: schema text does not match the fields")
        fmt, _, _ = cdr_layout(list(fields))
        ch = Channel(self._next_id, topic, schema_name, fields, struct.Struct(fmt), text or "", has_arrays(fields))
        self._next_id += 1
        self._channels[topic] = ch
        self._send_control(b"R" + json.dumps({"id": ch.id, "topic": topic, "schema": schema_name,
                                              "fields": fields, "text": text or ""}).encode())
        return ch

    def _send_control(self, rec: bytes) -> None:
        """Registrations, metadata and attachments are never dropped: wait (briefly) for room."""
        deadline = time.monotonic() + 5.0
        while not self._ring.put(rec):
            if len(rec) + 4 > self._ring.capacity or time.monotonic() > deadline or self._proc.poll() is not None:
                raise OSError(f"{self.path}: the log writer cannot take a {len(rec)}-byte record")
            time.sleep(0.001)

    def write(self, ch: Channel, t_ns: int, values: tuple) -> bool:
        """Queue one message (``values`` in field order). False if dropped (ring full or closed)."""
        if self._closed:
            return self._drop("closed")
        try:
            rec = b"W" + _ID.pack(ch.id) + _T.pack(int(t_ns)) + ch.struct.pack(
                *(flatten_row(values) if ch.flat else values))
        except (struct.error, TypeError):
            return self._drop("unencodable")
        if self._ring.put(rec):
            return True
        return self._drop("ring_full")

    def _drop(self, cause: str) -> bool:
        self._causes[cause] += 1
        return False

    def event(self, t_ns: int, kind: str, **fields: Any) -> bool:
        """Queue a JSON event on ``/events``. False if dropped."""
        if self._closed:
            return self._drop("closed")
        rec = b"E" + _T.pack(int(t_ns)) + json.dumps({"kind": kind, "fields": fields}, default=str).encode()
        if self._ring.put(rec):
            return True
        return self._drop("ring_full")

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        d = {"name": name, "data": {str(k): str(v) for k, v in data.items()}}
        self._send_control(b"M" + json.dumps(d).encode())

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        head = json.dumps({"name": name, "media_type": media_type}).encode()
        self._send_control(b"A" + _ID.pack(len(head)) + head + bytes(data))

    @property
    def dropped(self) -> int:
        """Records lost: refused here (the ring full) plus dropped or unencodable in the writer."""
        return sum(self.drop_causes.values())

    @property
    def drop_causes(self) -> dict[str, int]:
        """``dropped`` by cause: here (``closed``, ``unencodable``, ``ring_full``) and in the writer
        (``writer_refused``: its queue full or the disk full; ``writer_errors``: records it could not write)."""
        if self._ring.buf is not None:
            st = self._ring.stats()
            w = {"writer_refused": st[1], "writer_errors": st[2]}
        else:  # closed: the writer's own final count (the ring and its stats are gone)
            f = self.final or {}
            w = {"writer_refused": int(f.get("dropped", 0)), "writer_errors": int(f.get("errors", 0))}
        return {**self._causes, **w}

    @property
    def written(self) -> int:
        return self._ring.stats()[0] if self._ring.buf is not None else 0

    @property
    def queued(self) -> int:
        return self._ring.used if self._ring.buf is not None else 0

    def close(self, timeout: float = 30.0) -> None:
        """Let the writer drain the ring, finish the file (summary, indexes) and exit. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_control(b"S")
        except OSError:
            pass
        deadline = time.monotonic() + timeout
        while self.final is None and time.monotonic() < deadline:
            lines = self._poll(0.05)
            if lines:
                self.final = lines[-1]
            elif self._proc.poll() is not None:
                lines = self._poll(0)
                self.final = lines[-1] if lines else None
                break
        try:
            self._proc.wait(5)
        except subprocess.TimeoutExpired:  # the writer hangs (a dead disk): do not hang the daemon's exit
            self._proc.kill()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                pass
        self._proc.stdout.close()
        self._ring.close()

    @property
    def pieces(self) -> list[Path]:
        """The finished pieces of this run, oldest first (known once closed; see ``McapLog.pieces``)."""
        return [Path(x) for x in (self.final or {}).get("pieces", [])]

    @property
    def deleted(self) -> list[Path]:
        """Pieces removed by the retention rule (``keep``), known once closed."""
        return [Path(x) for x in (self.final or {}).get("deleted", [])]

    def __enter__(self) -> LogProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- the writer process ------------------------------------------------------------------------------------
def _say(msg: dict) -> None:
    try:
        sys.stdout.write(json.dumps(msg) + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):  # the parent is gone
        pass


def _child_main(ring_name: str, path: str, profile: str, flush_s: float, wall_offset_ns: int, parent: int,
                writer: dict | None = None) -> None:
    # the whole process group gets Ctrl-C and systemd's SIGTERM: only the parent decides when we stop
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    from common.io.mcaplog import McapLog

    ring = ShmRing(name=ring_name)
    from common.errors import UserError

    try:
        log = McapLog(path, profile=profile, flush_s=flush_s, wall_offset_ns=wall_offset_ns, **(writer or {}))
    except (UserError, OSError) as e:  # NoSpaceError is a UserError: the parent raises the same type
        msg = str(e) if isinstance(e, UserError) else f"{path}: {e.strerror or e}"
        _say({"error": msg, "errno": getattr(e, "errno", 0) or 0, "type": type(e).__name__})
        ring.close(unlink=True)
        return
    _say({"ok": True, "pid": os.getpid(), "kept": str(log.kept) if log.kept else None})
    chans: dict[int, Channel] = {}
    orphan = False
    stop = False
    while not stop:
        recs = ring.take(4096)
        if not recs:
            if os.getppid() != parent:  # the daemon is gone (SIGKILL): what it wrote is all in the ring
                recs = ring.take()
                stop = orphan = True
            else:
                time.sleep(0.002)
        for rec in recs:
            tag = rec[:1]
            if tag == b"W":
                (cid,) = _ID.unpack_from(rec, 1)
                ch = chans.get(cid)
                if ch is None:
                    log.errors += 1
                    continue
                (t,) = _T.unpack_from(rec, 3)
                log.write(ch, t, ch.struct.unpack_from(rec, 11))
            elif tag == b"E":
                (t,) = _T.unpack_from(rec, 1)
                d = json.loads(rec[9:])
                log.event(t, d["kind"], **d["fields"])
            elif tag == b"R":
                d = json.loads(rec[1:])
                chans[d["id"]] = log.channel(d["topic"], d["schema"], [tuple(f) for f in d["fields"]],
                                             text=d["text"] or None)
            elif tag == b"M":
                d = json.loads(rec[1:])
                log.metadata(d["name"], d["data"])
            elif tag == b"A":
                (n,) = _ID.unpack_from(rec, 1)
                head = json.loads(rec[3:3 + n])
                log.attach(head["name"], rec[3 + n:], head["media_type"])
            elif tag == b"S":
                stop = True
                break
        ring.set_stats((log.written, log.drop_causes["refused"], log.errors, 0, 0))
        while log.notices:  # disk full / resumed / rotated: the parent prints them
            kind, fields = log.notices.popleft()
            _say({"notice": kind, "fields": fields})
    log.close()
    while log.notices:
        kind, fields = log.notices.popleft()
        _say({"notice": kind, "fields": fields})
    ring.set_stats((log.written, log.drop_causes["refused"], log.errors, 0, 1))
    _say({"written": log.written, "dropped": log.drop_causes["refused"], "errors": log.errors,
          "last_error": log.last_error, "orphan": orphan, "pieces": [str(x) for x in getattr(log, "pieces", [])],
          "deleted": [str(x) for x in getattr(log, "deleted", [])]})
    ring.close(unlink=orphan)  # a dead parent cannot remove the ring's file


if __name__ == "__main__":
    _a = json.loads(sys.argv[1])
    _child_main(_a["ring"], _a["path"], _a["profile"], _a["flush_s"], _a["wall_offset_ns"], _a["parent"],
                _a.get("writer"))
