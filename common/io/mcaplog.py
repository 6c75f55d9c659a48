"""MCAP logging off the control loop, and a reader that survives killed writers.

Writing: ``log = McapLog(path)``; ``ch = log.channel("/master/state", "waveteleop/msg/State",
[("t_ns", "uint64"), ("x", "float64"), ...])``; ``log.write(ch, t_ns, values)``; ``log.event(t_ns, "kind",
**fields)``; ``log.close()``. ``write``/``event`` only append a tuple to a bounded deque (well under a
microsecond; never blocks, never raises); when the deque is full the record is dropped and counted in
``log.dropped``. A logger thread drains it into an ``mcap`` Writer.

Encodings Foxglove decodes: numeric channels are ``cdr`` with a ``ros2msg`` schema (CDR_LE header
``00 01 00 00`` + fields at their natural CDR alignment; the padding is computed here, so any field order
works); events are ``json`` on ``/events`` with a ``jsonschema`` schema.

Time: ``write(ch, t_ns, ...)``/``event(t_ns, ...)`` take the writer's **monotonic** ns (the loop's clock, kept
in each message's ``t_ns`` field); the MCAP ``log_time``/``publish_time`` is the **wall clock** (UTC ns since the
epoch): ``t_ns + wall_offset_ns``, the offset between the two clocks measured once when the log opens and
stored in the ``clock`` metadata record, so Foxglove shows dates and two hosts' logs share an axis as far as
their wall clocks agree (``/net/clock`` and ``teleop log metrics`` estimate the monotonic offset from packets).

Attachments and metadata: ``log.attach(name, bytes, media_type)`` (the σ table a run used, its config) and
``log.metadata(name, {...})``.

Crash safety: the writer calls ``flush()`` every ``flush_s`` (default 0.1 s), which closes the current
chunk and writes it out, so a SIGKILLed process leaves a file readable up to the last flush (no fsync:
a *power* loss can still lose what the page cache held). ``read_log`` streams records and stops at the
first broken one, reporting ``truncated``; ``recover`` rewrites such a file into a finished one.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CDR_HEADER = b"\x00\x01\x00\x00"
EVENTS_TOPIC = "/events"
EVENT_SCHEMA = json.dumps({"type": "object", "properties": {"t_ns": {"type": "integer"},
                                                            "kind": {"type": "string"}},
                           "required": ["t_ns", "kind"]}).encode()

# Field names older files used -> today's ROS 2-valid names (common.io.logschema declares the fields). The
# reader renames them and keeps the old name as a numpy field title, so ``arr["F"]`` and ``arr["f"]`` both work
# on old and new files alike.
LEGACY_NAMES: dict[str, str] = {"F": "f", "F_h": "f_h", "F_env": "f_env"}
_ALIAS_OF = {new: old for old, new in LEGACY_NAMES.items()}

# ros2msg primitive -> (struct code, size == CDR alignment, numpy dtype)
TYPES: dict[str, tuple[str, int, str]] = {
    "bool": ("?", 1, "?"), "uint8": ("B", 1, "u1"), "int8": ("b", 1, "i1"),
    "uint16": ("H", 2, "<u2"), "int16": ("h", 2, "<i2"), "uint32": ("I", 4, "<u4"),
    "int32": ("i", 4, "<i4"), "uint64": ("Q", 8, "<u8"), "int64": ("q", 8, "<i8"),
    "float32": ("f", 4, "<f4"), "float64": ("d", 8, "<f8"),
}


def _base(typ: str) -> tuple[str, int]:
    """``"float64[3]"`` -> ``("float64", 3)``; a plain primitive -> ``(typ, 0)`` (0: not an array)."""
    if typ.endswith("]") and "[" in typ:
        base, n = typ[:-1].split("[", 1)
        if not n.isdigit() or int(n) < 1:
            raise ValueError(f"unsupported array type {typ!r} (fixed-size arrays T[n] only)")
        return base, int(n)
    return typ, 0


def cdr_layout(fields: list[tuple[str, str]]) -> tuple[str, list[int], int]:
    """(struct format after the 4-byte header, field offsets, payload size) for CDR v1 alignment.

    Fixed-size arrays ``T[n]`` (the per-axis fields of a multi-DOF state) are laid out as CDR does: ``n``
    elements aligned to the element size, no length prefix."""
    fmt, offs, off = "<", [], 0
    for name, typ in fields:
        base, n = _base(typ)
        if base not in TYPES:
            raise ValueError(f"field {name}: unsupported type {typ!r} (one of {', '.join(TYPES)}, or T[n])")
        code, size, _ = TYPES[base]
        pad = (-off) % size
        fmt += "x" * pad + (f"{n}{code}" if n else code)
        off += pad
        offs.append(off)
        off += size * max(n, 1)
    return fmt, offs, off


def has_arrays(fields) -> bool:
    """Whether a channel's rows need :func:`flatten_row` before ``struct.pack``."""
    return any(_base(t)[1] for _, t in fields)


