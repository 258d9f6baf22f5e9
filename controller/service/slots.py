"""Trajectory slots: how a trajectory's points and spline reach the core without
passing through the channel (docs/service.md, "Two processes").

One file in the channel's private directory, `trajectory-slots` (0600; the directory
is on tmpfs, channel.private_dir), created and zeroed by the core, mapped MAP_SHARED
by both processes:

    file header   int64 MAGIC, N_SLOTS, capacity [points], 0
    per slot      int64 tag, int64 n, float64 dt [s], 0
                  float64 points[capacity]   x_j [m], j < n
                  float64 c1, c2, c3[capacity]  the clamped spline's coefficients of
                                              interval j (controller.loop.trajectory), j < n-1

The front-end writes a slot the core does not play (the core's status says which one
it plays), the slot's tag last, then sends the request {slot, tag, n, dt}. The core
checks the slot's header against the request (O(1)) and plays the slot in place, so
accepting 100,000 points costs it what 1,000 cost: no megabytes through a socket,
no copy, nothing to free when the trajectory is replaced. The front-end has one
upload with the core at a time (a second is answered `busy`), so of two slots one is
always free to write. Tags are random 63-bit numbers, so a request left in the
channel by a front-end that died never matches what a new front-end wrote.
"""

from __future__ import annotations

import mmap
import os
import secrets
import stat
from pathlib import Path
from typing import Any

import numpy as np

NAME = "trajectory-slots"
MAGIC = 0x4E43_5446_534C_4F54          # "NCTFSLOT"
N_SLOTS = 2
FILE_HEADER = 4                         # int64 words
SLOT_HEADER = 4                         # words: tag, n, dt, unused
FLIGHT_EXPIRE_S = 60.0                  # an upload the core never confirmed (reply and statuses lost)


class SlotError(ValueError):
    """A slot request that does not match the slot (stale, or not from our front-end)."""


