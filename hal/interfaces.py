"""The interfaces the control loop talks to.

An `Axis` is one position sensor plus one current actuator with an explicit lifecycle
(ros2_control style):

    unconfigured --configure()--> inactive --enable()--> active
          any --fault--> fault --reset()--> inactive
    disable() is safe and idempotent in every state: current zero, output off.

Tick-safe methods (`read`, `write`) do no allocation, never raise for a device fault
and never log: they set `fault_code` (hal.errors.FAULT_*) and `fault_detail`, and the
supervisor acts on it in the same tick. Everything else runs before or after the loop.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from hal.errors import FAULT_NONE, LifecycleError

UNCONFIGURED = "unconfigured"
INACTIVE = "inactive"
ACTIVE = "active"
FAULT = "fault"


class Axis(ABC):
    """One linear axis: interferometer position in, coil current out.

    Units: position in m, current in A, time in s.
    """

    #: name used in logs and error messages, e.g. "sim" or "hw"
    name: str = "axis"

    def __init__(self) -> None:
        self.state = UNCONFIGURED
        self.fault_code = FAULT_NONE
        self.fault_detail = ""
        self.period_s = 0.0

    # -- lifecycle (not tick-safe) -----------------------------------------------
    def configure(self, period_s: float) -> None:
        """Open devices, identify them and check their status. Leaves the output
        disabled. Raises HalError naming the device on failure."""
        if self.state != UNCONFIGURED:
            raise LifecycleError(f"configure() in state {self.state}", device=self.name)
        self.period_s = float(period_s)
        self._configure()
        self.state = INACTIVE

    def enable(self) -> None:
        """Energise the amplifier (current command starts at zero)."""
        if self.state != INACTIVE:
            raise LifecycleError(f"enable() in state {self.state}", device=self.name)
        self._enable()
        self.state = ACTIVE

    def disable(self) -> None:
        """Current to zero, then amplifier output off. Safe and idempotent in every
        state, including fault and after close; never raises."""
        try:
            self._disable()
        except Exception:  # noqa: BLE001 - disabling must not fail the caller
            pass
        if self.state == ACTIVE:
            self.state = INACTIVE

    def reset(self) -> bool:
        """Clear a fault whose cause is gone. Returns True when the axis is inactive
        again, False when the cause persists (the fault stays)."""
        if self.state != FAULT:
            return True
        if self._reset():
            self.fault_code = FAULT_NONE
            self.fault_detail = ""
            self.lost_code = FAULT_NONE
            self.lost_detail = ""
            self.state = INACTIVE
            return True
        return False

    def close(self) -> None:
        """Disable and release the devices."""
        self.disable()
        try:
            self._close()
        finally:
            self.state = UNCONFIGURED

    #: what the last successful reset() found worth saying (a position that jumped
    #: across the fault, ...): the service logs it and puts it in reset's reply
    reset_note = ""

    #: a device's transport seen gone in the last read()/write() (closed port, EOF,
    #: connection reset): FAULT_SENSOR / FAULT_ACTUATOR and the detail, else FAULT_NONE.
    #: Kept apart from fault_code (first fault wins) so the service can name the cause
    #: of a stall that the lost transport itself caused.
    lost_code = FAULT_NONE
    lost_detail = ""

    #: True after a read() that returned the last good position in place of a
    #: measurement (a bad frame within the driver's tolerance, no fault): the loop holds
    #: the feedback current and does not step the law on it (docs/service.md, "A
    #: tolerated bad frame"). Set by every read(); tick-safe.
    stale = False

    def note_lost(self, code: int, detail: str) -> None:
        """A device's transport is gone (tick-safe)."""
        if self.lost_code == FAULT_NONE:
            self.lost_code = code
            self.lost_detail = detail

    def set_fault(self, code: int, detail: str) -> None:
        """Latch a fault (tick-safe: no allocation when `detail` is a constant)."""
        if self.fault_code == FAULT_NONE:
            self.fault_code = code
            self.fault_detail = detail
        self.state = FAULT

    # -- hot path -----------------------------------------------------------------
    @abstractmethod
    def read(self) -> float:
        """Sample the position [m] for this tick. Tick-safe. On a device problem sets
        `fault_code` and returns the last good position."""

    @abstractmethod
    def write(self, current_a: float) -> None:
        """Command the coil current [A] for this tick. Tick-safe. Ignored (zero sent)
        unless the axis is active."""

    # -- backend hooks ---------------------------------------------------------------
    @abstractmethod
    def _configure(self) -> None: ...

    @abstractmethod
    def _enable(self) -> None: ...

    @abstractmethod
    def _disable(self) -> None: ...

    def _reset(self) -> bool:
        return True

    def _close(self) -> None:
        return None
