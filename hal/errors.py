"""One exception tree for the whole project, and the fault codes that the HAL, the
supervisor and the ZeroMQ protocol share.

Faults inside the tick are *not* raised: the HAL sets a fault code that the supervisor
reads (no exceptions for control flow in the hot path). Exceptions are for set-up,
configuration and programming errors.
"""

from __future__ import annotations


class NctfError(Exception):
    """Root of every error this project raises on purpose."""


class ConfigError(NctfError):
    """A config file is missing, malformed, has an unknown key, a wrong type or an
    out-of-range value. The message names the file and the key."""


class HalError(NctfError):
    """A device or backend could not be opened, configured or started.

    `device` names the device (e.g. "interferometer /dev/ttyUSB0"), `code` is one of
    the fault codes below.
    """

    def __init__(self, message: str, *, code: str = "hal", device: str = "") -> None:
        super().__init__(f"{device}: {message}" if device else message)
        self.code = code
        self.device = device


class LifecycleError(HalError):
    """A HAL method was called in a lifecycle state that does not allow it."""

    def __init__(self, message: str, *, device: str = "") -> None:
        super().__init__(message, code="lifecycle", device=device)


class DesignError(NctfError):
    """The design procedure cannot proceed (e.g. the open-loop experiment would leave
    the travel range)."""


# Fault codes: small ints in the tick (cheap to compare and record), names outside.
FAULT_NONE = 0
FAULT_SENSOR = 1          # timeout, bad frame, crc, sequence gap
FAULT_BEAM = 2            # interferometer beam / signal lost
FAULT_ACTUATOR = 3        # amplifier fault, EMCY, missing TPDO
FAULT_TRAVEL = 4          # soft travel limit
FAULT_CURRENT = 5         # current command beyond the clamp
FAULT_FOLLOWING = 6       # following error limit
FAULT_OVERRUN = 7         # too many deadline overruns
FAULT_ESTOP = 8           # operator emergency stop
FAULT_INTERNAL = 9        # exception in the tick
FAULT_STALL = 10          # one wake-up later than [rt] max_stall_s

FAULT_NAMES = {
    FAULT_NONE: "none",
    FAULT_SENSOR: "sensor",
    FAULT_BEAM: "beam",
    FAULT_ACTUATOR: "actuator",
    FAULT_TRAVEL: "travel",
    FAULT_CURRENT: "current",
    FAULT_FOLLOWING: "following_error",
    FAULT_OVERRUN: "overrun",
    FAULT_ESTOP: "estop",
    FAULT_INTERNAL: "internal",
    FAULT_STALL: "stall",
}
