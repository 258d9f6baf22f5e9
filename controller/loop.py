"""The fixed-period control loop: the tick that the real-time service and the virtual
clock both run (architecture.md, "The tick"):

    x = axis.read(); xr = reference.next(t); i = law.step(xr, x);
    i = supervisor.check(xr, x, i); axis.write(i); recorder.record(...)

The virtual clock (`run_virtual`) never sleeps: tick k is at t = k T exactly, so a run
is deterministic for a given plant seed.
"""

from __future__ import annotations

from hal.errors import FAULT_NONE
from hal.interfaces import ACTIVE, Axis

from controller.laws.base import Law
from controller.recorder import FLAG_ACTIVE, FLAG_FAULT, Recorder
from controller.supervisor import Supervisor
from controller.trajectory import Reference


class ControlLoop:
    def __init__(self, axis: Axis, law: Law, reference: Reference, supervisor: Supervisor,
                 recorder: Recorder, period_s: float) -> None:
        self.axis = axis
        self.law = law
        self.reference = reference
        self.supervisor = supervisor
        self.recorder = recorder
        self.period_s = float(period_s)
        self.x_m = 0.0       # last measured position
        self.xr_m = 0.0      # last reference
        self.current_a = 0.0 # last current written
        self.k = -1          # last tick index run

    # -- outside the tick ----------------------------------------------------------
    def enable(self) -> None:
        """Hold the present position and energise: no jump in reference or current."""
        self.reference.reset(self.x_m)
        self.law.reset(self.x_m, self.x_m)
        self.axis.enable()

    def disable(self) -> None:
        self.axis.disable()
        self.reference.reset(self.x_m)

    def set_law(self, law: Law) -> None:
        law.reset(self.reference.last_m, self.x_m)
        self.law = law

    # -- the tick -------------------------------------------------------------------
    def tick(self, k: int, late_s: float = 0.0, compute_s: float = 0.0) -> float:
        """Run tick k (deadline t = k T). Returns the current written [A]."""
        t_s = k * self.period_s
        axis = self.axis
        x = axis.read()
        ref = self.reference
        xr = ref.next(t_s)
        law = self.law
        if axis.state == ACTIVE and axis.fault_code == FAULT_NONE:
            if ref.jump_m != 0.0:
                law.reference_jump(ref.jump_m)   # a step input is not differentiated
            i = law.step(xr, x)
        else:
            i = 0.0
        sup = self.supervisor
        i = sup.check(xr, x, i)
        axis.write(i)
        if axis.fault_code != FAULT_NONE and sup.fault_code == FAULT_NONE:
            # the actuator reported a fault in this write (EMCY, fault statusword,
            # missing TPDO1): make it safe in this same tick, not the next
            sup.trip(axis.fault_code, axis.fault_detail)
        flags = FLAG_ACTIVE if axis.state == ACTIVE else 0
        code = sup.fault_code
        if code != FAULT_NONE:
            flags |= FLAG_FAULT | (code << 8)
        self.recorder.record(k, t_s, xr, x, i, law.u_p1, law.u_p2, law.integral, late_s, compute_s, flags)
        self.x_m = x
        self.xr_m = xr
        self.current_a = i
        self.k = k
        return i


def run_virtual(loop: ControlLoop, n_ticks: int, start_tick: int = 0) -> None:
    """Run n_ticks under the virtual clock (no sleeping, exact periods)."""
    tick = loop.tick
    for k in range(start_tick, start_tick + n_ticks):
        tick(k)
