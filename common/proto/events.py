"""Typed events of the link, the peer port and the cores, in the manner of aioquic's ``quic/events.py``.

Each event is a frozen dataclass with a ``kind`` (the name it is logged under on ``/events`` and shown on
stderr) and ``fields()``: the JSON-able fields the log stores. The log format is unchanged from the
``(kind, dict)`` pairs these replace: ``kind`` and the field names are the same.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class Event:
    """Base class. Subclasses set ``KIND`` (or override :attr:`kind`)."""

    KIND: ClassVar[str] = ""

    @property
    def kind(self) -> str:
        return self.KIND

    def fields(self) -> dict:
        """The fields as logged (name -> JSON-able value)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


# -- link (common.proto.link) ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Refused(Event):
    """A rate-limited summary of refused datagrams of one group (``auth_fail``, ``replay``,
    ``second_peer``, ``foreign_session``): ``counts`` per reason, their ``total``, ``since_ms`` since the
    group's previous summary (None: the first), and group-specific ``details`` (e.g. the epochs)."""

    group: str
    counts: dict
    total: int
    since_ms: float | None
    details: dict = dataclasses.field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.group

    def fields(self) -> dict:
        return {"counts": self.counts, "total": self.total, "since_ms": self.since_ms, **self.details}


@dataclass(frozen=True)
class PeerEpoch(Event):
    """A new peer incarnation proved itself fresh (it echoed ``ours``); ``previous`` is retired."""

    KIND: ClassVar[str] = "peer_epoch"
    epoch: str | None
    previous: str | None
    ours: str | None


# -- peer port (common.proto.peer) ----------------------------------------------------------------------
@dataclass(frozen=True)
class Stall(Event):
    """Our own loop stalled for ``gap_ms`` (> ``timeout_ms``): safe, then only post-stall packets."""

    KIND: ClassVar[str] = "stall"
    gap_ms: float
    timeout_ms: float


@dataclass(frozen=True)
class PeerBye(Event):
    """The peer said BYE (packet ``seq``): safe now, not after the watchdog."""

    KIND: ClassVar[str] = "peer_bye"
    seq: int


@dataclass(frozen=True)
class Transition(Event):
    """The watchdog's transition of this side's port: ``safe`` (no valid packet younger than the timeout;
    ``peer_seq`` the packet last held) or ``resume`` (live packets again; ``peer_seq`` the one now held)."""

    what: str  # "safe" or "resume"
    side: str
    peer_seq: int

    @property
    def kind(self) -> str:
        return self.what

    def fields(self) -> dict:
        return {"side": self.side, "peer_seq": self.peer_seq}


def transition(kind: str | None, side: str, peer_seq: int) -> Transition | None:
    """The event of a receiver step's transition (``RxSample.event``; None: none)."""
    return None if kind is None else Transition(kind, side, peer_seq)
