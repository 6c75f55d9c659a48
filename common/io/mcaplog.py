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


def cdr_layout(fields: list[tuple[str, str]]) -> tuple[str, list[int], int]:
    """The CDR v1 layout of a flat message of numeric fields.

    Parameters
    ----------
    fields : list of (str, str)
        ``(name, ros2 type)`` in message order; types from :data:`TYPES`.

    Returns
    -------
    fmt : str
        ``struct`` format of the payload after the 4-byte encapsulation header (alignment padding
        included).
    offsets : list of int
        Byte offset of each field in that payload.
    size : int
        Payload size (bytes).

    Raises
    ------
    ValueError
        An unsupported type.
    """
    fmt, offs, off = "<", [], 0
    for name, typ in fields:
        if typ not in TYPES:
            raise ValueError(f"field {name}: unsupported type {typ!r} (one of {', '.join(TYPES)})")
        code, size, _ = TYPES[typ]
        pad = (-off) % size
        fmt += "x" * pad + code
        off += pad
        offs.append(off)
        off += size
    return fmt, offs, off


def ros2msg_text(fields: list[tuple[str, str]]) -> str:
    """The ros2msg schema text of flat fields, one ``type name`` line each.

    Parameters
    ----------
    fields : list of (str, str)
        ``(name, ros2 type)``.

    Returns
    -------
    str
    """
    return "".join(f"{typ} {name}\n" for name, typ in fields)


def parse_ros2msg(text: str) -> list[tuple[str, str]]:
    """The fields of a flat ros2msg schema text (comments and blank lines skipped).

    Parameters
    ----------
    text : str
        The schema text.

    Returns
    -------
    list of (str, str)
        ``(name, ros2 type)`` in message order.
    """
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            typ, name = line.split()[:2]
            out.append((name, typ))
    return out


@dataclass(frozen=True)
class Channel:
    """A registered numeric channel (returned by ``McapLog.channel``).

    Attributes
    ----------
    id : int
        MCAP channel id.
    topic : str
        Its topic.
    schema_name : str
        ROS 2 message type name.
    fields : tuple of (str, str)
        ``(name, ros2 type)``.
    struct : struct.Struct
        The CDR encoder of a message.
    text : str
        The ros2msg schema text stored (default: built from ``fields``).
    """

    id: int
    topic: str
    schema_name: str
    fields: tuple[tuple[str, str], ...]
    struct: struct.Struct = field(repr=False, compare=False)
    text: str = field(default="", repr=False, compare=False)  # ros2msg schema text (default: from fields)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.fields)


_STOP = object()


