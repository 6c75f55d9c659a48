"""The configuration both daemons share and the checks and helpers that read it: the ``[link]`` and
``[run]`` sections, the refusal of NaN/inf and of values that disable safety, the session id, the packet
key, the default log path and the in-process delay emulator. The roles' configs (master.daemon,
slave.daemon) compose these; the daemon skeleton (app.daemon) runs them."""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import UserError
from common.science.channel import ChannelSpec, DelayLine, DelayModel


@dataclass(frozen=True)
class LinkConfig:
    """Packet security and test knobs.

    Parameters
    ----------
    key_file : Path, optional
        HMAC key file (hex); else ``$TELEOP_KEY``.
    insecure : bool
        No HMAC (loopback only).
    emulate_delay : str, optional
        In-process one-way delay applied to *received* packets (a delay spec as for ``teleop sim --delay``),
        for trying the system without root / netem.
    emulate_loss : float
        In-process loss fraction of received packets (0..1).
    emulate_seed : int
        Random seed of the emulator.
    """

    key_file: Path | None = None
    insecure: bool = False
    emulate_delay: str | None = None
    emulate_loss: float = 0.0
    emulate_seed: int = 0


@dataclass(frozen=True)
class RunConfig:
    """How a daemon runs.

    Parameters
    ----------
    log : Path, optional
        MCAP path (default ``runs/<role>-<time>-<pid>.mcap``).
    duration_s : float, optional
        Stop after this long (s; None: until signalled).
    realtime : bool
        SCHED_FIFO at ``rt_priority`` (root).
    rt_priority : int
        SCHED_FIFO priority (1-99).
    cpu : int, optional
        Pin to this CPU.
    spin_us : int
        The most the loop busy-waits before a tick (us; shorter than one tick); the margin adapts below it
        to the measured wake-up lateness (common.io.rtloop).
    stats_every : int
        Ticks between the loop-timing, counter and clock rows.
    switch_interval_us : float
        The interpreter's GIL switch interval while the loop runs (us).
    max_catch_up : int
        Missed deadlines run back to back (up to this many) so the simulated plants keep wall-clock time.
    log_process : bool
        The MCAP writer runs in its own process (issue 10: its compression, disk I/O and GC off the loop).
    log_ring_mb : float
        The shared-memory ring to it (MiB).
    gc_off : bool
        The cyclic garbage collector frozen and off while the loop runs.
    log_max_mb, log_max_s : float, optional
        Log pieces (common.io.mcaplog): the log is finished and renamed to ``STEM.N.mcap`` (N counting up)
        once it is this many megabytes or seconds old, and goes on in a new file under ``log``; each piece
        is a complete MCAP file with the run's schemas, channels, metadata and attachments. The time limit
        also bounds the writer's memory (it keeps one chunk index per 0.1 s flush until a file is finished).
    log_keep : int
        > 0: keep only the newest log_keep finished pieces of ``log`` (earlier runs' included); 0 keeps all.
    log_min_free_mb : float
        A start with less free space on the log's filesystem is refused (exit 73), and after a full disk
        the log resumes only once this much is free again.
    """

    log: Path | None = None
    duration_s: float | None = field(default=None, metadata={"min": 0.001})
    realtime: bool = False
    rt_priority: int = field(default=50, metadata={"min": 1, "max": 99})  # SCHED_FIFO's range on Linux
    cpu: int | None = field(default=None, metadata={"min": 0})  # and < os.cpu_count(): check_bounds
    spin_us: int = field(default=250, metadata={"min": 0, "max": 100_000})  # and < one tick: check_bounds
    stats_every: int = field(default=100, metadata={"min": 1})
    switch_interval_us: float = field(default=100.0, metadata={"min": 10.0})
    max_catch_up: int = field(default=50, metadata={"min": 0})
    # the MCAP writer in its own process (common.io.logproc), fed through a shared-memory ring of
    # log_ring_mb; false: a writer thread in the loop's process (common.io.mcaplog)
    log_process: bool = True
    log_ring_mb: float = field(default=16.0, metadata={"min": 1.0, "max": 4096.0})
    # the cyclic garbage collector off while the loop runs (objects made before it frozen)
    gc_off: bool = True
    log_max_mb: float | None = field(default=256.0, metadata={"min": 1.0})
    log_max_s: float | None = field(default=600.0, metadata={"min": 1.0})
    log_keep: int = field(default=0, metadata={"min": 0})
    log_min_free_mb: float = field(default=8.0, metadata={"min": 0.0})


