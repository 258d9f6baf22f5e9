"""The emulated VCM amplifier as a CANopen node (CiA 301 + CiA 402), applying the current
i of eq. 1 to the plant: object dictionary from an EDS (config/eds/nctf-emu-vcm.eds),
canopen's SDO server (expedited and segmented) on it, NMT with boot-up after a delay,
heartbeat per 0x1017, RPDO1/TPDO1 mapped and typed as written by SDO (sync RPDOs latched
and applied at SYNC, sync TPDOs sampled at SYNC), the CiA 402 state machine (incl. QUICK
STOP ACTIVE and FAULT REACTION ACTIVE), and the watchdog configured over SDO: RPDO event
timer (0x1400:5) or heartbeat consumer (0x1016), with the reaction of 0x6007.

Pure logic with an explicit time argument and an `emit(cob, data, delay_s)` callback; the
emulator's selector loop owns the clock and the transports. Timed events (boot-up,
heartbeat, watchdogs, fault reaction, quick stop) come due through `next_event_s()` /
`on_time(now)`.
"""

from __future__ import annotations

import math
import struct
from typing import Any, Callable

from canopen import objectdictionary as odmod
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError, SdoServer

from config import bundled
from drivers import cia402_framing as f

INF = math.inf

# CiA 402 states (names as canopen's BaseNode402 and docs/devices.md use them, lower case)
NOT_READY = "not ready to switch on"
SOD = "switch on disabled"
READY = "ready to switch on"
SWITCHED_ON = "switched on"
OP_ENABLED = "operation enabled"
QUICK_STOP = "quick stop active"
FAULT_REACTION = "fault reaction active"
FAULT = "fault"
#: statusword per state: bit 9 remote, bit 4 voltage enabled, bit 5 quick stop (1 = not active)
STATUSWORD = {NOT_READY: 0x0200, SOD: 0x0240, READY: 0x0231, SWITCHED_ON: 0x0233, OP_ENABLED: 0x0237,
              QUICK_STOP: 0x0217, FAULT_REACTION: 0x020F, FAULT: 0x0208}

# NMT states (heartbeat values)
NMT_INIT = f.HB_BOOTUP

# SDO abort codes (CiA 301 7.2.4.3.17)
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_TOO_LONG = 0x06040042
ABORT_LENGTH = 0x06070010
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022

_COMM_AREA = range(0x1000, 0x2000)


class _SdoNode:
    """What canopen's SdoServer needs of a node: the OD and get_data/set_data (the
    drive's objects, with its side effects)."""

    def __init__(self, od: odmod.ObjectDictionary, drive: "CanopenDrive") -> None:
        self.object_dictionary = od
        self._drive = drive

    def _find(self, index: int, subindex: int) -> ODVariable:
        od = self.object_dictionary
        if index not in od:
            raise SdoAbortedError(ABORT_NO_OBJECT)
        obj = od[index]
        if not isinstance(obj, ODVariable):
            if subindex not in obj:
                raise SdoAbortedError(0x06090011)
            obj = obj[subindex]
        return obj

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        obj = self._find(index, subindex)
        if check_readable and not obj.readable:
            raise SdoAbortedError(0x06010001)
        return obj.encode_raw(self._drive.read_value(obj))

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        obj = self._find(index, subindex)
        if check_writable and not obj.writable:
            raise SdoAbortedError(ABORT_READ_ONLY)
        if obj.data_type in odmod.NUMBER_TYPES and 8 * len(data) != len(obj):
            raise SdoAbortedError(ABORT_LENGTH)
        self._drive.sdo_downloads += 1
        self._drive.write_value(obj, obj.decode_raw(bytes(data)))


class _Net:
    """The `network` of canopen's SdoServer: its responses go out through emit."""

    def __init__(self, emit: Callable[[int, bytes, float], None], silent: Callable[[], bool]) -> None:
        self._emit = emit
        self._silent = silent

    def send_message(self, can_id: int, data: Any, remote: bool = False) -> None:
        if not self._silent():
            self._emit(can_id, bytes(data), 0.0)


class _Pdo:
    """One PDO as its communication and mapping objects currently define it."""

    def __init__(self) -> None:
        self.cob = 0
        self.valid = False
        self.trans_type = 255
        self.event_timer_ms = 0
        self.entries: list[tuple[int, int]] = []      # (index, subindex)
        self.st = struct.Struct("<")
        self.sync_count = 0