def flatten_row(values) -> list:
    """A row whose per-axis fields are arrays (or sequences) as the flat list ``struct.pack`` takes."""
    out: list = []
    for v in values:
        if type(v) is np.ndarray and v.ndim == 1:  # the cores' rows: tolist() alone (numpy calls dominate)
            out.extend(v.tolist())
        elif isinstance(v, (np.ndarray, list, tuple)):
            out.extend(np.asarray(v).ravel().tolist())
        else:
            out.append(v)
    return out


def ros2msg_text(fields: list[tuple[str, str]]) -> str:
    return "".join(f"{typ} {name}\n" for name, typ in fields)


def parse_ros2msg(text: str) -> list[tuple[str, str]]:
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            typ, name = line.split()[:2]
            out.append((name, typ))
    return out


@dataclass(frozen=True)
class Channel:
    """A registered numeric channel (returned by ``McapLog.channel``)."""

    id: int
    topic: str
    schema_name: str
    fields: tuple[tuple[str, str], ...]
    struct: struct.Struct = field(repr=False, compare=False)
    text: str = field(default="", repr=False, compare=False)  # ros2msg schema text (default: from fields)
    flat: bool = field(default=False, repr=False, compare=False)  # rows carry arrays: flatten before packing

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.fields)


_STOP = object()


def registered(channels: dict, topic: str, fields: tuple) -> Channel | None:
    """The channel already registered on ``topic`` (None: none yet); the same topic with other fields is
    refused (``ValueError``). One rule for the writer thread's log and the writer process's proxy."""
    old = channels.get(topic)
    if old is not None and old.fields != fields:
        raise ValueError(f"{topic}: already registered with other fields")
    return old
_WRITE_ERRNOS_FULL = (errno.ENOSPC, errno.EDQUOT)


class _Sink:
    """The file the mcap ``Writer`` writes to. ``write`` only appends to ``pending`` (it never fails, so a
    full disk cannot leave the Writer half-way through a record); ``drain`` hands ``pending`` to the file
    descriptor and keeps whatever the kernel refused (ENOSPC, EIO, ...) for the next try. ``tell`` is the
    logical offset (what is on disk plus what is pending), so the Writer's chunk offsets stay right and the
    file becomes whole again once the rest is written."""

    def __init__(self, fd: int, os_write=os.write):
        self.fd, self._os_write = fd, os_write
        self.committed = 0
        self.pending = bytearray()
        self.error: OSError | None = None

    def write(self, data) -> int:
        self.pending += data
        return len(data)

    def tell(self) -> int:
        return self.committed + len(self.pending)

    def flush(self) -> None:  # the Writer's flush() calls this: never raise inside the Writer
        self.drain()

    def drain(self) -> bool:
        while self.pending:
            try:
                with memoryview(self.pending) as mv:
                    n = self._os_write(self.fd, mv)
            except InterruptedError:
                continue
            except OSError as e:
                self.error = e
                return False
            del self.pending[:n]
            self.committed += n
        self.error = None
        return True


class _PackedChunkIndexes:
    """Stand-in for the mcap Writer's list of ChunkIndex records (one per flush, kept until ``finish``):
    each record is serialised when the Writer appends it and kept as bytes in one bytearray. Measured with
    tracemalloc (8 channels): 955 B of Python objects per flush as a list, ~150 B packed; at 10 flushes/s
    that is 34 MB/h against 5.4 MB/h, and a rotated piece (``max_s``) holds only its own."""

    def __init__(self):
        self._buf = bytearray()
        self._n = 0

    def append(self, index) -> None:
        from mcap.data_stream import RecordBuilder

        b = RecordBuilder()
        index.write(b)
        self._buf += b.end()
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __iter__(self):
        yield _RawRecords(bytes(self._buf))

    @property
    def nbytes(self) -> int:
        return len(self._buf)


class _RawRecords:
    def __init__(self, data: bytes):
        self.data = data

    def write(self, builder) -> None:
        builder.write(self.data)


def _pack_chunk_indexes(w) -> bool:
    """Give a fresh mcap Writer the packed chunk-index store (see :class:`_PackedChunkIndexes`). It relies on
    the Writer's private list (mcap 1.x: ``_Writer__chunk_indices``, appended to and iterated by ``finish``
    only); if a future mcap has no such empty list, the Writer keeps its own and only the memory differs."""
    if getattr(w, "_Writer__chunk_indices", None) == []:
        w._Writer__chunk_indices = _PackedChunkIndexes()
        return True
    return False


def free_bytes(directory: str | Path) -> int | None:
    """Bytes an unprivileged writer may still use on the filesystem holding ``directory`` (None: unknown)."""
    try:
        st = os.statvfs(directory)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def _mb(n: int | None) -> str:
    return "?" if n is None else (f"{n / 1e6:.1f} MB" if n >= 100_000 else f"{n / 1e3:.0f} kB")


