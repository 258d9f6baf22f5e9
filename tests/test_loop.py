"""The tick's order and its fault handling, with a scripted axis."""

from __future__ import annotations

from controller.laws.base import Law
from controller.loop.recorder import FLAG_ACTIVE, FLAG_FAULT, Recorder
from controller.loop.supervisor import Limits, Supervisor
from controller.loop.tick import ControlLoop, run_virtual
from controller.loop.trajectory import Reference, Step
from hal.errors import FAULT_ACTUATOR, FAULT_SENSOR
from hal.interfaces import ACTIVE, Axis

T = 400e-6


class ScriptedAxis(Axis):
    name = "scripted"

    def __init__(self):
        super().__init__()
        self.written = []           # (tick, current) the device received
        self.disables = 0
        self.fault_on_write_at = None
        self.fault_on_read_at = None
        self.n = -1

    def read(self):
        self.n += 1
        if self.n == self.fault_on_read_at:
            self.set_fault(FAULT_SENSOR, "scripted sensor fault")
        return 0.0

    def write(self, current_a):
        self.written.append((self.n, current_a if self.state == ACTIVE else 0.0))
        if self.n == self.fault_on_write_at:
            self.set_fault(FAULT_ACTUATOR, "scripted EMCY")

    def _configure(self):
        pass

    def _enable(self):
        pass

    def _disable(self):
        self.disables += 1


class Constant(Law):
    name = "constant"

    def reset(self, xr_m, x_m):
        pass

    def step(self, xr_m, x_m):
        return 0.5


def make(axis):
    axis.configure(T)
    rec = Recorder(100)
    loop = ControlLoop(axis, Constant(T, 6.0), Reference(0.0), Supervisor(axis, Limits()), rec, T)
    loop.enable()
    return loop, rec


def test_fault_heard_in_write_trips_in_the_same_tick():
    axis = ScriptedAxis()
    axis.fault_on_write_at = 5
    loop, rec = make(axis)
    run_virtual(loop, 10)
    tr = rec.trace()
    assert tr["flags"][4] & FLAG_ACTIVE and not tr["flags"][4] & FLAG_FAULT
    assert tr["flags"][5] & FLAG_FAULT and (tr["flags"][5] >> 8) == FAULT_ACTUATOR
    assert axis.disables >= 1 and loop.supervisor.fault_code == FAULT_ACTUATOR
    assert all(i == 0.0 for n, i in axis.written if n > 5)     # nothing but zero after the fault


def test_fault_heard_in_read_sends_zero_in_that_tick():
    axis = ScriptedAxis()
    axis.fault_on_read_at = 3
    loop, rec = make(axis)
    run_virtual(loop, 6)
    assert [i for n, i in axis.written] == [0.5, 0.5, 0.5, 0.0, 0.0, 0.0]
    assert rec.trace()["i"][3] == 0.0


def test_reference_step_reaches_the_law_in_its_tick():
    axis = ScriptedAxis()
    loop, rec = make(axis)
    loop.reference.set(Step(0.0, 1e-3, 2 * T))
    run_virtual(loop, 4)
    assert list(rec.trace()["xr"]) == [0.0, 0.0, 1e-3, 1e-3]