class CanopenDrive:
    """The VCM amplifier. `on_frame(cob, data, now)` for bus input; `on_time(now)` when
    `next_event_s()` is due. Faults latch until a fault reset (controlword bit 7 rising
    edge) once the cause (an injected fault) is gone."""

    def __init__(self, plant: Any, faults: Any, node_id: int, params: Any, eds_path: str,
                 sync: Callable[[float], None], emit: Callable[[int, bytes, float], None],
                 boot_delay_s: float = 0.2, overcurrent_trip_a: float = 6.5,
                 fault_reaction_s: float = 1e-3, quick_stop_s: float = 2e-3) -> None:
        self.sync_listener = None          # called with `now` at each SYNC (the emulator's board)
        self.plant = plant
        self.faults = faults
        self.node = node_id
        self.params = params
        self._sync = sync
        self._emit = emit
        self.boot_delay_s = boot_delay_s
        self.overcurrent_trip_a = overcurrent_trip_a
        self.fault_reaction_s = fault_reaction_s
        self.quick_stop_s = quick_stop_s
        self.od = odmod.import_od(eds_path, node_id)
        self.sdo = SdoServer(f.SDO_RX_BASE + node_id, f.SDO_TX_BASE + node_id, _SdoNode(self.od, self))
        self.sdo.network = _Net(emit, lambda: self.faults.can_silent)
        self.values: dict[tuple[int, int], Any] = {}
        self.rpdo = _Pdo()
        self.tpdo = _Pdo()
        self._rpdo_latched: bytes | None = None
        self.nmt_state = NMT_INIT
        self.state = NOT_READY
        self.cw = 0
        self.applied_a = 0.0
        self.fault_code = 0
        self.rpdo_count = 0
        self.tpdo_count = 0
        self.sync_count = 0
        self.emcy_sent: list[int] = []          # codes, for tests and `status`
        #: (EMCY code, time of the trip, time of the last RPDO1 / master heartbeat heard), monotonic s
        self.watchdog_trips: list[tuple[int, float, float]] = []
        self.last_rpdo_cw: int | None = None
        self.last_rpdo_target_a: float | None = None
        self.bootups = 0
        self.sdo_downloads = 0
        self.nmt_commands = 0
        # timers (INF = not armed)
        self.boot_due_s = INF
        self.next_heartbeat_s = INF
        self.last_rpdo_s = INF                  # RPDO event-timer monitoring starts at the first RPDO1
        self.last_master_hb_s = INF             # heartbeat consumer starts at the first heartbeat
        self.fault_reaction_end_s = INF
        self.quick_stop_end_s = INF
        self.next_tpdo_timer_s = INF
        self._rpdo_expired = False
        self._hb_expired = False
        self._last_tpdo_sw = -1
        self._sync_cob = f.SYNC_ID
        self._hb_cob = -1                       # heartbeat consumer: COB of the monitored node
        self._load_defaults(all_objects=True)

    # -- power on / reset ---------------------------------------------------------------------
    def power_on(self, now: float) -> None:
        """Start booting: boot-up message after boot_delay_s (CiA 301 7.3.2.1)."""
        self._reset(now, all_objects=True)

    def _reset(self, now: float, all_objects: bool) -> None:
        self.nmt_state = NMT_INIT
        self._load_defaults(all_objects)
        if all_objects:
            self.state = NOT_READY if not self.faults.amp_fault else FAULT
            self.cw = 0
        self._set_current(now, 0.0)
        self._rpdo_latched = None
        self.next_heartbeat_s = INF
        self.last_rpdo_s = self.last_master_hb_s = INF
        self.fault_reaction_end_s = self.quick_stop_end_s = INF
        self.next_tpdo_timer_s = INF
        self.boot_due_s = now + self.boot_delay_s

    def _load_defaults(self, all_objects: bool) -> None:
        if all_objects:
            self.values.clear()
        else:
            for key in [k for k in self.values if k[0] in _COMM_AREA]:
                del self.values[key]
        self._rebuild_pdo(self.rpdo, f.OD_RPDO1_COMM, f.OD_RPDO1_MAP)
        self._rebuild_pdo(self.tpdo, f.OD_TPDO1_COMM, f.OD_TPDO1_MAP)
        self._refresh()

    def _refresh(self) -> None:
        self._sync_cob = self.value(f.OD_COB_ID_SYNC) & 0x7FF
        hb = self.value(f.OD_HB_CONSUMER, 1)
        self._hb_cob = f.HEARTBEAT_BASE + ((hb >> 16) & 0x7F) if hb & 0xFFFF and (hb >> 16) & 0x7F else -1

    def _boot_done(self, now: float) -> None:
        self.boot_due_s = INF
        self.nmt_state = f.HB_PRE_OPERATIONAL
        self.bootups += 1
        if self.state == NOT_READY:
            self.state = SOD                                     # CiA 402 transition 1
        if not self.faults.can_silent:
            self._emit(f.HEARTBEAT_BASE + self.node, bytes((f.HB_BOOTUP,)), 0.0)
        self._arm_heartbeat(now)

    # -- object access (SDO and internal) ----------------------------------------------------------
    def _obj(self, index: int, sub: int = 0) -> ODVariable:
        o = self.od[index]
        return o if isinstance(o, ODVariable) else o[sub]

    def value(self, index: int, sub: int = 0) -> Any:
        return self.read_value(self._obj(index, sub))

    def read_value(self, obj: ODVariable) -> Any:
        i, s = obj.index, obj.subindex
        if i == f.OD_STATUSWORD:
            return self.statusword()
        if i == f.OD_CONTROLWORD:
            return self.cw
        if i == f.OD_MODES_DISPLAY:
            return self.values.get((f.OD_MODES, 0), self.od[f.OD_MODES].default)
        if i == f.OD_CURRENT_ACTUAL or i == f.OD_TORQUE_ACTUAL:
            return _clamp16(round(self.plant.applied_current_a / self._a_per_mille()))
        if i == 0x2078:
            return int(round(self.plant.applied_current_a * 1e6))
        if i == 0x2079:
            return _clamp16(round(self.coil_voltage_v() * 100.0))
        if i == f.OD_ERROR_CODE:
            return self.fault_code
        if i == f.OD_ERROR_REGISTER:
            return 0x01 if self.state in (FAULT, FAULT_REACTION) else 0
        v = self.values.get((i, s))
        if v is not None:
            return v
        if obj.value is not None:
            return obj.value
        if obj.default is not None:
            return obj.default
        raise SdoAbortedError(0x060A0023)

    def write_value(self, obj: ODVariable, value: Any, now: float | None = None) -> None:
        """An SDO download (or a PDO-mapped write): checks, stores, side effects."""
        i, s = obj.index, obj.subindex
        if i in (f.OD_RPDO1_MAP, f.OD_TPDO1_MAP):
            self._check_map_write(i, s, value)
        elif i in (f.OD_RPDO1_COMM, f.OD_TPDO1_COMM) and s == 2 and not (value <= 240 or value >= 254):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif i == f.OD_MODES and not self._mode_supported(value):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif i == f.OD_ABORT_CONNECTION and value not in (0, 1, 2, 3):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if i == f.OD_CONTROLWORD:
            self.cw_in(value, self._now if now is None else now)
            return
        self.values[(i, s)] = value
        if i in (f.OD_RPDO1_COMM, f.OD_RPDO1_MAP):
            self._rebuild_pdo(self.rpdo, f.OD_RPDO1_COMM, f.OD_RPDO1_MAP)
        elif i in (f.OD_TPDO1_COMM, f.OD_TPDO1_MAP):
            self._rebuild_pdo(self.tpdo, f.OD_TPDO1_COMM, f.OD_TPDO1_MAP)
        elif i == f.OD_HB_PRODUCER:
            self._arm_heartbeat(self._now if now is None else now)
        elif i in (f.OD_COB_ID_SYNC, f.OD_HB_CONSUMER):
            self._refresh()
        elif i in (f.OD_TARGET_TORQUE, 0x2071, f.OD_MODES, f.OD_MAX_CURRENT, f.OD_MAX_TORQUE):
            self._apply_output(self._now if now is None else now)

    def _mode_supported(self, mode: int) -> bool:
        supported = self.value(f.OD_SUPPORTED_MODES)
        return mode == 0 or (1 <= mode <= 16 and bool(supported >> (mode - 1) & 1))

    def _check_map_write(self, index: int, sub: int, value: int) -> None:
        """CiA 301 7.5.2.36 procedure: PDO invalid (COB-ID bit 31), sub 0 = 0, entries, sub 0 = n."""
        comm = f.OD_RPDO1_COMM if index == f.OD_RPDO1_MAP else f.OD_TPDO1_COMM
        if self.value(comm, 1) & f.PDO_COB_INVALID == 0:
            raise SdoAbortedError(ABORT_DEVICE_STATE)
        if sub == 0:
            bits = 0
            for k in range(1, value + 1):
                entry = self.value(index, k)
                bits += entry & 0xFF
                self._check_entry(index, entry)
            if bits > 64:
                raise SdoAbortedError(ABORT_PDO_TOO_LONG)
        else:
            if self.value(index, 0) != 0:
                raise SdoAbortedError(ABORT_DEVICE_STATE)
            if value:
                self._check_entry(index, value)

    def _check_entry(self, map_index: int, entry: int) -> None:
        i, s, bits = f.split_map_entry(entry)
        try:
            obj = self._obj(i, s)
        except KeyError:
            raise SdoAbortedError(ABORT_NO_OBJECT) from None
        receive = map_index == f.OD_RPDO1_MAP
        if not obj.pdo_mappable or (receive and not obj.writable) or (not receive and not obj.readable):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if len(obj) != bits:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    def _rebuild_pdo(self, pdo: _Pdo, comm: int, mapping: int) -> None:
        cob = self.value(comm, 1)
        pdo.cob = cob & 0x7FF
        pdo.valid = cob & f.PDO_COB_INVALID == 0
        pdo.trans_type = self.value(comm, 2)
        pdo.event_timer_ms = self.value(comm, 5)
        entries = []
        fmt = "<"
        for k in range(1, self.value(mapping, 0) + 1):
            i, s, bits = f.split_map_entry(self.value(mapping, k))
            obj = self._obj(i, s)
            entries.append((i, s))
            fmt += f.int_format(bits, obj.data_type in odmod.SIGNED_TYPES)
        pdo.entries = entries
        pdo.st = struct.Struct(fmt)
        pdo.sync_count = 0

    # -- helpers -----------------------------------------------------------------------------------------
    _now = 0.0

    def _a_per_mille(self) -> float:
        return self.value(f.OD_RATED_CURRENT) * 1e-6        # 0x6075 mA -> A per 1/1000

    def _set_current(self, now: float, current_a: float) -> None:
        self._sync(now)
        self.applied_a = current_a
        self.plant.set_current(current_a)

    def holds_between_syncs(self) -> bool:
        """The output changes only at a SYNC (RPDO1 synchronous), so the
        plant's input until the next SYNC is known (the emulator's plant lead)."""
        return self.rpdo.valid and self.rpdo.trans_type <= 240

    def statusword(self) -> int:
        return STATUSWORD[self.state]

    def coil_voltage_v(self) -> float:
        p = self.params
        v = p.coil_resistance_ohm * self.plant.applied_current_a + p.back_emf_v_s_per_m * self.plant.velocity_m_per_s
        return max(-p.voltage_limit_v, min(p.voltage_limit_v, v))

    def _send_emcy(self, code: int, register: int) -> None:
        self.emcy_sent.append(code)
        if len(self.emcy_sent) > 64:
            del self.emcy_sent[:32]
        if not self.faults.can_silent:
            self._emit(f.EMCY_BASE + self.node, f.pack_emcy(code, register), 0.0)

    def raise_fault(self, now: float, code: int, register: int) -> None:
        """CiA 402: any state -> FAULT REACTION ACTIVE (output off) -> FAULT (transition 14)."""
        if self.state in (FAULT, FAULT_REACTION):
            return
        self.state = FAULT_REACTION
        self.fault_code = code
        self._set_current(now, 0.0)
        self.fault_reaction_end_s = now + self.fault_reaction_s
        self.quick_stop_end_s = INF
        self._send_emcy(code, register | f.ERR_REG_GENERIC)
        self._state_changed()

    def _connection_lost(self, now: float, code: int) -> None:
        """0x6007 abort connection option code: 0 none, 1 fault, 2 disable voltage, 3 quick stop."""
        self.watchdog_trips.append((code, now, self.last_rpdo_s if code == f.EMCY_RPDO_TIMEOUT else self.last_master_hb_s))
        if len(self.watchdog_trips) > 16:
            del self.watchdog_trips[:8]
        self._send_emcy(code, f.ERR_REG_COMMUNICATION)
        option = self.value(f.OD_ABORT_CONNECTION)
        if option == 1:
            self.raise_fault(now, code, f.ERR_REG_COMMUNICATION)
        elif option == 2:
            self._enter(now, SOD)
        elif option == 3:
            self._enter(now, QUICK_STOP)

    def _enter(self, now: float, state: str) -> None:
        if state == self.state:
            return
        self.state = state
        if state == QUICK_STOP:
            option = self.value(f.OD_QUICK_STOP_OPTION)
            self.quick_stop_end_s = now + self.quick_stop_s if 1 <= option <= 4 else INF
            if option == 0:
                self.state = SOD
        else:
            self.quick_stop_end_s = INF
        self._apply_output(now)
        self._state_changed()

    def _state_changed(self) -> None:
        tp = self.tpdo
        if tp.valid and tp.trans_type >= 254 and self.nmt_state == f.HB_OPERATIONAL:
            sw = self.statusword()
            if sw != self._last_tpdo_sw:
                self._send_tpdo()

    # -- CiA 402 state machine (controlword, CiA 402 6.3) -------------------------------------------------
    def cw_in(self, cw: int, now: float) -> None:
        prev = self.cw
        self.cw = cw
        st = self.state
        if st in (NOT_READY, FAULT_REACTION):
            return
        if st == FAULT:
            if cw & 0x80 and not prev & 0x80 and not self.faults.amp_fault:     # transition 15
                self.fault_code = 0
                self._send_emcy(f.EMCY_NO_ERROR, 0)
                self._enter(now, SOD)
            return
        if cw & 0x80:
            return                                     # fault reset outside FAULT: no command
        if cw & 0x02 == 0:                             # disable voltage: 7, 9, 10, 12
            self._enter(now, SOD)
        elif cw & 0x04 == 0:                           # quick stop: 7, 10 -> SOD; 11 -> QSA
            self._enter(now, QUICK_STOP if st in (OP_ENABLED, QUICK_STOP) else SOD)
        elif st == QUICK_STOP:
            if cw & 0x0F == 0x0F and self.value(f.OD_QUICK_STOP_OPTION) >= 5:
                self._enter(now, OP_ENABLED)           # 16
        elif cw & 0x0F == 0x06:                        # shutdown: 2, 6, 8
            self._enter(now, READY)
        elif cw & 0x0F == 0x07:                        # switch on: 3, 5
            if st in (READY, OP_ENABLED):
                self._enter(now, SWITCHED_ON)
        elif cw & 0x0F == 0x0F:                        # enable operation: 4 (3 + 4 from READY)
            if st in (SWITCHED_ON, READY):
                self._enter(now, OP_ENABLED)
        if self.faults.amp_fault and self.state not in (FAULT, FAULT_REACTION):
            self.raise_fault(now, self.faults.amp_fault, 0)

    def demand_a(self) -> float:
        """Current demand: 0x6071 (per mille of rated current via 0x6075) + vendor 0x2071 uA."""
        return self.value(f.OD_TARGET_TORQUE) * self._a_per_mille() + self.value(0x2071) * 1e-6

    def _apply_output(self, now: float) -> None:
        if self.state == OP_ENABLED and self.value(f.OD_MODES) in (f.MODE_CST, f.MODE_PROFILE_TORQUE):
            target_a = self.demand_a()
            if abs(target_a) > self.overcurrent_trip_a:
                self.raise_fault(now, f.EMCY_OVER_CURRENT, f.ERR_REG_CURRENT)
                return
            per_mille = min(self.value(f.OD_MAX_CURRENT), self.value(f.OD_MAX_TORQUE))
            lim_a = per_mille * self._a_per_mille()
            self._set_current(now, max(-lim_a, min(lim_a, target_a)))
        elif self.applied_a != 0.0:
            self._set_current(now, 0.0)

    # -- bus input ----------------------------------------------------------------------------------------
    def on_frame(self, cob: int, data: bytes, now: float) -> None:
        if self.faults.can_silent:
            return
        self._now = now
        nmt = self.nmt_state
        if cob == f.NMT_ID:
            if len(data) >= 2 and data[1] in (0, self.node) and nmt != NMT_INIT:
                self._nmt(data[0], now)
            return
        if nmt == NMT_INIT or nmt == f.HB_STOPPED:
            return
        if cob == self.sdo.rx_cobid:
            if len(data) == 8:
                self.sdo.on_request(cob, bytearray(data), now)
            return
        if cob == self._hb_cob:
            self.last_master_hb_s = now
            self._hb_expired = False
            return
        if nmt != f.HB_OPERATIONAL:
            return
        if cob == self._sync_cob:
            self._on_sync(now)
        elif self.rpdo.valid and cob == self.rpdo.cob:
            self._on_rpdo(data, now)

    def _nmt(self, cmd: int, now: float) -> None:
        self.nmt_commands += 1
        if cmd == f.NMT_START:
            self.nmt_state = f.HB_OPERATIONAL
        elif cmd in (f.NMT_STOP, f.NMT_PRE_OPERATIONAL):
            was = self.nmt_state
            self.nmt_state = f.HB_STOPPED if cmd == f.NMT_STOP else f.HB_PRE_OPERATIONAL
            self.last_rpdo_s = INF
            self._rpdo_latched = None
            if was == f.HB_OPERATIONAL and self.state in (OP_ENABLED, QUICK_STOP):
                self._enter(now, SOD)                # no PDO, no setpoint: output off
        elif cmd == f.NMT_RESET_NODE:
            self._reset(now, all_objects=True)
        elif cmd == f.NMT_RESET_COMM:
            self._reset(now, all_objects=False)
            if self.state in (OP_ENABLED, QUICK_STOP):
                self._enter(now, SOD)

    def _on_rpdo(self, data: bytes, now: float) -> None:
        pdo = self.rpdo
        n = pdo.st.size
        if len(data) != n:
            # CiA 301 7.2.2.5: not processed; 0x8210 too short, 0x8220 too long
            self._send_emcy(f.EMCY_PDO_LENGTH if len(data) < n else f.EMCY_PDO_LENGTH_EXCEEDED,
                            f.ERR_REG_COMMUNICATION)
            return
        self.rpdo_count += 1
        self.last_rpdo_s = now
        self._rpdo_expired = False
        if pdo.trans_type <= 240:
            self._rpdo_latched = bytes(data)             # applied at the next SYNC
        else:
            self._apply_rpdo(data, now)
        cw, target = self._peek_rpdo(data)
        self.last_rpdo_cw = cw
        self.last_rpdo_target_a = target

    def _peek_rpdo(self, data: bytes) -> tuple[int | None, float | None]:
        cw = None
        target = 0.0
        for (i, s), v in zip(self.rpdo.entries, self.rpdo.st.unpack(data)):
            if i == f.OD_CONTROLWORD:
                cw = v
            elif i == f.OD_TARGET_TORQUE:
                target += v * self._a_per_mille()
            elif i == 0x2071:
                target += v * 1e-6
        return cw, target

    def _apply_rpdo(self, data: bytes, now: float) -> None:
        cw = None
        for (i, s), v in zip(self.rpdo.entries, self.rpdo.st.unpack(data)):
            if i == f.OD_CONTROLWORD:
                cw = v
            else:
                self.values[(i, s)] = v
        if cw is not None:
            self.cw_in(cw, now)
        self._apply_output(now)

    def _on_sync(self, now: float) -> None:
        if self.sync_listener is not None:
            self.sync_listener(now, self.value(0x1006) * 1e-6)   # the emulator's board (devices.py); 0x1006 = period [us]
        self.sync_count += 1
        latched, self._rpdo_latched = self._rpdo_latched, None
        if latched is not None:
            self._apply_rpdo(latched, now)
        tp = self.tpdo
        if tp.valid and 1 <= tp.trans_type <= 240 or tp.valid and tp.trans_type == 0:
            tp.sync_count += 1
            if tp.trans_type == 0 or tp.sync_count >= tp.trans_type:
                tp.sync_count = 0
                self._sync(now)
                self._send_tpdo()

    def _send_tpdo(self) -> None:
        flt = self.faults
        tp = self.tpdo
        self._last_tpdo_sw = self.statusword()
        if flt.drop_tpdo > 0:
            flt.drop_tpdo -= 1
            return
        self.tpdo_count += 1
        data = tp.st.pack(*[self.read_value(self._obj(i, s)) for i, s in tp.entries])
        self._emit(tp.cob, data, flt.tpdo_delay_s)

    # -- timers -----------------------------------------------------------------------------------------------
    def _arm_heartbeat(self, now: float) -> None:
        ms = self.value(f.OD_HB_PRODUCER)
        self.next_heartbeat_s = now + ms * 1e-3 if ms and self.nmt_state != NMT_INIT else INF

    def _rpdo_deadline(self) -> float:
        ms = self.rpdo.event_timer_ms
        if ms and self.state in (OP_ENABLED, QUICK_STOP) and not self._rpdo_expired:
            return self.last_rpdo_s + ms * 1e-3
        return INF

    def _hb_deadline(self) -> float:
        hb = self.value(f.OD_HB_CONSUMER, 1)
        ms = hb & 0xFFFF
        if ms and (hb >> 16) & 0x7F and self.state in (OP_ENABLED, QUICK_STOP) and not self._hb_expired:
            return self.last_master_hb_s + ms * 1e-3
        return INF

    def next_event_s(self) -> float:
        t = min(self.boot_due_s, self.next_heartbeat_s, self.fault_reaction_end_s, self.quick_stop_end_s,
                self._rpdo_deadline(), self._hb_deadline())
        if self.faults.amp_fault and self.state not in (FAULT, FAULT_REACTION) and self.nmt_state != NMT_INIT:
            t = 0.0
        return t

    def watchdog_due(self, now: float) -> bool:
        return now > self._rpdo_deadline() or now > self._hb_deadline()

    def on_time(self, now: float) -> None:
        self._now = now
        flt = self.faults
        if now >= self.boot_due_s:
            self._boot_done(now)
        if self.nmt_state == NMT_INIT:
            return
        if now > self._rpdo_deadline():
            self._rpdo_expired = True
            self._connection_lost(now, f.EMCY_RPDO_TIMEOUT)
        if now > self._hb_deadline():
            self._hb_expired = True
            self._connection_lost(now, f.EMCY_HEARTBEAT)
        if now >= self.fault_reaction_end_s:
            self.fault_reaction_end_s = INF
            self.state = FAULT
            self._state_changed()
        if now >= self.quick_stop_end_s:
            self.quick_stop_end_s = INF
            self._enter(now, SOD)                                # transition 12 after the stop
        if flt.amp_fault and self.state not in (FAULT, FAULT_REACTION):
            self.raise_fault(now, flt.amp_fault, 0)
        if now >= self.next_heartbeat_s:
            self._arm_heartbeat(now)
            if not flt.can_silent and not flt.no_heartbeat:
                self._emit(f.HEARTBEAT_BASE + self.node, bytes((self.nmt_state,)), 0.0)


