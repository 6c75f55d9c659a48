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
    """Base class. Subclasses set ``KIND``, or ``KIND_FIELD``: the field whose value is the kind (or decides
    it, where the subclass overrides :attr:`kind`), which is then not logged among the fields;
    ``SPREAD_FIELD`` names a dict field whose items are logged as fields of their own."""

    KIND: ClassVar[str] = ""
    KIND_FIELD: ClassVar[str] = ""
    SPREAD_FIELD: ClassVar[str] = ""

    @property
    def kind(self) -> str:
        return getattr(self, self.KIND_FIELD) if self.KIND_FIELD else self.KIND

    def fields(self) -> dict:
        """The fields as logged: field name -> JSON-able value, in field order (the ``KIND_FIELD`` left out,
        the ``SPREAD_FIELD``'s items in its place)."""
        out: dict = {}
        for f in dataclasses.fields(self):
            if f.name == self.SPREAD_FIELD:
                out.update(getattr(self, f.name))
            elif f.name != self.KIND_FIELD:
                out[f.name] = getattr(self, f.name)
        return out


# -- link (common.proto.link) ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Refused(Event):
    """A rate-limited summary of refused datagrams of one group; ``kind`` is the group; logged: counts, total,
    since_ms and the details.

    Parameters
    ----------
    group : str
        ``auth_fail``, ``replay``, ``second_peer`` or ``foreign_session``.
    counts : dict of str to int
        Refusals per reason since the group's previous summary.
    total : int
        Their sum.
    since_ms : float or None
        Time since the group's previous summary (ms; None: the first).
    details : dict
        Group-specific fields (e.g. the epochs), logged beside the others.
    """

    KIND_FIELD: ClassVar[str] = "group"
    SPREAD_FIELD: ClassVar[str] = "details"
    group: str
    counts: dict
    total: int
    since_ms: float | None
    details: dict = dataclasses.field(default_factory=dict)


@dataclass(frozen=True)
class PeerEpoch(Event):
    """A new peer incarnation proved itself fresh (it echoed ``ours``); ``previous`` is retired.

    Parameters
    ----------
    epoch : str or None
        The new peer epoch (16 hex digits).
    previous : str or None
        The peer epoch it replaces (None: the first).
    ours : str or None
        Our own epoch.
    """

    KIND: ClassVar[str] = "peer_epoch"
    epoch: str | None
    previous: str | None
    ours: str | None


# -- peer port (common.proto.peer) ----------------------------------------------------------------------
@dataclass(frozen=True)
class Stall(Event):
    """Our own loop stalled longer than the timeout: safe, then only post-stall packets.

    Parameters
    ----------
    gap_ms : float
        How long our ticks stopped (ms).
    timeout_ms : float
        The watchdog timeout it exceeded (ms).
    """

    KIND: ClassVar[str] = "stall"
    gap_ms: float
    timeout_ms: float


@dataclass(frozen=True)
class PeerBye(Event):
    """The peer said BYE: safe now, not after the watchdog.

    Parameters
    ----------
    seq : int
        Sequence number of the BYE packet.
    """

    KIND: ClassVar[str] = "peer_bye"
    seq: int


@dataclass(frozen=True)
class Transition(Event):
    """The watchdog's transition of this side's port; ``kind`` is ``what``, and the fields logged are side and
    peer_seq.

    Parameters
    ----------
    what : str
        ``safe`` (no valid packet younger than the timeout) or ``resume`` (live packets again).
    side : str
        ``master`` or ``slave``.
    peer_seq : int
        ``safe``: the packet last held; ``resume``: the one now held.
    """

    KIND_FIELD: ClassVar[str] = "what"
    what: str  # "safe" or "resume"
    side: str
    peer_seq: int


@dataclass(frozen=True)
class DeviceLost(Event):
    """The device behind the plant interface stopped streaming for longer than the watchdog timeout
    (``device_lost``: the core is in the safe state) or streams again (``device_back``).

    Parameters
    ----------
    side : str
        ``master`` or ``slave``.
    lost : bool
        True: lost; False: back.
    age_ms : float or None
        Age of its newest sample (ms; None: it never sent one).
    """

    KIND_FIELD: ClassVar[str] = "lost"  # decides the kind; not logged
    side: str
    lost: bool
    age_ms: float | None

    @property
    def kind(self) -> str:
        return "device_lost" if self.lost else "device_back"


def transition(kind: str | None, side: str, peer_seq: int) -> Transition | None:
    """The event of a receiver step's transition.

    Parameters
    ----------
    kind : str or None
        ``RxSample.event``: ``safe``, ``resume`` or None.
    side : str
        ``master`` or ``slave``.
    peer_seq : int
        ``RxSample.seq``.

    Returns
    -------
    Transition or None
        None when the step had no transition.
    """
    return None if kind is None else Transition(kind, side, peer_seq)