class McapLog:
    """Bounded-queue MCAP writer with a logger thread. See the module docstring.

    ``profile`` goes into the MCAP header; ``flush_s`` bounds what a SIGKILL loses; ``queue_max`` bounds
    memory (records beyond it are dropped and counted); ``compression`` is ``"zstd"``, ``"lz4"`` or
    ``"none"``.

    Pieces: with ``max_bytes`` (file size, bytes) or ``max_s`` (seconds), the writer finishes the file
    once it reaches either, renames it to the next ``STEM.N.SUFFIX`` and goes on in a new ``path``; every
    piece is a complete MCAP file with the header, schemas, channels, metadata and attachments of the
    first (plus a ``piece`` metadata record and a ``log_rotated`` event naming the previous piece).
    ``keep`` > 0 deletes all but the newest ``keep`` finished pieces of ``path`` (those of earlier runs,
    which ``keep_existing`` numbered the same way, included). Rotation also bounds the writer's memory:
    the mcap Writer keeps one chunk index per flush until the file is finished.

    Disk full (or any write error): the thread keeps what the kernel refused, ``write``/``event`` drop and
    count every new record (``dropped``; those queued before stay queued, at most ``queue_max``) while it
    retries every ``retry_s``, and resumes once the rest is written and
    ``min_free_bytes`` are free; the file then is whole again, with a ``log_full`` and a ``log_resumed``
    event. ``notices`` receives ``(kind, fields)`` for each such happening (``log_full``,
    ``log_resumed``, ``log_rotated``, ``log_failed``) for the daemon to print. At start, less than
    ``min_free_bytes`` free (at least 1 byte) or a header that cannot be written raises
    :class:`common.errors.NoSpaceError` (nothing left behind: the previous log keeps its name).

    ``wall_offset_ns``: the wall minus monotonic offset to stamp with (default: measured now; the writer
    process of ``common.io.logproc.LogProcess`` gets its parent's, so both agree).
    """

    def __init__(self, path: str | Path, profile: str = "", *, flush_s: float = 0.1, queue_max: int = 100_000,
                 compression: str = "zstd", chunk_size: int = 1 << 20, library: str = "waveteleop",
                 max_bytes: int | None = None, max_s: float | None = None, keep: int = 0,
                 min_free_bytes: int = 0, retry_s: float = 1.0, wall_offset_ns: int | None = None,
                 _os_write=os.write):
        from mcap.writer import CompressionType

        from common.errors import NoSpaceError

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression must be one of {sorted(comp)}")
        self.path = Path(path)
        self._comp, self._chunk_size, self._profile, self._library = comp[compression], chunk_size, profile, library
        self.max_bytes = int(max_bytes) if max_bytes else None
        self.max_s = float(max_s) if max_s else None
        self.keep = int(keep)
        self.min_free_bytes = int(min_free_bytes)
        self.retry_s = float(retry_s)
        self._os_write = _os_write
        if self.path.is_dir():
            from common.errors import UserError

            raise UserError(f"log {self.path}: is a directory")
        free = free_bytes(self.path.parent)
        need = max(self.min_free_bytes, 1)
        if free is not None and free < need:
            raise NoSpaceError(f"log {self.path}: {_mb(free)} free on its filesystem, {_mb(need)} needed "
                               "(run.log_min_free_mb): free space or set run.log elsewhere")
        # log_time = t_ns (monotonic) + this: the wall clock, measured once so log_time keeps t_ns's order
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns() if wall_offset_ns is None else wall_offset_ns
        self._replay: list = [("meta", "clock", {
            "log_time": "wall clock, UTC ns since the epoch", "t_ns": "monotonic clock of this host, ns",
            "wall_minus_monotonic_ns": str(self.wall_offset_ns), "host": socket.gethostname(),
            "pid": str(os.getpid())})]
        self.pieces: list[Path] = []  # finished pieces of this run, oldest first
        self.deleted: list[Path] = []  # pieces removed by the retention rule (keep)
        self.kept = keep_existing(self.path)  # never overwrite a log: the old one moves to NAME.N.mcap
        self._w = None
        self._sink: _Sink | None = None
        self._ids: dict[int, int] = {}
        try:
            self._open_piece()
            if not self._sink.drain():  # the header is on disk even if we die before the first tick
                raise self._sink.error
        except OSError as e:
            self._abandon_start()
            if e.errno in _WRITE_ERRNOS_FULL:
                raise NoSpaceError(f"log {self.path}: {e.strerror} ({_mb(free_bytes(self.path.parent))} free): "
                                   "free space or set run.log elsewhere") from None
            raise  # another OSError (permissions, not a directory): the CLI prints it as one line
        self._q: deque = deque()
        self._qmax = int(queue_max)
        self.flush_s = float(flush_s)
        # A size-limited piece is also flushed (and checked) after this many message bytes: flushing only on
        # the clock let a backlog the thread worked off in one go (a loaded machine) overshoot the limit by
        # whatever had queued up. An eighth: at most that past the limit, a few more chunk indexes per piece.
        self._flush_bytes = max(self.max_bytes // 8, 1) if self.max_bytes else None
        self._unflushed = 0
        self._dropped_q = 0  # refused by write()/event(): queue full, closed, or the disk full
        self.errors = 0  # records the logger thread could not encode (wrong arity, bad type)
        self.written = 0
        self.last_error: str | None = None
        self.notices: deque = deque(maxlen=64)
        self.full = False  # the disk refused our writes; records are dropped until it takes them again
        self.full_since_ns: int | None = None
        self.full_count = 0
        self._full_error = ""
        self._dropped_at_full = 0
        self._need_open = False  # the next piece could not even be created
        self._finishing = False  # the finished piece's tail is pending: rename and open the next after it
        self._channels: dict[str, Channel] = {}
        self._next_id = 0
        self._events: Channel | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="mcaplog", daemon=True)
        self._thread.start()
        self._events = self._register(EVENTS_TOPIC, "waveteleop.Event", (), json_channel=True)

    @property
    def dropped(self) -> int:
        """Records lost: refused by write()/event() (queue full, closed, or the disk full) plus those the
        writer could not encode or write (``errors``)."""
        return self._dropped_q + self.errors

    @property
    def drop_causes(self) -> dict[str, int]:
        """``dropped`` by cause: ``refused`` (queue full, closed, disk full) and ``errors``."""
        return {"refused": self._dropped_q, "errors": self.errors}

    # -- producer side (control loop) -------------------------------------------------------------------
    def channel(self, topic: str, schema_name: str, fields: list[tuple[str, str]] | tuple,
                text: str | None = None) -> Channel:
        """Register a CDR channel of numeric ``fields`` [(name, ros2 type)]; same topic -> same channel.
        ``text``: the ros2msg schema text to store (e.g. with unit comments); default built from ``fields``."""
        fields = tuple((str(n), str(t)) for n, t in fields)
        old = registered(self._channels, topic, fields)
        if old is not None:
            return old
        return self._register(topic, schema_name, fields, text=text or "")

    def _register(self, topic: str, schema_name: str, fields: tuple, json_channel: bool = False,
                  text: str = "") -> Channel:
        if self._closed:
            raise RuntimeError("log is closed")
        fmt, _, _ = cdr_layout(list(fields)) if fields else ("<", [], 0)
        if text and parse_ros2msg(text) != list(fields):
            raise ValueError(f"{topic}: schema text does not match the fields")
        ch = Channel(self._next_id, topic, schema_name, fields, struct.Struct(fmt), text, has_arrays(fields))
        self._next_id += 1
        self._channels[topic] = ch
        self._q.append(("reg", ch, json_channel))  # never dropped
        return ch

    def write(self, ch: Channel, t_ns: int, values: tuple) -> bool:
        """Queue one message (``values`` in field order; the log time is ``t_ns``). False if dropped."""
        if self.full or len(self._q) >= self._qmax or self._closed:
            self._dropped_q += 1
            return False
        self._q.append((ch, t_ns, values))
        return True

    def event(self, t_ns: int, kind: str, **fields: Any) -> bool:
        """Queue a JSON event on ``/events`` (fields must be JSON-serialisable). False if dropped."""
        if self.full or len(self._q) >= self._qmax or self._closed:
            self._dropped_q += 1
            return False
        self._q.append((self._events, t_ns, (kind, fields)))
        return True

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        """Queue an MCAP metadata record (values stringified; e.g. the run's config). Never dropped; every
        later piece repeats it."""
        self._q.append(("meta", name, {str(k): str(v) for k, v in data.items()}))

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """Queue an MCAP attachment (e.g. the σ table JSON the run used, the effective config). Never
        dropped; every later piece repeats it."""
        self._q.append(("att", name, media_type, bytes(data), time.time_ns()))

    @property
    def queued(self) -> int:
        return len(self._q)

    def close(self, timeout: float = 10.0) -> None:
        """Drain the queue, finish the file (summary, indexes) and close it. Idempotent. With the disk
        still full the file stays as it is (readable up to what was written; ``recover`` finishes it)."""
        if self._closed:
            return
        self._closed = True
        self._q.append(_STOP)
        self._thread.join(timeout)

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- pieces -------------------------------------------------------------------------------------------
    def _open_piece(self) -> None:
        """Create ``path`` and start a complete MCAP file in it: header, then every schema, channel, metadata
        record and attachment so far (``_replay``), then the ``piece`` record. Raises OSError."""
        from mcap.writer import Writer

        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        self._sink = _Sink(fd, self._os_write)
        self._w = w = Writer(self._sink, chunk_size=self._chunk_size, compression=self._comp)
        self.packed_indexes = _pack_chunk_indexes(w)
        w.start(profile=self._profile, library=self._library)
        self._ids = {}
        for item in self._replay:
            self._apply(item)
        w.add_metadata("piece", {"index": str(len(self.pieces)), "log": self.path.name,
                                 "previous": self.pieces[-1].name if self.pieces else "",
                                 "started_wall_ns": str(time.time_ns())})
        w.flush()
        self._piece_t0 = time.monotonic()
        self._piece_msgs = 0

    def _apply(self, item) -> None:
        w, head = self._w, item[0]
        if head == "reg":
            _, ch, is_json = item
            if is_json:
                sid = w.register_schema(ch.schema_name, "jsonschema", EVENT_SCHEMA)
                self._ids[ch.id] = w.register_channel(ch.topic, "json", sid)
            else:
                text = (ch.text or ros2msg_text(list(ch.fields))).encode()
                sid = w.register_schema(ch.schema_name, "ros2msg", text)
                self._ids[ch.id] = w.register_channel(ch.topic, "cdr", sid)
        elif head == "meta":
            w.add_metadata(item[1], item[2])
        elif head == "att":
            _, name, media, blob, t_wall = item
            w.add_attachment(create_time=t_wall, log_time=t_wall, name=name, media_type=media, data=blob)

    def _control(self, item) -> None:
        """A registration, metadata record or attachment: into every piece from now on."""
        self._replay.append(item)
        if self._w is not None:
            self._apply(item)

    def _add_event(self, t_ns: int, kind: str, fields: dict) -> None:
        if self._w is None or self._events is None or self._events.id not in self._ids:
            return
        data = json.dumps({"t_ns": t_ns, "kind": kind, **fields}, default=str).encode()
        lt = int(t_ns) + self.wall_offset_ns
        self._w.add_message(self._ids[self._events.id], log_time=lt, publish_time=lt, data=data)
        self.written += 1

    def _close_fd(self) -> None:
        if self._sink is not None:
            try:
                os.close(self._sink.fd)
            except OSError:
                pass

    def _abandon_start(self) -> None:
        """Undo a start that could not write its header: remove the new file, give the old log its name back."""
        self._close_fd()
        try:
            self.path.unlink()
        except OSError:
            pass
        if self.kept is not None:
            try:
                self.kept.rename(self.path)
                self.kept = None
            except OSError:
                pass

    def _rotate(self) -> None:
        self._w.finish()
        self._finishing = True
        if not self._sink.drain():
            self._enter_full(self._sink.error)
            return
        self._next_piece()

    def _next_piece(self) -> None:
        """The finished piece is on disk: rename it, apply the retention rule, open the next one."""
        self._finishing = False
        self._close_fd()
        prev = next_piece_path(self.path)
        self.path.rename(prev)
        self.pieces.append(prev)
        deleted = self._retention()
        self._w, self._sink = None, None
        try:
            self._open_piece()
        except OSError as e:  # could not even create the file: retried like a full disk
            self._need_open = True
            self._enter_full(e)
            return
        if not self._sink.drain():
            self._enter_full(self._sink.error)
        fields = {"previous": prev.name, "piece": len(self.pieces), "deleted": [p.name for p in deleted]}
        self._add_event(time.monotonic_ns(), "log_rotated", fields)
        self.notices.append(("log_rotated", {"path": str(self.path), **fields}))

    def _retention(self) -> list[Path]:
        if self.keep <= 0:
            return []
        old = list_pieces(self.path)
        gone = []
        for p in old[: max(0, len(old) - self.keep)]:
            try:
                p.unlink()
                gone.append(p)
            except OSError:
                pass
        self.deleted += gone
        return gone

    # -- disk full ----------------------------------------------------------------------------------------
    def _enter_full(self, err: OSError | None) -> None:
        if self.full:
            return
        self.full = True
        self.full_count += 1
        self.full_since_ns = time.monotonic_ns()
        self._dropped_at_full = self.dropped
        self._full_error = (err.strerror or str(err)) if err is not None else "write failed"
        self._next_retry = time.monotonic() + self.retry_s
        self.last_error = f"{self.path}: {self._full_error}"
        self.notices.append(("log_full", {"path": str(self.path), "error": self._full_error,
                                          "errno": getattr(err, "errno", None),
                                          "free_bytes": free_bytes(self.path.parent), "retry_s": self.retry_s}))

    def _retry(self) -> None:
        if self._need_open:
            try:
                self._open_piece()
                self._need_open = False
            except OSError:
                return
        if not self._sink.drain():
            return
        free = free_bytes(self.path.parent)
        if free is not None and free < self.min_free_bytes:
            return
        if self._finishing:
            self._next_piece()
            if self.full and (self._need_open or self._sink.pending):
                return
        now = time.monotonic_ns()
        self.full = False  # first: a producer that still saw it set has counted its drop by the time we read
        lost = self.dropped - self._dropped_at_full
        fields = {"full_s": (now - self.full_since_ns) / 1e9, "dropped": lost, "free_bytes": free}
        self._add_event(self.full_since_ns, "log_full", {"error": self._full_error})
        self._add_event(now, "log_resumed", fields)
        self.notices.append(("log_resumed", {"path": str(self.path), **fields}))

    # -- logger thread ------------------------------------------------------------------------------------
    def _flush(self) -> None:
        self._w.flush()
        self._unflushed = 0
        if self._sink.pending or self._sink.error is not None:
            self._enter_full(self._sink.error)
            return
        if self._piece_msgs and ((self.max_bytes and self._sink.tell() >= self.max_bytes)
                                 or (self.max_s and time.monotonic() - self._piece_t0 >= self.max_s)):
            self._rotate()

    def _run(self) -> None:
        q = self._q
        last_flush = time.monotonic()
        burst = 0
        try:
            while True:
                if self.full:
                    # write() refuses new records meanwhile (counted); the ones queued before stay queued
                    # (at most queue_max) and are written once the disk takes them again
                    if self._closed or time.monotonic() >= self._next_retry:
                        self._retry()
                        self._next_retry = time.monotonic() + self.retry_s
                        if self.full and self._closed:
                            self.last_error = (f"{self.path}: closed while the disk was full ({self._full_error}); "
                                               "the file ends at the last write that succeeded")
                            self.notices.append(("log_failed", {"path": str(self.path), "error": self.last_error}))
                            return
                    else:
                        time.sleep(0.01)
                    continue
                try:
                    item = q.popleft()
                except IndexError:
                    now = time.monotonic()
                    if now - last_flush >= self.flush_s:
                        self._flush()
                        last_flush = now
                    time.sleep(0.002)
                    continue
                if item is _STOP:
                    break
                if isinstance(item[0], str):
                    self._control(item)
                    continue
                ch, t_ns, values = item
                try:
                    if ch is self._events:
                        kind, extra = values
                        data = json.dumps({"t_ns": t_ns, "kind": kind, **extra}, default=str).encode()
                    else:
                        data = CDR_HEADER + ch.struct.pack(*(flatten_row(values) if ch.flat else values))
                    lt = int(t_ns) + self.wall_offset_ns
                    self._w.add_message(self._ids[ch.id], log_time=lt, publish_time=lt, data=data)
                    self.written += 1
                    self._piece_msgs += 1
                    self._unflushed += len(data)
                except Exception as e:  # noqa: BLE001 -- a bad record must not kill the logger
                    self.errors += 1
                    self.last_error = f"{ch.topic}: {type(e).__name__}: {e}"
                burst += 1
                if burst >= 32:
                    # Hand the GIL back now and then: otherwise a control loop waking from its sleep waits
                    # for the interpreter's switch interval (5 ms) while we encode a backlog.
                    burst = 0
                    time.sleep(0)
                now = time.monotonic()
                if now - last_flush >= self.flush_s or (self._flush_bytes and self._unflushed >= self._flush_bytes):
                    self._flush()
                    last_flush = now
            self._w.finish()
            deadline = time.monotonic() + min(2.0, 2 * self.retry_s)
            while not self._sink.drain() and time.monotonic() < deadline:
                time.sleep(0.05)
            if self._sink.pending:
                self.last_error = (f"{self.path}: could not finish the file ({self._sink.error}); it ends at the "
                                   "last write that succeeded")
                self.notices.append(("log_failed", {"path": str(self.path), "error": self.last_error}))
        except Exception as e:  # noqa: BLE001 -- a bug or an unexpected error: stop logging, keep the loop alive
            self.last_error = f"logger thread: {type(e).__name__}: {e}"
            self._closed = True
            self.notices.append(("log_failed", {"path": str(self.path), "error": self.last_error}))
        finally:
            self._close_fd()


