"""Device models of the emulated stage, as the drivers see them on the wire: the
interferometer axis board (trigger -> position frame of the plant's count, eq. 1 output)
and the CiA 402 VCM amplifier (RPDO1 current -> plant input i of eq. 1, with the
drive's own protections), plus the fault-injection switches.

Pure logic with an explicit time argument and an `emit` callback: the emulator's
selector loop owns the clock and the transports, so these are testable without I/O.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

from drivers import cia402_framing as f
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
    none), can_silent (drive off the bus: it neither hears nor answers, so its own RPDO
    watchdog trips), drop_tpdo (next N TPDO1 not sent), tpdo_delay_s, no_heartbeat.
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

    def clear(self) -> None:
        for fld in dataclasses.fields(self):
            setattr(self, fld.name, fld.default)


class InterferometerBoard:
    """Answers the request bytes of devices.md from the plant's interferometer count."""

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

    def _frame(self, now: float) -> None:
        flt = self.faults
        if flt.sensor_silent:
            return
        self._sync(now)
        count = self.plant.count() - self.zero_count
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


# CiA 402 states of the emulated drive (statusword values incl. bit 9 remote, bit 4 voltage)
SOD, READY, SWITCHED_ON, OP_ENABLED, FAULT = "switch on disabled", "ready", "switched on", "operation enabled", "fault"
STATUSWORD = {SOD: 0x0240, READY: 0x0231, SWITCHED_ON: 0x0233, OP_ENABLED: 0x0237, FAULT: 0x0208}


