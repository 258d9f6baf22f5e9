"""The service in-process (sim backend, virtual clock): every error code of
docs/protocol.md leaves the loop running and the stage exactly as it was (bit-for-bit
against a twin service that never saw the request); commands drive the reference as
documented; controller switching rules; the shutdown paths leave zero current."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from controller.loop.recorder import FLAG_ACTIVE, FLAG_FAULT
from controller.service import protocol as P
from hal.errors import FAULT_INTERNAL, HalError
from hal.interfaces import ACTIVE

try:
    from tests.service_fixtures import Harness
except ImportError:  # tests/ not a package
    from service_fixtures import Harness


def active_pair():
    """Two identical services, enabled and stepping 0.5 mm, 200 ticks in."""
    pair = []
    for _ in range(2):
        h = Harness()
        h.ticks(10)
        assert h.cmd("enable")["ok"]
        assert h.cmd("step", target=0.5e-3)["ok"]
        h.ticks(200)
        pair.append(h)
    return pair


def snapshot(h):
    s = h.svc
    return (s.state, s.axis.state, s.supervisor.fault_code, s.reference.segment, s.loop.law, s.reference.last_m,
            s.axis.stage.position_m, s.axis.stage.velocity_m_per_s, s.axis._pending_a)


BAD = {
    P.BAD_REQUEST: [b"\xc1", b"\x93\x01\x02\x03", msgpack.packb({"target": 1e-3}),
                    msgpack.packb({"cmd": "ping", "pad": "x" * (2 << 20)})],
    P.UNKNOWN_COMMAND: [msgpack.packb({"cmd": "jump"})],
    P.BAD_ARGUMENT: [msgpack.packb(m) for m in (
        {"cmd": "step"}, {"cmd": "step", "target": 1e-3, "v": 1}, {"cmd": "step", "target": "1"},
        {"cmd": "step", "target": math.nan}, {"cmd": "step", "target": -math.inf},
        {"cmd": "move", "target": 1e-3, "v_max": None, "a_max": 1.0})],
    P.OUT_OF_RANGE: [msgpack.packb(m) for m in (
        {"cmd": "step", "target": 0.05}, {"cmd": "move", "target": 1e-3, "v_max": 5.0, "a_max": 1.0},
        {"cmd": "sine", "amplitude": 1e-3, "frequency": 1000.0},
        {"cmd": "sine", "amplitude": 5e-3, "frequency": 0.1, "offset": 16e-3})],
}


@pytest.mark.parametrize("code", list(BAD))
def test_bad_input_changes_nothing_and_the_loop_runs_on(code):
    a, b = active_pair()
    for raw in BAD[code]:
        before = snapshot(a)
        rep = a.raw(raw)
        assert rep["ok"] is False and rep["error"]["code"] == code, rep
        assert snapshot(a) == before
    a.ticks(300)
    b.ticks(300)
    ta, tb = a.trace(), b.trace()
    assert a.svc.ticks_run == b.svc.ticks_run == 510           # the loop kept running
    assert np.array_equal(ta["x"], tb["x"]) and np.array_equal(ta["i"], tb["i"])  # the stage did exactly the same
    assert a.svc.state == "active" and np.all(ta["flags"][-300:] & FLAG_ACTIVE)


def test_sine_offset_default_is_the_present_reference_and_is_range_checked():
    h = Harness(commands={"sine_amplitude_m": 20e-3})
    h.ticks(10)
    h.cmd("enable")
    h.cmd("step", target=0.5e-3)
    h.ticks(100)
    # offset defaults to the reference (0.5 mm): 0.5 + 19.6 mm leaves the 20 mm travel
    before = snapshot(h)
    rep = h.cmd("sine", amplitude=19.6e-3, frequency=0.01)
    assert rep["error"]["code"] == P.OUT_OF_RANGE and snapshot(h) == before
    # with offset 0 it fits
    assert h.cmd("sine", amplitude=19.6e-3, frequency=0.01, offset=0.0)["ok"]


def test_internal_error_is_reported_and_changes_nothing(monkeypatch):
    a, b = active_pair()
    import controller.service.core as S

    def broken(*args, **kw):
        raise ZeroDivisionError("bug")
    monkeypatch.setattr(S, "Move", broken)
    before = snapshot(a)
    rep = a.cmd("move", target=1e-3, v_max=0.01, a_max=1.0)
    assert rep["error"]["code"] == P.INTERNAL and "ZeroDivisionError" in rep["error"]["message"]
    assert snapshot(a) == before
    a.ticks(100)
    b.ticks(100)
    assert np.array_equal(a.trace()["x"], b.trace()["x"])
    assert any(e["event"] == "command_internal_error" and "traceback" in e for e in a.log_events())


def test_wrong_state_changes_nothing():
    h = Harness()
    h.ticks(10)
    for cmd, args in (("step", {"target": 1e-3}), ("move", {"target": 1e-3, "v_max": 0.01, "a_max": 1.0}),
                      ("sine", {"amplitude": 1e-3, "frequency": 0.5}),
                      ("trajectory", {"dt": 1e-3, "points": [0.0, 1e-6]})):
        before = snapshot(h)
        rep = h.cmd(cmd, **args)
        assert rep["error"]["code"] == P.WRONG_STATE and snapshot(h) == before
    # faulted: enable refused until reset
    assert h.cmd("estop")["ok"]
    before = snapshot(h)
    assert h.cmd("enable")["error"]["code"] == P.WRONG_STATE and snapshot(h) == before
    h.ticks(10)
    assert h.svc.ticks_run == 20
    # switching the controller while moving is refused; while holding still it is allowed
    h2 = Harness()
    h2.ticks(5)
    h2.cmd("enable")
    h2.cmd("move", target=1e-3, v_max=0.01, a_max=0.1)
    h2.ticks(50)
    law = h2.svc.loop.law
    assert h2.cmd("controller", name="cm")["error"]["code"] == P.WRONG_STATE
    assert h2.svc.loop.law is law


def test_controller_switch_inactive_and_holding_still():
    h = Harness()
    h.ticks(5)
    assert h.cmd("controller", name="pddo-a")["ok"] and h.svc.law_name() == "pddo-a"
    assert h.cmd("controller", name="ar-cm")["ok"]
    h.cmd("enable")
    h.cmd("step", target=0.2e-3)
    h.ticks(2500)  # 1 s: settled
    assert abs(h.svc.loop.xr_m - h.svc.loop.x_m) < 1e-6
    assert h.cmd("controller", name="cm")["ok"] and h.svc.law_name() == "cm"
    h.ticks(1000)
    assert abs(h.svc.loop.x_m - 0.2e-3) < 1e-6  # bumpless: still holding


def test_step_settles_and_status_reports_it():
    h = Harness()
    h.ticks(10)
    h.cmd("enable")
    h.cmd("step", target=1e-3)
    h.ticks(7500)
    tr = h.trace()
    assert abs(tr["x"][-1] - 1e-3) < 100e-9
    st = h.cmd("status")["result"]
    assert st["state"] == "active" and st["controller"] == "ar-cm" and st["xr"] == 1e-3
    assert st["tick"] == tr["k"][-1] and st["fault"] == "none"


def test_move_is_velocity_and_acceleration_limited():
    h = Harness()
    h.ticks(10)
    h.cmd("enable")
    rep = h.cmd("move", target=2e-3, v_max=5e-3, a_max=0.05)
    # trapezoid: t_acc = v/a = 0.1 s, flat (2e-3 - 5e-3*0.1)/5e-3 = 0.3 s, total 0.5 s
    assert rep["result"]["duration_s"] == pytest.approx(0.5)
    h.ticks(2000)
    tr = h.trace()
    xr = tr["xr"]
    v = np.diff(xr) / 400e-6
    assert v.max() <= 5e-3 * (1 + 1e-9) and np.abs(np.diff(v)).max() / 400e-6 <= 0.05 * (1 + 1e-6)
    assert xr[-1] == 2e-3 and abs(tr["x"][-1] - 2e-3) < 1e-6


def test_sine_and_hold():
    h = Harness()
    h.ticks(10)
    h.cmd("enable")
    rep = h.cmd("sine", amplitude=1e-3, frequency=0.5, cycles=1)
    t0 = rep["result"]["t0"]
    h.ticks(1250)  # 0.5 s = a quarter period... plus
    tr = h.trace()
    sel = tr["t"] >= t0
    expect = 1e-3 * np.sin(2 * np.pi * 0.5 * (tr["t"][sel] - t0))
    assert np.allclose(tr["xr"][sel], expect, atol=1e-12)
    assert h.cmd("hold")["ok"]
    held = h.svc.reference.last_m
    h.ticks(100)
    assert np.all(h.trace()["xr"][-100:] == held)


def test_buffered_trajectory_plays_at_loop_rate():
    h = Harness()
    h.ticks(10)
    h.cmd("enable")
    pts = [0.0, 10e-6, 30e-6, 30e-6]
    rep = h.cmd("trajectory", dt=4e-3, points=pts)
    t0 = rep["result"]["t0"]
    h.ticks(60)
    tr = h.trace()
    # through every point at its time (a clamped cubic spline between them), then held
    for t_rel, want in ((0.0, 0.0), (4e-3, 10e-6), (8e-3, 30e-6), (12e-3, 30e-6), (20e-3, 30e-6)):
        j = int(np.argmin(np.abs(tr["t"] - (t0 + t_rel))))
        assert tr["xr"][j] == pytest.approx(want, abs=1e-12)
    sel = (tr["t"] >= t0) & (tr["t"] <= t0 + 12e-3)
    xr = tr["xr"][sel]
    # C2: no velocity kink at the points; linear interpolation's largest kink is at 10 um
    t_ticks = tr["t"][sel] - t0
    lin = np.interp(t_ticks, [0.0, 4e-3, 8e-3, 12e-3], pts)
    assert np.max(np.abs(np.diff(xr, 2))) < 0.5 * np.max(np.abs(np.diff(lin, 2)))
    assert xr.max() <= 30e-6 * (1 + 0.05)                 # a cubic passes a plateau by a few %, here < 5 %


def test_a_replaced_trajectory_is_freed_in_the_next_period_not_the_accepting_one():
    """Freeing a large trajectory costs the core ~0.2 ms (its buffers unmapped); the
    reference keeps the segment it replaced until the next period's after-phase, so
    that cost and the new request's never share one period (docs/service.md)."""
    import gc
    import weakref

    from controller.loop.trajectory import Buffered
    h = Harness()
    h.ticks(10)
    h.cmd("enable")
    x = h.svc.loop.x_m
    assert h.cmd("trajectory", dt=4e-3, points=[x, x + 1e-6, x + 2e-6, x + 2e-6])["ok"]
    first = h.svc.reference.segment
    assert isinstance(first, Buffered)
    gone = weakref.ref(first)
    del first
    h.ticks(3)
    assert h.cmd("hold")["ok"]                     # replaces the trajectory, outside the tick
    assert h.svc.reference.retired is gone()       # kept: not freed by the command itself
    h.ticks(1)                                     # the next period's after-phase frees it
    gc.collect()
    assert h.svc.reference.retired is None and gone() is None


