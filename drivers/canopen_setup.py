"""Start-up of the CiA 402 drive by SDO with the `canopen` package, before the loop runs
(its Notifier thread is fine here; the network is disconnected before the loop): the
drive that applies the current i of eq. 1 is identified, put in the configured mode,
mapped (RPDO1/TPDO1), scaled, given its heartbeat and watchdog, and set to NMT
operational. Every value written is read back; a mismatch is a HalError naming the
object, the expected and the read value. `inspect` reads the same objects and writes
nothing (`nctf drive inspect`).

CiA 301: 0x1000/0x1018 identity, 0x1005 SYNC, 0x1006 cycle, 0x1016/0x1017 heartbeat,
0x1400/0x1600 and 0x1800/0x1A00 PDO parameters (7.5.2.35-38). CiA 402: 0x6007, 0x6040/
0x6041, 0x6060/0x6061, 0x6071-0x6078, 0x6502.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from drivers.config import AmplifierConfig
from drivers import cia402_framing as f
from hal.errors import HalError

NAMES = {
    0x1000: "device type", 0x1001: "error register", 0x1005: "COB-ID SYNC", 0x1006: "communication cycle period",
    0x1008: "manufacturer device name", 0x1016: "consumer heartbeat time", 0x1017: "producer heartbeat time",
    0x1018: "identity", 0x1400: "RPDO1 communication parameter", 0x1600: "RPDO1 mapping",
    0x1800: "TPDO1 communication parameter", 0x1A00: "TPDO1 mapping", 0x6007: "abort connection option code",
    0x603F: "error code", 0x6040: "controlword", 0x6041: "statusword", 0x6060: "modes of operation",
    0x6061: "modes of operation display", 0x6071: "target torque", 0x6072: "max torque", 0x6073: "max current",
    0x6075: "motor rated current", 0x6076: "motor rated torque", 0x6077: "torque actual value",
    0x6078: "current actual value", 0x6502: "supported drive modes",
}
MODE_NAMES = {0: "no mode", 1: "profile position", 3: "profile velocity", 4: "profile torque", 6: "homing",
              8: "cyclic synchronous position", 9: "cyclic synchronous velocity", 10: "cyclic synchronous torque"}
# (struct code) of the communication / 402 objects read or written here
_FMT = {0x1000: "I", 0x1005: "I", 0x1006: "I", 0x1016: "I", 0x1017: "H", 0x1018: "I", 0x1400: "I",
        0x1800: "I", 0x1600: "I", 0x1A00: "I", 0x6007: "h", 0x603F: "H", 0x6040: "H", 0x6041: "H",
        0x6060: "b", 0x6061: "b", 0x6072: "H", 0x6073: "H", 0x6075: "I", 0x6076: "I", 0x6502: "I"}
_SUB_FMT = {(0x1400, 2): "B", (0x1400, 3): "H", (0x1400, 5): "H", (0x1800, 2): "B", (0x1800, 3): "H",
            (0x1800, 5): "H", (0x1600, 0): "B", (0x1A00, 0): "B", (0x1016, 0): "B", (0x1018, 0): "B"}
ABORT_NO_OBJECT = 0x06020000


def parse_object(text: str, where: str = "") -> tuple[int, int]:
    """'0x6071' or '0x6071:0' -> (index, subindex)."""
    try:
        idx, _, sub = text.partition(":")
        index, subindex = int(idx, 16), int(sub, 16) if sub else 0
    except ValueError:
        raise HalError(f"{where}: object {text!r} is not 0xIIII or 0xIIII:SS", code="config") from None
    if not (0 < index <= 0xFFFF and 0 <= subindex <= 0xFF):
        raise HalError(f"{where}: object {text!r} out of range", code="config")
    return index, subindex


def obj_text(index: int, sub: int = 0) -> str:
    name = NAMES.get(index)
    return f"0x{index:04X}:{sub:02X}" + (f" ({name})" if name else "")


@dataclass
class MappedObject:
    index: int
    subindex: int
    bits: int
    signed: bool
    name: str

    @property
    def entry(self) -> int:
        return f.map_entry(self.index, self.subindex, self.bits)

    def text(self) -> str:
        return f"0x{self.index:04X}:{self.subindex:02X} {self.name} ({'int' if self.signed else 'uint'}{self.bits})"


@dataclass
class DriveReport:
    """What start-up found and set (printed at start-up and by `nctf drive inspect`)."""

    device: str = ""
    device_type: int = -1
    vendor_id: int = -1
    product_code: int = -1
    revision_number: int = -1
    serial_number: int = -1
    device_name: str = ""
    mode: int = -1
    mode_display: int = -1
    supported_modes: int = -1
    rpdo1: list[MappedObject] = field(default_factory=list)
    tpdo1: list[MappedObject] = field(default_factory=list)
    rpdo1_cob: int = -1
    tpdo1_cob: int = -1
    rpdo1_type: int = -1
    tpdo1_type: int = -1
    rpdo1_event_timer_ms: int = -1
    rated_current_a: float = math.nan
    rated_torque: float = math.nan      # mNm (mN on a linear motor)
    max_torque_per_mille: int = -1
    max_current_per_mille: int = -1
    target_a_per_lsb: float = math.nan
    actual_a_per_lsb: float = math.nan
    current_limit_a: float = math.nan
    cycle_period_us: int = -1
    heartbeat_ms: int = -1
    heartbeat_consumer: int = -1
    abort_connection_option: int = -99
    statusword: int = -1
    error_code: int = -1
    nmt_state: int = -1
    bus_load: float = math.nan
    bus_load_text: str = ""
    watchdog_text: str = ""
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        def h(v: int, w: int = 8) -> str:
            return "n/a" if v < 0 else f"0x{v:0{w}X}"
        out = [f"{self.device}",
               f"  identity: device type {h(self.device_type)}, vendor {h(self.vendor_id)}, product {h(self.product_code)}, "
               f"revision {h(self.revision_number)}, serial {h(self.serial_number)}"
               + (f", name {self.device_name!r}" if self.device_name else ""),
               f"  mode: 0x6060 = {self.mode} ({MODE_NAMES.get(self.mode, 'vendor/other')}), 0x6061 = {self.mode_display}, "
               f"supported 0x6502 = {h(self.supported_modes)}",
               f"  RPDO1: COB-ID {h(self.rpdo1_cob, 3)}, transmission type {self.rpdo1_type}, event timer "
               f"{self.rpdo1_event_timer_ms} ms: " + ", ".join(m.text() for m in self.rpdo1),
               f"  TPDO1: COB-ID {h(self.tpdo1_cob, 3)}, transmission type {self.tpdo1_type}: "
               + ", ".join(m.text() for m in self.tpdo1),
               f"  scaling: rated current 0x6075 = {self.rated_current_a:g} A, rated torque 0x6076 = {self.rated_torque:g} "
               f"mNm, max torque 0x6072 = {self.max_torque_per_mille} per mille, max current 0x6073 = "
               f"{self.max_current_per_mille} per mille",
               f"  current: target {self.target_a_per_lsb * 1e6:g} uA per unit (the command's resolution), actual "
               f"{self.actual_a_per_lsb * 1e6:g} uA per unit, limit "
               + (f"{self.current_limit_a:g} A" if math.isfinite(self.current_limit_a)
                  else "(set by the service's start-up, from the config and 0x6073)"),
               f"  cycle 0x1006 = {self.cycle_period_us} us, heartbeat 0x1017 = {self.heartbeat_ms} ms, consumer 0x1016:1 = "
               f"{h(self.heartbeat_consumer)}, abort connection 0x6007 = {self.abort_connection_option}",
               f"  state: statusword {f.statusword_text(self.statusword) if self.statusword >= 0 else 'n/a'}, "
               f"error code 0x603F = {h(self.error_code, 4)}, NMT {h(self.nmt_state, 2)}"]
        if self.watchdog_text:
            out.append(f"  watchdog: {self.watchdog_text}")
        if self.bus_load_text:
            out.append(f"  bus load: {self.bus_load_text}")
        out += [f"  note: {n}" for n in self.notes]
        return out


class Sdo:
    """Raw SDO access to one node through canopen (uploads/downloads of bytes, typed here),
    every failure a HalError naming the object."""

    def __init__(self, node: Any, device: str, od: Any) -> None:
        self.node = node
        self.device = device
        self.od = od

    def fmt(self, index: int, sub: int) -> str:
        code = _SUB_FMT.get((index, sub)) or _FMT.get(index)
        if code is None:
            bits, signed = self.type_of(index, sub)
            code = f.int_format(bits, signed)
        return "<" + code

    def type_of(self, index: int, sub: int) -> tuple[int, bool]:
        """(bits, signed): from the EDS if given, the standard table, or the SDO upload length."""
        from canopen import objectdictionary as odmod
        if self.od is not None and index in self.od:
            o = self.od[index]
            if not isinstance(o, odmod.ODVariable):
                o = o[sub]
            return len(o), o.data_type in odmod.SIGNED_TYPES
        if index in f.STANDARD_TYPES and sub == 0:
            return f.STANDARD_TYPES[index]
        data = self.upload_bytes(index, sub)
        return 8 * len(data), True     # vendor current objects are signed

    def upload_bytes(self, index: int, sub: int) -> bytes:
        from canopen.sdo import SdoAbortedError, SdoCommunicationError
        try:
            return bytes(self.node.sdo.upload(index, sub))
        except SdoAbortedError as exc:
            raise HalError(f"SDO read of {obj_text(index, sub)} aborted by the drive: 0x{exc.code:08X} ({exc})",
                           device=self.device) from None
        except SdoCommunicationError as exc:
            raise HalError(f"SDO read of {obj_text(index, sub)}: {exc} (is the drive on this bus with node id "
                           f"{self.node.id}?)", device=self.device) from None

    def read(self, index: int, sub: int = 0) -> int:
        data = self.upload_bytes(index, sub)
        fmt = self.fmt(index, sub)
        size = struct.calcsize(fmt)
        if len(data) < size:
            raise HalError(f"SDO read of {obj_text(index, sub)}: {len(data)} bytes, expected {size}", device=self.device)
        return struct.unpack_from(fmt, data, 0)[0]

    def try_read(self, index: int, sub: int = 0, default: int = -1) -> int:
        try:
            return self.read(index, sub)
        except HalError:
            return default

    def write(self, index: int, sub: int, value: int) -> None:
        from canopen.sdo import SdoAbortedError, SdoCommunicationError
        try:
            self.node.sdo.download(index, sub, struct.pack(self.fmt(index, sub), value))
        except SdoAbortedError as exc:
            raise HalError(f"SDO write of {obj_text(index, sub)} = {_vtext(value)} aborted by the drive: "
                           f"0x{exc.code:08X} ({exc})", device=self.device) from None
        except SdoCommunicationError as exc:
            raise HalError(f"SDO write of {obj_text(index, sub)} = {_vtext(value)}: {exc}", device=self.device) from None
        except struct.error as exc:
            raise HalError(f"{obj_text(index, sub)}: value {value} does not fit: {exc}", code="config",
                           device=self.device) from None

    def write_checked(self, index: int, sub: int, value: int, what: str = "") -> None:
        """Write, read back, compare: a mismatch names the object, expected and read value."""
        self.write(index, sub, value)
        got = self.read(index, sub)
        if got != value:
            raise HalError(f"{obj_text(index, sub)}{' ' + what if what else ''}: wrote {_vtext(value)}, read back "
                           f"{_vtext(got)}", device=self.device)

    def expect(self, index: int, sub: int, expected: int, got: int, why: str = "") -> None:
        if got != expected:
            raise HalError(f"{obj_text(index, sub)}: expected {_vtext(expected)}, read {_vtext(got)}"
                           + (f" ({why})" if why else ""), device=self.device)


def _vtext(v: int) -> str:
    return f"{v} (0x{v & 0xFFFFFFFF:X})" if abs(v) > 9 else str(v)


def load_eds(cfg: AmplifierConfig, device: str) -> Any:
    if not cfg.eds:
        return None
    import canopen
    try:
        return canopen.import_od(cfg.eds, cfg.node_id)
    except Exception as exc:  # noqa: BLE001 - the EDS parser raises many kinds
        raise HalError(f"cannot read the drive's EDS {cfg.eds!r}: {type(exc).__name__}: {exc}", code="config",
                       device=device) from None


def mapped(sdo: Sdo, cfg_list: tuple[str, ...], first: int, what: str, eds: Any) -> list[MappedObject]:
    out = []
    for k, text in enumerate(cfg_list):
        index, sub = parse_object(text, f"{sdo.device}: {what}")
        out.append(MappedObject(index, sub, *sdo.type_of(index, sub), name=_name(eds, index, sub)))
    if len(out) < 2 or out[0].index != first:
        raise HalError(f"{what} = {list(cfg_list)}: must start with 0x{first:04X} and name the current object second",
                       code="config", device=sdo.device)
    if sum(m.bits for m in out) > 64:
        raise HalError(f"{what} = {list(cfg_list)}: {sum(m.bits for m in out)} bits, a PDO holds 64", code="config",
                       device=sdo.device)
    return out


def _name(eds: Any, index: int, sub: int) -> str:
    if eds is not None and index in eds:
        from canopen.objectdictionary import ODVariable
        o = eds[index]
        if isinstance(o, ODVariable):
            return o.name
        if sub in o:
            return o[sub].name
    return NAMES.get(index, "vendor object")


def bus_load(cfg: AmplifierConfig, period_s: float, rpdo_bytes: int, tpdo_bytes: int) -> tuple[float, str]:
    """Worst-case bus time per period of RPDO1 + SYNC + TPDO1 and the heartbeats (amortised)."""
    r, s, t = f.frame_bits_worst(rpdo_bytes), f.frame_bits_worst(0), f.frame_bits_worst(tpdo_bytes)
    hb = f.frame_bits_worst(1) * period_s / cfg.heartbeat_producer_s
    if cfg.watchdog == "heartbeat_consumer":
        hb += f.frame_bits_worst(1) * period_s / cfg.master_heartbeat_s
    bits = r + s + t + hb
    wire_s = bits / cfg.bitrate
    load = wire_s / period_s
    text = (f"RPDO1 ({rpdo_bytes} bytes, {r} bits) + SYNC ({s} bits) + TPDO1 ({tpdo_bytes} bytes, {t} bits) + "
            f"heartbeats ({hb:.1f} bits per period) = {bits:.0f} bits worst case = {wire_s * 1e6:.0f} us at "
            f"{cfg.bitrate} bit/s, {100 * load:.0f} % of the {period_s * 1e6:.0f} us period")
    return load, text


def connect(cfg: AmplifierConfig, device: str, bus: Any, eds: Any) -> tuple[Any, Any]:
    import canopen
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = 0.05              # disconnect joins the notifier thread within this
    net.connect()
    node = canopen.RemoteNode(cfg.node_id, eds if eds is not None else canopen.ObjectDictionary())
    node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
    # one attempt per request; wait_for_sdo does the retrying, bounded by boot_timeout_s.
    # canopen counts MAX_RETRIES down to zero after each failure: 0 would never reach it
    # and retry forever (a drive that is off or on another node id hung start-up)
    node.sdo.MAX_RETRIES = 1
    net.add_node(node)
    return net, node


#: one SDO attempt's timeout while waiting for a booting drive
BOOT_POLL_S = 0.1


def wait_for_sdo(sdo: Sdo, timeout_s: float) -> int:
    """A booting drive answers nothing: retry 0x1000 until it does (CiA 301 boot-up).
    The timeouts on the way are expected, so canopen's own lines for them ("No SDO
    response received", "Transfer aborted by client") are held back; the last one is
    the HalError that names the object and the node id."""
    end = time.monotonic() + timeout_s
    log = logging.getLogger("canopen.sdo.client")
    level = log.level
    log.setLevel(logging.CRITICAL)
    # short attempts while it boots (a drive answers an SDO in ms once up): the wait
    # ends within BOOT_POLL_S of the boot-up, and a short boot wait still tries often
    client = sdo.node.sdo
    per_attempt = client.RESPONSE_TIMEOUT
    client.RESPONSE_TIMEOUT = min(per_attempt, BOOT_POLL_S)
    try:
        while True:
            try:
                return sdo.read(f.OD_DEVICE_TYPE)
            except HalError:
                if time.monotonic() >= end:
                    raise
    finally:
        client.RESPONSE_TIMEOUT = per_attempt
        log.setLevel(level)


def read_identity(sdo: Sdo, rep: DriveReport) -> None:
    rep.vendor_id = sdo.read(f.OD_IDENTITY, 1)
    rep.product_code = sdo.try_read(f.OD_IDENTITY, 2)
    rep.revision_number = sdo.try_read(f.OD_IDENTITY, 3)
    rep.serial_number = sdo.try_read(f.OD_IDENTITY, 4)
    try:
        rep.device_name = sdo.upload_bytes(f.OD_DEVICE_NAME, 0).decode("latin-1").rstrip("\0")
    except HalError:
        rep.device_name = ""


def read_pdo(sdo: Sdo, comm: int, mapping: int, eds: Any) -> tuple[int, int, int, list[MappedObject]]:
    cob = sdo.read(comm, 1)
    ttype = sdo.read(comm, 2)
    timer = sdo.try_read(comm, 5)
    objs = []
    for k in range(1, sdo.read(mapping, 0) + 1):
        i, s, bits = f.split_map_entry(sdo.read(mapping, k))
        signed = f.STANDARD_TYPES.get(i, (bits, True))[1]
        objs.append(MappedObject(i, s, bits, signed, _name(eds, i, s)))
    return cob, ttype, timer, objs


def inspect(cfg: AmplifierConfig, device: str, bus: Any, listen_s: float = 0.0) -> DriveReport:
    """Read-only: identity, mode, mapping, scaling, heartbeat/watchdog, state. No SDO
    download, no NMT command, no PDO."""
    eds = load_eds(cfg, device)
    net, node = connect(cfg, device, bus, eds)
    rep = DriveReport(device=device)
    try:
        sdo = Sdo(node, device, eds)
        rep.device_type = wait_for_sdo(sdo, cfg.boot_timeout_s)
        read_identity(sdo, rep)
        rep.mode = sdo.try_read(f.OD_MODES, default=-1)
        rep.mode_display = sdo.try_read(f.OD_MODES_DISPLAY, default=-1)
        rep.supported_modes = sdo.try_read(f.OD_SUPPORTED_MODES)
        rep.rpdo1_cob, rep.rpdo1_type, rep.rpdo1_event_timer_ms, rep.rpdo1 = read_pdo(sdo, f.OD_RPDO1_COMM, f.OD_RPDO1_MAP, eds)
        rep.tpdo1_cob, rep.tpdo1_type, _, rep.tpdo1 = read_pdo(sdo, f.OD_TPDO1_COMM, f.OD_TPDO1_MAP, eds)
        _read_scaling(sdo, rep)
        rep.cycle_period_us = sdo.try_read(f.OD_CYCLE_PERIOD)
        rep.heartbeat_ms = sdo.try_read(f.OD_HB_PRODUCER)
        rep.heartbeat_consumer = sdo.try_read(f.OD_HB_CONSUMER, 1)
        rep.abort_connection_option = sdo.try_read(f.OD_ABORT_CONNECTION, default=-99)
        rep.statusword = sdo.try_read(f.OD_STATUSWORD)
        rep.error_code = sdo.try_read(f.OD_ERROR_CODE)
        if listen_s > 0 or rep.heartbeat_ms > 0:
            try:
                node.nmt.wait_for_heartbeat(max(listen_s, 2.5 * rep.heartbeat_ms * 1e-3))
                rep.nmt_state = node.nmt._state_received if node.nmt._state_received is not None else -1
            except Exception:  # noqa: BLE001 - canopen's NmtError: no heartbeat heard
                rep.notes.append("no heartbeat heard")
        else:
            rep.notes.append("0x1017 = 0: the drive sends no heartbeat, NMT state unknown")
        if rep.statusword >= 0 and not rep.statusword & f.SW_BIT_REMOTE:
            rep.notes.append("statusword bit 9 (remote) is clear: the drive does not take its controlword from the bus")
    finally:
        net.disconnect()
    return rep


def clear_fault(cfg: AmplifierConfig, device: str, bus: Any) -> tuple[int, int, int]:
    """A fault reset by SDO, for a drive that latched a fault while no service ran (its
    watchdog tripped when the service died, an over-current): NMT pre-operational (no
    PDO acts), then controlword 0x06, 0x80 (the rising edge of bit 7), 0x06 on 0x6040,
    and up to step_timeout_s for the statusword to leave fault. The drive is left
    disabled; a cause that persists keeps it in fault. Returns (statusword before,
    error code 0x603F before, statusword after)."""
    eds = load_eds(cfg, device)
    net, node = connect(cfg, device, bus, eds)
    try:
        sdo = Sdo(node, device, eds)
        wait_for_sdo(sdo, cfg.boot_timeout_s)
        node.nmt.send_command(f.NMT_PRE_OPERATIONAL)
        before = sdo.read(f.OD_STATUSWORD)
        code = sdo.try_read(f.OD_ERROR_CODE)
        after = before
        if f.sw_fault(before):
            sdo.write(f.OD_CONTROLWORD, 0, f.CW_SHUTDOWN)
            sdo.write(f.OD_CONTROLWORD, 0, f.CW_FAULT_RESET)
            sdo.write(f.OD_CONTROLWORD, 0, f.CW_SHUTDOWN)
            end = time.monotonic() + cfg.step_timeout_s
            while True:
                after = sdo.read(f.OD_STATUSWORD)
                if not f.sw_fault(after) or time.monotonic() >= end:
                    break
    finally:
        net.disconnect()
    return before, code, after


def _read_scaling(sdo: Sdo, rep: DriveReport) -> None:
    rated_ma = sdo.try_read(f.OD_RATED_CURRENT)
    rep.rated_current_a = rated_ma * 1e-3 if rated_ma >= 0 else math.nan
    rated_t = sdo.try_read(f.OD_RATED_TORQUE)
    rep.rated_torque = float(rated_t) if rated_t >= 0 else math.nan
    rep.max_torque_per_mille = sdo.try_read(f.OD_MAX_TORQUE)
    rep.max_current_per_mille = sdo.try_read(f.OD_MAX_CURRENT)
    if rated_ma > 0:
        rep.target_a_per_lsb = rep.actual_a_per_lsb = rated_ma * 1e-6


def start_up(cfg: AmplifierConfig, device: str, period_s: float, bus: Any,
             check_load: Callable[[float, str], None] | None = None) -> DriveReport:
    """The whole SDO start-up (module docstring). Leaves the drive NMT operational and not
    enabled; on any error the drive is sent controlword 0x06 (shutdown) by SDO and NMT
    pre-operational, best effort, and the HalError propagates."""
    eds = load_eds(cfg, device)
    net, node = connect(cfg, device, bus, eds)
    rep = DriveReport(device=device)
    sdo = Sdo(node, device, eds)
    try:
        _start_up(cfg, sdo, node, period_s, rep, eds)
    except BaseException:
        try:
            sdo.write(f.OD_CONTROLWORD, 0, f.CW_SHUTDOWN)
        except Exception:  # noqa: BLE001 - best effort: the error that matters is being raised
            pass
        try:
            node.nmt.send_command(f.NMT_PRE_OPERATIONAL)
        except Exception:  # noqa: BLE001
            pass
        raise
    finally:
        net.disconnect()
    return rep


def _start_up(cfg: AmplifierConfig, sdo: Sdo, node: Any, period_s: float, rep: DriveReport, eds: Any) -> None:
    dev = sdo.device
    # -- 1. the node answers (it may still be booting), identity --------------------------------
    rep.device_type = wait_for_sdo(sdo, cfg.boot_timeout_s)
    if cfg.device_type >= 0:
        sdo.expect(f.OD_DEVICE_TYPE, 0, cfg.device_type, rep.device_type)
    elif rep.device_type & 0xFFFF != 402:
        raise HalError(f"{obj_text(f.OD_DEVICE_TYPE)}: expected device profile 402 (0x0192) in bits 0..15, read "
                       f"0x{rep.device_type:08X}: not a CiA 402 drive", device=dev)
    read_identity(sdo, rep)
    for sub, key, want, got in ((1, "vendor_id", cfg.vendor_id, rep.vendor_id),
                                (2, "product_code", cfg.product_code, rep.product_code),
                                (3, "revision_number", cfg.revision_number, rep.revision_number)):
        if want >= 0:
            sdo.expect(f.OD_IDENTITY, sub, want, got, f"[hw.amplifier] {key} in the config")
    # NMT pre-operational: PDO parameters may be changed, no PDO is processed meanwhile
    node.nmt.send_command(f.NMT_PRE_OPERATIONAL)
    # -- 2. not enabled, not in fault ------------------------------------------------------------------
    sw = sdo.read(f.OD_STATUSWORD)
    if f.sw_fault(sw):
        code = sdo.try_read(f.OD_ERROR_CODE)
        raise HalError(f"the drive is in fault: statusword {f.statusword_text(sw)}, error code 0x603F = "
                       f"0x{code & 0xFFFF:04X} ({f.emcy_name(code)}); clear the cause, then `nctf drive reset` "
                       f"(a fault the drive latched while no service ran, e.g. its watchdog)",
                       code="actuator", device=dev)
    if f.sw_operation_enabled(sw) or f.sw_is(sw, f.SW_QUICK_STOP_ACTIVE):
        sdo.write(f.OD_CONTROLWORD, 0, f.CW_SHUTDOWN)
        rep.notes.append(f"the drive was {f.sw_state_name(sw)} at start-up: shut down by SDO")
    # -- 3. mode of operation ---------------------------------------------------------------------------
    rep.supported_modes = sdo.try_read(f.OD_SUPPORTED_MODES)
    mode = cfg.mode_of_operation
    if rep.supported_modes >= 0 and 1 <= mode <= 32 and not rep.supported_modes >> (mode - 1) & 1:
        raise HalError(f"{obj_text(f.OD_SUPPORTED_MODES)}: mode {mode} ({MODE_NAMES.get(mode, 'vendor')}) not "
                       f"supported, read 0x{rep.supported_modes:08X}", device=dev)
    sdo.write_checked(f.OD_MODES, 0, mode)
    end = time.monotonic() + cfg.step_timeout_s
    while True:
        rep.mode_display = sdo.read(f.OD_MODES_DISPLAY)
        if rep.mode_display == mode or time.monotonic() >= end:
            break
    sdo.expect(f.OD_MODES_DISPLAY, 0, mode, rep.mode_display, "the drive did not take the mode written to 0x6060")
    rep.mode = mode
    # -- 4. scaling --------------------------------------------------------------------------------------------
    _read_scaling(sdo, rep)
    rpdo = mapped(sdo, cfg.rpdo1_mapping, f.OD_CONTROLWORD, "rpdo1_mapping", eds)
    tpdo = mapped(sdo, cfg.tpdo1_mapping, f.OD_STATUSWORD, "tpdo1_mapping", eds)
    rep.target_a_per_lsb = _a_per_lsb(cfg.target_a_per_lsb, rpdo[1], rep, "target_a_per_lsb", dev)
    rep.actual_a_per_lsb = _a_per_lsb(cfg.actual_a_per_lsb, tpdo[1], rep, "actual_a_per_lsb", dev)
    limit_a = cfg.current_limit_a
    if rep.rated_current_a > 0:
        for index, per_mille in ((f.OD_MAX_CURRENT, rep.max_current_per_mille), (f.OD_MAX_TORQUE, rep.max_torque_per_mille)):
            if per_mille >= 0:
                limit_a = min(limit_a, per_mille * rep.rated_current_a * 1e-3)
    t = rpdo[1]
    full_scale_a = ((1 << (t.bits - 1)) - 1 if t.signed else (1 << t.bits) - 1) * rep.target_a_per_lsb
    if full_scale_a < limit_a:
        raise HalError(f"{obj_text(t.index, t.subindex)}: its range reaches {full_scale_a:g} A, less than the "
                       f"current limit {limit_a:g} A", code="config", device=dev)
    rep.current_limit_a = limit_a
    # -- 5. bus load (before anything is mapped) --------------------------------------------------------------
    rpdo_bytes = sum(m.bits for m in rpdo) // 8
    tpdo_bytes = sum(m.bits for m in tpdo) // 8
    rep.bus_load, rep.bus_load_text = bus_load(cfg, period_s, rpdo_bytes, tpdo_bytes)
    if rep.bus_load > cfg.max_bus_load:
        raise HalError(f"bus load too high: {rep.bus_load_text}; the limit max_bus_load is "
                       f"{100 * cfg.max_bus_load:.0f} % (a longer [loop] period_s, a higher bit rate, or fewer "
                       f"bytes in rpdo1_mapping / tpdo1_mapping)", code="config", device=dev)
    # -- 6. watchdog timing ----------------------------------------------------------------------------------
    wd_ms = int(math.ceil(cfg.watchdog_timeout_s * 1e3 - 1e-9))
    if cfg.watchdog_timeout_s < 2 * period_s:
        raise HalError(f"watchdog_timeout_s = {cfg.watchdog_timeout_s * 1e3:g} ms is under two periods "
                       f"({2 * period_s * 1e3:g} ms): one late tick would trip it", code="config", device=dev)
    if cfg.watchdog == "heartbeat_consumer" and cfg.master_heartbeat_s * 2 > cfg.watchdog_timeout_s:
        raise HalError(f"master_heartbeat_s = {cfg.master_heartbeat_s * 1e3:g} ms: the drive's consumer time "
                       f"{wd_ms} ms must be at least two master heartbeats", code="config", device=dev)
    # -- 7. PDO communication and mapping (CiA 301 7.5.2.36 procedure) -------------------------------------
    rpdo_cob = f.RPDO1_BASE + cfg.node_id
    tpdo_cob = f.TPDO1_BASE + cfg.node_id
    event_ms = wd_ms if cfg.watchdog == "rpdo_event_timer" else 0
    _map(sdo, f.OD_RPDO1_COMM, f.OD_RPDO1_MAP, rpdo_cob, rpdo, event_ms, "RPDO1")
    _map(sdo, f.OD_TPDO1_COMM, f.OD_TPDO1_MAP, tpdo_cob, tpdo, 0, "TPDO1")
    rep.rpdo1, rep.tpdo1 = rpdo, tpdo
    rep.rpdo1_cob, rep.tpdo1_cob = rpdo_cob, tpdo_cob
    rep.rpdo1_type = rep.tpdo1_type = f.TT_SYNC_EVERY
    rep.rpdo1_event_timer_ms = event_ms
    sync_cob = sdo.try_read(f.OD_COB_ID_SYNC)
    if sync_cob >= 0 and sync_cob & 0x7FF != f.SYNC_ID:
        sdo.expect(f.OD_COB_ID_SYNC, 0, f.SYNC_ID, sync_cob, "the driver sends SYNC on 0x080")
    # -- 8. cycle, heartbeat, watchdog -------------------------------------------------------------------------
    rep.cycle_period_us = int(round(period_s * 1e6))
    sdo.write_checked(f.OD_CYCLE_PERIOD, 0, rep.cycle_period_us)
    rep.heartbeat_ms = int(round(cfg.heartbeat_producer_s * 1e3))
    sdo.write_checked(f.OD_HB_PRODUCER, 0, rep.heartbeat_ms)
    if cfg.watchdog == "heartbeat_consumer":
        rep.heartbeat_consumer = (cfg.master_node_id << 16) | wd_ms
        sdo.write_checked(f.OD_HB_CONSUMER, 1, rep.heartbeat_consumer)
        rep.watchdog_text = (f"heartbeat consumer 0x1016:1 = node {cfg.master_node_id}, {wd_ms} ms; the master "
                             f"heartbeat 0x{f.HEARTBEAT_BASE + cfg.master_node_id:03X} is sent every "
                             f"{cfg.master_heartbeat_s * 1e3:g} ms from the tick")
    else:
        hb = sdo.try_read(f.OD_HB_CONSUMER, 1)
        if hb > 0:
            sdo.write_checked(f.OD_HB_CONSUMER, 1, 0)      # one watchdog, the one configured
        rep.heartbeat_consumer = 0 if hb >= 0 else -1
        rep.watchdog_text = f"RPDO1 event timer 0x1400:05 = {wd_ms} ms"
    sdo.write_checked(f.OD_ABORT_CONNECTION, 0, cfg.abort_connection_option)
    rep.abort_connection_option = cfg.abort_connection_option
    rep.watchdog_text += (f", reaction 0x6007 = {cfg.abort_connection_option} "
                          f"({ {1: 'fault', 2: 'disable voltage', 3: 'quick stop'}[cfg.abort_connection_option] })")
    # -- 9. NMT operational, checked on the heartbeat; statusword remote ----------------------------------------
    node.nmt.send_command(f.NMT_START)
    wait_s = max(cfg.step_timeout_s, 3.0 * cfg.heartbeat_producer_s)
    end = time.monotonic() + wait_s
    state = None
    while time.monotonic() < end:
        try:
            node.nmt.wait_for_heartbeat(max(0.0, end - time.monotonic()))
        except Exception:  # noqa: BLE001 - canopen's NmtError: none within the time
            break
        state = node.nmt._state_received
        if state == f.HB_OPERATIONAL:
            break
    if state != f.HB_OPERATIONAL:
        raise HalError(f"after NMT start the heartbeat (0x{f.HEARTBEAT_BASE + cfg.node_id:03X}) reported "
                       f"{'nothing' if state is None else hex(state)} within {wait_s:g} s, expected 0x05 operational",
                       device=dev)
    rep.nmt_state = state
    rep.statusword = sw = sdo.read(f.OD_STATUSWORD)
    if not sw & f.SW_BIT_REMOTE:
        raise HalError(f"{obj_text(f.OD_STATUSWORD)}: expected bit 9 (remote) set, read {f.statusword_text(sw)}: the "
                       "drive does not take its controlword from the bus (local control); switch it to bus control",
                       device=dev)
    if f.sw_fault(sw):
        raise HalError(f"the drive went to fault during start-up: statusword {f.statusword_text(sw)}, error code "
                       f"0x{sdo.try_read(f.OD_ERROR_CODE) & 0xFFFF:04X}", code="actuator", device=dev)
    rep.error_code = sdo.try_read(f.OD_ERROR_CODE)


def _a_per_lsb(cfg_value: float, obj: MappedObject, rep: DriveReport, key: str, dev: str) -> float:
    if cfg_value > 0:
        return cfg_value
    if obj.index in f.PER_MILLE_OF_RATED:
        if not rep.rated_current_a > 0:
            raise HalError(f"{obj_text(f.OD_RATED_CURRENT)}: expected a rated current > 0 to scale "
                           f"{obj_text(obj.index)}, read {rep.rated_current_a}", device=dev)
        return rep.rated_current_a * 1e-3
    raise HalError(f"{obj_text(obj.index, obj.subindex)} is a vendor object: give {key} (A per unit) in the config",
                   code="config", device=dev)


def _map(sdo: Sdo, comm: int, mapping: int, cob: int, objs: list[MappedObject], event_ms: int, what: str) -> None:
    sdo.write(comm, 1, cob | f.PDO_COB_INVALID)                  # PDO invalid while it is changed
    sdo.write_checked(comm, 2, f.TT_SYNC_EVERY, f"{what} transmission type")
    if comm == f.OD_RPDO1_COMM or event_ms:
        try:
            sdo.write_checked(comm, 5, event_ms, f"{what} event timer")
        except HalError:
            if event_ms:
                raise
    sdo.write(mapping, 0, 0)
    for k, m in enumerate(objs, 1):
        try:
            sdo.write(mapping, k, m.entry)
        except HalError as exc:
            raise HalError(f"{what} entry {k} = {m.text()} refused: {exc}", device="") from None
    try:
        sdo.write(mapping, 0, len(objs))
    except HalError as exc:
        raise HalError(f"{what} = {', '.join(m.text() for m in objs)} refused: {exc}", device="") from None
    for k, m in enumerate(objs, 1):
        got = sdo.read(mapping, k)
        if got != m.entry:
            gi, gs, gb = f.split_map_entry(got)
            raise HalError(f"{obj_text(mapping, k)} {what} entry {k}: expected 0x{m.entry:08X} ({m.text()}), read "
                           f"0x{got:08X} (0x{gi:04X}:{gs:02X}, {gb} bits)", device=sdo.device)
    sdo.expect(mapping, 0, len(objs), sdo.read(mapping, 0), f"{what} number of mapped objects")
    sdo.write(comm, 1, cob)
    sdo.expect(comm, 1, cob, sdo.read(comm, 1) & ~f.PDO_NO_RTR, f"{what} COB-ID, valid")