class Cia402Drive:
    """The VCM amplifier as a CANopen node. Protections: RPDO1 watchdog (EMCY 0x8250),
    over-current trip (EMCY 0x2310), injected faults; faults latch until a fault reset
    (controlword bit 7 rising edge) once the cause is gone."""

    def __init__(self, plant: Any, faults: Faults, node_id: int, params: Any,
                 sync: Callable[[float], None], emit: Callable[[int, bytes, float], None],
                 rpdo_timeout_s: float = 5e-3, overcurrent_trip_a: float = 6.5,
                 heartbeat_period_s: float = 0.1) -> None:
        self.plant = plant
        self.faults = faults
        self.node = node_id
        self.params = params
        self._sync = sync
        self._emit = emit                    # emit(cob_id, data, delay_s)
        self.rpdo_timeout_s = rpdo_timeout_s
        self.overcurrent_trip_a = overcurrent_trip_a
        self.heartbeat_period_s = heartbeat_period_s
        self.nmt_state = f.HB_PRE_OPERATIONAL
        self.state = SOD
        self.prev_cw = 0
        self.applied_a = 0.0
        self.last_rpdo_s = 0.0
        self.next_heartbeat_s = 0.0
        self.fault_code = 0
        self.rpdo_count = 0
        self.tpdo_count = 0
        self.received: list[tuple[int, int]] = []   # (controlword, uA) of every RPDO1, for tests
        self.keep_received = 0                      # >0: keep at most this many

    # -- helpers ------------------------------------------------------------------------
    def _set_current(self, now: float, current_a: float) -> None:
        self._sync(now)
        self.applied_a = current_a
        self.plant.set_current(current_a)

    def raise_fault(self, now: float, code: int, register: int) -> None:
        if self.state != FAULT:
            self.state = FAULT
            self.fault_code = code
            self._set_current(now, 0.0)
            if not self.faults.can_silent:
                self._emit(f.EMCY_BASE + self.node, f.pack_emcy(code, register | f.ERR_REG_GENERIC), 0.0)

    def statusword(self) -> int:
        return STATUSWORD[self.state]

    def coil_voltage_v(self) -> float:
        p = self.params
        v = p.coil_resistance_ohm * self.plant.applied_current_a + p.back_emf_v_s_per_m * self.plant.velocity_m_per_s
        return max(-p.voltage_limit_v, min(p.voltage_limit_v, v))

    # -- bus input ------------------------------------------------------------------------
    def on_frame(self, cob: int, data: bytes, now: float) -> None:
        if self.faults.can_silent:
            return
        if cob == f.NMT_ID and len(data) >= 2 and data[1] in (0, self.node):
            self._nmt(data[0], now)
        elif cob == f.RPDO1_BASE + self.node and len(data) >= f.RPDO1_LEN:
            if self.nmt_state == f.HB_OPERATIONAL:
                self._rpdo1(data, now)

    def _nmt(self, cmd: int, now: float) -> None:
        if cmd == f.NMT_START:
            self.nmt_state = f.HB_OPERATIONAL
            self.last_rpdo_s = now
        elif cmd in (f.NMT_STOP, f.NMT_PRE_OPERATIONAL):
            self.nmt_state = f.HB_STOPPED if cmd == f.NMT_STOP else f.HB_PRE_OPERATIONAL
            if self.state != FAULT:
                self.state = SOD
            self._set_current(now, 0.0)
        elif cmd in (f.NMT_RESET_NODE, f.NMT_RESET_COMM):
            self.nmt_state = f.HB_PRE_OPERATIONAL
            if self.state != FAULT or not self.faults.amp_fault:
                self.state = SOD
            self._set_current(now, 0.0)
            self._emit(f.HEARTBEAT_BASE + self.node, bytes((f.HB_BOOTUP,)), 0.0)

    def _rpdo1(self, data: bytes, now: float) -> None:
        cw, ua = f.unpack_rpdo1(data)
        self.rpdo_count += 1
        if self.keep_received:
            self.received.append((cw, ua))
            if len(self.received) > self.keep_received:
                del self.received[: len(self.received) - self.keep_received]
        self.last_rpdo_s = now
        st = self.state
        rising_reset = cw & 0x80 and not self.prev_cw & 0x80
        self.prev_cw = cw
        if st == FAULT:
            if rising_reset and not self.faults.amp_fault:
                self.state = SOD
                self.fault_code = 0
                self._emit(f.EMCY_BASE + self.node, f.pack_emcy(f.EMCY_NO_ERROR, 0), 0.0)
        elif cw & 0x80:
            pass
        elif not cw & 0x02 or not cw & 0x04:      # disable voltage / quick stop
            self.state = SOD
        elif cw & 0x0F == 0x06:
            self.state = READY
        elif cw & 0x0F == 0x07:
            if st in (READY, OP_ENABLED):
                self.state = SWITCHED_ON
        elif cw & 0x0F == 0x0F:
            if st == SWITCHED_ON:
                self.state = OP_ENABLED
        if self.faults.amp_fault and self.state != FAULT:
            self.raise_fault(now, self.faults.amp_fault, 0)
        if self.state == OP_ENABLED:
            target_a = ua * 1e-6
            if abs(target_a) > self.overcurrent_trip_a:
                self.raise_fault(now, f.EMCY_OVER_CURRENT, f.ERR_REG_CURRENT)
            else:
                self._set_current(now, target_a)
        elif self.applied_a != 0.0:
            self._set_current(now, 0.0)
        else:
            self._sync(now)
        self._tpdo1()

    def _tpdo1(self) -> None:
        flt = self.faults
        if flt.drop_tpdo > 0:
            flt.drop_tpdo -= 1
            return
        self.tpdo_count += 1
        data = f.pack_tpdo1(self.statusword(), int(round(self.plant.applied_current_a * 1e6)),
                            int(round(self.coil_voltage_v() / f.V_PER_LSB)))
        self._emit(f.TPDO1_BASE + self.node, data, flt.tpdo_delay_s)

    # -- timers ---------------------------------------------------------------------------------
    def next_event_s(self) -> float:
        t = self.next_heartbeat_s
        if self.state == OP_ENABLED:
            t = min(t, self.last_rpdo_s + self.rpdo_timeout_s)
        return t

    def watchdog_due(self, now: float) -> bool:
        return self.state == OP_ENABLED and now - self.last_rpdo_s > self.rpdo_timeout_s

    def on_time(self, now: float) -> None:
        flt = self.faults
        if self.state == OP_ENABLED and now - self.last_rpdo_s > self.rpdo_timeout_s:
            self.raise_fault(now, f.EMCY_RPDO_TIMEOUT, f.ERR_REG_COMMUNICATION)
        if flt.amp_fault and self.state != FAULT and self.nmt_state == f.HB_OPERATIONAL:
            self.raise_fault(now, flt.amp_fault, 0)
        if now >= self.next_heartbeat_s:
            self.next_heartbeat_s = now + self.heartbeat_period_s
            if not flt.can_silent and not flt.no_heartbeat:
                self._emit(f.HEARTBEAT_BASE + self.node, bytes((self.nmt_state,)), 0.0)
