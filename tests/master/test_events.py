"""master.events: the master core's typed events log under the kind and with exactly the field names of
the ``(kind, dict)`` pairs they replaced (master/core.py at fba6fc8), and the core emits them."""

from __future__ import annotations

import inspect

import pytest

from common.proto.link import Link
from master import events
from master.core import MasterCore, MasterParams
from master.events import Forecast, GainsChanged, ObserverTrip, OperatorStart
from master.policy import GainPolicy, PolicyParams

OLD_FORMAT = [
    (OperatorStart(120), "operator_start", {"tick": 120}),
    (Forecast(True, 1010.0, 75.0), "forecast_stale", {"last_sample_age_ms": 1010.0, "forecast_oneway_ms": 75.0}),
    (Forecast(False, None, 20.0), "forecast_fresh", {"last_sample_age_ms": None, "forecast_oneway_ms": 20.0}),
    (GainsChanged(4.0, 1.0, "b target 10 -> 4", 450.0), "gains",
     {"b_target": 4.0, "sigma_target": 1.0, "reason": "b target 10 -> 4", "forecast_oneway_ms": 450.0}),
    (ObserverTrip(0.07, -0.07), "observer", {"generated_j": 0.07, "balance_j": -0.07}),
]


@pytest.mark.parametrize("ev, kind, fields", OLD_FORMAT, ids=lambda x: x if isinstance(x, str) else "")
def test_kind_and_fields_are_the_old_log_format(ev, kind, fields):
    assert ev.kind == kind and ev.fields() == fields


def test_every_event_of_the_module_is_in_the_table():
    mine = {c for _, c in inspect.getmembers(events, inspect.isclass) if c.__module__ == events.__name__}
    assert mine == {type(ev) for ev, _, _ in OLD_FORMAT}


def test_the_core_starts_the_operator_when_the_first_packet_arrives():
    from slave.core import SlaveCore, SlaveParams

    m = MasterCore(MasterParams(), Link(7, None, "master", insecure=True), GainPolicy(None, PolicyParams(mode="fixed")))
    s = SlaveCore(SlaveParams(), Link(7, None, "slave", insecure=True))
    kinds, back = [], None
    for k in range(30):
        now = k * 1_000_000
        if back is not None:
            m.receive(back, now)
        out = m.tick(k, now)
        kinds += [(e.kind, e.fields()) for e in out.events]
        s.receive(out.datagram, now)
        back = s.tick(k, now).datagram if k >= 9 else None  # the slave is heard from tick 10 on
    assert ("operator_start", {"tick": 10}) in kinds and m.k0 == 10