def _clamp16(v: int) -> int:
    return max(-32768, min(32767, int(v)))


class DriveOnBus:
    """The emulated drive alone on a python-can bus (e.g. `virtual`), run by a thread:
    for tests of the node itself against another CANopen implementation in-process. The
    plant is the friction stage of eq. 1, advanced to each event."""

    def __init__(self, bus: Any, node_id: int = 1, eds_path: str | None = None, boot_delay_s: float = 0.05) -> None:
        import threading
        import time as _time

        from sim_backend.devices import Faults
        from sim_backend.params import StageParams
        from sim_backend.plant import FrictionStage

        self.bus = bus
        self.params = StageParams()
        self.plant = FrictionStage(self.params, 400e-6)
        self.faults = Faults()
        self._t_last = _time.monotonic()
        self._clock = _time.monotonic
        self.lock = threading.RLock()
        eds = eds_path or str(bundled("eds/nctf-emu-vcm.eds"))
        self.drive = CanopenDrive(self.plant, self.faults, node_id, self.params, eds, self._sync, self._emit,
                                  boot_delay_s=boot_delay_s)
        self._running = True
        self.drive.power_on(self._clock())
        self._thread = threading.Thread(target=self._run, name="nctf-drive-on-bus", daemon=True)
        self._thread.start()

    def _sync(self, now: float) -> None:
        dt = now - self._t_last
        if dt > 0.0:
            self.plant.advance(min(dt, 1.0))
            self._t_last = now

    def _emit(self, cob: int, data: bytes, delay_s: float) -> None:
        import can
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def _run(self) -> None:
        while self._running:
            now = self._clock()
            with self.lock:
                timeout = max(0.0, min(self.drive.next_event_s() - now, 0.01))
            msg = self.bus.recv(timeout=timeout)
            with self.lock:
                now = self._clock()
                if msg is not None and not msg.is_error_frame and not msg.is_remote_frame:
                    self.drive.on_frame(msg.arbitration_id, bytes(msg.data), now)
                self.drive.on_time(now)

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=2.0)
        self.bus.shutdown()