def test_disable_zeroes_current_at_once_and_reference_holds():
    h = Harness()
    h.ticks(10)
    h.cmd("enable")
    h.cmd("step", target=1e-3)
    h.ticks(20)
    assert h.svc.axis.stage.applied_current_a != 0.0
    assert h.cmd("disable")["ok"]
    assert h.svc.axis.stage.applied_current_a == 0.0 and h.svc.axis._pending_a == 0.0
    h.ticks(50)
    tr = h.trace()
    assert np.all(tr["i"][-50:] == 0.0) and not np.any(tr["flags"][-50:] & FLAG_ACTIVE)


class RaisingLaw:
    """A law that breaks at its 30th step (an exception in the tick)."""
    name = "ar-cm"
    u_p1 = u_p2 = integral = 0.0
    at_limit = False

    def __init__(self):
        self.n = 0

    def reset(self, xr, x):
        pass

    def step(self, xr, x):
        self.n += 1
        if self.n >= 30:
            raise RuntimeError("law bug")
        return 1.0


def test_exception_in_the_tick_is_an_internal_fault_and_the_service_keeps_serving():
    """Issue 11: no path of the tick raises out of it. A law that raises is fault
    `internal` with zero current in that same tick, logged with its traceback after
    write(); the service keeps its period and its clients, and a normal stop exits 0."""
    h = Harness(laws={"ar-cm": RaisingLaw()})
    h.ticks(5)
    h.cmd("enable")
    assert h.svc.axis.stage.applied_current_a == 0.0
    h.ticks(100)
    tr = h.trace()
    bad = int(np.flatnonzero(tr["flags"] & FLAG_FAULT)[0])
    assert tr["i"][bad] == 0.0 and np.all(tr["i"][bad:] == 0.0)
    assert np.all(tr["i"][bad - 20:bad] == 1.0)             # the law's 1 A until it broke
    st = h.cmd("status")["result"]
    assert st["state"] == "fault" and st["fault"] == "internal" and st["ticks_run"] == 105
    axis = h.svc.axis
    assert axis.stage.applied_current_a == 0.0 and axis._pending_a == 0.0 and axis.state != ACTIVE
    assert h.svc.supervisor.fault_code == FAULT_INTERNAL
    ev = {e["event"]: e for e in h.log_events()}
    assert "law bug" in ev["tick_exception"]["traceback"]
    code = h.svc.run(max_ticks=10)
    assert code == 0
    fin = [e for e in h.log_events() if e["event"] == "final_state"][-1]
    assert fin["applied_current_a"] == 0.0 and fin["commanded_current_a"] == 0.0 and fin["exit_code"] == 0
    assert fin["axis_state"] in ("inactive", "fault")


