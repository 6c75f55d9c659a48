"""systemd's readiness protocol (sd_notify(3)) without libsystemd: one datagram to ``$NOTIFY_SOCKET``.

``notify("READY=1")`` tells a ``Type=notify`` unit that the daemon is up; ``STATUS=...`` is what
``systemctl status`` shows; ``STOPPING=1`` on shutdown. Outside systemd (no ``$NOTIFY_SOCKET``) it does
nothing. Never raises: a supervisor that went away must not stop the control loop.
"""

from __future__ import annotations

import os
import socket


def notify(message: str, env: dict | None = None) -> bool:
    """Send a message to the supervisor.

    Parameters
    ----------
    message : str
        ``KEY=VALUE`` lines (``READY=1``, ``STATUS=...``, ``STOPPING=1``).
    env : dict, optional
        The environment to read ``$NOTIFY_SOCKET`` from (default ``os.environ``).

    Returns
    -------
    bool
        True if a supervisor socket took it.
    """
    addr = (env if env is not None else os.environ).get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):  # abstract namespace
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(message.encode())
        return True
    except OSError:
        return False
