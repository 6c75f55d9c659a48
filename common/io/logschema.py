"""The daemons' MCAP channels: every logged field is declared here once (name, ROS 2 type, unit, meaning).

To add a field, add one ``F(...)`` line to its topic below, and put the value at the same place in the row
the code writes (the cores' state tuples are in table order; ``row(topic, **kw)`` builds a tuple by name for
code that is not on the hot path). Readers decode any layout from the schema stored in the file, so older
logs stay readable, and ``LEGACY`` maps names older files used (``F`` -> ``f``).

Rules the ecosystem enforces (``mcap_ros2``, Foxglove): names match ``^[a-z][a-z0-9_]*$`` without ``__``
or a trailing ``_``; types are ROS 2 primitives. Each schema is written as ``ros2msg`` text with the unit and
meaning of each field as a trailing comment, so Foxglove's schema view and ``mcap info`` users see them.
``tests/common/io/test_logschema.py`` checks all of it.

Time: ``t_ns`` in every message is the writer's **monotonic** clock (what the control loop runs on and the
packets carry); the MCAP ``log_time`` of every message is the **wall clock** (UTC ns since the epoch), so
Foxglove and ``teleop log info`` show real dates. ``/net/clock`` logs this host's estimate of the peer's
monotonic clock, so two hosts' logs can be put on one time axis (``teleop log metrics``).
"""

from __future__ import annotations

import re
from typing import NamedTuple

from common.io.mcaplog import LEGACY_NAMES, Channel, McapLog
from common.wire.packet import REASONS

ROS2_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


class F(NamedTuple):
    """One field of a logged topic.

    Attributes
    ----------
    name : str
        ROS 2-valid name.
    type : str
        ROS 2 primitive type.
    unit : str
        Its unit ("" = dimensionless or a count).
    doc : str
        One line of meaning.
    axis : bool
        One value per axis: a multi-DOF daemon (``control.dof = n > 1``) logs it as the fixed array
        ``type[n]`` (Foxglove plots ``x[0]``, ``x[1]``...); a 1-DOF one as the scalar ``type``.
    """

    name: str
    type: str
    unit: str = ""
    doc: str = ""
    axis: bool = False


class Topic(NamedTuple):
    """One logged topic: its message type and fields.

    Attributes
    ----------
    schema : str
        ROS 2 message type name, ``package/msg/Type``.
    fields : tuple of F
        The fields in row order.
    doc : str
        When a message is written.
    """
    schema: str  # ROS 2 message type name, package/msg/Type
    fields: tuple[F, ...]
    doc: str = ""


_STATE = (
    F("t_ns", "uint64", "ns", "tick time, this host's monotonic clock"),
    F("seq", "uint64", "", "sequence number of the packet sent this tick"),
    F("peer_seq", "uint64", "", "newest peer packet held this tick (0 before the first)"),
    F("peer_send_ns", "uint64", "ns", "its send stamp, the peer's monotonic clock (0 before the first)"),
    F("x", "float64", "m", "position of this side's plant", True),
    F("xdot", "float64", "m/s", "velocity of this side's plant", True),
    F("f", "float64", "N", "force the plant sees from the channel (master: reflected; slave: PD force)", True),
    F("wave_out", "float64", "sqrt(W)", "wave sent this tick (master u, slave v), eq. (1)", True),
    F("wave_in", "float64", "sqrt(W)", "wave in the held packet", True),
    F("wave_used", "float64", "sqrt(W)", "wave applied after eq. (5) (0 in the safe state)", True),
    F("int_out", "float64", "sqrt(W) s", "running integral of the wave sent", True),
    F("int_in", "float64", "sqrt(W) s", "running integral in the held packet", True),
    F("int_used", "float64", "sqrt(W) s", "running integral of the wave used", True),
    F("delta", "float64", "sqrt(W) s", "integral mismatch Delta, eq. (5)", True),
    F("sigma", "float64", "1/s", "energy-balance gain in force"),
)

