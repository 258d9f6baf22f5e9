"""VCM amplifier driver: a CiA 402 drive in cyclic synchronous torque (or vendor current)
mode on CAN. It applies the current i of eq. 1 (force Kf i).

Start-up (`configure`) is done by SDO with the `canopen` package (drivers.canopen_setup),
whose network is then disconnected: the loop uses a plain python-can bus, no Notifier, no
thread. Each tick: drain what has arrived (EMCY, heartbeat, the TPDO1 of the previous
SYNC), send RPDO1 (controlword + target) and SYNC (CiA 301 7.2.5: the drive latches the
RPDO at the SYNC and sends the TPDO1 sampled at it), then take that TPDO1 (statusword +
actual current) within `tpdo_deadline_s`, or, with `tpdo_deadline_s = 0`, at the next
tick's drain (no wait for a CAN round trip in the tick; docs/devices.md). EMCY faults, a
fault statusword, a lost operational state, a stale heartbeat, a missing TPDO1 or a lost
transport are a fault; the driver never re-enables the drive by itself.

On socketcand the loop reads and writes the TCP socket itself (drivers.socketcand_raw,
preallocated buffers) instead of python-can's recv/send, unless `socketcand_raw = false`.
"""

from __future__ import annotations

import dataclasses
import select
import socket
import struct
import time
from typing import Any, Callable

from drivers.canopen_setup import DriveReport, start_up
from drivers.config import AmplifierConfig
from drivers.socketcand_raw import SocketcandRaw
from drivers import cia402_framing as f
from hal.errors import FAULT_ACTUATOR, FAULT_NONE, HalError

D_EMCY = "amplifier: EMCY received"
D_FAULT_SW = "amplifier: statusword reports a fault"
D_LEFT_ENABLED = "amplifier: drive left operation enabled"
D_NO_TPDO = "amplifier: TPDO1 missing"
D_NMT = "amplifier: drive left NMT operational"
D_HB_AGE = "amplifier: no heartbeat from the drive within heartbeat_max_age_s"
D_TPDO_LEN = "amplifier: TPDO1 of the wrong length (garbled, or the mapping changed)"
D_BUS = "amplifier: CAN bus error"
D_LOST = "amplifier: CAN transport closed (socketcand server gone)"
D_STALLED = "amplifier: CAN transport stalled (socketcand server not reading frames)"
D_CLOSED = "amplifier: bus not open"
D_NOT_CONFIGURED = "amplifier: not configured"

_POLL_S = 2e-3   # pause between the steps of the enable sequence


def bus_fd(bus: Any) -> int:
    """A descriptor that select() can wait on for this bus, or -1 (poll instead).
    socketcan: the raw socket; socketcand: its TCP socket (python-can 4.6 keeps it private)."""
    try:
        return int(bus.fileno())
    except (NotImplementedError, AttributeError, OSError, ValueError):
        pass
    sock = getattr(bus, "_SocketCanDaemonBus__socket", None)
    if sock is not None:
        try:
            return sock.fileno()
        except OSError:
            return -1
    return -1


#: how long a socketcand server has to send its "< hi >" on connect
SOCKETCAND_GREETING_S = 2.0

#: cycles a fault reset waits for the statusword to leave fault (each one SYNC period)
FAULT_RESET_SETTLE_CYCLES = 4


def _lost_detail(raw: SocketcandRaw) -> str:
    """Why a lost raw connection is lost: the server stopped reading, or closed it."""
    return D_STALLED if raw.stalled else D_LOST


def _socketcand_socket(bus: Any) -> Any:
    return getattr(bus, "_SocketCanDaemonBus__socket", None)


