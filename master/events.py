"""The master core's typed events (logged on ``/events`` under ``kind``; see common.proto.events)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from common.proto.events import Event


@dataclass(frozen=True)
class OperatorStart(Event):
    """The link came up for the first time at ``tick``: the simulated operator's time origin."""

    KIND: ClassVar[str] = "operator_start"
    tick: int


@dataclass(frozen=True)
class Forecast(Event):
    """``stale``: no valid RTT sample for the policy's ``max_age_s``, so the table's fallback gains are
    used (logged as ``forecast_stale``); else valid samples again (``forecast_fresh``)."""

    KIND_FIELD: ClassVar[str] = "stale"
    stale: bool
    last_sample_age_ms: float | None
    forecast_oneway_ms: float

    @property
    def kind(self) -> str:
        return "forecast_stale" if self.stale else "forecast_fresh"


@dataclass(frozen=True)
class GainsChanged(Event):
    """The policy retargeted (``reason``): b (N s/m) and sigma (1/s) now ramp towards these."""

    KIND: ClassVar[str] = "gains"
    b_target: float
    sigma_target: float
    reason: str
    forecast_oneway_ms: float


@dataclass(frozen=True)
class ObserverTrip(Event):
    """The passivity observer saw the incoming direction generate more than ``observer_trip_j``."""

    KIND: ClassVar[str] = "observer"
    generated_j: float
    balance_j: float
