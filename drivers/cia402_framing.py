"""Framing of the VCM amplifier, a CiA 402 drive in cyclic synchronous torque (or vendor
current) mode (docs/devices.md): CANopen ids (CiA 301 pre-defined connection set), NMT,
SYNC, PDO mapping entries, EMCY and its classification, heartbeat, the statusword masks
(CiA 402 6.5) and the worst-case bus time of a frame. No transport. The RPDO1 carries the
current command i of eq. 1 (force Kf i).

All multi-byte fields are little-endian (CANopen).
"""

from __future__ import annotations

import struct

# -- COB ids (11 bit) ---------------------------------------------------------------
NMT_ID = 0x000
SYNC_ID = 0x080                 # CiA 301 7.2.5: default COB-ID SYNC (object 0x1005)
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
SDO_TX_BASE = 0x580             # server -> client
SDO_RX_BASE = 0x600             # client -> server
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
EMCY_CAN_OVERRUN = 0x8110
EMCY_ERROR_PASSIVE = 0x8120
EMCY_HEARTBEAT = 0x8130         # life guard / heartbeat consumer error
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_PDO_LENGTH = 0x8210        # PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_NAMES = {
    EMCY_NO_ERROR: "no error",
    EMCY_OVER_CURRENT: "over-current",
    EMCY_OVER_VOLTAGE: "over-voltage",
    EMCY_OVER_TEMPERATURE: "over-temperature",
    EMCY_CAN_OVERRUN: "CAN overrun (objects lost)",
    EMCY_ERROR_PASSIVE: "CAN in error passive mode",
    EMCY_HEARTBEAT: "life guard / heartbeat error",
    EMCY_BUS_OFF_RECOVERED: "recovered from bus off",
    EMCY_PDO_LENGTH: "PDO not processed due to length error",
    EMCY_PDO_LENGTH_EXCEEDED: "PDO length exceeded",
    EMCY_RPDO_TIMEOUT: "RPDO timeout",
}
#: EMCY codes that are warnings: the drive keeps working and says so (CiA 301 7.2.7.1).
#: Every other code != 0 is a fault of the axis. docs/devices.md has the table; a
#: deployment adds vendor warnings with [hw.amplifier] emcy_warnings.
EMCY_WARNINGS = frozenset((EMCY_CAN_OVERRUN, EMCY_ERROR_PASSIVE))


def emcy_is_warning(code: int, extra: frozenset[int] = frozenset()) -> bool:
    return code in EMCY_WARNINGS or code in extra
# error register bits (object 0x1001)
ERR_REG_GENERIC = 0x01
ERR_REG_CURRENT = 0x02
ERR_REG_VOLTAGE = 0x04
ERR_REG_TEMPERATURE = 0x08
ERR_REG_COMMUNICATION = 0x10

# -- statusword bits (CiA 402 6.5.2) ---------------------------------------------------------
SW_BIT_WARNING = 0x0080
SW_BIT_REMOTE = 0x0200          # the drive takes its controlword from the bus