# -- reading -----------------------------------------------------------------------------------------------
@dataclass
class LogData:
    """What ``read_log`` found: per-topic structured arrays, events, and whether the file was cut short."""

    path: Path
    channels: dict[str, np.ndarray]
    events: list[dict]
    schemas: dict[str, str]  # topic -> schema name
    truncated: bool
    error: str | None
    metadata: dict[str, dict[str, str]]
    log_times: dict[str, np.ndarray]  # wall clock ns (monotonic in files older than the wall-clock change)
    other: dict[str, int]  # topic -> count of messages in encodings we do not decode
    attachments: list[dict] = field(default_factory=list)  # name, media_type, log_time, data (bytes)
    encodings: dict[str, tuple[str, str]] = field(default_factory=dict)  # topic -> (message, schema encoding)
    schema_texts: dict[str, str] = field(default_factory=dict)  # topic -> schema text
    header: dict[str, str] = field(default_factory=dict)  # profile, library

    @property
    def wall_offset_ns(self) -> int | None:
        """Wall minus monotonic clock of the writer (None: a file from before log_time was the wall clock)."""
        v = self.metadata.get("clock", {}).get("wall_minus_monotonic_ns")
        try:
            return int(v) if v is not None else None
        except ValueError:
            return None

    def __getitem__(self, topic: str) -> np.ndarray:
        return self.channels[topic]