def test_normal_exit_leaves_the_axis_disabled():
    h = Harness()
    h.ticks(5)
    h.cmd("enable")
    h.cmd("step", target=1e-3)
    assert h.svc.run(max_ticks=200) == 0
    fin = [e for e in h.log_events() if e["event"] == "final_state"][-1]
    assert fin["applied_current_a"] == 0.0 and fin["axis_state"] == "inactive"
    assert h.svc.axis.stage.applied_current_a == 0.0
    # every tick is in exactly one (possibly short, final) batch
    assert h.svc.batch_start == h.svc.recorder.count == 205


def test_after_phase_work_waits_in_a_late_period_at_most_eight_in_a_row():
    """A tick that ends with less than half the period left (here: woken 0.6 T late, not
    a skip) leaves the telemetry batch, the status and the commands to the next period,
    at most 8 periods in a row: 20 late periods in a row are 8 deferred, one done, 8
    deferred, one done, 2 deferred. Nothing is lost: the batches catch up after."""
    h = Harness()
    h.ticks(100)
    svc, clock = h.svc, h.clock
    T = svc.period_s
    d0, b0, s0, c0 = svc.deferred_periods, svc.batches_local, svc.batch_start, svc.recorder.count
    for w in range(clock._waits, clock._waits + 20):
        clock.add_lateness(w, 0.6 * T)
    h.ticks(20)
    assert svc.deferred_periods - d0 == 18
    assert svc.skipped_ticks == 0 and svc.supervisor.overruns == 0     # late, never skipped
    h.ticks(200)
    assert svc.deferred_periods - d0 == 18
    rec, B = svc.recorder, svc.batch_ticks
    assert rec.count - c0 == 220 and rec.count - svc.batch_start < B        # every full batch closed
    assert svc.batch_start - s0 == (svc.batches_local - b0) * B             # each of B ticks, none lost


