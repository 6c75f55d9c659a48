"""Sans-I/O protocol: the link (authentication, replay window, epochs, in-band RTT and clock sync) and
the peer port the cores compose. ``receive(datagram, now_ns)`` in, datagrams and typed events out;
time is always passed in. Imports science and wire below it, nothing above."""
