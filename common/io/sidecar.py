"""A helper process beside the control loop (the RTT prober, the UDP echo responder): started with
``python -m MODULE '<json args>'``, it talks JSON lines on its stdout and stops when its stdin closes.

Why (issue 10): in the loop's process the prober's and the echo responder's threads shared the GIL with
the 1 kHz loop, so an echo flood (43 k/s measured) raised the slave's tick p99 from 1.3 ms to 3.7 ms.
In their own processes the kernel schedules them apart from the loop and a flood costs the loop nothing
but the CPU the responder uses (which its rate limit and ``deploy/`` firewall rules bound).

Parent side: :class:`Sidecar` -- ``ready`` (the first line, or a one-line error raised before the loop
starts), :meth:`Sidecar.lines` (non-blocking: what arrived since the last call), :meth:`Sidecar.close`
(the last line, e.g. the final counters). Child side: :func:`run_child` -- ignores SIGINT/SIGTERM (a
terminal's Ctrl-C and systemd's stop reach the whole process group; the parent decides), and sets
``stop`` when stdin closes or the parent dies.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

# The environment variable that hands a helper process a key (hex): the environment of a process is
# readable only by its user, its argv by everyone.
KEY_ENV = "WAVETELEOP_SIDECAR_KEY"


class SidecarError(RuntimeError):
    """The helper process refused to start (its one-line reason) or died."""


class Sidecar:
    """Parent end of a helper process.

    Parameters
    ----------
    module : str
        ``python -m`` module of the child (it calls :func:`run_child`).
    args : dict
        JSON-able arguments for the child.
    ready_timeout_s : float
        How long to wait for the child's first line (s).
    env : dict, optional
        Extra environment variables for the child (secrets go here, e.g. :data:`KEY_ENV`, not in ``args``).
    """

    def __init__(self, module: str, args: dict, ready_timeout_s: float = 20.0, env: dict | None = None):
        self.module = module
        self._proc = subprocess.Popen([sys.executable, "-m", module, json.dumps(args)], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, close_fds=True,
                                      env={**os.environ, **env} if env else None)
        self.pid = self._proc.pid
        self._fd = self._proc.stdout.fileno()
        os.set_blocking(self._fd, False)
        self._buf = b""
        self._pending: list[dict] = []
        deadline = time.monotonic() + ready_timeout_s
        while not self._pending:
            left = deadline - time.monotonic()
            if left <= 0 or not self._read(left):
                self._kill()
                raise SidecarError(f"{module}: no answer within {ready_timeout_s:g} s")
        first = self._pending.pop(0)
        if "error" in first:
            self._kill()
            raise SidecarError(first["error"])
        self.ready = first

    def _read(self, timeout: float) -> bool:
        """Read what is there (waiting up to ``timeout`` s for something); False at EOF or timeout."""
        r, _, _ = select.select([self._fd], [], [], timeout)
        if not r:
            return False
        try:
            chunk = os.read(self._fd, 1 << 16)
        except BlockingIOError:
            return True
        if not chunk:
            return False
        self._buf += chunk
        *whole, self._buf = self._buf.split(b"\n")
        for line in whole:
            try:
                self._pending.append(json.loads(line))
            except ValueError:
                pass  # not ours (a library printed something): ignored
        return True

    def lines(self) -> list[dict]:
        """The child's lines since the last call (never blocks)."""
        self._read(0)
        out, self._pending = self._pending, []
        return out

    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self, timeout: float = 5.0) -> dict:
        """Close its stdin (the child stops), wait, and return its last line ({} if none)."""
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        deadline = time.monotonic() + timeout
        while self._proc.poll() is None and time.monotonic() < deadline:
            self._read(0.05)
        if self._proc.poll() is None:
            self._kill()
        while self._read(0):
            pass
        self._proc.stdout.close()
        return self._pending[-1] if self._pending else {}

    def _kill(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait(5)


def emit(msg: dict) -> None:
    """Child side: one JSON line to the parent (ignored once the parent is gone)."""
    try:
        sys.stdout.write(json.dumps(msg, default=str) + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):
        pass


def run_child(body: Callable[[dict, threading.Event], dict | None]) -> None:
    """Child side: ``body(args, stop)`` runs until ``stop`` is set (stdin closed or the parent gone); it
    calls :func:`emit` for its ready line (or ``{"error": ...}``) and its results, and returns its final
    line."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    args = json.loads(sys.argv[1])
    parent = os.getppid()
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            r, _, _ = select.select([sys.stdin], [], [], 0.2)
            if (r and not sys.stdin.buffer.read1(4096)) or os.getppid() != parent:
                stop.set()

    threading.Thread(target=watch, name="sidecar-watch", daemon=True).start()
    final = body(args, stop)
    if final is not None:
        emit(final)
