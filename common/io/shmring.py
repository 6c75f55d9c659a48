"""A single-producer, single-consumer byte ring in shared memory, for handing records from the control
loop's process to a helper process (the MCAP writer) without a system call or a lock per record.

Layout: a 64-byte header -- ``head`` (u64, bytes ever written, producer-owned), ``tail`` (u64, bytes ever
consumed, consumer-owned), five u64 counters the consumer publishes (``stats``) and the capacity -- then
``capacity`` data bytes. A record is a u32 length and its payload, copied in at most two pieces across the wrap.

Ordering: the producer copies the record, then stores the new ``head``; the consumer loads ``head``, then
the record, then stores ``tail``. Each index is one aligned 8-byte store, atomic on the 64-bit targets
this runs on; x86-64 keeps stores in program order and loads in program order (TSO), which is all an
SPSC ring needs. (A weakly ordered CPU would need fences that Python cannot issue: there, use a pipe.)

``put`` never blocks: a record that does not fit is refused (False) and the caller counts it.
"""

from __future__ import annotations

import mmap
import os
import secrets
import struct
import tempfile

HEADER = 64
_U32 = struct.Struct("<I")
N_STATS = 5
_CAP = 56  # header offset of the capacity


def _shm_dir() -> str:
    return "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()


class ShmRing:
    """One end of the ring, on a file in ``/dev/shm`` (tmpfs) mapped by both processes.

    Plain ``mmap`` rather than ``multiprocessing.shared_memory``: the latter registers each attachment
    with a resource-tracker process that unlinks the segment when *that* process exits, and would start
    such a tracker in every writer process.

    Parameters
    ----------
    capacity : int
        Data bytes (the file is ``capacity + 64`` bytes). Ignored when attaching.
    name : str, optional
        Attach to an existing ring by the path its creator reports (``.name``); None creates one.
    """

    def __init__(self, capacity: int = 1 << 24, name: str | None = None):
        if name is None:
            if capacity < 64:
                raise ValueError("capacity must be >= 64 bytes")
            self.name = os.path.join(_shm_dir(), f"waveteleop-{os.getpid()}-{secrets.token_hex(4)}")
            fd = os.open(self.name, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                os.ftruncate(fd, HEADER + capacity)
                self._mm = mmap.mmap(fd, HEADER + capacity)
            finally:
                os.close(fd)
            self.owner = True
        else:
            self.name = name
            fd = os.open(name, os.O_RDWR)
            try:
                self._mm = mmap.mmap(fd, os.fstat(fd).st_size)
            finally:
                os.close(fd)
            self.owner = False
        self.buf = memoryview(self._mm)
        self._idx = self.buf[:HEADER].cast("Q")  # native byte order: this ring never leaves the machine
        if self.owner:
            self._set(_CAP, capacity)
        self.capacity = self._get(_CAP)
        self._prefault()

    def _prefault(self) -> None:
        """Touch every page now (write in the creator, read in the writer): the loop then takes no page fault
        in the ring, and both processes' RSS holds the whole ring from the start instead of growing by up to
        its size while it fills for the first time (a soak read that as a leak)."""
        mm, page = self._mm, mmap.PAGESIZE
        if self.owner:
            for off in range(HEADER, len(mm), page):
                mm[off] = 0  # the file is new: every byte is 0 already
        else:
            sum(mm[off] for off in range(0, len(mm), page))

    # -- indices ---------------------------------------------------------------------------------------
    # The header's u64s through a native 'Q' view: one aligned 8-byte load or store each (memoryview
    # copies the item with one memcpy of its size). ``struct``'s "<Q" assembles the value byte by byte on some
    # builds, so the other process could read a torn index: measured here, a producer then saw a nearly
    # empty ring as full about once per 16 MB written (records dropped as "ring_full").
    def _get(self, off: int) -> int:
        return self._idx[off >> 3]

    def _set(self, off: int, v: int) -> None:
        self._idx[off >> 3] = v

    @property
    def used(self) -> int:
        """Bytes written and not yet consumed."""
        return self._get(0) - self._get(8)

    # -- producer ----------------------------------------------------------------------------------------
    def put(self, payload: bytes) -> bool:
        """Append one record; False (nothing written) if it does not fit now."""
        n = 4 + len(payload)
        head = self._get(0)
        if n > self.capacity - (head - self._get(8)):
            return False
        self._copy_in(head, _U32.pack(len(payload)))
        self._copy_in(head + 4, payload)
        self._set(0, head + n)  # publish only after the bytes are in
        return True

    def _copy_in(self, pos: int, data: bytes) -> None:
        cap, i = self.capacity, pos % self.capacity
        first = min(len(data), cap - i)
        self.buf[HEADER + i:HEADER + i + first] = data[:first]
        if first < len(data):
            self.buf[HEADER:HEADER + len(data) - first] = data[first:]

    # -- consumer ----------------------------------------------------------------------------------------
    def take(self, max_records: int = 1 << 30) -> list[bytes]:
        """The records written since the last call (oldest first), at most ``max_records``."""
        head, tail = self._get(0), self._get(8)
        out = []
        while tail < head and len(out) < max_records:
            (n,) = _U32.unpack(self._copy_out(tail, 4))
            out.append(self._copy_out(tail + 4, n))
            tail += 4 + n
        self._set(8, tail)
        return out

    def _copy_out(self, pos: int, n: int) -> bytes:
        cap, i = self.capacity, pos % self.capacity
        first = min(n, cap - i)
        data = bytes(self.buf[HEADER + i:HEADER + i + first])
        if first < n:
            data += bytes(self.buf[HEADER:HEADER + n - first])
        return data

    # -- counters the consumer publishes -------------------------------------------------------------------
    def set_stats(self, values: tuple[int, ...]) -> None:
        for k, v in enumerate(values[:N_STATS]):
            self._set(16 + 8 * k, int(v))

    def stats(self) -> tuple[int, ...]:
        return tuple(self._get(16 + 8 * k) for k in range(N_STATS))

    def close(self, unlink: bool | None = None) -> None:
        """Detach; the creating end (or ``unlink=True``: a writer whose creator died) removes the file."""
        if self.buf is not None:
            self._idx.release()
            self.buf.release()
            self.buf = None
            self._mm.close()
        if self.owner if unlink is None else unlink:
            try:
                os.unlink(self.name)
            except FileNotFoundError:
                pass