def test_the_command_event_shows_the_arguments_as_sent():
    """docs/protocol.md, evt `command`: lists as `<name>_n`; a trajectory that reached the
    core in a slot shows `points_n`, not the slot's bookkeeping."""
    from controller.service.core import _public
    assert _public({"dt": 1e-3, "slot": 1, "tag": 123456789, "n": 1001}) == {"dt": 1e-3, "points_n": 1001}
    assert _public({"dt": 1e-3, "points": [0.0, 1e-6, 2e-6]}) == {"dt": 1e-3, "points_n": 3}
    assert _public({"target": 1e-3}) == {"target": 1e-3}


def test_a_missing_design_file_is_said_in_status_and_refused_with_the_feedforward(tmp_path, capsys):
    """A mistyped [loop] design runs the paper's design: status `design` says so and the
    start-up warns; with the feedforward on it is an error that says the file is missing
    (it said "has no [feedforward] table")."""
    missing = str(tmp_path / "nonexistent-design.toml")
    h = Harness(loop={"design": missing, "feedforward": False})
    st = h.cmd("status")["result"]
    assert st["design"] == {"path": missing, "source": "paper_design (the file does not exist)"}
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(HalError, match="nonexistent-design.toml .*does not exist"):
        Harness(loop={"design": missing, "feedforward": True})
