"""Issue 11, the core's side, on the virtual clock: a stall is a fault and an overrun is
not (the law is advanced over the real elapsed time), a lost device transport or a
non-finite reading is a fault with zero current and never an exception out of the
tick, accepted motion is executable, and a controller switch is bumpless."""

from __future__ import annotations

import numpy as np
import pytest

from controller.loop.recorder import FLAG_FAULT, FLAG_STALE
from controller.rt.clock import VirtualClock
from hal.interfaces import ACTIVE

try:
    from tests.service_fixtures import Harness
except ImportError:  # pragma: no cover - run from inside tests/
    from service_fixtures import Harness

T = 400e-6


def ok(rep):
    assert rep["ok"], rep
    return rep["result"]


def err(rep, code):
    assert not rep["ok"] and rep["error"]["code"] == code, rep
    return rep["error"]["message"]


# -- a stall is a fault, an overrun is not ------------------------------------------------------------
def test_a_single_wake_up_later_than_max_stall_is_a_stall_fault_with_zero_current():
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"max_stall_s": 10e-3, "overrun_fault_count": 1000})
    h.ticks(10)
    ok(h.cmd("enable"))
    ok(h.cmd("move", target=0.2e-3, v_max=5e-3, a_max=0.1))
    clock.add_lateness(clock._waits + 50, 12e-3)          # one wake-up 12 ms late (> 10 ms)
    h.ticks(100)
    st = ok(h.cmd("status"))
    assert st["state"] == "fault" and st["fault"] == "stall" and st["stalls"] == 1
    assert "12.0 ms" in st["fault_detail"]
    tr = h.trace()
    j = int(np.flatnonzero(tr["flags"] & FLAG_FAULT)[0])
    assert tr["i"][j] == 0.0 and np.all(tr["i"][j:] == 0.0)   # zero current in the tick after the stall
    assert h.svc.axis.stage.applied_current_a == 0.0


def test_a_shorter_late_wake_up_is_an_overrun_only():
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"max_stall_s": 10e-3, "overrun_fault_count": 1000})
    h.ticks(10)
    ok(h.cmd("enable"))
    clock.add_lateness(clock._waits + 50, 8e-3)           # 8 ms: 20 periods skipped, no fault
    h.ticks(100)
    st = ok(h.cmd("status"))
    assert st["state"] == "active" and st["stalls"] == 0 and st["overruns"] == 1 and st["skipped_ticks"] == 20


def run_move_with_overrun(lateness_s: float, catch_up: bool = True) -> dict:
    """AR-CM during a move; one overrun of `lateness_s` in the middle of the ramp."""
    clock = VirtualClock()
    h = Harness(clock=clock, loop={"feedforward": False}, rt={"overrun_fault_count": 1000})
    h.ticks(10)
    ok(h.cmd("enable"))
    ok(h.cmd("move", target=1e-3, v_max=5e-3, a_max=0.1))
    if not catch_up:
        h.svc.loop.law.catch_up = lambda *a: None
    if lateness_s:
        clock.add_lateness(clock._waits + 500, lateness_s)
    h.ticks(1500)
    return h.trace()


def test_after_an_overrun_the_law_is_advanced_over_the_real_elapsed_time():
    """10 periods missed mid-move: with the catch-up the current right after the gap is
    what an uninterrupted run commands at that tick (no derivative kick: e' sees one
    period of change; the integral covers the 11 periods); without it, the derivative
    of 11 periods of error change taken over one period kicks the current."""
    ref = run_move_with_overrun(0.0)
    fix = run_move_with_overrun(10.5 * T)
    raw = run_move_with_overrun(10.5 * T, catch_up=False)
    k = fix["k"]
    j = int(np.flatnonzero(np.diff(k) > 1)[0]) + 1           # first tick after the gap
    kj = int(k[j])
    i_ref = float(ref["i"][ref["k"] == kj][0])
    err_fix = abs(float(fix["i"][j]) - i_ref)
    err_raw = abs(float(raw["i"][raw["k"] == kj][0]) - i_ref)
    assert int(k[j] - k[j - 1]) == 11
    assert err_raw > 5 * err_fix, (err_fix, err_raw, i_ref)
    assert err_fix < 0.05 * max(abs(i_ref), 0.05)
    # and the integral is the uninterrupted run's, not short by 10 periods of Ki T u_p
    int_ref = float(ref["integral"][ref["k"] == kj][0])
    assert abs(float(fix["integral"][j]) - int_ref) < 0.02 * max(abs(int_ref), 1e-3)


