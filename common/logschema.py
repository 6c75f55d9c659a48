"""The daemons' MCAP channels, in one table so master, slave, demo and ``teleop log`` agree.

Each entry: topic -> (ros2msg schema name, [(field, ros2 type), ...]). To add a field, add it to the table
(the reader decodes any layout from the schema stored in the file, so older logs stay readable).
``open_channels(log)`` registers them all on an ``McapLog`` and returns topic -> Channel; ``log.write(ch,
t_ns, values)`` takes values in the table's order (``row(topic, **kw)`` builds that tuple by name, for
code that is not on the hot path).

Units: times ns on the writer's monotonic clock, positions m, velocities m/s, forces N, waves sqrt(W),
delays ms, loop periods us.
"""

from __future__ import annotations

from common.mcaplog import Channel, McapLog

_STATE = [
    ("t_ns", "uint64"), ("seq", "uint64"), ("peer_seq", "uint64"), ("peer_send_ns", "uint64"),
    ("x", "float64"), ("xdot", "float64"), ("F", "float64"),
    ("wave_out", "float64"), ("wave_in", "float64"), ("wave_used", "float64"),
    ("int_out", "float64"), ("int_in", "float64"), ("int_used", "float64"),
    ("delta", "float64"), ("sigma", "float64"),
]

SCHEMAS: dict[str, tuple[str, list[tuple[str, str]]]] = {
    # per tick. peer_seq/peer_send_ns: the newest peer packet held this tick (0 before the first one);
    # F: the force the side's plant sees from the channel (master: reflected force; slave: PD force).
    "/master/state": ("waveteleop/msg/MasterState", [*_STATE, ("F_h", "float64"), ("flags", "uint32"),
                                                     ("has_peer", "uint8")]),
    "/slave/state": ("waveteleop/msg/SlaveState", [*_STATE, ("F_env", "float64"), ("flags", "uint32"),
                                                   ("has_peer", "uint8"), ("safe", "uint8")]),
    "/master/delay": ("waveteleop/msg/Delay", [
        ("t_ns", "uint64"), ("rtt_ms", "float64"), ("inband_rtt_ms", "float64"),
        ("forecast_oneway_ms", "float64"), ("sigma_target", "float64"), ("sigma", "float64")]),
    "/probe/rtt": ("waveteleop/msg/ProbeRtt", [("t_ns", "uint64"), ("seq", "uint64"), ("rtt_ms", "float64")]),
    "/loop/timing": ("waveteleop/msg/LoopTiming", [
        ("t_ns", "uint64"), ("ticks", "uint64"), ("overruns", "uint64"),
        ("p50_us", "float64"), ("p99_us", "float64"), ("max_us", "float64"), ("mean_us", "float64"),
        ("late", "uint64")]),
    "/net/counters": ("waveteleop/msg/NetCounters", [
        ("t_ns", "uint64"), ("rx_ok", "uint64"), ("tx", "uint64"),
        ("length", "uint64"), ("magic", "uint64"), ("version", "uint64"), ("reserved", "uint64"),
        ("bad_tag", "uint64"), ("session", "uint64"), ("direction", "uint64"), ("non_finite", "uint64"),
        ("duplicate", "uint64"), ("too_old", "uint64"), ("stale", "uint64"), ("log_dropped", "uint64")]),
}
# /events is the JSON channel McapLog always has (kind + free fields).

LOOP_TIMING = "/loop/timing"
NET_COUNTERS = "/net/counters"


def fields(topic: str) -> list[tuple[str, str]]:
    return SCHEMAS[topic][1]


def open_channels(log: McapLog, topics: list[str] | None = None) -> dict[str, Channel]:
    """Register ``topics`` (default: all) on ``log``; returns topic -> Channel."""
    return {t: log.channel(t, SCHEMAS[t][0], SCHEMAS[t][1]) for t in (topics or list(SCHEMAS))}


def row(topic: str, **values: float) -> tuple:
    """Values by field name -> tuple in table order; unknown names raise, missing ones are 0."""
    names = [n for n, _ in SCHEMAS[topic][1]]
    unknown = set(values) - set(names)
    if unknown:
        raise KeyError(f"{topic}: unknown fields {sorted(unknown)}")
    return tuple(values.get(n, 0) for n in names)


def counters_row(t_ns: int, counters: dict[str, int], log_dropped: int = 0) -> tuple:
    """A ``/net/counters`` row from ``Link.counters.as_dict()`` (``ok`` -> rx_ok)."""
    c = dict(counters)
    c["rx_ok"] = c.pop("ok", 0)
    names = [n for n, _ in SCHEMAS[NET_COUNTERS][1]]
    c = {k: v for k, v in c.items() if k in names}
    return row(NET_COUNTERS, **c, t_ns=t_ns, log_dropped=log_dropped)


def timing_row(t_ns: int, stats) -> tuple:
    """A ``/loop/timing`` row from ``rtloop.Ticker.stats()`` (a ``LoopStats``)."""
    return row(LOOP_TIMING, t_ns=t_ns, ticks=stats.ticks, overruns=stats.overruns, p50_us=stats.p50_us,
               p99_us=stats.p99_us, max_us=stats.max_us, mean_us=stats.mean_us, late=stats.late)