TOPICS: dict[str, Topic] = {
    "/master/state": Topic("waveteleop/msg/MasterState", (
        *_STATE,
        F("f_h", "float64", "N", "operator force", True),
        F("flags", "uint32", "", "packet flags sent (bit 0 SAFE)"),
        F("has_peer", "uint8", "", "1: a live peer packet was used this tick"),
        F("b", "float64", "N s/m", "wave impedance in force (the gain schedule's, ramped; x the axis' b scale)", True),
        F("balance", "float64", "J", "passivity observer of the incoming direction: energy sent - used", True),
    ), "one row per master tick"),
    "/slave/state": Topic("waveteleop/msg/SlaveState", (
        *_STATE,
        F("f_env", "float64", "N", "environment (wall) force on the slave", True),
        F("flags", "uint32", "", "packet flags sent (bit 0 SAFE)"),
        F("has_peer", "uint8", "", "1: a live peer packet was used this tick"),
        F("safe", "uint8", "", "1: watchdog safe state"),
        F("b", "float64", "N s/m", "wave impedance of the held packet (the slave decodes with it)", True),
        F("balance", "float64", "J", "passivity observer of the incoming direction: energy sent - used", True),
    ), "one row per slave tick"),
    "/master/delay": Topic("waveteleop/msg/Delay", (
        F("t_ns", "uint64", "ns", "monotonic time of the sample"),
        F("rtt_ms", "float64", "ms", "newest RTT sample fed to the predictor (NaN: lost)"),
        F("inband_rtt_ms", "float64", "ms", "RTT measured by the packets' echo fields"),
        F("forecast_oneway_ms", "float64", "ms", "forecast one-way delay the scheduler uses"),
        F("sigma_target", "float64", "1/s", "sigma the table gives for the forecast"),
        F("sigma", "float64", "1/s", "sigma in force (rate-limited towards the target)"),
        F("b_target", "float64", "N s/m", "wave impedance the table gives for the forecast"),
        F("b", "float64", "N s/m", "wave impedance in force (ramped in log b towards the target)"),
        F("stale", "uint8", "", "1: no fresh forecast (the table's fallback gains are used)"),
    ), "one row per RTT sample"),
    "/probe/rtt": Topic("waveteleop/msg/ProbeRtt", (
        F("t_ns", "uint64", "ns", "monotonic time the result arrived"),
        F("seq", "uint64", "", "probe sequence number"),
        F("rtt_ms", "float64", "ms", "round-trip time (NaN: lost)"),
    ), "UDP/ICMP probe results"),
    "/loop/timing": Topic("waveteleop/msg/LoopTiming", (
        F("t_ns", "uint64", "ns", "monotonic time"),
        F("ticks", "uint64", "", "ticks run so far"),
        F("overruns", "uint64", "", "deadlines skipped"),
        F("p50_us", "float64", "us", "median tick lateness"),
        F("p99_us", "float64", "us", "99th percentile tick lateness"),
        F("max_us", "float64", "us", "largest tick lateness"),
        F("mean_us", "float64", "us", "mean tick lateness"),
        F("late", "uint64", "", "ticks late by more than a period"),
    ), "every stats_every ticks"),
    "/net/counters": Topic("waveteleop/msg/NetCounters", (
        F("t_ns", "uint64", "ns", "monotonic time"),
        F("rx_ok", "uint64", "", "packets accepted"),
        F("tx", "uint64", "", "packets sent"),
        *(F(r, "uint64", "", f"packets refused: {r}") for r in REASONS),
        F("log_dropped", "uint64", "", "log records dropped (writer queue full)"),
    ), "every stats_every ticks; counters are totals since start"),
    "/net/clock": Topic("waveteleop/msg/ClockOffset", (
        F("t_ns", "uint64", "ns", "monotonic time of the estimate"),
        F("wall_ns", "uint64", "ns", "this host's wall clock (UTC since the epoch) at t_ns"),
        F("offset_ns", "int64", "ns", "peer monotonic clock minus ours (NTP on-wire, min-RTT sample)"),
        F("rtt_ns", "int64", "ns", "round trip of the sample the offset comes from"),
        F("uncertainty_ns", "int64", "ns", "half that RTT: the offset's error bound"),
        F("valid", "uint8", "", "1: an estimate exists"),
    ), "this host's estimate of the peer's clock, every stats_every ticks"),
}
# /events is the JSON channel McapLog always has (kind + free fields).