# -- a tolerated bad frame is not a measurement ------------------------------------------------------------
STATUS_AFTER: dict = {}     # the status at the end of the last run_move_with_stale_frames


def run_move_with_stale_frames(burst: int, at_s: float, flagged: bool = True, ff: bool = True,
                               catch_up: bool = True) -> tuple[dict, np.ndarray]:
    """A 2 mm move (10 mm/s, 0.5 m/s^2); from `at_s` on the axis answers `burst` reads
    with the last good position, as the hw driver does within bad_frame_tolerance.
    flagged=False hides the stale flag (the loop before 2026-12-18: the law ran on the
    frozen position). Returns the trace and the true error xr - (the stage's position)."""
    h = Harness(loop={"feedforward": ff})
    h.ticks(10)
    ok(h.cmd("enable"))
    ok(h.cmd("move", target=2e-3, v_max=10e-3, a_max=0.5))
    ax, loop = h.svc.axis, h.svc.loop
    if not catch_up:
        loop.law.catch_up = lambda *a: None
    if not flagged:
        read = ax.read

        def r():
            x = read()
            ax.stale = False
            return x
        ax.read = r
    true_e = np.empty(int(0.5 / T))
    for n in range(true_e.size):
        if n == int(at_s / T):
            ax.drop_frames(burst)
        h.ticks(1)
        true_e[n] = loop.xr_m - ax.stage.position_m
    STATUS_AFTER.update(ok(h.cmd("status")))
    return h.trace(), true_e



@pytest.mark.parametrize("at_s", [0.02, 0.2])        # end of acceleration, start of deceleration
def test_a_tolerated_bad_frame_holds_the_feedback_current_and_the_law_catches_up(at_s):
    tr_clean, e_clean = run_move_with_stale_frames(0, at_s)
    tr, e_held = run_move_with_stale_frames(25, at_s)
    stale_ticks = STATUS_AFTER["stale_ticks"]
    _, e_frozen = run_move_with_stale_frames(25, at_s, flagged=False)
    stale = np.flatnonzero(tr["flags"] & FLAG_STALE)
    assert stale.size == 25 and np.all(np.diff(stale) == 1)         # every stale tick is flagged
    assert stale_ticks == 25                                         # and counted in the status
    run = slice(stale[0] - 1, stale[-1] + 1)                         # the last good tick and the gap
    assert np.all(tr["x"][run] == tr["x"][stale[0] - 1])             # the frozen position is recorded as such
    fb = tr["i"][run] - tr["i_ff"][run]
    assert np.all(np.abs(fb - fb[0]) < 1e-12)                        # the feedback part is held ...
    same_k = np.isin(tr_clean["k"], tr["k"][run])                    # ... the feedforward follows xr
    assert np.array_equal(tr["i_ff"][run], tr_clean["i_ff"][same_k])   # as without the burst
    # the stage: within 1 um of the clean run's largest error; the law on the frozen
    # position drove it tens of um away (the reference ran away from what it saw)
    clean = np.max(np.abs(e_clean))
    assert np.max(np.abs(e_held)) < clean + 1e-6, (np.max(np.abs(e_held)), clean)
    assert np.max(np.abs(e_frozen)) > clean + 20e-6, (np.max(np.abs(e_frozen)), clean)
    # and settled where it should, to 10 nm, with no fault
    assert abs(e_held[-1]) < 10e-9 and not np.any(tr["flags"] & FLAG_FAULT)