# -- standard objects (CiA 301 / CiA 402) ------------------------------------------------------
OD_DEVICE_TYPE = 0x1000
OD_ERROR_REGISTER = 0x1001
OD_COB_ID_SYNC = 0x1005
OD_CYCLE_PERIOD = 0x1006        # u32 us
OD_DEVICE_NAME = 0x1008
OD_HB_CONSUMER = 0x1016         # array of u32: node id << 16 | time ms
OD_HB_PRODUCER = 0x1017         # u16 ms
OD_IDENTITY = 0x1018            # 1 vendor, 2 product, 3 revision, 4 serial
OD_RPDO1_COMM = 0x1400          # 1 COB-ID, 2 transmission type, 5 event timer ms
OD_RPDO1_MAP = 0x1600
OD_TPDO1_COMM = 0x1800
OD_TPDO1_MAP = 0x1A00
OD_ABORT_CONNECTION = 0x6007    # int16: 0 none, 1 fault, 2 disable voltage, 3 quick stop
OD_ERROR_CODE = 0x603F
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_QUICK_STOP_OPTION = 0x605A
OD_MODES = 0x6060
OD_MODES_DISPLAY = 0x6061
OD_TARGET_TORQUE = 0x6071       # int16, per mille of rated torque
OD_MAX_TORQUE = 0x6072          # u16, per mille of rated torque
OD_MAX_CURRENT = 0x6073         # u16, per mille of rated current
OD_RATED_CURRENT = 0x6075       # u32, mA
OD_RATED_TORQUE = 0x6076        # u32, mNm (mN for a linear motor)
OD_TORQUE_ACTUAL = 0x6077       # int16, per mille of rated torque
OD_CURRENT_ACTUAL = 0x6078      # int16, per mille of rated current
OD_SUPPORTED_MODES = 0x6502
MODE_CST = 10                   # cyclic synchronous torque
MODE_PROFILE_TORQUE = 4
PDO_COB_INVALID = 1 << 31       # COB-ID bit 31: PDO does not exist / not valid
PDO_NO_RTR = 1 << 30
TT_SYNC_EVERY = 1               # transmission type 1: on every SYNC
TT_ASYNC = 255

#: (bits, signed) of the standard objects the driver may map (CiA 402 tables)
STANDARD_TYPES = {
    OD_CONTROLWORD: (16, False), OD_STATUSWORD: (16, False), OD_TARGET_TORQUE: (16, True),
    OD_TORQUE_ACTUAL: (16, True), OD_CURRENT_ACTUAL: (16, True), OD_MODES: (8, True),
    OD_MODES_DISPLAY: (8, True), OD_ERROR_CODE: (16, False), OD_ERROR_REGISTER: (8, False),
}
#: objects whose unit is per mille of the rated current (0x6071 and 0x6077 via the
#: rated torque, which corresponds to the rated current)
PER_MILLE_OF_RATED = frozenset((OD_TARGET_TORQUE, OD_TORQUE_ACTUAL, OD_CURRENT_ACTUAL))


def map_entry(index: int, subindex: int, bits: int) -> int:
    """PDO mapping entry (CiA 301 7.4.8.1): index << 16 | subindex << 8 | length in bits."""
    return (index << 16) | (subindex << 8) | bits


def split_map_entry(entry: int) -> tuple[int, int, int]:
    return entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF


def int_format(bits: int, signed: bool) -> str:
    """struct code of a little-endian integer of 8/16/32/64 bits."""
    code = {8: "b", 16: "h", 32: "i", 64: "q"}[bits]
    return code if signed else code.upper()


def frame_bits_worst(data_bytes: int) -> int:
    """Bits of a CAN 2.0A data frame with the worst-case bit stuffing (Tindell/Davis):
    47 fixed bits + 8 n data bits + floor((34 + 8 n - 1) / 4) stuff bits."""
    return 47 + 8 * data_bytes + (34 + 8 * data_bytes - 1) // 4


def statusword_text(sw: int) -> str:
    extra = []
    if sw & SW_BIT_REMOTE:
        extra.append("remote")
    if sw & SW_BIT_WARNING:
        extra.append("warning")
    return f"0x{sw:04X} ({sw_state_name(sw)}{', ' + ', '.join(extra) if extra else ''})"


EMCY_STRUCT = struct.Struct("<HB5s")       # error code u16, error register u8, vendor 5 bytes
EMCY_LEN = EMCY_STRUCT.size                # 8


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


def nmt(command: int, node_id: int) -> bytes:
    return bytes((command, node_id))


def pack_emcy(code: int, register: int, vendor: bytes = b"\0\0\0\0\0") -> bytes:
    return EMCY_STRUCT.pack(code, register, vendor)


def unpack_emcy(data) -> tuple[int, int]:
    """(error code, error register); short frames are padded."""
    if len(data) < 3:
        data = bytes(data) + b"\0\0\0"
    return struct.unpack_from("<HB", data, 0)


def emcy_name(code: int) -> str:
    return EMCY_NAMES.get(code, f"vendor/unknown 0x{code:04X}")