class McapLog:
    """Bounded-queue MCAP writer with a logger thread. See the module docstring.

    Parameters
    ----------
    path : str or Path
        The file; an existing one is moved to ``NAME.N.mcap`` first (a log is never overwritten).
    profile : str
        The MCAP header's profile.
    flush_s : float
        Longest time between flushes (s): what a SIGKILL loses.
    queue_max : int
        Records queued at most; beyond it they are dropped and counted in ``dropped``.
    compression : str
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    chunk_size : int
        MCAP chunk size (bytes).
    library : str
        The MCAP header's library.
    keep : bool
        False: the caller already moved an old file aside.
    wall_offset_ns : int, optional
        The wall minus monotonic offset to stamp with (default: measured now).

    ``common.io.logproc.LogProcess`` runs one of these in a child process.
    """

    def __init__(self, path: str | Path, profile: str = "", *, flush_s: float = 0.1, queue_max: int = 100_000,
                 compression: str = "zstd", chunk_size: int = 1 << 20, library: str = "waveteleop",
                 keep: bool = True, wall_offset_ns: int | None = None):
        from mcap.writer import CompressionType, Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression must be one of {sorted(comp)}")
        self.path = Path(path)
        # never overwrite a log: the old one moves to NAME.N.mcap (keep=False: the caller did it already)
        self.kept = keep_existing(self.path) if keep else None
        self._fh = open(self.path, "wb")  # noqa: SIM115 -- owned until close()
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=comp[compression])
        self._w.start(profile=profile, library=library)
        # log_time = t_ns (monotonic) + this: the wall clock, measured once so log_time keeps t_ns's order
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns() if wall_offset_ns is None else wall_offset_ns
        self._w.add_metadata("clock", {"log_time": "wall clock, UTC ns since the epoch",
                                       "t_ns": "monotonic clock of this host, ns",
                                       "wall_minus_monotonic_ns": str(self.wall_offset_ns),
                                       "host": socket.gethostname(), "pid": str(os.getpid())})
        self._w.flush()  # the header is on disk even if we die before the first tick
        self._q: deque = deque()
        self._qmax = int(queue_max)
        self.flush_s = float(flush_s)
        self.dropped = 0  # records refused because the queue was full
        self.errors = 0  # records the logger thread could not encode (wrong arity, bad type)
        self.written = 0
        self.last_error: str | None = None
        self._channels: dict[str, Channel] = {}
        self._next_id = 0
        self._events: Channel | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="mcaplog", daemon=True)
        self._thread.start()
        self._events = self._register(EVENTS_TOPIC, "waveteleop.Event", (), json_channel=True)

    # -- producer side (control loop) -------------------------------------------------------------------
    def channel(self, topic: str, schema_name: str, fields: list[tuple[str, str]] | tuple,
                text: str | None = None) -> Channel:
        """Register a CDR channel of numeric fields; the same topic gives the same channel.

        Parameters
        ----------
        topic : str
            The topic.
        schema_name : str
            ROS 2 message type name (``package/msg/Type``).
        fields : list or tuple of (str, str)
            ``(name, ros2 type)`` in message order.
        text : str, optional
            The ros2msg schema text to store (e.g. with unit comments); default built from ``fields``.

        Returns
        -------
        Channel

        Raises
        ------
        ValueError
            The topic is registered with other fields, ``text`` does not match them, or a type is unsupported.
        RuntimeError
            The log is closed.
        """
        fields = tuple((str(n), str(t)) for n, t in fields)
        old = self._channels.get(topic)
        if old is not None:
            if old.fields != fields:
                raise ValueError(f"{topic}: already registered with other fields")
            return old
        return self._register(topic, schema_name, fields, text=text or "")

    def _register(self, topic: str, schema_name: str, fields: tuple, json_channel: bool = False,
                  text: str = "") -> Channel:
        if self._closed:
            raise RuntimeError("log is closed")
        fmt, _, _ = cdr_layout(list(fields)) if fields else ("<", [], 0)
        if text and parse_ros2msg(text) != list(fields):
            raise ValueError(f"{topic}: schema text does not match the fields")
        ch = Channel(self._next_id, topic, schema_name, fields, struct.Struct(fmt), text)
        self._next_id += 1
        self._channels[topic] = ch
        self._q.append(("reg", ch, json_channel))  # never dropped
        return ch

    def write(self, ch: Channel, t_ns: int, values: tuple) -> bool:
        """Queue one message.

        Parameters
        ----------
        ch : Channel
            Its channel.
        t_ns : int
            Its time (ns, the writer's monotonic clock; the log time is the wall clock at that instant).
        values : tuple
            The values in field order (a typed row is a tuple).

        Returns
        -------
        bool
            False if dropped (queue full or log closed).
        """
        if len(self._q) >= self._qmax or self._closed:
            self.dropped += 1
            return False
        self._q.append((ch, t_ns, values))
        return True

    def event(self, t_ns: int, kind: str, **fields: Any) -> bool:
        """Queue a JSON event on ``/events``.

        Parameters
        ----------
        t_ns : int
            Its time (ns, monotonic clock).
        kind : str
            The event's kind.
        **fields
            Its fields (JSON-serialisable).

        Returns
        -------
        bool
            False if dropped.
        """
        if len(self._q) >= self._qmax or self._closed:
            self.dropped += 1
            return False
        self._q.append((self._events, t_ns, (kind, fields)))
        return True

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        """Queue an MCAP metadata record (e.g. the run's config).

        Parameters
        ----------
        name : str
            The record's name.
        data : dict
            Its entries (values stringified).
        """
        self._q.append(("meta", name, {str(k): str(v) for k, v in data.items()}))

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """Queue an MCAP attachment (e.g. the σ table JSON the run used, the effective config).

        Parameters
        ----------
        name : str
            The attachment's name.
        data : bytes
            Its content.
        media_type : str
            Its MIME type.
        """
        self._q.append(("att", name, media_type, bytes(data), time.time_ns()))

    @property
    def queued(self) -> int:
        return len(self._q)

    def close(self, timeout: float = 10.0) -> None:
        """Drain the queue, finish the file (summary, indexes) and close it. Idempotent.

        Parameters
        ----------
        timeout : float
            How long to wait for the logger thread (s).
        """
        if self._closed:
            return
        self._closed = True
        self._q.append(_STOP)
        self._thread.join(timeout)

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- logger thread ------------------------------------------------------------------------------------
    def _run(self) -> None:
        w, q = self._w, self._q
        ids: dict[int, int] = {}
        last_flush = time.monotonic()
        burst = 0
        try:
            while True:
                try:
                    item = q.popleft()
                except IndexError:
                    now = time.monotonic()
                    if now - last_flush >= self.flush_s:
                        w.flush()
                        last_flush = now
                    time.sleep(0.002)
                    continue
                if item is _STOP:
                    break
                head = item[0]
                if head == "reg":
                    _, ch, is_json = item
                    if is_json:
                        sid = w.register_schema(ch.schema_name, "jsonschema", EVENT_SCHEMA)
                        ids[ch.id] = w.register_channel(ch.topic, "json", sid)
                    else:
                        text = (ch.text or ros2msg_text(list(ch.fields))).encode()
                        sid = w.register_schema(ch.schema_name, "ros2msg", text)
                        ids[ch.id] = w.register_channel(ch.topic, "cdr", sid)
                    continue
                if head == "meta":
                    w.add_metadata(item[1], item[2])
                    continue
                if head == "att":
                    _, name, media, blob, t_wall = item
                    w.add_attachment(create_time=t_wall, log_time=t_wall, name=name, media_type=media, data=blob)
                    continue
                ch, t_ns, values = item
                try:
                    if ch is self._events:
                        kind, extra = values
                        data = json.dumps({"t_ns": t_ns, "kind": kind, **extra}, default=str).encode()
                    else:
                        data = CDR_HEADER + ch.struct.pack(*values)
                    lt = int(t_ns) + self.wall_offset_ns
                    w.add_message(ids[ch.id], log_time=lt, publish_time=lt, data=data)
                    self.written += 1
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
                if now - last_flush >= self.flush_s:
                    w.flush()
                    last_flush = now
            w.finish()
        except Exception as e:  # noqa: BLE001 -- disk full etc.: stop logging, keep the loop alive
            self.last_error = f"logger thread: {type(e).__name__}: {e}"
            self._closed = True
        finally:
            try:
                self._fh.close()
            except OSError:
                pass