def _dtype(fields: list[tuple[str, str]], size: int) -> np.dtype:
    """Structured dtype over the CDR payload; legacy names renamed, the other spelling kept as a title."""
    _, offs, _ = cdr_layout(fields)
    names = [LEGACY_NAMES.get(n, n) for n, _ in fields]
    if len(set(names)) != len(names):  # a file with both spellings: keep it as written
        names = [n for n, _ in fields]
    titles = [_ALIAS_OF.get(n) for n in names]
    if any(t in names for t in titles if t):
        titles = [None] * len(names)
    formats = []
    for _, t in fields:
        base, n = _base(t)
        formats.append((TYPES[base][2], (n,)) if n else TYPES[base][2])
    return np.dtype({"names": names, "formats": formats,
                     "offsets": offs, "itemsize": size, "titles": titles})


def iter_records(path: str | Path):
    """Yield MCAP records in file order; at a broken/truncated record yield ``("error", msg)`` and stop."""
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        try:
            yield from StreamReader(fh, skip_magic=False).records
        except Exception as e:  # noqa: BLE001 -- truncated chunk, bad CRC, partial record
            yield ("error", f"{type(e).__name__}: {e}")


class _IntactRecords:
    """Iterate the records of ``path`` up to the first broken one (:func:`iter_records`); ``error`` then says
    what broke (None: the file read to its end)."""

    def __init__(self, path: str | Path):
        self.path = path
        self.error: str | None = None

    def __iter__(self):
        for rec in iter_records(self.path):
            if isinstance(rec, tuple):
                self.error = rec[1]
                return
            yield rec


