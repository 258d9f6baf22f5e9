"""Safety supervisor: runs inside every tick after the law and before the write.

Any fault disables the amplifier with zero current in the same tick and latches; only
`reset()` (outside the tick) clears it, and only when the cause is gone. Checks: HAL
sensor/actuator faults, soft travel limits, current clamp and saturation, following
error, deadline overruns (more than N in a window, fed by the real-time runner through
`note_overrun`), and the operator's `estop()`.
Tick-safe: `check()` and `note_overrun()` compare floats and, at most once per fault,
call axis.disable() and axis.set_fault() with constant detail strings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hal.config import rng
from hal.errors import (FAULT_CURRENT, FAULT_ESTOP, FAULT_FOLLOWING, FAULT_INTERNAL, FAULT_NONE, FAULT_OVERRUN,
                        FAULT_STALL, FAULT_TRAVEL)
from hal.interfaces import ACTIVE, Axis


@dataclass(frozen=True)
class Limits:
    soft_travel_m: float = field(default=20e-3, metadata=rng(0.0, 22e-3, "commands may reach |x| = this (inside the +-22 mm range)"))
    travel_margin_m: float = field(default=0.5e-3, metadata=rng(0.0, 2e-3, "|x| beyond soft_travel_m + this is a "
                                                                           "fault: an overshoot at the limit is not"))
    current_clamp_a: float = field(default=6.0, metadata=rng(0.0, 6.0, "current command is clamped to +-this"))
    current_fault_a: float = field(default=6.0, metadata=rng(0.0, 100.0, "a law output at or beyond +-this "
                                                                         "(at most current_clamp_a), or held at the clamp, ..."))
    current_fault_ticks: int = field(default=2500, metadata=rng(1, 10**9, "... for this many consecutive ticks is a fault"))
    following_error_m: float = field(default=5e-3, metadata=rng(0.0, 1.0, "|xr - x| beyond this is a fault"))

    @property
    def travel_trip_m(self) -> float:
        """|x| beyond this is the travel fault."""
        return self.soft_travel_m + self.travel_margin_m


# constant detail strings: set_fault in the tick must not build strings
_D_TRAVEL = "soft travel limit"
_D_FOLLOWING = "following error limit"
_D_CURRENT = "current limit exceeded"
_D_OVERRUN = "too many deadline overruns"
_D_ESTOP = "emergency stop"


class Supervisor:
    def __init__(self, axis: Axis, limits: Limits, overrun_fault_count: int = 20,
                 overrun_window_s: float = 1.0, overrun_fault: bool = True) -> None:
        self.axis = axis
        self.limits = limits
        self.fault_code = FAULT_NONE
        self.fault_detail = ""
        self._sat_ticks = 0
        self.x_m = 0.0               # last position seen by check() (for reset's cause test)
        # overrun window: times of the last N+1 overruns in a preallocated ring
        self.overrun_fault_count = int(overrun_fault_count)
        self.overrun_window_s = float(overrun_window_s)
        self.overrun_fault = bool(overrun_fault)   # False: count overruns, never trip on them
        self._ovr_times = [-1e300] * (self.overrun_fault_count + 1)
        self._ovr_j = 0
        self.overruns = 0            # overruns noted in total
        self.fault_x_m = 0.0         # at the trip: position, reference, law output (describe())
        self.fault_xr_m = 0.0
        self.fault_i_a = 0.0

    def trip(self, code: int, detail: str) -> None:
        """Latch a fault and make the axis safe (tick-safe): current zero, output off."""
        if self.fault_code == FAULT_NONE:
            self.fault_code = code
            self.fault_detail = detail
            self.fault_x_m = self.x_m          # what describe() reports (floats only: tick-safe)
        self.axis.disable()
        self.axis.set_fault(code, detail)

    def reclassify_stall(self, code: int, detail: str) -> bool:
        """A stall fault whose cause was a device transport going away (seen in the tick
        after the late wake-up): the fault is that device's, the stall is its symptom.
        The axis is already safe. True if it changed the fault."""
        if self.fault_code != FAULT_STALL:
            return False
        self.fault_code = code
        self.fault_detail = detail
        self.axis.fault_code = code
        self.axis.fault_detail = detail
        return True

    def estop(self) -> None:
        """Operator emergency stop: disable at once and latch FAULT_ESTOP."""
        self.trip(FAULT_ESTOP, _D_ESTOP)

    def internal(self, detail: str = "exception in the tick") -> None:
        self.trip(FAULT_INTERNAL, detail)

    def note_overrun(self, t_s: float) -> None:
        """An overrun happened at loop time t_s (tick-safe). More than
        overrun_fault_count of them within overrun_window_s trips FAULT_OVERRUN."""
        self.overruns += 1
        times = self._ovr_times
        j = self._ovr_j
        times[j] = t_s
        j += 1
        if j == len(times):
            j = 0
        self._ovr_j = j
        # times[j] is now the oldest of the last N+1 overruns
        # a fault only while active: inactive, nothing is energised, and a latched
        # fault would only have to be reset (a review got one on an idle service)
        if t_s - times[j] <= self.overrun_window_s and self.overrun_fault and self.axis.state == ACTIVE:
            self.trip(FAULT_OVERRUN, _D_OVERRUN)

    def check(self, xr_m: float, x_m: float, current_a: float, at_limit: bool = False) -> float:
        """Return the current to write (0.0 when not active or faulted). `at_limit`: the
        law held its output at its limit this tick (Law.at_limit)."""
        self.x_m = x_m
        axis = self.axis
        if axis.fault_code != FAULT_NONE:
            if self.fault_code == FAULT_NONE:
                self.trip(axis.fault_code, axis.fault_detail)
            elif axis.state == ACTIVE:
                axis.disable()
            return 0.0
        if self.fault_code != FAULT_NONE or axis.state != ACTIVE:
            return 0.0
        lim = self.limits
        trip_m = lim.travel_trip_m
        if x_m > trip_m or x_m < -trip_m:
            self.trip(FAULT_TRAVEL, _D_TRAVEL)
            self.fault_xr_m = xr_m
            return 0.0
        e = xr_m - x_m
        if e > lim.following_error_m or e < -lim.following_error_m:
            self.trip(FAULT_FOLLOWING, _D_FOLLOWING)
            self.fault_xr_m = xr_m
            return 0.0
        # a law held at its limit counts: the laws clamp at current_clamp_a (an NCTF law's
        # conditional integration holds it just inside), so with the fault level at the
        # clamp (the default) the output alone never reached it and the fault never tripped
        if at_limit or current_a >= lim.current_fault_a or current_a <= -lim.current_fault_a:
            self._sat_ticks += 1
            if self._sat_ticks >= lim.current_fault_ticks:
                self.trip(FAULT_CURRENT, _D_CURRENT)
                self.fault_xr_m = xr_m
                self.fault_i_a = current_a
                return 0.0
        else:
            self._sat_ticks = 0
        c = lim.current_clamp_a
        if current_a > c:
            return c
        if current_a < -c:
            return -c
        if current_a != current_a:  # NaN from a law is never written
            self.trip(FAULT_INTERNAL, "law returned NaN")
            return 0.0
        return current_a

    def describe(self) -> str:
        """The latched fault's detail with its numbers: what was measured against which
        limit (config key named). Not tick-safe: the service calls it after the tick
        that tripped (the tick itself sets only a constant text and floats)."""
        lim, code = self.limits, self.fault_code
        x_mm, xr_mm = self.fault_x_m * 1e3, self.fault_xr_m * 1e3
        if code == FAULT_TRAVEL and self.fault_detail is _D_TRAVEL:
            return (f"{_D_TRAVEL}: x = {x_mm:.6f} mm beyond +-{lim.travel_trip_m * 1e3:g} mm "
                    f"([limits] soft_travel_m {lim.soft_travel_m * 1e3:g} mm + travel_margin_m "
                    f"{lim.travel_margin_m * 1e3:g} mm); xr = {xr_mm:.6f} mm")
        if code == FAULT_FOLLOWING and self.fault_detail is _D_FOLLOWING:
            return (f"{_D_FOLLOWING}: |xr - x| = {abs(xr_mm - x_mm):.4f} mm > [limits] following_error_m "
                    f"{lim.following_error_m * 1e3:g} mm (x = {x_mm:.6f} mm, xr = {xr_mm:.6f} mm)")
        if code == FAULT_CURRENT and self.fault_detail is _D_CURRENT:
            return (f"{_D_CURRENT}: the law gave {self.fault_i_a:.3f} A, held at its limit or at or beyond [limits] current_fault_a "
                    f"{lim.current_fault_a:g} A for current_fault_ticks = {lim.current_fault_ticks} ticks in a row "
                    f"(x = {x_mm:.6f} mm, xr = {xr_mm:.6f} mm)")
        if code == FAULT_OVERRUN and self.fault_detail is _D_OVERRUN:
            return (f"{_D_OVERRUN}: {self.overrun_fault_count + 1} within {self.overrun_window_s:g} s "
                    f"([rt] overrun_fault_count = {self.overrun_fault_count}, overrun_window_s = "
                    f"{self.overrun_window_s:g}); {self.overruns} since start")
        return self.fault_detail

    def cause_persists(self) -> str:
        """Why reset() would refuse now ("" if it would not). Not tick-safe."""
        if self.fault_code == FAULT_TRAVEL:
            s = self.limits.travel_trip_m
            if self.x_m > s or self.x_m < -s:
                return (f"position {self.x_m:.6g} m is still outside the soft travel limit +-{s:.6g} m "
                        f"(soft_travel_m + travel_margin_m)")
        return ""

    def reset(self) -> bool:
        """Clear the latch if its cause is gone (the axis can be reset and the stage is
        back inside the soft travel range). Not tick-safe."""
        if self.cause_persists():
            return False
        if not self.axis.reset():
            return False
        self.fault_code = FAULT_NONE
        self.fault_detail = ""
        self._sat_ticks = 0
        for n in range(len(self._ovr_times)):
            self._ovr_times[n] = -1e300
        return True
