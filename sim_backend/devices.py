"""Device models of the emulated stage, as the drivers see them on the wire: the
interferometer axis board (trigger -> position frame of the plant's count, eq. 1 output)
and the fault-injection switches. The CiA 402 VCM amplifier (current -> plant input i of
eq. 1) is sim_backend.canopen_drive.

Pure logic with an explicit time argument and an `emit` callback: the emulator's
selector loop owns the clock and the transports, so these are testable without I/O.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable

from drivers.interferometer_framing import (
    FRAME_LEN, ST_BEAM_OK, ST_GLITCH, ST_NO_REF, pack_position_into,
)


@dataclass
class Faults:
    """Fault-injection switches (the emulator's `inject` commands set them).

    Interferometer: beam_lost, sensor_silent (no answers), drop_frames (answers lost on
    the line; the board's seq still advances), corrupt_crc, glitch, skip_seq (board seq
    jumps), garbage_bytes (noise before the next frame), sensor_delay_s (every answer).
    Amplifier: amp_fault (EMCY code of a fault whose cause persists until cleared; 0 =
    none), can_silent (drive off the bus: it neither hears nor answers, so the watchdog
    configured over SDO trips), drop_tpdo (next N TPDO1 not sent), tpdo_delay_s,
    no_heartbeat. CAN server: can_server_stall (the socketcand server stops reading its
    clients, as a hung gateway: their sends back up).
    """

    beam_lost: bool = False
    sensor_silent: bool = False
    drop_frames: int = 0
    corrupt_crc: int = 0
    glitch: int = 0
    skip_seq: int = 0
    garbage_bytes: int = 0
    sensor_delay_s: float = 0.0
    amp_fault: int = 0
    can_silent: bool = False
    drop_tpdo: int = 0
    tpdo_delay_s: float = 0.0
    no_heartbeat: bool = False
    can_server_stall: bool = False

    def clear(self) -> None:
        for fld in dataclasses.fields(self):
            setattr(self, fld.name, fld.default)


class SyncGrid:
    """The instants a real board would latch its count at, from the SYNCs this emulator
    hears. The master triggers the board and sends SYNC at its deadlines t0 + k T; this
    single-threaded Python process hears them late, by a varying amount: tens of us on
    a quiet machine, up to the driver's frame timeout and beyond when the machine is
    starved (2026-12-18: the board sampled when it heard, up to a period off, at 30 mm/s
    jumps of 10 um that the design tool rightly refused). The board samples on the
    master's lattice instead, as a real one latches at the trigger.

    The lattice's phase is where most of the last `WINDOW` SYNCs were heard: the
    earliest offset of the densest `CLUSTER` x T window of their offsets from it,
    taken round the period (a SYNC heard more than half a period late looks early, so
    neither the earliest offset nor a quantile would do); the late ones spread thin.
    It starts again at the first SYNC after `RESTART_S` without one (a new run of the
    master, at its own phase). A trigger is sampled at the last lattice instant at or
    before it was heard, up to a quarter period before (the trigger goes out just
    before the SYNC), so one heard late is sampled when it was sent. The emulator
    passes each SYNC's kernel receive stamp (SocketcandClient.rx_s), not the moment
    it read it."""

    RESTART_S = 0.1
    WINDOW = 64
    CLUSTER = 0.125

    def __init__(self) -> None:
        self.anchor_s = math.nan     # one lattice instant
        self.period_s = 0.0
        self.last_heard_s = -math.inf
        self.interval_s = math.nan   # mean time between SYNCs heard
        self._off = [0.0] * self.WINDOW
        self._n = 0

    def note(self, now: float, period_s: float) -> None:
        """A SYNC heard at `now`; `period_s` from 0x1006 (0: no lattice)."""
        if period_s <= 0.0 or period_s != self.period_s or now - self.last_heard_s > self.RESTART_S \
                or math.isnan(self.anchor_s):
            self.anchor_s = now
            self._n = 0
            self.interval_s = math.nan
        elif math.isnan(self.interval_s):
            self.interval_s = now - self.last_heard_s
        else:                                            # EMA over ~16 SYNCs
            self.interval_s += 0.0625 * (now - self.last_heard_s - self.interval_s)
        self.last_heard_s = now
        self.period_s = T = period_s
        if T <= 0.0:
            return
        a = self.anchor_s
        off = now - (a + round((now - a) / T) * T)
        w = self.WINDOW
        self._off[self._n % w] = off
        self._n += 1
        if self._n >= 8 and self._n % 8 == 0:          # every 8 SYNCs
            m = min(self._n, w)
            q = _densest_start(sorted(self._off[:m]), T, self.CLUSTER * T)
            if q != 0.0:
                self.anchor_s = a + q
                for j in range(m):
                    self._off[j] = (self._off[j] - q + 0.5 * T) % T - 0.5 * T

    def _live(self, now: float) -> bool:
        """A lattice, and a SYNC heard within RESTART_S of `now`."""
        return self.period_s > 0.0 and not math.isnan(self.anchor_s) and now - self.last_heard_s <= self.RESTART_S

    def instant(self, now: float) -> float:
        """The sample instant of a trigger heard at `now` (`now` itself without a
        lattice, or long after the last SYNC)."""
        if not self._live(now):
            return now
        a, T = self.anchor_s, self.period_s
        return a + math.floor((now - a + 0.25 * T) / T) * T

    def lead(self, now: float) -> float:
        """How far the plant's motion is already determined at `now`: the lattice
        instant after the last SYNC heard (its current, latched at that SYNC, holds
        until the next one), when that is ahead of `now` by at most a period; else
        `now`. Only when that SYNC's slot is certain: heard at most T/4 after its
        instant, and the SYNCs come every T (0x1006) on the average. A late SYNC, or a
        master whose SYNCs do not keep 0x1006 (the tests' nominal periods), gets no lead:
        its current then takes effect when it is heard."""
        T = self.period_s
        if not self._live(now) or not abs(self.interval_s - T) < 0.25 * T:   # (NaN: not yet known)
            return now
        a, last = self.anchor_s, self.last_heard_s
        j = math.floor((last - a + 0.125 * T) / T)
        if last - (a + j * T) > 0.25 * T:
            return now
        nxt = a + (j + 1.0) * T
        return nxt if now < nxt <= now + T else now


def _densest_start(offsets: list[float], period_s: float, width_s: float) -> float:
    """The smallest offset of the `width_s` window, round the period, that holds the
    most of the sorted `offsets` (in [-period/2, period/2))."""
    n = len(offsets)
    ext = offsets + [o + period_s for o in offsets]
    best, best_i, j = 0, 0, 0
    for i in range(n):
        if j < i:
            j = i
        while j < i + n and ext[j] - ext[i] < width_s:
            j += 1
        if j - i > best:
            best, best_i = j - i, i
    return offsets[best_i]


class InterferometerBoard:
    """Answers the request bytes of docs/devices.md from the plant's interferometer count."""

    def __init__(self, plant: Any, faults: Faults, identity: str,
                 sync: Callable[[float], float], emit: Callable[[bytes, float], None]) -> None:
        self.plant = plant
        self.faults = faults
        self.identity = identity
        self._sync = sync          # sync(t): advance the plant to `t` (never back); returns its time
        self._emit = emit          # emit(data, delay_s)
        self.seq = 0
        self.zero_count = 0
        self.referenced = False
        self.frames_sent = 0
        self.triggers = 0
        self.grid = SyncGrid()

    def on_bytes(self, data: bytes, now: float) -> None:
        for b in data:
            if b == 0x50:        # 'P'
                self.triggers += 1
                self._frame(now)
            elif b == 0x53:      # 'S'
                self._frame(now)
            elif b == 0x5A:      # 'Z'
                self._sync(now)
                self.zero_count = self.plant.count()
                self.referenced = True
            elif b == 0x49:      # 'I'
                if not self.faults.sensor_silent:
                    self._emit((self.identity + "\n").encode("ascii"), 0.0)
            # anything else: ignored, as the board does

    def note_sync(self, now: float, period_s: float) -> None:
        """The drive heard a SYNC (the driver sends it at the trigger's instant): the
        board's grid of sample instants follows it (SyncGrid)."""
        self.grid.note(now, period_s)

    def _frame(self, now: float) -> None:
        flt = self.faults
        if flt.sensor_silent:
            return
        at_s = self.grid.instant(now)
        # the plant to the sample instant (no further: what happens after it is not in
        # this sample), and from where it is to the instant at its present speed (it may
        # be there already, the emulator advances it ahead: Emulator._plant_lead)
        t_s = self._sync(min(at_s, now))
        plant = self.plant
        back_m = plant.velocity_m_per_s * (t_s - at_s)
        plant.position_m -= back_m
        count = plant.count() - self.zero_count
        plant.position_m += back_m
        status = 0 if flt.beam_lost else ST_BEAM_OK
        if not self.referenced:
            status |= ST_NO_REF
        if flt.glitch > 0:
            flt.glitch -= 1
            status |= ST_GLITCH
        if flt.skip_seq > 0:
            self.seq = (self.seq + flt.skip_seq) & 0xFF
            flt.skip_seq = 0
        buf = bytearray(FRAME_LEN)
        pack_position_into(buf, 0, self.seq, count, status)
        self.seq = (self.seq + 1) & 0xFF
        if flt.corrupt_crc > 0:
            flt.corrupt_crc -= 1
            buf[9] ^= 0x5A
        if flt.drop_frames > 0:
            flt.drop_frames -= 1
            return
        out = bytes(buf)
        if flt.garbage_bytes > 0:
            out = bytes((0x11 * (k + 1)) & 0x7F for k in range(flt.garbage_bytes)) + out
            flt.garbage_bytes = 0
        self.frames_sent += 1
        self._emit(out, flt.sensor_delay_s)