# -- reading -----------------------------------------------------------------------------------------------
@dataclass
class LogData:
    """What ``read_log`` found: per-topic structured arrays, events, and whether the file was cut short.

    Attributes
    ----------
    path : Path
        The file read.
    channels : dict of str to ndarray
        Topic -> structured array of its messages (field names as in ``common.io.logschema``).
    events : list of dict
        The ``/events`` records: ``t_ns``, ``kind`` and the event's fields.
    schemas : dict of str to str
        Topic -> schema name.
    truncated : bool
        The file was cut short (no footer, or a broken last record).
    error : str or None
        What stopped the reading, if anything.
    metadata : dict of str to dict
        Metadata records by name.
    log_times : dict of str to ndarray
        Topic -> log time of each message (wall clock ns; monotonic in files from before the wall-clock
        change).
    other : dict of str to int
        Topic -> count of messages in encodings we do not decode.
    attachments : list of dict
        ``name``, ``media_type``, ``log_time``, ``data`` (bytes).
    encodings : dict of str to (str, str)
        Topic -> (message encoding, schema encoding).
    schema_texts : dict of str to str
        Topic -> schema text.
    header : dict of str to str
        The MCAP header's profile and library.
    """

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
    return np.dtype({"names": names, "formats": [TYPES[t][2] for _, t in fields],
                     "offsets": offs, "itemsize": size, "titles": titles})


def iter_records(path: str | Path):
    """The MCAP records of a file in file order, tolerating a broken end.

    Parameters
    ----------
    path : str or Path
        The file.

    Yields
    ------
    record
        Each ``mcap.records`` record; at a broken or truncated record ``("error", msg)``, and then stops.
    """
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        try:
            yield from StreamReader(fh, skip_magic=False).records
        except Exception as e:  # noqa: BLE001 -- truncated chunk, bad CRC, partial record
            yield ("error", f"{type(e).__name__}: {e}")


def keep_existing(path: Path) -> Path | None:
    """Move an existing file aside, so a restarted daemon writing to the same configured path never
    overwrites the last run's log.

    Parameters
    ----------
    path : Path
        The log about to be written.

    Returns
    -------
    Path or None
        The first free ``STEM.N.SUFFIX`` (N = 1, 2, ...) it was renamed to; None if there was no file.
    """
    if not path.exists() or path.is_dir():
        return None
    n = 1
    while True:
        cand = path.with_name(f"{path.stem}.{n}{path.suffix}")
        if not cand.exists():
            path.rename(cand)
            return cand
        n += 1


def recover(src: str | Path, out: str | Path) -> dict:
    """Copy every intact record of a log into a valid, indexed MCAP file that the standard readers open
    (``mcap.reader.make_reader``, Foxglove) -- e.g. a file cut off by SIGKILL: no summary, no footer, maybe
    a half-written last chunk.

    Parameters
    ----------
    src : str or Path
        The damaged log.
    out : str or Path
        The copy; must not exist (never overwritten).

    Returns
    -------
    dict
        ``source``, ``out``, counts of schemas, channels, messages, metadata and attachments copied,
        ``last_log_time_ns`` (the last message's log time, ns) and ``stopped_at`` (the error that ended the
        copy, or None).

    Raises
    ------
    common.errors.UserError
        A missing or non-MCAP ``src``, or an existing ``out``.
    """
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
    error = None
    last_log_time = None
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    tmp = out.with_name(out.name + ".part")
    with open(tmp, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        started = False
        for rec in iter_records(src):
            if isinstance(rec, tuple):
                error = rec[1]
                break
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
            "stopped_at": error}


def read_log(path: str | Path) -> LogData:
    """Read every message of an MCAP file we wrote (or any CDR/ros2msg + JSON file), tolerating truncation.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    LogData

    Raises
    ------
    common.errors.UserError
        Only if the file is missing or not MCAP at all.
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
    error = None
    finished = False
    for rec in iter_records(p):
        if isinstance(rec, tuple):
            error = rec[1]
            break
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
    truncated = error is not None or not finished
    if truncated and error is None:
        error = "file ends before the MCAP footer (writer did not finish)"
    return LogData(p, out, events, names, truncated, error, meta, ltimes, other, attachments, encs, texts, header)
