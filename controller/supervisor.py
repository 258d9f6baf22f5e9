"""Safety supervisor: runs inside every tick after the law and before the write.

Any fault disables the amplifier with zero current in the same tick and latches; only
`reset()` (outside the tick) clears it, and only when the cause is gone. Checks: HAL
sensor/actuator faults, soft travel limits, current clamp, following error.
Tick-safe: `check()` compares floats and, at most once per fault, calls axis.set_fault
and axis.disable().
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hal.config import rng
from hal.errors import FAULT_CURRENT, FAULT_FOLLOWING, FAULT_NONE, FAULT_TRAVEL
from hal.interfaces import ACTIVE, Axis


@dataclass(frozen=True)
class Limits:
    soft_travel_m: float = field(default=20e-3, metadata=rng(0.0, 22e-3, "|x| beyond this is a fault (inside the +-22 mm range)"))
    current_clamp_a: float = field(default=6.0, metadata=rng(0.0, 6.0, "current command is clamped to +-this"))
    current_fault_a: float = field(default=6.0, metadata=rng(0.0, 100.0, "a law output beyond +-this ..."))
    current_fault_ticks: int = field(default=2500, metadata=rng(1, 10**9, "... for this many consecutive ticks is a fault"))
    following_error_m: float = field(default=5e-3, metadata=rng(0.0, 1.0, "|xr - x| beyond this is a fault"))


class Supervisor:
    def __init__(self, axis: Axis, limits: Limits) -> None:
        self.axis = axis
        self.limits = limits
        self.fault_code = FAULT_NONE
        self.fault_detail = ""
        self._sat_ticks = 0

    def trip(self, code: int, detail: str) -> None:
        """Latch a fault and make the axis safe (tick-safe)."""
        if self.fault_code == FAULT_NONE:
            self.fault_code = code
            self.fault_detail = detail
        self.axis.disable()
        self.axis.set_fault(code, detail)

    def check(self, xr_m: float, x_m: float, current_a: float) -> float:
        """Return the current to write (0.0 when not active or faulted)."""
        axis = self.axis
        if axis.fault_code != FAULT_NONE:
            if self.fault_code == FAULT_NONE:
                self.trip(axis.fault_code, axis.fault_detail)
            return 0.0
        if self.fault_code != FAULT_NONE or axis.state != ACTIVE:
            return 0.0
        lim = self.limits
        if x_m > lim.soft_travel_m or x_m < -lim.soft_travel_m:
            self.trip(FAULT_TRAVEL, "soft travel limit")
            return 0.0
        e = xr_m - x_m
        if e > lim.following_error_m or e < -lim.following_error_m:
            self.trip(FAULT_FOLLOWING, "following error limit")
            return 0.0
        if current_a > lim.current_fault_a or current_a < -lim.current_fault_a:
            self._sat_ticks += 1
            if self._sat_ticks >= lim.current_fault_ticks:
                self.trip(FAULT_CURRENT, "current limit exceeded")
                return 0.0
        else:
            self._sat_ticks = 0
        c = lim.current_clamp_a
        if current_a > c:
            return c
        if current_a < -c:
            return -c
        return current_a

    def reset(self) -> bool:
        """Clear the latch if the axis can be reset (its cause is gone)."""
        if not self.axis.reset():
            return False
        self.fault_code = FAULT_NONE
        self.fault_detail = ""
        self._sat_ticks = 0
        return True