def piece_number(path: Path, candidate: Path) -> int | None:
    """N if ``candidate`` is the piece ``STEM.N.SUFFIX`` of the log ``path`` (same directory), else None."""
    stem, suf = path.stem, path.suffix
    name = candidate.name
    if candidate.parent != path.parent or not name.startswith(stem + ".") or not name.endswith(suf):
        return None
    mid = name[len(stem) + 1: len(name) - len(suf)]
    return int(mid) if mid.isdigit() and not mid.startswith("0") else None


def list_pieces(path: Path) -> list[Path]:
    """The finished pieces of the log ``path`` (``STEM.N.SUFFIX``: rotated, or an earlier run's moved by
    ``keep_existing``), oldest (smallest N) first; ``path`` itself, the active one, is not among them."""
    path = Path(path)
    try:
        found = [(piece_number(path, p), p) for p in path.parent.iterdir()]
    except OSError:
        return []
    return [p for n, p in sorted((n, p) for n, p in found if n is not None) if p.is_file()]


def next_piece_path(path: Path) -> Path:
    """``STEM.N.SUFFIX`` with N one above the largest existing one, so numbers follow the order of writing
    even after the retention rule deleted the oldest."""
    path = Path(path)
    pieces = list_pieces(path)
    n = (piece_number(path, pieces[-1]) + 1) if pieces else 1
    return path.with_name(f"{path.stem}.{n}{path.suffix}")