def test_after_a_stale_burst_the_law_is_caught_up_without_a_derivative_kick():
    """The first good frame after 25 stale ones: with the catch-up the law sees one
    period of change and its integral covers the gap, so the current is near the
    uninterrupted run's (it differs by what the held current did to the stage: 0.20
    against 0.18 A here); without it the derivative of 26 periods of error change over
    one period kicks it (0.90 A)."""
    clean, _ = run_move_with_stale_frames(0, 0.1, ff=False)
    fix, _ = run_move_with_stale_frames(25, 0.1, ff=False)
    raw, _ = run_move_with_stale_frames(25, 0.1, ff=False, catch_up=False)
    j = int(np.flatnonzero(fix["flags"] & FLAG_STALE)[-1]) + 1      # first good tick after the gap
    kj = int(fix["k"][j])
    i_ref = float(clean["i"][clean["k"] == kj][0])
    err_fix = abs(float(fix["i"][j]) - i_ref)
    err_raw = abs(float(raw["i"][raw["k"] == kj][0]) - i_ref)
    assert err_raw > 5 * err_fix, (err_fix, err_raw, i_ref)
    assert err_fix < 0.25 * abs(i_ref), (err_fix, i_ref)
    int_ref = float(clean["integral"][clean["k"] == kj][0])
    int_before = float(fix["integral"][j - 1])                       # held through the gap
    assert abs(float(fix["integral"][j]) - int_ref) < 0.2 * abs(int_before - int_ref)


def test_a_disable_and_enable_inside_a_stale_burst_start_the_law_afresh():
    """disable and enable back to back (one tick window allows 4 commands) while stale
    reads go on: the re-enabled loop holds no current from before the disable and does
    not catch the new law up over samples from before it (a review saw the old -0.53 A
    held for 15 more ticks)."""
    h = Harness(stage={"disturbance_force_n": 3.0}, loop={"feedforward": False})
    h.ticks(10)
    ok(h.cmd("enable"))
    h.ticks(int(1.0 / T))
    assert abs(h.svc.loop.current_a) > 0.4
    h.svc.axis.drop_frames(20)
    h.ticks(5)
    ok(h.cmd("disable"))
    ok(h.cmd("enable"))
    h.ticks(15)                                          # the rest of the burst, active again
    tr = h.trace()
    assert np.all(tr["flags"][-15:] & FLAG_STALE) and np.all(tr["i"][-15:] == 0.0)


def test_stale_reads_between_overruns_are_limited_in_time_not_in_reads():
    """bad_frame_tolerance counts reads; with an overrun before each, 25 reads were 310 ms
    without a measurement. The loop counts the periods: beyond max_stall_s (20 ms = 50
    periods here) it is a sensor fault with zero current."""
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"max_stall_s": 20e-3, "overrun_fault_count": 1000})
    h.ticks(10)
    ok(h.cmd("enable"))
    h.ticks(200)
    h.svc.axis.drop_frames(25)
    for j in range(4):                                   # 4 wake-ups 12 ms late (< max_stall_s): 30 skipped each
        clock.add_lateness(clock._waits + 2 + 3 * j, 12e-3)
    h.ticks(20)
    st = ok(h.cmd("status"))
    assert st["state"] == "fault" and st["fault"] == "sensor" and "max_stall_s" in st["fault_detail"], st
    assert st["stalls"] == 0
    tr = h.trace()
    j = int(np.flatnonzero(tr["flags"] & FLAG_FAULT)[0])
    assert np.all(tr["i"][j:] == 0.0) and np.all(tr["flags"][:j][-3:] & FLAG_STALE)


def test_holding_still_through_the_largest_tolerated_burst_keeps_the_position():
    h = Harness()
    h.ticks(10)
    ok(h.cmd("enable"))
    h.ticks(500)
    stage = h.svc.axis.stage
    x0, i0 = stage.position_m, h.svc.loop.current_a
    h.svc.axis.drop_frames(100)                      # 40 ms, the largest bad_frame_tolerance
    h.ticks(100)
    assert np.all(h.trace()["flags"][-100:] & FLAG_STALE)
    assert h.svc.loop.current_a == pytest.approx(i0, abs=1e-12)     # held, not re-computed on a frozen x
    h.ticks(200)
    assert abs(stage.position_m - x0) < 5e-9 and h.svc.state == "active"


