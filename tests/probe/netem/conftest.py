"""What the injector's and the worker's link tests share: a UDP echo pair across the lab's veth."""

from __future__ import annotations

import threading

import pytest


class EchoPair:
    """UDP echo server in b and prober in a (in-process, namespaces per socket)."""

    def __init__(self, lab, timeout_s=0.5):
        from probe.udpecho import EchoServer, UdpEchoProber

        self.stop = threading.Event()
        with lab.b.entered():
            self.srv = EchoServer((lab.b.addr, 0), rate_limit=None)
        self.thread = self.srv.start_thread(self.stop)
        with lab.a.entered():
            self.prober = UdpEchoProber(lab.b.addr, self.srv.address[1], timeout_s=timeout_s)

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.srv.close()
        self.prober.close()


@pytest.fixture
def echo_pair(lab):
    """``echo_pair(timeout_s=0.5)``: an :class:`EchoPair` across ``lab``, closed after the test."""
    pairs: list[EchoPair] = []

    def make(timeout_s: float = 0.5) -> EchoPair:
        pairs.append(EchoPair(lab, timeout_s))
        return pairs[-1]

    yield make
    for p in pairs:
        p.close()