class Amplifier:
    """One CiA 402 drive. Tick calls: `send_cycle(controlword, current_a)`, then `poll()`
    until `tpdo_done` or the deadline, then `finish()`; `exchange()` does all three."""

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
        self.fd = -1
        self._rl: list[int] = []
        self._none: tuple = ()
        self.report: DriveReport | None = None
        self.tpdo_id = f.TPDO1_BASE + self.node
        self.rpdo_id = f.RPDO1_BASE + self.node
        self.emcy_id = f.EMCY_BASE + self.node
        self.hb_id = f.HEARTBEAT_BASE + self.node
        self._rpdo_msg = None
        self._tcp = None
        self._raw: SocketcandRaw | None = None
        self._raw_made: SocketcandRaw | None = None
        self._sync_ascii = b""
        self._sync_msg = None
        self._master_hb_msg = None
        self._master_hb_every = 0        # ticks between master heartbeats (0 = none)
        self._master_hb_count = 0
        self._rpdo_st = struct.Struct("<Hh")
        self._tpdo_st = struct.Struct("<Hh")
        self._tpdo_len = 4
        self._target_per_a = 1.0
        self._actual_a_per_lsb = 1.0
        self._target_max = 0
        self._deadline_s = cfg.tpdo_deadline_s
        self._accept_late = cfg.tpdo_accept_late
        self._tolerance = cfg.tpdo_miss_tolerance
        tol = cfg.tpdo_miss_tolerance      # the fault's detail, formatted here (the tick only picks it)
        self._miss_detail = (f"{D_NO_TPDO} ({tol + 1} in a row; [hw.amplifier] tpdo_miss_tolerance = {tol})" if tol
                             else f"{D_NO_TPDO} ([hw.amplifier] tpdo_miss_tolerance = 0: none tolerated)")
        self._limit_a = cfg.current_limit_a
        self._hb_max_age_s = cfg.heartbeat_max_age_s
        self._warnings = frozenset(cfg.emcy_warnings)
        self._awaiting = False
        self._misses = 0
        self._expect_enabled = False
        self._expect_operational = False
        self._last_hb_s = 0.0
        self._fault_detail = ""        # latched by the frame handler
        self.reset_refusal = ""        # why the last fault_reset() failed, when not the statusword
        self.tpdo_done = True
        self.deadline = 0.0
        # last values seen
        self.statusword = -1
        self.actual_current_a = 0.0
        self.nmt_state = -1
        self.last_emcy_code = -1
        self.last_emcy_register = 0
        self.last_warning_code = -1
        self.warnings = 0
        self.tpdo_count = 0
        self.missed_tpdo = 0
        self.detail = ""
        self._on_frame_cb = self._on_frame      # bound once: no method object per tick

    # -- set-up (not tick-safe) ----------------------------------------------------------
    def _open_bus(self, filtered: bool) -> Any:
        import can

        cfg = self.cfg
        kwargs: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel}
        if filtered and cfg.interface == "socketcan":
            # kernel filters only: python-can's software filtering makes recv(timeout=0)
            # return None on a filtered-out frame while more wait in its buffer
            kwargs["can_filters"] = [{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                     for i in (self.tpdo_id, self.emcy_id, self.hb_id)]
        if cfg.interface == "socketcand":
            # python-can retries a refused connection for 10 s: probe first for a clear message
            # ... and a server that accepts but does not speak socketcand (another port,
            # a typo) would hang python-can's wait for "< hi >": check the greeting here
            try:
                probe = socket.create_connection((cfg.host, cfg.port), timeout=1.0)
            except OSError as exc:
                raise HalError(f"cannot connect to the socketcand server: {exc} (is `nctf emulate` running?)",
                               device=self.device) from None
            got = b""
            try:
                end = time.monotonic() + SOCKETCAND_GREETING_S
                while b">" not in got and time.monotonic() < end:
                    probe.settimeout(max(1e-3, end - time.monotonic()))
                    chunk = probe.recv(64)
                    if not chunk:
                        break
                    got += chunk
            except OSError:
                pass
            finally:
                probe.close()
            if not got.startswith(b"< hi >"):
                raise HalError(f"{cfg.host}:{cfg.port} is not a socketcand server: it sent "
                               f"{got[:40]!r} within {SOCKETCAND_GREETING_S:g} s, not '< hi >' (check [hw.amplifier] "
                               f"host and port)", device=self.device)
            kwargs.update(host=cfg.host, port=cfg.port, tcp_tune=True)
        elif cfg.interface == "socketcan":
            kwargs["bitrate"] = cfg.bitrate
        try:
            factory = self._bus_factory or can.Bus
            return factory(**kwargs)
        except Exception as exc:  # noqa: BLE001 - python-can raises many kinds
            raise HalError(f"cannot open the CAN bus: {type(exc).__name__}: {exc}", device=self.device) from None

    def open(self) -> None:
        """Only the socketcand probe (a clear error before any wait); configure() opens."""
        if self.cfg.interface == "socketcand":
            self._open_bus(False).shutdown()

    def configure(self, period_s: float, boot_timeout_s: float | None = None) -> DriveReport:
        """SDO start-up on a canopen network (then disconnected), then the plain bus of
        the loop. Raises HalError (the drive left disabled) on any mismatch.
        `boot_timeout_s`: instead of the config's wait for a booting drive (a reconnect)."""
        self.close()
        self._fault_detail = ""
        self._expect_enabled = self._expect_operational = False
        cfg = self.cfg if boot_timeout_s is None else dataclasses.replace(self.cfg, boot_timeout_s=boot_timeout_s)
        rep = start_up(cfg, self.device, period_s, self._open_bus(False))
        self.report = rep
        self._build(rep, period_s)
        self._bus = self._open_bus(True)
        self.fd = bus_fd(self._bus)
        self._rl = [self.fd] if self.fd >= 0 else []
        # socketcand: RPDO1 and SYNC in one TCP write (one loopback wake-up of the server
        # instead of two, ~50 us on this VM); python-can's own ASCII encoder, its socket
        self._tcp = _socketcand_socket(self._bus) if self.cfg.interface == "socketcand" else None
        self._raw = self._raw_made = None
        if self._tcp is not None:
            hb = self._master_hb_msg
            self._raw_made = SocketcandRaw(self._tcp, self.rpdo_id, self._rpdo_st.size, f.SYNC_ID,
                                           -1 if hb is None else hb.arbitration_id,
                                           b"" if hb is None else bytes(hb.data))
            if self.cfg.socketcand_raw:
                self._raw = self._raw_made
            # from here on no send may block the loop (python-can's path too: its sendall
            # then raises instead of waiting for a server that stopped reading)
            self._tcp.setblocking(False)
        self._last_hb_s = time.perf_counter()
        self.nmt_state = rep.nmt_state
        self.statusword = rep.statusword
        self._expect_operational = True
        return rep

    def _build(self, rep: DriveReport, period_s: float) -> None:
        import can

        rfmt = "<" + "".join(f.int_format(m.bits, m.signed) for m in rep.rpdo1)
        tfmt = "<" + "".join(f.int_format(m.bits, m.signed) for m in rep.tpdo1)
        self._rpdo_st = struct.Struct(rfmt)
        self._tpdo_st = struct.Struct(tfmt)
        self._tpdo_len = self._tpdo_st.size
        t = rep.rpdo1[1]
        self._target_max = (1 << (t.bits - 1)) - 1 if t.signed else (1 << t.bits) - 1
        self._target_per_a = 1.0 / rep.target_a_per_lsb
        self._actual_a_per_lsb = rep.actual_a_per_lsb
        self._limit_a = rep.current_limit_a
        self._rpdo_msg = can.Message(arbitration_id=self.rpdo_id, data=bytearray(self._rpdo_st.size), is_extended_id=False)
        self._sync_msg = can.Message(arbitration_id=f.SYNC_ID, data=bytearray(0), is_extended_id=False)
        if self.cfg.interface == "socketcand":
            from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message
            self._to_ascii = convert_can_message_to_ascii_message
            self._sync_ascii = convert_can_message_to_ascii_message(self._sync_msg).encode("ascii")
        if self._deadline_s <= 0.0 and not self._accept_late:
            raise HalError("tpdo_deadline_s = 0 (no in-tick wait) needs tpdo_accept_late = true: the TPDO1 "
                           "of a SYNC is taken at the next tick", code="config", device=self.device)
        if self.cfg.watchdog == "heartbeat_consumer":
            self._master_hb_msg = can.Message(arbitration_id=f.HEARTBEAT_BASE + self.cfg.master_node_id,
                                              data=bytearray((f.HB_OPERATIONAL,)), is_extended_id=False)
            self._master_hb_every = max(1, int(self.cfg.master_heartbeat_s / period_s))
        else:
            self._master_hb_msg = None
            self._master_hb_every = 0

    def close(self) -> None:
        bus, self._bus = self._bus, None
        self.fd = -1
        if bus is None:
            return
        try:
            self._send_rpdo_sync(bus, f.CW_SHUTDOWN, 0)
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
            raise HalError("not configured (bus not open)", device=self.device)
        return self._bus

    def _send_rpdo(self, bus, controlword: int, target: int) -> None:
        msg = self._rpdo_msg
        self._rpdo_st.pack_into(msg.data, 0, controlword, target)
        bus.send(msg)

    def _send_rpdo_sync(self, bus, controlword: int, target: int) -> None:
        """RPDO1 + SYNC: the raw socketcand path in one write, else python-can's sends."""
        raw = self._raw
        if raw is not None:
            self._rpdo_st.pack_into(raw.payload, 0, controlword, target)
            raw.send_cycle()
        else:
            self._send_rpdo(bus, controlword, target)
            bus.send(self._sync_msg)

    def _pump(self, bus) -> None:
        """Take in every frame waiting, without waiting (tick-safe). OSError on a lost
        transport (raw path: EOF latches D_LOST)."""
        raw = self._raw
        if raw is not None:
            raw.pump(self._on_frame)
            if raw.lost and not self._fault_detail:
                self._fault_detail = _lost_detail(raw)
            return
        msg = bus.recv(0.0)
        while msg is not None:
            self._on_frame(msg.arbitration_id, msg.data)
            msg = bus.recv(0.0)

    def _wait_frames(self, bus, timeout_s: float) -> None:
        """Set-up only: wait up to timeout_s for something, then take it in."""
        raw = self._raw
        if raw is not None:
            select.select(self._rl, self._none, self._none, timeout_s)
            self._pump(bus)
            return
        msg = bus.recv(timeout=timeout_s)
        if msg is not None:
            self._on_frame(msg.arbitration_id, msg.data)

    def use_path(self, raw: bool, tpdo_deadline_s: float | None = None) -> None:
        """Benchmarks only (`nctf bench drivers`): choose python-can's recv/send or the raw
        socketcand path, and the in-tick TPDO1 wait, between ticks of one run."""
        bus = self._require_bus()
        self._pump(bus)
        self._raw = self._raw_made if raw else None
        if tpdo_deadline_s is not None:
            self._deadline_s = tpdo_deadline_s

    def _emcy_text(self) -> str:
        if self.last_emcy_code < 0:
            return "no EMCY received"
        return (f"last EMCY 0x{self.last_emcy_code:04X} ({f.emcy_name(self.last_emcy_code)}, error register "
                f"0x{self.last_emcy_register:02X})")

    def _sw_text(self) -> str:
        if self.statusword < 0:
            return "no statusword yet"
        return f"statusword {f.statusword_text(self.statusword)}"

    def drain(self) -> None:
        self._pump(self._require_bus())

    def _cycle_blocking(self, controlword: int, what: str) -> int:
        """One RPDO1(controlword, 0) + SYNC, wait for its TPDO1 (set-up only). Returns the
        statusword; HalError if none within step_timeout_s."""
        bus = self._require_bus()
        self.drain()
        if self._awaiting:
            # the TPDO1 of the last tick's SYNC is still on its way (tpdo_deadline_s = 0 or
            # accept_late): take it first, or it would be read as the answer to this SYNC
            end = time.monotonic() + self.cfg.step_timeout_s
            while self._awaiting and time.monotonic() < end and not (self._raw is not None and self._raw.lost):
                self._wait_frames(bus, end - time.monotonic())
            self._awaiting = False
        if self._master_hb_msg is not None:
            # the drive's heartbeat consumer starts monitoring at the first master heartbeat
            # it hears (CiA 301 7.2.8.3.2): send one with every step, so the watchdog is
            # armed before operation enabled, not up to master_heartbeat_s after it
            if self._raw is not None:
                self._raw.send_extra()
            else:
                bus.send(self._master_hb_msg)
            self._master_hb_count = 0
        self._send_rpdo_sync(bus, controlword, 0)
        self._awaiting = True
        end = time.monotonic() + self.cfg.step_timeout_s
        while self._awaiting:
            left = end - time.monotonic()
            if left <= 0:
                self._awaiting = False
                raise HalError(f"{what}: no TPDO1 (id 0x{self.tpdo_id:03X}) answered SYNC within "
                               f"{self.cfg.step_timeout_s:g} s; {self._sw_text()}", device=self.device)
            self._wait_frames(bus, left)
            if self._raw is not None and self._raw.lost:
                self._awaiting = False
                raise HalError(f"{what}: {D_LOST}", code="actuator", device=self.device)
        return self.statusword

    def enable_sequence(self) -> None:
        """CiA 402: 0x06 shutdown -> ready to switch on; 0x07 -> switched on; 0x0F ->
        operation enabled, by RPDO1 + SYNC, each step checked on the statusword."""
        self.drain()
        if self._fault_detail:
            raise HalError(f"cannot enable: {self._fault_detail}; {self._sw_text()}, {self._emcy_text()}",
                           code="actuator", device=self.device)
        steps = ((f.CW_SHUTDOWN, f.SW_READY_TO_SWITCH_ON, "shutdown 0x06"),
                 (f.CW_SWITCH_ON, f.SW_SWITCHED_ON, "switch on 0x07"),
                 (f.CW_ENABLE_OPERATION, f.SW_OPERATION_ENABLED, "enable operation 0x0F"))
        try:
            for cw, want, what in steps:
                end = time.monotonic() + self.cfg.step_timeout_s
                while True:
                    sw = self._cycle_blocking(cw, f"controlword {what}")
                    if f.sw_fault(sw):
                        raise HalError(f"controlword {what}: drive answered {self._sw_text()}, {self._emcy_text()}",
                                       code="actuator", device=self.device)
                    if not sw & f.SW_BIT_REMOTE:
                        raise HalError(f"controlword {what}: statusword bit 9 (remote) cleared: {self._sw_text()}",
                                       code="actuator", device=self.device)
                    if f.sw_is(sw, want):
                        break
                    if time.monotonic() >= end:
                        raise HalError(f"controlword {what}: drive stayed in {self._sw_text()} for "
                                       f"{self.cfg.step_timeout_s:g} s", code="actuator", device=self.device)
                    time.sleep(_POLL_S)
        except BaseException:
            self.disable()
            raise
        self._awaiting = False
        self._misses = 0
        self._fault_detail = ""
        self._expect_enabled = True

    def disable(self) -> None:
        """Zero current + controlword shutdown, latched at a SYNC (two frames, no wait:
        callable in the tick)."""
        self._expect_enabled = False
        bus = self._bus
        if bus is not None and not (self._raw is not None and self._raw.lost):
            try:
                self._send_rpdo_sync(bus, f.CW_SHUTDOWN, 0)
            except Exception:  # noqa: BLE001 - disabling must not raise; the watchdog is the backstop
                pass

    def fault_reset(self) -> bool:
        """Rising edge on controlword bit 7, then check the statusword. True when the
        drive is out of fault (it stays disabled)."""
        import can

        bus = self._require_bus()
        self._expect_enabled = False
        self.reset_refusal = ""
        self.drain()
        if self.nmt_state != f.HB_OPERATIONAL:
            bus.send(can.Message(arbitration_id=f.NMT_ID, data=f.nmt(f.NMT_START, self.node), is_extended_id=False))
        self._fault_detail = ""
        try:
            self._cycle_blocking(f.CW_SHUTDOWN, "fault reset (edge low)")
            if f.sw_fault(self.statusword):
                self._cycle_blocking(f.CW_FAULT_RESET, "fault reset 0x80")
                sw = self._cycle_blocking(f.CW_SHUTDOWN, "fault reset (after)")
                # the TPDO1 just taken may still be the one sampled at the 0x80 SYNC (a
                # TPDO1 shows the state before that SYNC's RPDO1 acts, and in accept-late
                # mode a late one counts): a few more cycles before calling it persistent
                for _ in range(FAULT_RESET_SETTLE_CYCLES):
                    if not f.sw_fault(sw):
                        break
                    sw = self._cycle_blocking(f.CW_SHUTDOWN, "fault reset (after)")
            else:
                sw = self.statusword
        except HalError as exc:                 # no answer: the drive is off the bus or silent
            msg = str(exc)
            self.reset_refusal = msg.removeprefix(f"{self.device}: ")
            return False
        # the heartbeat is heard in every drain, the fault's ticks and the cycles above
        # included: one older than the limit now is a cause that persists (the drive is
        # silent or no longer produces it), not something a reset may forgive
        hb_age_s = time.perf_counter() - self._last_hb_s
        if hb_age_s > self._hb_max_age_s:
            self._fault_detail = D_HB_AGE
            self.reset_refusal = (f"no heartbeat from the drive for {hb_age_s:.2f} s "
                                  f"(heartbeat_max_age_s = {self._hb_max_age_s:g} s)")
            return False
        self._fault_detail = ""
        self._awaiting = False
        self._misses = 0
        self._expect_operational = True
        return not f.sw_fault(sw)

    # -- frame handler (tick-safe) ------------------------------------------------------------
    def _on_frame(self, cob: int, data) -> None:
        """One received frame: id and its data bytes (a bytearray or memoryview)."""
        if cob == self.tpdo_id:
            if len(data) != self._tpdo_len:
                if not self._fault_detail:
                    self._fault_detail = D_TPDO_LEN
                return
            vals = self._tpdo_st.unpack_from(data, 0)
            sw = vals[0]
            self.statusword = sw
            self.actual_current_a = vals[1] * self._actual_a_per_lsb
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
            if code == f.EMCY_NO_ERROR:
                return
            if code in f.EMCY_WARNINGS or code in self._warnings:
                self.last_warning_code = code
                self.warnings += 1
                return
            self.last_emcy_code = code
            self.last_emcy_register = reg
            if not self._fault_detail:
                self._fault_detail = D_EMCY
        elif cob == self.hb_id and len(data) >= 1:
            state = data[0] & 0x7F
            self.nmt_state = state
            self._last_hb_s = time.perf_counter()
            if self._expect_operational and state != f.HB_OPERATIONAL and not self._fault_detail:
                self._fault_detail = D_NMT

    # -- hot path --------------------------------------------------------------------------------
    def send_cycle(self, controlword: int, current_a: float) -> int:
        """Tick, first half: drain, RPDO1 (controlword, target) + SYNC. A fault seen in the
        drain replaces the command by zero + shutdown. Returns FAULT_NONE or FAULT_ACTUATOR."""
        bus = self._bus
        self.tpdo_done = True
        if bus is None:
            self.detail = D_CLOSED
            return FAULT_ACTUATOR
        try:
            raw = self._raw
            if raw is not None:
                raw.pump(self._on_frame_cb)
                if raw.lost and not self._fault_detail:
                    self._fault_detail = _lost_detail(raw)
            else:
                msg = bus.recv(0.0)
                while msg is not None:
                    self._on_frame(msg.arbitration_id, msg.data)
                    msg = bus.recv(0.0)
            now = time.perf_counter()
            if self._awaiting:            # the previous SYNC's TPDO1 never came (accept_late mode)
                self._awaiting = False
                self._miss()
            if now - self._last_hb_s > self._hb_max_age_s and not self._fault_detail:
                self._fault_detail = D_HB_AGE
            if self._fault_detail:
                self.detail = self._fault_detail
                if raw is not None and raw.lost:
                    # the transport went away after another fault: say so (the service
                    # notes a lost transport by this detail), and send nothing more
                    self.detail = _lost_detail(raw)
                else:
                    self._send_rpdo_sync(bus, f.CW_SHUTDOWN, 0)
                return FAULT_ACTUATOR
            lim = self._limit_a
            if current_a > lim:
                current_a = lim
            elif current_a < -lim:
                current_a = -lim
            if controlword != f.CW_ENABLE_OPERATION:
                current_a = 0.0
            target = int(round(current_a * self._target_per_a))
            if target > self._target_max:
                target = self._target_max
            elif target < -self._target_max:
                target = -self._target_max
            if raw is not None:
                self._rpdo_st.pack_into(raw.payload, 0, controlword, target)
                raw.send_cycle()
            elif self._tcp is not None:
                tcp = self._tcp
                msg = self._rpdo_msg
                self._rpdo_st.pack_into(msg.data, 0, controlword, target)
                tcp.sendall(self._to_ascii(msg).encode("ascii") + self._sync_ascii)
            else:
                self._send_rpdo(bus, controlword, target)
                bus.send(self._sync_msg)
            if self._master_hb_every:
                self._master_hb_count += 1
                if self._master_hb_count >= self._master_hb_every:
                    self._master_hb_count = 0
                    if raw is not None:
                        raw.send_extra()
                    else:
                        bus.send(self._master_hb_msg)
            self._awaiting = True
            self.deadline = now + self._deadline_s
            self.tpdo_done = self._deadline_s <= 0.0     # 0: taken at the next tick's drain
        except Exception:  # noqa: BLE001 - a bus error is a fault, not an exception in the tick
            raw = self._raw
            self.detail = D_STALLED if raw is not None and raw.stalled else D_BUS
            if raw is not None and raw.stalled and not self._fault_detail:
                self._fault_detail = D_STALLED
            return FAULT_ACTUATOR
        return FAULT_NONE

    def poll(self) -> None:
        """Take in what has arrived (recv(timeout=0)); sets tpdo_done on this SYNC's TPDO1."""
        bus = self._bus
        if bus is None or self.tpdo_done:
            return
        try:
            raw = self._raw
            if raw is not None:
                raw.pump(self._on_frame_cb)
                if raw.lost:
                    self._fault_detail = self._fault_detail or _lost_detail(raw)
                    self.tpdo_done = True
                elif not self._awaiting:
                    self.tpdo_done = True
                return
            msg = bus.recv(0.0)
            while msg is not None:
                self._on_frame(msg.arbitration_id, msg.data)
                if not self._awaiting:
                    self.tpdo_done = True
                    return
                msg = bus.recv(0.0)
        except Exception:  # noqa: BLE001
            self._fault_detail = self._fault_detail or D_BUS
            self.tpdo_done = True

    def _miss(self) -> None:
        self._misses += 1
        self.missed_tpdo += 1
        if self._misses > self._tolerance and not self._fault_detail:
            self._fault_detail = self._miss_detail

    def finish(self) -> int:
        """Tick, second half (after poll() until tpdo_done or the deadline)."""
        if self._awaiting and not self._accept_late:
            self._awaiting = False
            self._miss()
        self.tpdo_done = True
        if self._fault_detail:
            self.detail = self._fault_detail
            return FAULT_ACTUATOR
        return FAULT_NONE

    def exchange(self, controlword: int, current_a: float) -> int:
        """One tick on its own (no overlap): send_cycle, poll until the deadline, finish."""
        code = self.send_cycle(controlword, current_a)
        if code != FAULT_NONE:
            return code
        perf = time.perf_counter
        poll = self.poll
        deadline = self.deadline
        fd = self.fd
        poll()
        while not self.tpdo_done:
            wait = deadline - perf()
            if wait <= 0.0:
                break
            if fd >= 0:
                select.select(self._rl, self._none, self._none, wait)    # no busy spin
            poll()
        return self.finish()
