"""common.proto.events: each typed event logs under the kind and with exactly the field names of the
``(kind, dict)`` pairs it replaced (the log format is unchanged), through a real MCAP log too."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from common.io.mcaplog import McapLog, read_log
from common.proto import events
from common.proto.events import DeviceLost, Event, PeerBye, PeerEpoch, Refused, Stall, Transition, transition

# event -> (kind, fields) exactly as the link, the peer port and the cores logged them before
# (common/proto/link.py, common/proto/peer.py, master/core.py, slave/core.py at fba6fc8)
OLD_FORMAT = [
    (PeerEpoch("00000000000000aa", None, "00000000000000bb"), "peer_epoch",
     {"epoch": "00000000000000aa", "previous": None, "ours": "00000000000000bb"}),
    (Refused("auth_fail", {"bad_tag": 3, "magic": 1}, 4, None), "auth_fail",
     {"counts": {"bad_tag": 3, "magic": 1}, "total": 4, "since_ms": None}),
    (Refused("foreign_session", {"unproven": 9}, 9, 1000.0, {"peer_epoch": "ab", "echoes": "cd"}), "foreign_session",
     {"counts": {"unproven": 9}, "total": 9, "since_ms": 1000.0, "peer_epoch": "ab", "echoes": "cd"}),
    (Stall(300.0, 100.0), "stall", {"gap_ms": 300.0, "timeout_ms": 100.0}),
    (PeerBye(41), "peer_bye", {"seq": 41}),
    (Transition("safe", "slave", 12), "safe", {"side": "slave", "peer_seq": 12}),
    (Transition("resume", "master", 13), "resume", {"side": "master", "peer_seq": 13}),
    # new with the plant interface (issue 12)
    (DeviceLost("slave", True, 101.5), "device_lost", {"side": "slave", "age_ms": 101.5}),
    (DeviceLost("master", False, 0.5), "device_back", {"side": "master", "age_ms": 0.5}),
]


@pytest.mark.parametrize("ev, kind, fields", OLD_FORMAT, ids=lambda x: x if isinstance(x, str) else "")
def test_kind_and_fields_are_the_old_log_format(ev, kind, fields):
    assert ev.kind == kind and ev.fields() == fields


def test_every_event_of_the_module_is_in_the_table():
    mine = {c for _, c in inspect.getmembers(events, inspect.isclass) if issubclass(c, Event) and c is not Event
            and c.__module__ == events.__name__}
    assert mine == {type(ev) for ev, _, _ in OLD_FORMAT}


def test_events_are_frozen_and_transition_maps_a_receiver_step():
    with pytest.raises(dataclasses.FrozenInstanceError):
        PeerBye(1).seq = 2
    assert transition(None, "slave", 3) is None
    assert transition("safe", "slave", 3) == Transition("safe", "slave", 3)


def test_logged_as_before(tmp_path):
    """What the daemon's loop does with each event (``log.event(now, ev.kind, **ev.fields())``)."""
    path = tmp_path / "e.mcap"
    with McapLog(path) as log:
        for i, (ev, _, _) in enumerate(OLD_FORMAT):
            log.event(i, ev.kind, **ev.fields())
    got = read_log(path).events
    assert [e["kind"] for e in got] == [k for _, k, _ in OLD_FORMAT]
    for e, (_, _, fields) in zip(got, OLD_FORMAT, strict=True):
        assert {k: v for k, v in e.items() if k not in ("kind", "t_ns")} == fields