# -- faults, not crashes --------------------------------------------------------------------------------
class FlakyTransport:
    """Wraps the sim axis: write() raises BrokenPipeError while `broken` (the device
    process went away), read() raises while `read_broken`, or returns `reading`."""

    def __init__(self, axis):
        self.axis = axis
        self.broken = False
        self.read_broken = False
        self.reading = None

    def install(self):
        ax = self.axis
        read, write = ax.read, ax.write

        def r():
            if self.read_broken:
                raise ConnectionResetError("emulator gone")
            x = read()
            return x if self.reading is None else self.reading

        def w(i):
            if self.broken:
                raise BrokenPipeError(32, "Broken pipe")
            write(i)

        ax.read, ax.write = r, w
        return self


def test_a_lost_amplifier_transport_is_an_actuator_fault_and_reset_works_when_it_is_back():
    h = Harness()
    fl = FlakyTransport(h.svc.axis).install()
    h.ticks(10)
    ok(h.cmd("enable"))
    ok(h.cmd("sine", amplitude=0.2e-3, frequency=1.0))
    h.ticks(200)
    fl.broken = True
    h.ticks(50)                                         # never raises out of the tick
    st = ok(h.cmd("status"))
    assert st["state"] == "fault" and st["fault"] == "actuator" and "Broken pipe" in st["fault_detail"]
    assert h.svc.axis.stage.applied_current_a == 0.0 and h.svc.loop.current_a == 0.0
    assert st["ticks_run"] == 260                       # the loop kept its period
    fl.broken = False
    ok(h.cmd("reset"))
    ok(h.cmd("enable"))
    h.ticks(50)
    assert ok(h.cmd("status"))["state"] == "active"


def test_a_lost_interferometer_transport_is_a_sensor_fault():
    h = Harness()
    fl = FlakyTransport(h.svc.axis).install()
    h.ticks(10)
    ok(h.cmd("enable"))
    fl.read_broken = True
    h.ticks(20)
    st = ok(h.cmd("status"))
    assert st["fault"] == "sensor" and "emulator gone" in st["fault_detail"]
    assert h.svc.axis.stage.applied_current_a == 0.0


@pytest.mark.parametrize("side", ["read", "write"])
def test_a_stall_caused_by_a_transport_going_away_is_that_devices_fault(side):
    """Killing the device emulator can block the core in the kernel (a write to a pty
    whose master is being closed waits for the hang-up) and the next wake-up is a stall;
    the tick right after finds the transport gone. The fault is the device's (sensor /
    actuator, zero current), the stall is named in its detail; a stall with the devices
    still there stays a stall (test above)."""
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"max_stall_s": 10e-3, "overrun_fault_count": 1000})
    fl = FlakyTransport(h.svc.axis).install()
    h.ticks(10)
    ok(h.cmd("enable"))
    ok(h.cmd("sine", amplitude=0.2e-3, frequency=1.0))
    h.ticks(50)
    clock.add_lateness(clock._waits + 5, 45e-3)          # a wake-up 45 ms late ...
    h.ticks(5)
    if side == "read":                                   # ... and in its tick the transport is gone
        fl.read_broken = True
    else:
        fl.broken = True
    h.ticks(20)
    st = ok(h.cmd("status"))
    want = "sensor" if side == "read" else "actuator"
    assert st["state"] == "fault" and st["fault"] == want, st
    assert "stalled 45.0 ms" in st["fault_detail"] and st["stalls"] == 1, st["fault_detail"]
    assert h.svc.axis.stage.applied_current_a == 0.0 and h.svc.loop.current_a == 0.0
    tr = h.trace()
    j = int(np.flatnonzero(tr["flags"] & FLAG_FAULT)[0])
    assert np.all(tr["i"][j:] == 0.0) and np.all((tr["flags"][j:] >> 8) & 0xFF == (1 if side == "read" else 3))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), 3.0])
