"""Device models of the emulated stage, as the drivers see them on the wire: the
interferometer axis board (trigger -> position frame of the plant's count, eq. 1 output)
and the fault-injection switches. The CiA 402 VCM amplifier (current -> plant input i of
eq. 1) is sim_backend.canopen_drive.

Pure logic with an explicit time argument and an `emit` callback: the emulator's
selector loop owns the clock and the transports, so these are testable without I/O.
"""

from __future__ import annotations

import dataclasses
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


class InterferometerBoard:
    """Answers the request bytes of docs/devices.md from the plant's interferometer count."""

    def __init__(self, plant: Any, faults: Faults, identity: str,
                 sync: Callable[[float], None], emit: Callable[[bytes, float], None]) -> None:
        self.plant = plant
        self.faults = faults
        self.identity = identity
        self._sync = sync          # sync(now): advance the plant to `now`
        self._emit = emit          # emit(data, delay_s)
        self.seq = 0
        self.zero_count = 0
        self.referenced = False
        self.frames_sent = 0
        self.triggers = 0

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

    #: the grid of sample instants follows the master's SYNCs within this much
    SYNC_GRID_TOLERANCE_S = 150e-6

    def note_sync(self, now: float, period_s: float) -> None:
        """The drive heard a SYNC (the driver sends it at the trigger's instant). The
        master sends SYNCs on a period grid; this single-threaded Python emulator hears
        them (and the trigger) up to ~200 us late and by a varying amount, which at
        30 mm/s would move each sample by up to ~6 um. So the board keeps the grid: the
        instant of this SYNC is the previous one plus whole periods, unless it is more
        than SYNC_GRID_TOLERANCE_S off (a restart, a stall: the grid starts again here);
        a trigger served before the next SYNC is sampled at that instant (the plant's
        position extrapolated back with its velocity), as a real board latches the count
        at the trigger."""
        g = getattr(self, "_grid_s", None)
        t_sync = now
        if g is not None and period_s > 0.0:
            t = g + max(1, round((now - g) / period_s)) * period_s
            if 0.0 <= now - t < self.SYNC_GRID_TOLERANCE_S:
                t_sync = t
        self._grid_s = t_sync
        self._grid_period_s = period_s

    def _grid_instant(self, now: float) -> float:
        """The grid instant nearest `now` (now itself without a grid or far off it)."""
        g = getattr(self, "_grid_s", None)
        T = getattr(self, "_grid_period_s", 0.0)
        if g is None or T <= 0.0:
            return now
        t = g + round((now - g) / T) * T
        return t if abs(now - t) < self.SYNC_GRID_TOLERANCE_S else now

    def _frame(self, now: float) -> None:
        flt = self.faults
        if flt.sensor_silent:
            return
        self._sync(now)
        plant = self.plant
        back_m = plant.velocity_m_per_s * (now - self._grid_instant(now))   # to the grid instant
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