def keep_existing(path: Path) -> Path | None:
    """If ``path`` exists, rename it to the next ``STEM.N.SUFFIX`` (N above every existing one) and return
    that name, so a restarted daemon writing to the same configured path never overwrites the last run's log."""
    if not path.exists() or path.is_dir():
        return None
    cand = next_piece_path(path)
    path.rename(cand)
    return cand


def recover(src: str | Path, out: str | Path) -> dict:
    """Copy every intact record of ``src`` (e.g. a file cut off by SIGKILL: no summary, no footer, maybe a
    half-written last chunk) into a valid, indexed MCAP file ``out`` that the standard readers open
    (``mcap.reader.make_reader``, Foxglove). Never overwrites: ``out`` must not exist. Returns counts and
    the last message's log_time. Raises ``common.errors.UserError`` for a missing or non-MCAP ``src``."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    from common.errors import UserError

    src, out = Path(src), Path(out)
    if not src.is_file():
        raise UserError(f"no such log file: {src}")
    with open(src, "rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise UserError(f"{src}: not an MCAP file")
    if out.exists():
        raise UserError(f"{out} exists: recover never overwrites (choose another --out)")
    counts = {"schemas": 0, "channels": 0, "messages": 0, "metadata": 0, "attachments": 0}
    records = _IntactRecords(src)
    last_log_time = None
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    tmp = out.with_name(out.name + ".part")
    with open(tmp, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        started = False
        for rec in records:
            if isinstance(rec, Header):
                w.start(profile=rec.profile, library=rec.library or "waveteleop recover")
                started = True
                continue
            if not started:
                w.start(profile="", library="waveteleop recover")
                started = True
            if isinstance(rec, Schema) and rec.id not in schema_ids:
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                counts["schemas"] += 1
            elif isinstance(rec, Channel) and rec.id not in channel_ids:
                channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                         schema_ids.get(rec.schema_id, 0), dict(rec.metadata))
                counts["channels"] += 1
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                counts["messages"] += 1
                last_log_time = rec.log_time if last_log_time is None else max(last_log_time, rec.log_time)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
                counts["metadata"] += 1
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                counts["attachments"] += 1
        if not started:
            w.start(profile="", library="waveteleop recover")
        w.finish()
    tmp.replace(out)
    return {"source": str(src), "out": str(out), **counts, "last_log_time_ns": last_log_time,
            "stopped_at": records.error}


def read_log(path: str | Path) -> LogData:
    """Read every message of an MCAP file we wrote (or any CDR/ros2msg + JSON file), tolerating truncation.

    Raises ``common.errors.UserError`` only if the file is missing or not MCAP at all.
    """
    from mcap.records import Attachment, DataEnd, Footer, Header, Message, Metadata, Schema
    from mcap.records import Channel as RChannel

    from common.errors import UserError

    p = Path(path)
    if not p.is_file():
        raise UserError(f"no such log file: {p}")
    with open(p, "rb") as fh:
        head = fh.read(8)
    if head != b"\x89MCAP0\r\n":
        raise UserError(f"{p}: not an MCAP file" + (" (empty)" if not head else ""))
    schemas: dict[int, Schema] = {}
    chans: dict[int, RChannel] = {}
    buf: dict[int, list[bytes]] = {}
    times: dict[int, list[int]] = {}
    events: list[dict] = []
    meta: dict[str, dict[str, str]] = {}
    other: dict[str, int] = {}
    attachments: list[dict] = []
    header: dict[str, str] = {}
    finished = False
    records = _IntactRecords(p)
    for rec in records:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, RChannel):
            chans[rec.id] = rec
        elif isinstance(rec, Message):
            ch = chans.get(rec.channel_id)
            if ch is None:
                continue
            if ch.message_encoding == "json":
                try:
                    events.append(json.loads(rec.data))
                    times.setdefault(rec.channel_id, []).append(rec.log_time)
                except ValueError:
                    other[ch.topic] = other.get(ch.topic, 0) + 1
            elif ch.message_encoding == "cdr" and rec.data[:4] == CDR_HEADER:
                buf.setdefault(rec.channel_id, []).append(rec.data[4:])
                times.setdefault(rec.channel_id, []).append(rec.log_time)
            else:
                other[ch.topic] = other.get(ch.topic, 0) + 1
        elif isinstance(rec, Metadata):
            meta[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Attachment):
            attachments.append({"name": rec.name, "media_type": rec.media_type, "log_time": rec.log_time,
                                "data": bytes(rec.data)})
        elif isinstance(rec, Header):
            header = {"profile": rec.profile, "library": rec.library}
        elif isinstance(rec, (DataEnd, Footer)):
            finished = True
    out: dict[str, np.ndarray] = {}
    ltimes: dict[str, np.ndarray] = {}
    names: dict[str, str] = {}
    encs: dict[str, tuple[str, str]] = {}
    texts: dict[str, str] = {}
    for cid, ch in chans.items():
        sch = schemas.get(ch.schema_id)
        names[ch.topic] = sch.name if sch else ""
        encs[ch.topic] = (ch.message_encoding, sch.encoding if sch else "")
        texts[ch.topic] = sch.data.decode(errors="replace") if sch else ""
        if ch.message_encoding == "json":
            ltimes[ch.topic] = np.asarray(times.get(cid, []), dtype=np.int64)
        if ch.message_encoding != "cdr" or sch is None or sch.encoding != "ros2msg":
            continue
        fields = parse_ros2msg(sch.data.decode())
        try:
            _, _, size = cdr_layout(fields)
        except ValueError:
            continue
        dt = _dtype(fields, size)
        rows = [b for b in buf.get(cid, []) if len(b) >= size]
        data = b"".join(b[:size] for b in rows)
        out[ch.topic] = np.frombuffer(data, dtype=dt).copy() if data else np.zeros(0, dtype=dt)
        ltimes[ch.topic] = np.asarray(times.get(cid, [])[: len(rows)], dtype=np.int64)
    events.sort(key=lambda e: e.get("t_ns", 0))
    error = records.error
    truncated = error is not None or not finished
    if truncated and error is None:
        error = "file ends before the MCAP footer (writer did not finish)"
    return LogData(p, out, events, names, truncated, error, meta, ltimes, other, attachments, encs, texts, header)


def _clock_identity(path: Path) -> tuple | None:
    """(host, pid, wall_minus_monotonic_ns) from the ``clock`` metadata at the start of a log we wrote: the
    same for every piece one writer made (it is measured once per McapLog), different for another run."""
    from mcap.records import Message, Metadata

    for rec in iter_records(path):
        if isinstance(rec, tuple) or isinstance(rec, Message):
            return None
        if isinstance(rec, Metadata) and rec.name == "clock":
            m = rec.metadata
            return m.get("host"), m.get("pid"), m.get("wall_minus_monotonic_ns")
    return None


def run_pieces(path: str | Path) -> list[Path]:
    """``path`` and the finished pieces the same run wrote before it (``STEM.N.SUFFIX`` with the same clock
    identity; an earlier run's files, also numbered that way, are left out), oldest first."""
    path = Path(path)
    ident = _clock_identity(path) if path.is_file() else None
    if ident is None:
        return [path]
    return [p for p in list_pieces(path) if _clock_identity(p) == ident] + [path]


def read_run(path: str | Path) -> LogData:
    """``read_log`` of ``path`` joined with the earlier pieces of its run (``run_pieces``): channels, events and
    log times concatenated in order; metadata, attachments and schemas from the first piece; truncated if
    any piece is."""
    parts = [read_log(p) for p in run_pieces(path)]
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    chans: dict[str, list] = {}
    times: dict[str, list] = {}
    for d in parts:
        for t, a in d.channels.items():
            chans.setdefault(t, []).append(a)
        for t, a in d.log_times.items():
            times.setdefault(t, []).append(a)
    ev = sorted((e for d in parts for e in d.events), key=lambda e: e.get("t_ns", 0))
    other: dict[str, int] = {}
    for d in parts:
        for t, n in d.other.items():
            other[t] = other.get(t, 0) + n
    bad = [d for d in parts if d.truncated]
    return LogData(Path(path), {t: np.concatenate(v) for t, v in chans.items()}, ev,
                   {**first.schemas, **parts[-1].schemas}, bool(bad), bad[0].error if bad else None,
                   first.metadata, {t: np.concatenate(v) for t, v in times.items()}, other, first.attachments,
                   {**first.encodings, **parts[-1].encodings}, {**first.schema_texts, **parts[-1].schema_texts},
                   first.header)
