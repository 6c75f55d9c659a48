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
    """Packet security and test knobs. key_file: HMAC key (hex); else $TELEOP_KEY; insecure: no HMAC
    (loopback only). emulate_delay: in-process one-way delay applied to *received* packets (a delay spec
    as for `teleop sim --delay`), for trying the system without root / netem; emulate_loss likewise."""

    key_file: Path | None = None
    insecure: bool = False
    emulate_delay: str | None = None
    emulate_loss: float = 0.0
    emulate_seed: int = 0


@dataclass(frozen=True)
class RunConfig:
    """log: MCAP path (default runs/<role>-<time>.mcap); duration_s: stop after (None: until signalled);
    realtime: SCHED_FIFO at rt_priority (root); cpu: pin to this CPU; spin_us: the most the loop busy-waits
    before a tick (the margin adapts below it to the wake-up lateness: common.io.rtloop);
    switch_interval_us: the interpreter's GIL switch interval while the loop runs; max_catch_up: missed
    deadlines run back to back (up to this many) so the simulated plants keep wall-clock time; log_process:
    the MCAP writer runs in its own process (issue 10: its compression, disk I/O and GC off the loop)."""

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


def check_finite(cfg, prefix: str = "") -> None:
    """Refuse a config holding NaN or an infinity anywhere (TOML allows ``nan`` and ``inf``), naming the
    dotted key: measured before this check, ``control.b = nan`` ran the whole loop on NaN and
    ``control.timeout_ms = nan`` died with a traceback."""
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
    """Cross-field and host-dependent bounds on the values that affect safety or timing (issue 8), each
    refused with one line naming the dotted key. Per-field ranges live in the dataclasses' metadata."""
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
    """The packet session id (u64) both daemons derive from the session name."""
    return int.from_bytes(hashlib.sha256(b"waveteleop:" + name.encode()).digest()[:8], "little")


def packet_key(link: LinkConfig) -> bytes | None:
    """The HMAC key of ``link`` (None when insecure); ``common.wire.packet.load_key`` says what is wrong."""
    if link.insecure:
        return None
    from common.wire.packet import load_key

    return load_key(link.key_file)


def default_log_path(role: str) -> Path:
    return Path("runs") / f"{role}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.mcap"


def emulator(link: LinkConfig) -> DelayLine | None:
    if not link.emulate_delay:
        return None
    try:
        model = DelayModel.parse(link.emulate_delay)
        return DelayLine(ChannelSpec(model, link.emulate_loss), seed=link.emulate_seed, start_ns=time.monotonic_ns())
    except ValueError as e:
        raise UserError(f"link.emulate_delay: {e}") from None