# Names older files used -> today's name (readers accept both; see mcaplog.read_log; row() too).
LEGACY: dict[str, str] = LEGACY_NAMES

LOOP_TIMING = "/loop/timing"
NET_COUNTERS = "/net/counters"
NET_CLOCK = "/net/clock"

# topic -> (schema name, [(field, ros2 type)]): the form McapLog.channel takes
SCHEMAS: dict[str, tuple[str, list[tuple[str, str]]]] = {
    t: (tp.schema, [(f.name, f.type) for f in tp.fields]) for t, tp in TOPICS.items()}
UNITS: dict[str, dict[str, str]] = {t: {f.name: f.unit for f in tp.fields} for t, tp in TOPICS.items()}


def fields(topic: str, dof: int = 1) -> list[tuple[str, str]]:
    """A topic's fields.

    Parameters
    ----------
    topic : str
        One of :data:`TOPICS`.
    dof : int
        The daemon's number of axes: with ``dof > 1`` the per-axis fields are ``type[dof]`` arrays.

    Returns
    -------
    list of (str, str)
        ``(name, ros2 type)`` in row order.
    """
    if dof == 1:
        return SCHEMAS[topic][1]
    return [(f.name, f"{f.type}[{dof}]" if f.axis else f.type) for f in TOPICS[topic].fields]


def unit(topic: str, name: str) -> str:
    """The unit of a topic's field (legacy names too).

    Parameters
    ----------
    topic : str
        The topic.
    name : str
        The field's name (today's or a legacy one).

    Returns
    -------
    str
        The unit; "" if unknown or dimensionless.
    """
    return UNITS.get(topic, {}).get(LEGACY.get(name, name), "")


def ros2msg(topic: str, dof: int = 1) -> str:
    """A topic's schema text: one ``type name  # [unit] meaning`` line per field.

    Parameters
    ----------
    topic : str
        One of :data:`TOPICS`.
    dof : int
        The number of axes (per-axis fields become ``type[dof]`` when > 1).

    Returns
    -------
    str
    """
    lines = []
    for f, (_, typ) in zip(TOPICS[topic].fields, fields(topic, dof)):
        note = " ".join(x for x in (f"[{f.unit}]" if f.unit else "", f.doc) if x)
        lines.append(f"{typ} {f.name}" + (f"  # {note}" if note else ""))
    return "\n".join(lines) + "\n"


def open_channels(log: McapLog, topics: list[str] | None = None, dof: int = 1) -> dict[str, Channel]:
    """Register topics on a log with their schema texts.

    Parameters
    ----------
    log : McapLog
        The log.
    topics : list of str, optional
        The topics (default: all).
    dof : int
        The daemon's number of axes (the state topics' per-axis fields are arrays when > 1).

    Returns
    -------
    dict of str to Channel
        Topic -> channel.
    """
    return {t: log.channel(t, SCHEMAS[t][0], fields(t, dof), text=ros2msg(t, dof))
            for t in (topics or list(SCHEMAS))}


def row(topic: str, **values: float) -> tuple:
    """A row built by field name, for code that is not on the hot path.

    Parameters
    ----------
    topic : str
        The topic.
    **values
        Field values by name (legacy names accepted); missing fields are 0.

    Returns
    -------
    tuple
        The values in table order.

    Raises
    ------
    KeyError
        An unknown field name.
    """
    values = {LEGACY.get(k, k): v for k, v in values.items()}
    names = [n for n, _ in SCHEMAS[topic][1]]
    unknown = set(values) - set(names)
    if unknown:
        raise KeyError(f"{topic}: unknown fields {sorted(unknown)}")
    return tuple(values.get(n, 0) for n in names)