def check_finite(cfg, prefix: str = "") -> None:
    """Refuse a config holding NaN or an infinity anywhere (TOML allows ``nan`` and ``inf``), naming the
    dotted key: measured before this check, ``control.b = nan`` ran the whole loop on NaN and
    ``control.timeout_ms = nan`` died with a traceback.

    Parameters
    ----------
    cfg : dataclass
        The config (nested dataclasses, tuples and tuples of tuples are walked).
    prefix : str
        Dotted key of ``cfg`` itself (for the nested calls).

    Raises
    ------
    common.errors.UserError
        ``KEY: VALUE is not a finite number``.
    """
    import dataclasses
    import math

    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            check_finite(v, key + ".")
        elif isinstance(v, float) and not math.isfinite(v):
            raise UserError(f"{key}: {v} is not a finite number")
        elif isinstance(v, (tuple, list)):
            for i, x in enumerate(v):
                if isinstance(x, float) and not math.isfinite(x):
                    raise UserError(f"{key}[{i}]: {x} is not a finite number")
                if isinstance(x, (tuple, list)):
                    for j, y in enumerate(x):
                        if isinstance(y, float) and not math.isfinite(y):
                            raise UserError(f"{key}[{i}][{j}]: {y} is not a finite number")


# The longest watchdog timeout accepted (ms): the watchdog is what stops a plant when its peer is gone;
# control.timeout_ms = 1e300 used to switch it off.
MAX_TIMEOUT_MS = 10_000.0


def check_bounds(cfg) -> None:
    """Cross-field and host-dependent bounds on the values that affect safety or timing (issue 8). Per-field
    ranges live in the dataclasses' metadata.

    Parameters
    ----------
    cfg : dataclass
        A daemon's config (its ``control`` and ``run`` sections are checked).

    Raises
    ------
    common.errors.UserError
        One line naming the dotted key: a watchdog timeout above :data:`MAX_TIMEOUT_MS`, a CPU this process
        may not use, or a spin as long as a tick.
    """
    ctl, run = getattr(cfg, "control", None), getattr(cfg, "run", None)
    if ctl is not None:
        t = getattr(ctl, "timeout_ms", None)
        if t is not None and t > MAX_TIMEOUT_MS:
            raise UserError(f"control.timeout_ms: {t:g} is above the maximum {MAX_TIMEOUT_MS:g} (the watchdog "
                            "that puts the plant safe when the peer is gone)")
    if run is not None:
        n = os.cpu_count() or 1
        try:
            allowed = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            allowed = list(range(n))
        if run.cpu is not None and run.cpu not in allowed:
            raise UserError(f"run.cpu: {run.cpu} is not a CPU this process may use (allowed: "
                            f"{', '.join(map(str, allowed))}; os.cpu_count() = {n})")
        rate = getattr(ctl, "rate_hz", None) if ctl is not None else None
        if rate and run.spin_us * 1e-6 >= 1.0 / rate:
            raise UserError(f"run.spin_us: {run.spin_us} us is not shorter than one tick ({1e6 / rate:g} us at "
                            f"control.rate_hz = {rate:g})")


def session_id(name: str) -> int:
    """The packet session id both daemons derive from the session name (it goes on the wire: stable).

    Parameters
    ----------
    name : str
        The session name.

    Returns
    -------
    int
        A u64: the first 8 bytes of SHA-256 of ``waveteleop:`` + name, little-endian.
    """
    return int.from_bytes(hashlib.sha256(b"waveteleop:" + name.encode()).digest()[:8], "little")


def packet_key(link: LinkConfig) -> bytes | None:
    """The HMAC key of a link config.

    Parameters
    ----------
    link : LinkConfig
        Its key file and insecure flag.

    Returns
    -------
    bytes or None
        The key; None when insecure.

    Raises
    ------
    common.errors.UserError
        From :func:`common.wire.packet.load_key`: what is wrong with the key.
    """
    if link.insecure:
        return None
    from common.wire.packet import load_key

    return load_key(link.key_file)


def default_log_path(role: str) -> Path:
    """Where a daemon logs when no path is given.

    Parameters
    ----------
    role : str
        ``master`` or ``slave``.

    Returns
    -------
    Path
        ``runs/<role>-<YYYYmmdd-HHMMSS>-<pid>.mcap``.
    """
    return Path("runs") / f"{role}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.mcap"


def emulator(link: LinkConfig) -> DelayLine | None:
    """The in-process delay emulator a link config asks for.

    Parameters
    ----------
    link : LinkConfig
        Its ``emulate_*`` fields.

    Returns
    -------
    DelayLine or None
        None when no delay is emulated; its clock starts now.

    Raises
    ------
    common.errors.UserError
        ``link.emulate_delay: ...``: a bad delay spec or loss.
    """
    if not link.emulate_delay:
        return None
    try:
        model = DelayModel.parse(link.emulate_delay)
        return DelayLine(ChannelSpec(model, link.emulate_loss), seed=link.emulate_seed, start_ns=time.monotonic_ns())
    except ValueError as e:
        raise UserError(f"link.emulate_delay: {e}") from None


