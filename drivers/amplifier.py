"""VCM amplifier driver: a CiA 402 drive in cyclic current mode on CAN (python-can),
framing in drivers.cia402_framing. It applies the current i of eq. 1 (force Kf i).

Real-time rules: no python-can Notifier and no thread; the tick drains the bus with
`recv(timeout=0)`, sends one RPDO1 and polls for this tick's TPDO1 up to a deadline.
The driver turns EMCY, a fault statusword, a lost operational state or a missing TPDO1
into a fault and never re-enables the drive by itself.
"""

from __future__ import annotations

import socket
import time
from typing import Any, Callable

from hal.errors import FAULT_ACTUATOR, FAULT_NONE, HalError
from drivers import cia402_framing as f
from drivers.config import AmplifierConfig

D_EMCY = "amplifier: EMCY received"
D_FAULT_SW = "amplifier: statusword reports a fault"
D_LEFT_ENABLED = "amplifier: drive left operation enabled"
D_NO_TPDO = "amplifier: TPDO1 missing"
D_NMT = "amplifier: drive left NMT operational"
D_BUS = "amplifier: CAN bus error"
D_CLOSED = "amplifier: bus not open"

_POLL_S = 2e-3   # retry interval of the start-up requests


class Amplifier:
    """One CiA 402 drive. `exchange(controlword, current_a)` is the tick call."""

    def __init__(self, cfg: AmplifierConfig, bus_factory: Callable[..., Any] | None = None) -> None:
        self.cfg = cfg
        self.node = cfg.node_id
        if cfg.interface == "socketcand":
            where = f"socketcand {cfg.host}:{cfg.port} channel {cfg.channel}"
        else:
            where = f"{cfg.interface} {cfg.channel}"
        self.device = f"amplifier node {cfg.node_id} on {where}"
        self._bus_factory = bus_factory
        self._bus = None
        self.tpdo_id = f.TPDO1_BASE + self.node
        self.rpdo_id = f.RPDO1_BASE + self.node
        self.emcy_id = f.EMCY_BASE + self.node
        self.hb_id = f.HEARTBEAT_BASE + self.node
        self._msg = None
        self._deadline_s = cfg.tpdo_deadline_s
        self._accept_late = cfg.tpdo_accept_late
        self._tolerance = cfg.tpdo_miss_tolerance
        self._limit_a = cfg.current_limit_a
        self._awaiting = False
        self._misses = 0
        self._expect_enabled = False
        self._expect_operational = False
        self._fault_detail = ""        # latched by the frame handler
        # last values seen
        self.statusword = -1
        self.actual_current_a = 0.0
        self.coil_voltage_v = 0.0
        self.nmt_state = -1
        self.last_emcy_code = -1
        self.last_emcy_register = 0
        self.tpdo_count = 0
        self.missed_tpdo = 0
        self.detail = ""

    # -- set-up (not tick-safe) ----------------------------------------------------------
    def open(self) -> None:
        import can

        cfg = self.cfg
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (self.tpdo_id, self.emcy_id, self.hb_id)]
        kwargs: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel, "can_filters": filters}
        if cfg.interface == "socketcand":
            # python-can retries a refused connection for 10 s: probe first for a clear message
            try:
                socket.create_connection((cfg.host, cfg.port), timeout=1.0).close()
            except OSError as exc:
                raise HalError(f"cannot connect to the socketcand server: {exc} (is `nctf emulate` running?)",
                               device=self.device) from None
            kwargs.update(host=cfg.host, port=cfg.port, tcp_tune=True)
        try:
            factory = self._bus_factory or can.Bus
            self._bus = factory(**kwargs)
        except Exception as exc:  # noqa: BLE001 - python-can raises many kinds
            raise HalError(f"cannot open the CAN bus: {type(exc).__name__}: {exc}", device=self.device) from None
        self._msg = can.Message(arbitration_id=self.rpdo_id, data=bytearray(f.RPDO1_LEN), is_extended_id=False)

    def close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is None:
            return
        try:
            self._send_rpdo(bus, f.CW_SHUTDOWN, 0)
            import can
            bus.send(can.Message(arbitration_id=f.NMT_ID, data=f.nmt(f.NMT_PRE_OPERATIONAL, self.node), is_extended_id=False))
        except Exception:  # noqa: BLE001
            pass
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001
            pass

    def _require_bus(self):
        if self._bus is None:
            raise HalError("bus not open", device=self.device)
        return self._bus

    def _send_rpdo(self, bus, controlword: int, current_ua: int) -> None:
        msg = self._msg
        f.RPDO1_STRUCT.pack_into(msg.data, 0, controlword, current_ua)
        bus.send(msg)

    def _wait_tpdo(self, timeout_s: float) -> bool:
        """Wait (blocking, set-up only) for one TPDO1; handles EMCY and heartbeat too."""
        bus = self._require_bus()
        end = time.monotonic() + timeout_s
        self._awaiting = True
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return False
            msg = bus.recv(timeout=left)
            if msg is not None:
                self._handle(msg)
                if not self._awaiting:
                    return True

    def _emcy_text(self) -> str:
        if self.last_emcy_code < 0:
            return "no EMCY received"
        return f"last EMCY 0x{self.last_emcy_code:04X} ({f.emcy_name(self.last_emcy_code)}, error register 0x{self.last_emcy_register:02X})"

    def _sw_text(self) -> str:
        if self.statusword < 0:
            return "no statusword yet"
        return f"statusword 0x{self.statusword:04X} ({f.sw_state_name(self.statusword)})"

    def drain(self) -> None:
        bus = self._require_bus()
        msg = bus.recv(timeout=0.0)
        while msg is not None:
            self._handle(msg)
            msg = bus.recv(timeout=0.0)

    def start(self) -> None:
        """Heartbeat check, NMT start, one exchange to read the statusword."""
        import can

        bus = self._require_bus()
        cfg = self.cfg
        self._expect_enabled = self._expect_operational = False
        self._fault_detail = ""
        self.drain()
        if cfg.heartbeat_timeout_s > 0 and self.nmt_state < 0:
            end = time.monotonic() + cfg.heartbeat_timeout_s
            while self.nmt_state < 0 and time.monotonic() < end:
                msg = bus.recv(timeout=max(0.0, end - time.monotonic()))
                if msg is not None:
                    self._handle(msg)
            if self.nmt_state < 0:
                raise HalError(f"no heartbeat (id 0x{self.hb_id:03X}) within {cfg.heartbeat_timeout_s:g} s: "
                               "is the drive powered, on this bus, with this node id?", device=self.device)
        bus.send(can.Message(arbitration_id=f.NMT_ID, data=f.nmt(f.NMT_START, self.node), is_extended_id=False))
        sw = self._request(f.CW_SHUTDOWN, "NMT start + shutdown")
        if f.sw_fault(sw):
            raise HalError(f"the drive is in fault: {self._sw_text()}, {self._emcy_text()}; clear the cause and reset",
                           code="actuator", device=self.device)
        self._expect_operational = True
        self._fault_detail = ""

    def _request(self, controlword: int, what: str) -> int:
        """Send RPDO1(controlword, 0 A) until a TPDO1 answers; returns the statusword."""
        bus = self._require_bus()
        end = time.monotonic() + self.cfg.step_timeout_s
        while time.monotonic() < end:
            self._send_rpdo(bus, controlword, 0)
            if self._wait_tpdo(min(_POLL_S * 5, max(0.0, end - time.monotonic()))):
                return self.statusword
        raise HalError(f"{what}: no TPDO1 (id 0x{self.tpdo_id:03X}) answered RPDO1 (id 0x{self.rpdo_id:03X}) "
                       f"within {self.cfg.step_timeout_s:g} s; {self._sw_text()}, heartbeat NMT state "
                       f"{'none' if self.nmt_state < 0 else hex(self.nmt_state)}", device=self.device)

    def enable_sequence(self) -> None:
        """CiA 402: 0x06 shutdown -> ready to switch on; 0x07 -> switched on; 0x0F ->
        operation enabled. Each step is checked on the statusword within step_timeout_s."""
        self.drain()
        if self._fault_detail:
            raise HalError(f"cannot enable: {self._fault_detail}; {self._sw_text()}, {self._emcy_text()}",
                           code="actuator", device=self.device)
        steps = ((f.CW_SHUTDOWN, f.SW_READY_TO_SWITCH_ON, "shutdown 0x06"),
                 (f.CW_SWITCH_ON, f.SW_SWITCHED_ON, "switch on 0x07"),
                 (f.CW_ENABLE_OPERATION, f.SW_OPERATION_ENABLED, "enable operation 0x0F"))
        for cw, want, what in steps:
            end = time.monotonic() + self.cfg.step_timeout_s
            while True:
                sw = self._request(cw, f"controlword {what}")
                if f.sw_fault(sw):
                    self._send_rpdo(self._bus, f.CW_SHUTDOWN, 0)
                    raise HalError(f"controlword {what}: drive answered {self._sw_text()}, {self._emcy_text()}",
                                   code="actuator", device=self.device)
                if f.sw_is(sw, want):
                    break
                if time.monotonic() >= end:
                    self._send_rpdo(self._bus, f.CW_SHUTDOWN, 0)
                    raise HalError(f"controlword {what}: drive stayed in {self._sw_text()} for "
                                   f"{self.cfg.step_timeout_s:g} s", code="actuator", device=self.device)
                time.sleep(_POLL_S)
        self._awaiting = False
        self._misses = 0
        self._fault_detail = ""
        self._expect_enabled = True

    def disable(self) -> None:
        """Zero current + controlword shutdown (one frame, no wait: callable in the tick)."""
        self._expect_enabled = False
        bus = self._bus
        if bus is not None:
            self._send_rpdo(bus, f.CW_SHUTDOWN, 0)

    def fault_reset(self) -> bool:
        """Rising edge on controlword bit 7, then check the statusword. True when the
        drive is out of fault (it stays disabled)."""
        import can

        bus = self._require_bus()
        self._expect_enabled = False
        self.drain()
        if self.nmt_state != f.HB_OPERATIONAL:
            bus.send(can.Message(arbitration_id=f.NMT_ID, data=f.nmt(f.NMT_START, self.node), is_extended_id=False))
        self._fault_detail = ""
        try:
            self._request(f.CW_SHUTDOWN, "fault reset (edge low)")
            if f.sw_fault(self.statusword):
                self._request(f.CW_FAULT_RESET, "fault reset 0x80")
                sw = self._request(f.CW_SHUTDOWN, "fault reset (after)")
            else:
                sw = self.statusword
        except HalError:
            return False
        self._fault_detail = ""
        self._awaiting = False
        self._misses = 0
        self._expect_operational = True
        return not f.sw_fault(sw)

    # -- frame handler (tick-safe) ------------------------------------------------------------
    def _handle(self, msg) -> None:
        cob = msg.arbitration_id
        data = msg.data
        if cob == self.tpdo_id and len(data) >= f.TPDO1_LEN:
            sw, ua, v10 = f.TPDO1_STRUCT.unpack_from(data, 0)
            self.statusword = sw
            self.actual_current_a = ua * 1e-6
            self.coil_voltage_v = v10 * f.V_PER_LSB
            self.tpdo_count += 1
            if self._awaiting:
                self._awaiting = False
                self._misses = 0
            if sw & 0x4F == 0x08 or sw & 0x4F == 0x0F:
                if not self._fault_detail:
                    self._fault_detail = D_FAULT_SW
            elif self._expect_enabled and sw & 0x6F != 0x27:
                if not self._fault_detail:
                    self._fault_detail = D_LEFT_ENABLED
        elif cob == self.emcy_id:
            code, reg = f.unpack_emcy(data)
            if code != f.EMCY_NO_ERROR:
                self.last_emcy_code = code
                self.last_emcy_register = reg
                if not self._fault_detail:
                    self._fault_detail = D_EMCY
        elif cob == self.hb_id and len(data) >= 1:
            state = data[0]
            self.nmt_state = state
            if self._expect_operational and state != f.HB_OPERATIONAL and not self._fault_detail:
                self._fault_detail = D_NMT

    # -- hot path --------------------------------------------------------------------------------
    def exchange(self, controlword: int, current_a: float) -> int:
        """One tick: drain, RPDO1, poll for TPDO1 until the deadline. Returns FAULT_NONE or
        FAULT_ACTUATOR (`detail` says why). Once a fault is seen in this call, the frame
        sent is zero current + shutdown, never the requested current."""
        bus = self._bus
        if bus is None:
            self.detail = D_CLOSED
            return FAULT_ACTUATOR
        perf = time.perf_counter
        try:
            msg = bus.recv(0.0)
            while msg is not None:
                self._handle(msg)
                msg = bus.recv(0.0)
            if self._awaiting:            # the previous tick's TPDO1 never came (accept_late mode)
                self._awaiting = False
                self._misses += 1
                self.missed_tpdo += 1
                if self._misses > self._tolerance and not self._fault_detail:
                    self._fault_detail = D_NO_TPDO
            if self._fault_detail:
                self._send_rpdo(bus, f.CW_SHUTDOWN, 0)
                self.detail = self._fault_detail
                return FAULT_ACTUATOR
            lim = self._limit_a
            if current_a > lim:
                current_a = lim
            elif current_a < -lim:
                current_a = -lim
            if controlword != f.CW_ENABLE_OPERATION:
                current_a = 0.0
            self._send_rpdo(bus, controlword, int(round(current_a * 1e6)))
            self._awaiting = True
            deadline = perf() + self._deadline_s
            while True:
                msg = bus.recv(0.0)
                if msg is not None:
                    self._handle(msg)
                    if not self._awaiting:
                        break
                elif perf() >= deadline:
                    break
            if self._awaiting and not self._accept_late:
                self._awaiting = False
                self._misses += 1
                self.missed_tpdo += 1
                if self._misses > self._tolerance and not self._fault_detail:
                    self._fault_detail = D_NO_TPDO
        except Exception:  # noqa: BLE001 - a bus error is a fault, not an exception in the tick
            self.detail = D_BUS
            return FAULT_ACTUATOR
        if self._fault_detail:
            self.detail = self._fault_detail
            return FAULT_ACTUATOR
        return FAULT_NONE