_PYTYPE = {"float64": float, "float32": float, "string": str, "bool": bool}


def row_type(topic: str, name: str) -> type:
    """A NamedTuple class whose fields are a topic's, in table order, generated from :data:`TOPICS`, so a row
    built by name cannot drift from the schema it is logged under (``tests/common/io`` checks it).

    Parameters
    ----------
    topic : str
        The topic.
    name : str
        The class name.

    Returns
    -------
    type
        The NamedTuple class (float fields for float types, int for the others).
    """
    return NamedTuple(name, [(f.name, _PYTYPE.get(f.type, int)) for f in TOPICS[topic].fields])


# The typed rows the cores and daemons build (they are tuples, so ``McapLog.write`` takes them as they are).
MasterState = row_type("/master/state", "MasterState")
SlaveState = row_type("/slave/state", "SlaveState")
DelayRow = row_type("/master/delay", "DelayRow")
ProbeRttRow = row_type("/probe/rtt", "ProbeRttRow")


def rows_array(rows: list):
    """Typed rows (one row type) as a numpy record array with their field names, e.g. ``a["sigma"]``; a per-axis
    field (an array in each row, ``dof > 1``) becomes a ``(rows, dof)`` column.

    Parameters
    ----------
    rows : list of NamedTuple
        The rows (not empty).

    Returns
    -------
    numpy.recarray
    """
    import numpy as np

    if not rows:
        raise ValueError("no rows")
    first = rows[0]
    dt = []
    for name, v in zip(type(first)._fields, first):
        a = np.asarray(v)
        kind = np.float64 if a.dtype.kind == "f" else (np.uint64 if a.dtype.kind == "u" else np.int64)
        dt.append((name, kind, a.shape) if a.ndim else (name, kind))
    return np.array([tuple(r) for r in rows], dtype=dt).view(np.recarray)


def counters_row(t_ns: int, counters: dict[str, int], log_dropped: int = 0) -> tuple:
    """A ``/net/counters`` row from ``Link.counters.as_dict()`` (``ok`` -> rx_ok).

    Parameters
    ----------
    t_ns : int
        Its time (ns, monotonic clock).
    counters : dict of str to int
        The link's counters.
    log_dropped : int
        Log records dropped so far.

    Returns
    -------
    tuple
    """
    c = dict(counters)
    c["rx_ok"] = c.pop("ok", 0)
    names = [n for n, _ in SCHEMAS[NET_COUNTERS][1]]
    c = {k: v for k, v in c.items() if k in names}
    return row(NET_COUNTERS, **c, t_ns=t_ns, log_dropped=log_dropped)


def timing_row(t_ns: int, stats) -> tuple:
    """A ``/loop/timing`` row from ``rtloop.Ticker.stats()``.

    Parameters
    ----------
    t_ns : int
        Its time (ns, monotonic clock).
    stats : LoopStats
        The loop's statistics (lateness in us).

    Returns
    -------
    tuple
    """
    return row(LOOP_TIMING, t_ns=t_ns, ticks=stats.ticks, overruns=stats.overruns, p50_us=stats.p50_us,
               p99_us=stats.p99_us, max_us=stats.max_us, mean_us=stats.mean_us, late=stats.late)


def clock_row(t_ns: int, wall_ns: int, clock) -> tuple:
    """A ``/net/clock`` row from a clock estimate.

    Parameters
    ----------
    t_ns : int
        Its time (ns, monotonic clock).
    wall_ns : int
        The wall clock at ``t_ns`` (UTC ns since the epoch).
    clock : ClockSync
        The estimate of the peer's clock (offsets 0 while not valid).

    Returns
    -------
    tuple
    """
    ok = bool(clock.valid)
    return row(NET_CLOCK, t_ns=t_ns, wall_ns=wall_ns, offset_ns=int(clock.offset_ns) if ok else 0,
               rtt_ns=int(clock.rtt_ns) if ok else 0, uncertainty_ns=int(clock.uncertainty_ns) if ok else 0,
               valid=int(ok))