class TrajectorySlots:
    """The mapped file. `create()` in the core, `open()` in the front-end."""

    def __init__(self, path: str | Path, capacity: int, mm: mmap.mmap) -> None:
        self.path = Path(path)
        self.capacity = int(capacity)
        self.stride = SLOT_HEADER + 4 * self.capacity               # words per slot
        self._mm = mm
        self._d = memoryview(mm).cast("d")                          # zero-copy float64 and int64 views
        self._q = memoryview(mm).cast("q")

    @staticmethod
    def size_bytes(capacity: int) -> int:
        return 8 * (FILE_HEADER + N_SLOTS * (SLOT_HEADER + 4 * int(capacity)))

    @classmethod
    def create(cls, directory: str | Path, capacity: int) -> "TrajectorySlots":
        """A new, zeroed file (every page written now: with mlockall the core's pages
        are resident before the loop starts, and no tick ever faults one in)."""
        if capacity < 2:
            raise ValueError(f"trajectory slots: capacity {capacity} points, need at least 2")
        path = Path(directory) / NAME
        size = cls.size_bytes(capacity)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, stat.S_IRUSR | stat.S_IWUSR)
        try:
            os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        chunk = bytes(1 << 20)
        for off in range(0, size, len(chunk)):
            n = min(len(chunk), size - off)
            mm[off:off + n] = chunk[:n]
        s = cls(path, capacity, mm)
        s._q[0], s._q[1], s._q[2] = MAGIC, N_SLOTS, int(capacity)
        return s

    @classmethod
    def open(cls, directory: str | Path) -> "TrajectorySlots":
        """The core's file; FileNotFoundError before the core made it, SlotError if it
        is not a slots file of this layout."""
        path = Path(directory) / NAME
        fd = os.open(path, os.O_RDWR)
        try:
            size = os.fstat(fd).st_size
            head = os.pread(fd, 8 * FILE_HEADER, 0)
            magic, n_slots, capacity, _ = np.frombuffer(head, dtype=np.int64) if len(head) == 32 else (0, 0, 0, 0)
            if magic != MAGIC or n_slots != N_SLOTS or size != cls.size_bytes(capacity):
                raise SlotError(f"{path} is not a trajectory-slots file of this version "
                                f"(magic {int(magic):#x}, {int(n_slots)} slots, {size} bytes)")
            mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        return cls(path, int(capacity), mm)

    def _base(self, slot: int) -> int:
        return FILE_HEADER + slot * self.stride

    def header(self, slot: int) -> tuple[int, int, float]:
        b = self._base(slot)
        return self._q[b], self._q[b + 1], self._d[b + 2]

    # -- the front-end ------------------------------------------------------------------------
    def write(self, slot: int, points: Any, coefficients: Any, dt_s: float) -> int:
        """Points (n) and the spline's c1, c2, c3 (3 x n-1) into `slot`; returns the new
        tag. The tag is cleared first and set last: a request for the old contents no
        longer matches while the slot is written."""
        pts = np.asarray(points, dtype=np.float64)
        c = np.asarray(coefficients, dtype=np.float64)
        n = pts.size
        if not 2 <= n <= self.capacity or c.shape != (3, n - 1):
            raise SlotError(f"{n} points and spline {c.shape} do not fit a slot of {self.capacity} points")
        b = self._base(slot)
        q, d = self._q, self._d
        q[b] = 0
        w = np.frombuffer(self._mm, dtype=np.float64, count=self.stride - SLOT_HEADER,
                          offset=8 * (b + SLOT_HEADER))
        cap = self.capacity
        w[:n] = pts
        for r in range(3):
            w[(r + 1) * cap:(r + 1) * cap + n - 1] = c[r]
        del w                                                        # no export left (close() works)
        q[b + 1] = n
        d[b + 2] = float(dt_s)
        tag = secrets.randbits(63) or 1
        q[b] = tag
        return tag

    # -- the core -----------------------------------------------------------------------------
    def view(self, slot: Any, tag: Any, n: Any, dt_s: Any) -> tuple[memoryview, tuple[memoryview, ...]]:
        """The points and (c1, c2, c3) of `slot` as float64 memoryviews into the file (no
        copy), after checking that the slot holds what the request says (SlotError)."""
        if not isinstance(slot, int) or not 0 <= slot < N_SLOTS:
            raise SlotError(f"trajectory slot {slot!r}: there are slots 0..{N_SLOTS - 1}")
        tag_s, n_s, dt_ss = self.header(slot)
        if tag_s == 0 or tag != tag_s or n != n_s or dt_s != dt_ss or not 2 <= n_s <= self.capacity:
            raise SlotError(f"trajectory slot {slot} holds tag {tag_s}, {n_s} points at dt {dt_ss} s, "
                            f"not what the request names (tag {tag!r}, {n!r} points, dt {dt_s!r}): "
                            "a request of an earlier front-end, or the slot was rewritten")
        b = self._base(slot) + SLOT_HEADER
        cap, d = self.capacity, self._d
        return d[b:b + n_s], tuple(d[b + r * cap:b + r * cap + n_s - 1] for r in (1, 2, 3))

    def close(self) -> None:
        """Unmap, if nothing still plays from it (a segment holding a view keeps it mapped
        until the process exits)."""
        for v in (self._d, self._q):
            v.release()
        try:
            self._mm.close()
        except BufferError:
            pass


class SlotBook:
    """The front-end's record of the slots: which one the core plays (its status, key
    "slots"), and the one upload that is with the core."""

    def __init__(self) -> None:
        self.playing = -1                     # the slot the core plays, as its last status said
        self.flight: tuple[int, int, float] | None = None      # (slot, tag, sent at [s])

    def free_slot(self, now_s: float) -> int | None:
        """The slot to write now, or None while an upload is with the core."""
        if self.flight is not None:
            slot, _, t = self.flight
            if now_s - t < FLIGHT_EXPIRE_S or self.playing == slot:
                return None
            self.flight = None                # never confirmed, and the core does not play it
        return 1 if self.playing == 0 else 0

    def sent(self, slot: int, tag: int, now_s: float) -> None:
        self.flight = (slot, tag, now_s)

    def from_status(self, status: dict[str, Any]) -> None:
        """Every status from the core, including the one each reply carries (computed
        after the request ran): the upload is done once the core has seen its tag."""
        s = status.get("slots")
        if not isinstance(s, dict):
            return
        self.playing = s.get("playing", -1)
        if self.flight is not None and s.get("tag_seen") == self.flight[1]:
            self.flight = None
