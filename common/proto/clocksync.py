"""The peer's monotonic clock relative to ours, from the stamps the packets already carry (pure, sans-I/O).

Every packet echoes the newest packet its sender had accepted: ``echo_send_ns`` (t1, our stamp, sent back
unchanged), ``echo_dwell_ns`` (how long it sat at the peer) and the packet's own ``send_ns`` (t3, the peer's
clock). With t4 our receive time, the NTP on-wire estimate (RFC 5905 section 8) is

    rtt    = (t4 - t1) - dwell
    offset = ((t3 - dwell - t1) + (t3 - t4)) / 2      # peer clock minus ours

exact when both directions take equally long; otherwise wrong by half the asymmetry, which is at most half
the RTT. Queueing only lengthens a sample's RTT, so the sample with the smallest RTT in a sliding window of
``window`` samples is the one trusted (as NTP's clock filter does); ``uncertainty_ns`` is half its RTT.

    cs = ClockSync(); cs.update(p.echo_send_ns, p.send_ns, p.echo_dwell_ns, now_ns)
    if cs.valid: peer_time_in_our_clock = cs.to_local(p.send_ns)

No clock is read here: the caller passes every time.
"""

from __future__ import annotations

from collections import deque


class ClockSync:
    """Sliding-window minimum-RTT estimate of ``offset_ns`` = peer monotonic clock minus ours.

    Parameters
    ----------
    window : int
        Samples the minimum is taken over (>= 1).
    """

    def __init__(self, window: int = 64):
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = int(window)
        # the window's minimum in O(1) amortised per sample (a monotonic queue): (index, rtt_ns, offset_ns) of
        # the samples that can still become the minimum, RTTs strictly increasing from the front
        self._cand: deque[tuple[int, int, int]] = deque()
        self.samples = 0  # accepted samples, total
        self.rejected = 0  # samples with a negative RTT (impossible stamps)

    def update(self, t1_ns: int, t3_peer_ns: int, dwell_ns: int, t4_ns: int) -> bool:
        """Add one echo sample.

        Parameters
        ----------
        t1_ns : int
            When we sent the packet the peer echoes (ns, our clock).
        t3_peer_ns : int
            When the peer sent its reply (ns, the peer's clock).
        dwell_ns : int
            How long our packet sat at the peer before that reply (ns).
        t4_ns : int
            When the reply arrived (ns, our clock).

        Returns
        -------
        bool
            False (and nothing changes) when the stamps are impossible: no send stamp, a negative dwell or a
            negative round trip.
        """
        rtt = (t4_ns - t1_ns) - dwell_ns
        if t1_ns <= 0 or dwell_ns < 0 or rtt < 0:
            self.rejected += 1
            return False
        offset = ((t3_peer_ns - dwell_ns - t1_ns) + (t3_peer_ns - t4_ns)) // 2
        i, cand = self.samples, self._cand
        while cand and cand[-1][1] >= rtt:  # a newer sample at least as fast: the older never becomes the min
            cand.pop()
        cand.append((i, rtt, offset))
        if cand[0][0] <= i - self.window:  # the minimum left the window
            cand.popleft()
        self.samples += 1
        return True

    def reset(self) -> None:
        """Forget every sample (a new peer incarnation: its clock may be another one, e.g. after a reboot)."""
        self._cand.clear()

    @property
    def valid(self) -> bool:
        return bool(self._cand)

    @property
    def offset_ns(self) -> int:
        """Peer monotonic clock minus ours (0 until ``valid``)."""
        return self._cand[0][2] if self._cand else 0

    @property
    def rtt_ns(self) -> int:
        """RTT of the sample the offset comes from (0 until ``valid``)."""
        return self._cand[0][1] if self._cand else 0

    @property
    def uncertainty_ns(self) -> int:
        """Half that RTT: the offset is within this of the truth whatever the path asymmetry."""
        return self.rtt_ns // 2

    def to_local(self, peer_ns: int) -> int:
        """A stamp of the peer's clock expressed on ours.

        Parameters
        ----------
        peer_ns : int
            Time on the peer's monotonic clock (ns).

        Returns
        -------
        int
            The same instant on our monotonic clock (ns), within ``uncertainty_ns``.
        """
        return peer_ns - self.offset_ns