def test_a_non_finite_or_absurd_reading_is_a_sensor_fault_in_the_same_tick(bad):
    h = Harness()
    fl = FlakyTransport(h.svc.axis).install()
    h.ticks(10)
    ok(h.cmd("enable"))
    h.ticks(10)
    fl.reading = bad
    h.ticks(1)
    tr = h.trace()
    assert tr["flags"][-1] & FLAG_FAULT and tr["i"][-1] == 0.0
    assert np.isfinite(tr["x"][-1])                     # the last good position is kept, not the NaN
    st = ok(h.cmd("status"))
    assert st["fault"] == "sensor" and "non-finite" in st["fault_detail"]


# -- accepted means executable -------------------------------------------------------------------------
def test_a_sine_or_trajectory_that_starts_beyond_the_following_error_limit_is_refused():
    h = Harness(limits={"following_error_m": 5e-3})
    h.ticks(10)
    ok(h.cmd("enable"))
    msg = err(h.cmd("sine", amplitude=1e-3, frequency=0.5, offset=15e-3), "out_of_range")
    assert "15.000 mm" in msg and "following-error" in msg
    msg = err(h.cmd("trajectory", dt=1e-3, points=[15e-3, 15.001e-3, 15.002e-3]), "out_of_range")
    assert "first trajectory point" in msg and "15.000 mm" in msg
    h.ticks(50)
    st = ok(h.cmd("status"))
    assert st["state"] == "active" and abs(st["xr"]) < 1e-9       # nothing was started
    ok(h.cmd("sine", amplitude=1e-3, frequency=0.5, offset=1e-3))  # within the limit: accepted


@pytest.mark.parametrize("cycles", [0.25, 1.6, 2.0])
def test_a_sine_of_any_real_number_of_cycles_ends_where_it_is_no_reference_jump(cycles):
    """The sine holds where it ended, offset + A sin(2 pi cycles): with 0.25 cycles
    that is A above the offset (it used to jump back to the offset: a following-error
    fault for a large amplitude)."""
    h = Harness()
    h.ticks(10)
    ok(h.cmd("enable"))
    amp, f = 1e-3, 1.0
    res = ok(h.cmd("sine", amplitude=amp, frequency=f, cycles=cycles))
    assert res["xr_final"] == pytest.approx(amp * np.sin(2 * np.pi * (cycles % 1.0)), abs=1e-12)
    assert res["duration_s"] == pytest.approx(cycles / f)
    n = int((cycles / f + 0.3) / T)
    h.ticks(n)
    tr = h.trace()
    xr = tr["xr"][-n - 5:]
    step_max = np.max(np.abs(np.diff(xr)))
    assert step_max <= amp * 2 * np.pi * f * T * 1.001, f"reference step {step_max * 1e6:.2f} um in one period"
    assert xr[-1] == pytest.approx(res["xr_final"], abs=1e-12)
    st = ok(h.cmd("status"))
    assert st["state"] == "active" and st["fault"] == "none"


@pytest.mark.parametrize("arg, value", [("a_max", 5e-324), ("a_max", 1e-300), ("v_max", 5e-324)])
def test_a_move_with_a_degenerate_speed_or_acceleration_is_refused_naming_it(arg, value):
    """A denormal a_max made the move's profile underflow to zero duration: a step of
    the whole distance in disguise; a tiny v_max an infinite duration."""
    h = Harness()
    h.ticks(10)
    ok(h.cmd("enable"))
    args = {"target": 2e-3, "v_max": 0.01, "a_max": 0.5, arg: value}
    msg = err(h.cmd("move", **args), "out_of_range")
    assert repr(arg) in msg and "m/s" in msg
    h.ticks(20)
    assert ok(h.cmd("status"))["xr"] == 0.0                         # nothing was started


def test_move_has_no_j_max_any_more():
    h = Harness()
    h.ticks(10)
    ok(h.cmd("enable"))
    msg = err(h.cmd("move", target=1e-3, v_max=5e-3, a_max=0.1, j_max=100.0), "bad_argument")
    assert "'j_max'" in msg


