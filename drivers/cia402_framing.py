"""Framing of the VCM amplifier, a CiA 402 drive in cyclic current mode (devices.md):
CANopen ids, NMT, RPDO1/TPDO1, EMCY, heartbeat and the statusword masks. No transport.
The RPDO1 carries the current command i of eq. 1 (force Kf i) in uA.

All multi-byte fields are little-endian (CANopen).
"""

from __future__ import annotations

import struct

# -- COB ids (11 bit) ---------------------------------------------------------------
NMT_ID = 0x000
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
HEARTBEAT_BASE = 0x700

# -- NMT commands [cmd, node] --------------------------------------------------------
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMM = 0x82

# -- heartbeat NMT states -------------------------------------------------------------
HB_BOOTUP = 0x00
HB_STOPPED = 0x04
HB_OPERATIONAL = 0x05
HB_PRE_OPERATIONAL = 0x7F

# -- controlword ------------------------------------------------------------------------
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80

# -- statusword: (mask, value) per CiA 402 state ---------------------------------------
SW_NOT_READY = (0x4F, 0x00)
SW_SWITCH_ON_DISABLED = (0x4F, 0x40)
SW_READY_TO_SWITCH_ON = (0x6F, 0x21)
SW_SWITCHED_ON = (0x6F, 0x23)
SW_OPERATION_ENABLED = (0x6F, 0x27)
SW_QUICK_STOP_ACTIVE = (0x6F, 0x07)
SW_FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
SW_FAULT = (0x4F, 0x08)

SW_STATES = (
    ("operation enabled", SW_OPERATION_ENABLED),
    ("switched on", SW_SWITCHED_ON),
    ("ready to switch on", SW_READY_TO_SWITCH_ON),
    ("quick stop active", SW_QUICK_STOP_ACTIVE),
    ("fault reaction active", SW_FAULT_REACTION_ACTIVE),
    ("fault", SW_FAULT),
    ("switch on disabled", SW_SWITCH_ON_DISABLED),
    ("not ready to switch on", SW_NOT_READY),
)

# -- EMCY error codes (CiA 301 / 402) ------------------------------------------------------
EMCY_NO_ERROR = 0x0000          # "error reset": sent when a fault is cleared
EMCY_OVER_CURRENT = 0x2310
EMCY_OVER_VOLTAGE = 0x3210
EMCY_OVER_TEMPERATURE = 0x4310
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_NAMES = {
    EMCY_NO_ERROR: "no error",
    EMCY_OVER_CURRENT: "over-current",
    EMCY_OVER_VOLTAGE: "over-voltage",
    EMCY_OVER_TEMPERATURE: "over-temperature",
    EMCY_RPDO_TIMEOUT: "RPDO timeout",
}
# error register bits (object 0x1001)
ERR_REG_GENERIC = 0x01
ERR_REG_CURRENT = 0x02
ERR_REG_VOLTAGE = 0x04
ERR_REG_TEMPERATURE = 0x08
ERR_REG_COMMUNICATION = 0x10

RPDO1_STRUCT = struct.Struct("<Hi")        # controlword u16, target current int32 uA
TPDO1_STRUCT = struct.Struct("<Hih")       # statusword u16, actual current int32 uA, coil voltage int16 10 mV
EMCY_STRUCT = struct.Struct("<HB5s")       # error code u16, error register u8, vendor 5 bytes
RPDO1_LEN = RPDO1_STRUCT.size              # 6
TPDO1_LEN = TPDO1_STRUCT.size              # 8
EMCY_LEN = EMCY_STRUCT.size                # 8

UA_PER_A = 1_000_000.0
V_PER_LSB = 0.01
INT32_MAX = (1 << 31) - 1


def sw_is(sw: int, state: tuple[int, int]) -> bool:
    return sw & state[0] == state[1]


def sw_operation_enabled(sw: int) -> bool:
    return sw & 0x6F == 0x27


def sw_fault(sw: int) -> bool:
    """Fault or fault reaction active (bit 3 set with the 0x4F pattern)."""
    return sw & 0x4F in (0x08, 0x0F)


def sw_state_name(sw: int) -> str:
    for name, (mask, value) in SW_STATES:
        if sw & mask == value:
            return name
    return f"unknown (0x{sw:04X})"


def current_to_ua(current_a: float) -> int:
    """A -> int32 uA, rounded to nearest and saturated to int32."""
    ua = int(round(current_a * UA_PER_A))
    if ua > INT32_MAX:
        return INT32_MAX
    if ua < -INT32_MAX:
        return -INT32_MAX
    return ua


def nmt(command: int, node_id: int) -> bytes:
    return bytes((command, node_id))


def pack_rpdo1_into(buf: bytearray, controlword: int, current_ua: int) -> None:
    RPDO1_STRUCT.pack_into(buf, 0, controlword, current_ua)


def pack_tpdo1(statusword: int, current_ua: int, voltage_10mv: int) -> bytes:
    return TPDO1_STRUCT.pack(statusword & 0xFFFF, current_ua, max(-32768, min(32767, voltage_10mv)))


def unpack_tpdo1(data) -> tuple[int, int, int]:
    """(statusword, actual current uA, coil voltage in 10 mV)."""
    return TPDO1_STRUCT.unpack_from(data, 0)


def unpack_rpdo1(data) -> tuple[int, int]:
    """(controlword, target current uA)."""
    return RPDO1_STRUCT.unpack_from(data, 0)


def pack_emcy(code: int, register: int, vendor: bytes = b"\0\0\0\0\0") -> bytes:
    return EMCY_STRUCT.pack(code, register, vendor)


def unpack_emcy(data) -> tuple[int, int]:
    """(error code, error register); short frames are padded."""
    if len(data) < 3:
        data = bytes(data) + b"\0\0\0"
    return struct.unpack_from("<HB", data, 0)


def emcy_name(code: int) -> str:
    return EMCY_NAMES.get(code, f"vendor/unknown 0x{code:04X}")
