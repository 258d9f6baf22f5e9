"""A fault test for each supervisor limit (travel, current, following error, overruns,
sensor fault, estop) on the in-process service: the amplifier is disabled with zero
current in the tick that detects the fault, stays disabled until `reset`, and the
cause is in status and in the log."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from controller.loop.recorder import FLAG_ACTIVE, FLAG_FAULT, FLAG_OVERRUN
from controller.rt.clock import VirtualClock
from controller.service import protocol as P
from hal.errors import FAULT_BEAM, FAULT_NAMES
from hal.interfaces import ACTIVE

try:
    from tests.service_fixtures import Harness
except ImportError:  # tests/ not a package
    from service_fixtures import Harness


def tick_until_fault(h, max_ticks=5000):
    """Tick one at a time; at the first fault tick check the same-tick disable."""
    svc = h.svc
    for _ in range(max_ticks):
        svc.run_ticks(1)
        if svc.supervisor.fault_code:
            # the very tick that saw the fault: output off, zero current on the coil
            assert svc.axis.state != ACTIVE
            assert svc.axis.stage.applied_current_a == 0.0 and svc.axis._pending_a == 0.0
            tr = h.trace()
            assert tr["i"][-1] == 0.0 and tr["flags"][-1] & FLAG_FAULT and not tr["flags"][-1] & FLAG_ACTIVE
            return tr
    raise AssertionError("no fault")


def stays_latched_until_reset(h, fault, fix=None):
    svc = h.svc
    st = h.cmd("status")["result"]
    assert st["state"] == "fault" and st["fault"] == fault and st["fault_detail"]
    assert any(e["event"] == "fault" and e["fault"] == fault for e in h.log_events())
    h.ticks(200)
    tr = h.trace()
    assert np.all(tr["i"][-200:] == 0.0) and np.all(tr["flags"][-200:] & FLAG_FAULT)
    assert svc.axis.stage.applied_current_a == 0.0
    assert h.cmd("enable")["error"]["code"] == P.WRONG_STATE
    assert h.cmd("step", target=0.0)["error"]["code"] == P.WRONG_STATE
    if fix is not None:
        assert h.cmd("reset")["error"]["code"] == P.WRONG_STATE   # cause still there
        fix()
    assert h.cmd("reset")["ok"]
    assert h.svc.state == "inactive"
    assert h.cmd("enable")["ok"]
    h.ticks(20)
    assert h.svc.state == "active" and h.trace()["flags"][-1] & FLAG_ACTIVE


def started(**sections):
    h = Harness(**sections)
    h.ticks(10)
    assert h.cmd("enable")["ok"]
    return h


def test_following_error_fault():
    h = started(limits={"following_error_m": 0.1e-3})
    h.ticks(10)
    # a step beyond the limit is refused up front, and changes nothing
    assert h.cmd("step", target=0.5e-3)["error"]["code"] == P.OUT_OF_RANGE
    assert h.svc.state == "active"
    h.svc.axis.stage.position_m += 0.2e-3     # the table is pushed away from the held reference
    tr = tick_until_fault(h)
    assert abs(tr["xr"][-1] - tr["x"][-1]) > 0.1e-3 and tr["flags"][-2] & FLAG_ACTIVE
    detail = h.cmd("status")["result"]["fault_detail"]
    assert detail.startswith("following error limit: |xr - x| = 0.2") and "following_error_m 0.1 mm" in detail, detail
    stays_latched_until_reset(h, "following_error")


def test_current_fault_and_clamp():
    # PDDO-B asks for Kp e = 25 A on a 1 mm step (the NCTF laws ask for < 1 A: bumpless step)
    h = started(loop={"controller": "pddo-b"},
                limits={"current_clamp_a": 2.0, "current_fault_a": 1.5, "current_fault_ticks": 20})
    h.cmd("step", target=1e-3)
    tr = tick_until_fault(h)
    i = tr["i"]
    assert np.max(np.abs(i)) <= 2.0 and np.max(np.abs(i)) == 2.0    # clamped at 2 A, not the 6 A amplifier
    # tripped after exactly 20 consecutive ticks above 1.5 A (the 20th is the fault tick)
    above = np.abs(i[:-1]) >= 1.5
    assert above[-19:].all() and not above[-20]
    detail = h.cmd("status")["result"]["fault_detail"]
    assert "current_fault_a 1.5 A for current_fault_ticks = 20 ticks" in detail, detail
    stays_latched_until_reset(h, "current")


def test_a_law_saturated_at_the_clamp_trips_the_current_fault():
    """The shipped configs put current_fault_a at current_clamp_a (6 A), and the laws
    clamp their output there: a stage that cannot move (blocked, or the amplifier's
    scaling wrong) saturates the law, and that must trip within current_fault_ticks,
    not hold 6 A for ever (a review found it held 57 s)."""
    h = started(limits={"current_clamp_a": 2.0, "current_fault_a": 2.0, "current_fault_ticks": 500})
    stage = h.svc.axis.stage
    assert h.cmd("step", target=1e-3)["ok"]
    for _ in range(3000):                               # the table held where it is: blocked
        stage.position_m = 0.0
        stage.velocity_m_per_s = 0.0
        h.ticks(1)
        if h.svc.state == "fault":
            break
    st = h.cmd("status")["result"]
    assert st["fault"] == "current" and st["i"] == 0.0, st
    i = h.trace()["i"]
    assert np.max(np.abs(i)) <= 2.0 and np.sum(np.abs(i) > 1.98) >= 499     # held at the limit, then tripped
    assert "current_fault_ticks = 500" in st["fault_detail"]


def test_a_current_fault_level_above_the_clamp_is_refused(tmp_path):
    from controller import deploy_config
    from hal.errors import ConfigError
    text = (Path(__file__).resolve().parents[1] / "config" / "sim.toml").read_text()
    cfg = tmp_path / "sim.toml"
    cfg.write_text(text.replace("current_fault_a = 6.0", "current_fault_a = 6.5").replace(
        "current_clamp_a = 6.0", "current_clamp_a = 5.0"))
    with pytest.raises(ConfigError, match="'current_fault_a' = 6.5 exceeds 'current_clamp_a' = 5.0.*never trip"):
        deploy_config.load(cfg)


def test_clamp_without_fault():
    h = started(loop={"controller": "pddo-b"}, limits={"current_clamp_a": 1.0, "current_fault_a": 1.0,
                                                       "current_fault_ticks": 10**6})
    h.cmd("step", target=1e-3)
    h.ticks(500)
    i = h.trace()["i"]
    assert np.max(np.abs(i)) == 1.0 and h.svc.state == "active"


def test_travel_fault_and_reset_refused_outside():
    h = started(limits={"soft_travel_m": 1e-3, "travel_margin_m": 0.3e-3})
    h.ticks(10)
    stage = h.svc.axis.stage
    stage.position_m = 1.2e-3          # beyond the soft limit, inside its margin: an overshoot, no fault
    h.ticks(5)
    assert h.svc.state == "active"
    stage.position_m = 1.6e-3          # the table is pushed beyond soft limit + margin (and held there)
    stage.velocity_m_per_s = 0.0
    tr = tick_until_fault(h)
    assert tr["x"][-1] > 1.3e-3
    detail = h.cmd("status")["result"]["fault_detail"]    # the numbers and the keys
    m = re.match(r"soft travel limit: x = ([0-9.]+) mm beyond \+-1\.3 mm", detail)
    assert m and float(m.group(1)) == pytest.approx(tr["x"][-1] * 1e3, abs=1e-6), detail
    assert "soft_travel_m 1 mm + travel_margin_m 0.3 mm" in detail, detail

    def back_inside():
        stage.position_m = 0.0
        h.ticks(2)
    stays_latched_until_reset(h, "travel", fix=back_inside)


def test_a_move_to_the_soft_travel_limit_is_executable():
    """Accepted means executable: `move` may go to soft_travel_m, and the few nm (um
    without the feedforward) it overshoots there are not a travel fault."""
    h = started(limits={"soft_travel_m": 2e-3})
    for ff in (True, False):
        assert h.cmd("controller", name="ar-cm", feedforward=ff)["ok"]
        assert h.cmd("move", target=2e-3, v_max=0.01, a_max=0.5)["ok"]
        h.ticks(4000)                                  # 0.7 s of motion, then settling
        assert h.svc.state == "active", h.cmd("status")["result"]["fault_detail"]
        x = h.trace()["x"]
        assert x.max() > 2e-3 and abs(x[-1] - 2e-3) < 1e-6   # it did overshoot, and it arrived
        assert h.cmd("move", target=0.0, v_max=0.01, a_max=0.5)["ok"]
        h.ticks(4000)
    # and beyond the limit is still refused up front
    r = h.cmd("move", target=2.01e-3, v_max=0.01, a_max=0.5)
    assert r["error"]["code"] == P.OUT_OF_RANGE and "'target'" in r["error"]["message"]


def test_sensor_fault():
    h = started()
    h.cmd("step", target=0.1e-3)
    h.ticks(100)
    h.svc.axis.inject_fault(FAULT_BEAM, "beam lost")
    tick_until_fault(h)
    stays_latched_until_reset(h, FAULT_NAMES[FAULT_BEAM], fix=h.svc.axis.clear_injected_fault)


def test_estop_disables_at_once():
    h = started()
    h.cmd("sine", amplitude=1e-3, frequency=2.0)
    h.ticks(300)
    assert h.svc.axis.stage.applied_current_a != 0.0
    assert h.cmd("estop")["ok"]
    # before the next tick: zero current on the coil, output off
    assert h.svc.axis.stage.applied_current_a == 0.0 and h.svc.axis.state != ACTIVE
    h.ticks(1)
    assert h.trace()["i"][-1] == 0.0
    stays_latched_until_reset(h, "estop")


def test_overrun_fault_with_a_virtual_clock():
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"overrun_fault_count": 3, "overrun_window_s": 1.0})
    h.ticks(10)
    h.cmd("enable")
    for w in (20, 30, 40):
        clock.add_lateness(w, 1.0e-3)     # 2.5 periods late: two periods skipped each time
    h.ticks(50)
    st = h.cmd("status")["result"]
    assert st["state"] == "active" and st["overruns"] == 3 and st["skipped_ticks"] == 6
    tr = h.trace()
    k = tr["k"]
    assert np.all(np.diff(k) >= 1)
    jumps = np.flatnonzero(np.diff(k) > 1) + 1
    assert len(jumps) == 3 and np.all(np.diff(k)[jumps - 1] == 3)          # skipped 2, no burst
    assert np.all(tr["flags"][jumps] & FLAG_OVERRUN)
    assert np.allclose(tr["late"][jumps], 1.0e-3 - 2 * 400e-6)              # runs the latest due tick
    clock.add_lateness(clock._waits + 5, 1.0e-3)                           # the 4th within 1 s
    tr = tick_until_fault(h, 20)
    assert tr["flags"][-1] & FLAG_OVERRUN
    detail = h.cmd("status")["result"]["fault_detail"]
    assert detail.startswith("too many deadline overruns: 4 within 1 s") and "overrun_fault_count = 3" in detail, detail
    stays_latched_until_reset(h, "overrun")


def test_overruns_spread_beyond_the_window_do_not_fault():
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"overrun_fault_count": 3, "overrun_window_s": 0.01})
    h.ticks(10)
    h.cmd("enable")
    for w in range(20, 220, 40):          # 5 overruns, 16 ms apart, window 10 ms
        clock.add_lateness(w, 0.5e-3)
    h.ticks(250)
    st = h.cmd("status")["result"]
    assert st["overruns"] == 5 and st["state"] == "active"


def test_overrun_fault_switched_off_counts_but_never_trips():
    """[rt] overrun_fault = false (the end-to-end tests on a shared machine): the same
    overruns that fault above are counted, skipped and flagged, and the axis stays active."""
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"overrun_fault_count": 3, "overrun_window_s": 1.0, "overrun_fault": False})
    h.ticks(10)
    h.cmd("enable")
    for w in range(20, 60, 4):            # 10 overruns within 20 ms
        clock.add_lateness(w, 1.0e-3)
    h.ticks(100)
    st = h.cmd("status")["result"]
    assert st["state"] == "active" and st["fault"] == "none"
    assert st["overruns"] == 10 and st["skipped_ticks"] == 20
    assert np.count_nonzero(h.trace()["flags"] & FLAG_OVERRUN) == 10


def test_every_deployment_file_keeps_the_overrun_fault():
    """Only tests switch the overrun fault off: every committed deployment has it on."""
    from controller import deploy_config
    for name in ("sim.toml", "emulated.toml", "stage-pc.toml", "hw-stage-pc.toml"):
        path = Path(__file__).resolve().parents[1] / "config" / name
        if path.is_file() and "[loop]" in path.read_text():
            assert deploy_config.load(path).rt.overrun_fault, name


def test_overrun_summary_at_most_once_a_second():
    clock = VirtualClock()
    h = Harness(clock=clock, rt={"overrun_fault_count": 100, "overrun_window_s": 1.0})
    for w in range(20, 2020, 100):        # 20 overruns within the first second of ticks
        clock.add_lateness(w, 0.5e-3)
    clock.add_lateness(4000, 0.5e-3)      # one more in the third second
    h.ticks(3 * 2500)
    summaries = [e for e in h.log_events() if e["event"] == "overruns"]
    assert [s["count"] for s in summaries] == [20, 1]
    assert summaries[0]["skipped_ticks"] == 20 and summaries[1]["total"] == 21


def test_overruns_while_inactive_are_counted_never_a_fault():
    """Nothing is energised while inactive: overruns count, and the loop keeps its spin
    (the wait's last ~100 us on the CPU) only while active."""
    clock = VirtualClock()
    clock.spin_ns = 100_000                       # as an RtClock's spin_s = 100 us
    h = Harness(clock=clock, rt={"overrun_fault_count": 3, "overrun_window_s": 1.0})
    h.ticks(10)
    assert clock.spin_ns == 0                     # inactive: no spin
    for w in (20, 25, 30, 35, 40, 45):
        clock.add_lateness(w, 1.0e-3)
    h.ticks(60)
    st = h.cmd("status")["result"]
    assert st["state"] == "inactive" and st["overruns"] == 6 and st["fault"] == "none"
    assert h.cmd("enable")["ok"]
    assert clock.spin_ns == 100_000               # active: the spin is back
    h.cmd("disable")
    assert clock.spin_ns == 0