# -- bumpless controller switch -------------------------------------------------------------------------
@pytest.mark.parametrize("to", ["pddo-b", "cm", "pddo-a"])
def test_switching_the_law_while_holding_against_a_force_keeps_the_current(to):
    """0.5 N pushes on the stage; AR-CM holds it (its integrator carries ~the force/Kf).
    A switch seeds the new law from the present current: the current does not step and
    the stage does not move."""
    h = Harness(stage={"disturbance_force_n": 0.5}, loop={"feedforward": False})
    h.ticks(10)
    ok(h.cmd("enable"))
    h.ticks(int(2.0 / T))                               # settle against the force
    st = ok(h.cmd("status"))
    i0, x0 = st["i"], st["x"]
    assert abs(i0) > 0.05                                # it really holds a force
    ok(h.cmd("controller", name=to))
    h.ticks(int(0.5 / T))
    tr = h.trace()
    n = int(0.5 / T)
    i_after, x_after = tr["i"][-n:], tr["x"][-n:]
    assert abs(i_after[0] - i0) < 0.01 * abs(i0), (i_after[0], i0)      # no step at the switch
    assert np.max(np.abs(i_after - i0)) < 0.05 * abs(i0)
    assert np.max(np.abs(x_after - x0)) < 50e-9, np.max(np.abs(x_after - x0))
    assert h.svc.axis.state == ACTIVE


@pytest.mark.parametrize("to", ["cm", "pddo-b"])
def test_a_law_switch_inside_a_stale_burst_keeps_the_current_and_the_position(to):
    """The switch comes 10 reads into a burst of 25 stale ones while holding against a
    force: the rest of the burst holds the present current (the switch restarts the
    gap with it; holding 0 A there would drop the stage by the force), and the new
    law takes over without a step when the frames come back."""
    h = Harness(stage={"disturbance_force_n": 0.5}, loop={"feedforward": False})
    h.ticks(10)
    ok(h.cmd("enable"))
    h.ticks(int(2.0 / T))
    st = ok(h.cmd("status"))
    i0, x0 = st["i"], st["x"]
    h.svc.axis.drop_frames(25)
    h.ticks(10)
    ok(h.cmd("controller", name=to))
    h.ticks(int(0.5 / T))
    tr = h.trace()
    n = int(0.5 / T) + 10
    i_after, x_after = tr["i"][-n:], tr["x"][-n:]
    assert np.count_nonzero(tr["flags"][-n:] & FLAG_STALE) == 25
    assert np.max(np.abs(i_after - i0)) < 0.05 * abs(i0), (np.max(np.abs(i_after - i0)), i0)
    assert np.max(np.abs(x_after - x0)) < 50e-9
    assert h.svc.axis.state == ACTIVE


# -- what an overrun came from ------------------------------------------------------------------------
def test_overrun_causes_tell_a_late_wake_up_from_a_long_device_read():
    """The status says what each overrun came from: a wake-up that came late after the
    previous period's work was done ("wake"), or the previous period's axis.read()
    running into the next period ("read", e.g. waiting on a device)."""
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"overrun_fault_count": 1000})
    h.ticks(10)
    ok(h.cmd("enable"))
    clock.add_lateness(clock._waits + 20, 2e-3)           # 5 periods late, the work long done
    h.ticks(100)
    causes = ok(h.cmd("status"))["overrun_causes"]
    assert causes["wake"][:2] == [1, 5] and causes["read"][:2] == [0, 0]
    axis = h.svc.axis
    read = axis.read
    slow = {"n": 0}

    def slow_read():
        slow["n"] += 1
        if slow["n"] == 30:
            clock.advance(1.5e-3)                        # one device exchange that takes 1.5 ms
        return read()

    axis.read = slow_read
    h.ticks(100)
    st = ok(h.cmd("status"))
    assert st["overrun_causes"]["read"][:2] == [1, 2]     # 1.5 ms from its deadline: the next 2 periods missed
    assert st["overrun_causes"]["read"][2] == 1_500_000
    assert st["overrun_causes"]["wake"][:2] == [1, 5] and st["overruns"] == 2
