"""`nctf design --config`: step I of section 3.2 (the open-loop pulse) on a deployment's
backend under the real-time clock (controller.design.open_loop), then design_from_record.

- sim backend through a deployment config, real clock: K = Kf/M and the NCT of the
  virtual-clock design (the sim plant advances one period per tick; only timing differs);
- the runner's overrun accounting and refusal, and a fault mid-record, under the
  virtual clock (deterministic);
- end to end against `nctf emulate` (the hw backend through the real drivers): the
  design, the refusal of a pulse that would leave the travel range, a beam loss and a
  SIGTERM during the experiment, each leaving the drive disabled with zero current.
No timing assertions: the real-clock runs assert physics and accounting only.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from controller.design.open_loop import ExperimentAborted, experiment_limits, run_open_loop
from controller.design import procedure as dp
from controller.laws.design_data import load_design
from controller.loop.supervisor import Limits
from controller.rt.clock import VirtualClock
from drivers import cia402_framing as f
from hal.errors import FAULT_BEAM, DesignError
from sim_backend.axis import SimAxis
from sim_backend.emulator import EmulatorControl
from sim_backend.params import StageParams
from test_end_to_end_hw import NCTF, ROOT, read_json_line, sub_once, write_configs, write_service_config
from tools import design as design_tool

P = StageParams()
K_TRUE = P.force_constant_n_per_a / P.mass_kg
PERIOD_S = 400e-6
SIM_DESIGN = load_design(ROOT / "config/design/sim-default.toml")   # = the virtual-clock design (test_design.py)


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    design_tool.add_arguments(p)
    return p.parse_args(list(argv))


def nct_at(design, e_m: float) -> float:
    return float(np.interp(e_m, design.nct_e_m, design.nct_de_m_per_s))


def sim_config(tmp_path: Path, initial_position_m: float | None = None) -> Path:
    text = (ROOT / "config/sim.toml").read_text()
    if initial_position_m is not None:
        text = sub_once(r"^\[stage\]$", f"[stage]\ninitial_position_m = {initial_position_m!r}", text)
    out = tmp_path / "sim.toml"
    out.write_text(text)
    return out


def plan(**kw) -> dp.PulsePlan:
    return dp.plan_pulse(mass_kg=P.m_eff_kg, force_constant_n_per_a=P.force_constant_n_per_a,
                         viscous_n_s_per_m=P.cn_eff_n_s_per_m, coulomb_n=P.fc_eff_n, **kw)


# -- sim backend through a deployment config, real-time clock --------------------------------------------
def test_sim_deployment_real_clock_matches_virtual_design(tmp_path):
    """The tool's refusal of a record with more than 3 % of its ticks skipped is tested
    under the virtual clock (test_too_many_overruns_refuse_the_design); here the limit is
    raised, because the VM this runs on may wake the loop late often (cyclictest here:
    10-13 wake-ups a second later than 400 us, 2026-12-17), and the physics is what is
    asserted: with the sim stage living through every gap, a record skipping far more
    still gives the same design (test_a_record_with_many_skipped_ticks_gives_the_same_design).
    A gap of more than 4 periods next to the 16 samples K is fitted on refuses the record
    (the tool's right answer; a user repeats it): on 2026-12-18 this VM woke a SCHED_FIFO
    thread more than 1.6 ms late 30 times a second (cyclictest -i 400, idle machine), and
    3 tries in a row were refused; so up to 10."""
    out = tmp_path / "d.toml"
    args = parse("--config", str(sim_config(tmp_path)), "--out", str(out), "--figure", "",
                 "--max-overrun-fraction", "0.5")
    for attempt in range(10):
        try:
            design, info, plan_, (t, x, i) = design_tool.run_design(args)
            break
        except DesignError as exc:     # a late wake-up of > 4 periods inside the pulse: what a user does
            if "pulse was not measured throughout" not in str(exc) or attempt == 9:
                raise
    rec = info["rt"]
    assert info["backend"] == "sim" and rec.t_s[1] == pytest.approx(PERIOD_S)
    assert rec.ticks_run + rec.skipped_ticks == rec.ticks == t.size
    assert design.gain_m_per_s2_per_a == pytest.approx(K_TRUE, rel=0.02)
    for e in (1e-3, 5e-3):
        assert nct_at(design, e) == pytest.approx(nct_at(SIM_DESIGN, e), rel=0.03), e
    # the pulse as planned: 2 A for ~26.8 ms, applied one period after it was written
    # (eq. 3); a gap that began inside the pulse holds 2 A until the next tick that ran
    n_pulse = int(round(plan_.duration_s / PERIOD_S))
    assert np.all(rec.command_a[:n_pulse] == 2.0)
    tail = rec.command_a[n_pulse:]
    held = int(np.argmax(tail == 0.0))
    assert held <= rec.skipped_ticks and np.all(tail[:held] == 2.0) and np.all(tail[held:] == 0.0)
    assert i[0] == 0.0 and np.all(i[1:n_pulse + 1] == 2.0) and np.all(i[n_pulse + 1 + held:] == 0.0)
    # the real-time set-up is undone (this is the pytest process)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER and gc.isenabled()
    print(f"\nsim, real clock (try {attempt + 1}): K = {design.gain_m_per_s2_per_a:.4f} (Kf/M {K_TRUE:.4f}), overruns {rec.overruns} "
          f"({rec.skipped_ticks} skipped), max lateness {rec.late_max_s * 1e6:.0f} us")


def test_sim_refuses_a_pulse_that_would_leave_the_travel_range(tmp_path, capsys):
    out = tmp_path / "d.toml"
    # predicted stop 12 + 9.4 mm (+10 %) > 20 mm: refused before the amplifier is enabled
    rc = design_tool.run(parse("--config", str(sim_config(tmp_path, 12e-3)), "--out", str(out), "--figure", ""))
    err = capsys.readouterr().err
    assert rc == 2 and "refused" in err and "12.000 mm" in err, err
    assert not out.exists()


# -- the runner under the virtual clock: overruns, a fault -------------------------------------------------
def configured_sim(**params) -> SimAxis:
    ax = SimAxis(StageParams(**params))
    ax.configure(PERIOD_S)
    return ax


def test_a_simulated_stage_lives_through_skipped_ticks():
    """An overrun of 20 periods mid-pulse: the sim stage moves on under the held command
    (SimAxis.skip), so the record after the gap is the uninterrupted one's: loop time
    and plant time stay the same time (without it the record would be shifted by 20
    periods and the NCT built from it distorted)."""
    pl = plan()
    clean = run_open_loop(configured_sim(), pl, PERIOD_S, experiment_limits(Limits(), 20e-3), clock=VirtualClock())
    clock = VirtualClock()
    clock.add_lateness(40, 20.5 * PERIOD_S)
    gap = run_open_loop(configured_sim(), pl, PERIOD_S, experiment_limits(Limits(), 20e-3), clock=clock,
                           max_overrun_fraction=0.5)
    assert gap.skipped_ticks == 20
    after = slice(70, 2000)
    assert np.max(np.abs(gap.x_m[after] - clean.x_m[after])) < 2e-9


def test_skipped_ticks_are_counted_held_and_interpolated():
    pl = plan()
    clock = VirtualClock()
    for w in (10, 200, 400):           # three waits 1.5 periods late: one tick skipped each
        clock.add_lateness(w, 1.5 * PERIOD_S)
    ax = configured_sim()
    rec = run_open_loop(ax, pl, PERIOD_S, experiment_limits(Limits(), 20e-3), clock=clock)
    assert rec.overruns == 3 and rec.skipped_ticks == 3 and rec.ticks_run == rec.ticks - 3
    # wait 10 woke 1.5 periods late: tick 10 skipped, its sample interpolated, tick 11 run on time
    x = rec.x_m
    assert not np.any(np.isnan(x)) and x[10] == pytest.approx(0.5 * (x[9] + x[11]), abs=1e-15)
    assert x[11] > x[9] > 0.0
    # the drive holds the pulse over the skipped tick; the applied current is it, one period later
    assert rec.command_a[10] == 2.0 and rec.applied_a[11] == 2.0
    assert ax.state == "inactive" and ax.stage.applied_current_a == 0.0


def test_a_late_first_wake_up_starts_the_record_then():
    """The first wait after the drive is enabled came 3.5 periods late (seen on a noisy
    VM, 2026-12-18: the record began with a skipped tick and the pulse with 0 A): nothing
    was written yet and the stage is at rest, so the record starts at that wake-up; no
    tick skipped, the whole pulse in the record, the same record as an on-time start."""
    pl = plan()
    lim = experiment_limits(Limits(), 20e-3)
    clean = run_open_loop(configured_sim(), pl, PERIOD_S, lim, clock=VirtualClock())
    clock = VirtualClock()
    clock.add_lateness(0, 3.5 * PERIOD_S)
    late = run_open_loop(configured_sim(), pl, PERIOD_S, lim, clock=clock)
    n_pulse = int(round(pl.duration_s / PERIOD_S))
    assert late.overruns == 0 and late.skipped_ticks == 0 and late.ticks_run == late.ticks
    assert np.all(late.command_a[:n_pulse] == 2.0) and np.all(late.command_a[n_pulse:] == 0.0)
    assert np.max(np.abs(late.x_m - clean.x_m)) < 1e-12
    # a late wake-up after the first tick is still a skip (the pulse is being applied)
    clock = VirtualClock()
    clock.add_lateness(1, 3.5 * PERIOD_S)
    assert run_open_loop(configured_sim(), pl, PERIOD_S, lim, clock=clock).skipped_ticks == 3


def test_a_record_with_many_skipped_ticks_gives_the_same_design():
    """Late wake-ups as this VM gives them at its worst (seen: 3-17 % of the ticks of a
    real-clock record skipped, gaps up to ~12 periods), placed at random under the
    virtual clock: 15 % of the ticks skipped, and K and the NCT stay within the
    real-clock test's tolerances of the clean record's design. The sim stage lives
    through each gap (SimAxis.skip) and the skipped samples are interpolated, so the
    3 % refusal is for hardware records (a guess where the real stage was), not for
    this; it is what lets test_sim_deployment_real_clock_matches_virtual_design raise
    the limit and still assert the physics."""
    pl = plan()
    lim = experiment_limits(Limits(), 20e-3)
    clean_rec = run_open_loop(configured_sim(), pl, PERIOD_S, lim, clock=VirtualClock())
    clean, _ = dp.design_from_record(clean_rec.t_s, clean_rec.x_m, clean_rec.applied_a)
    rng = np.random.default_rng(7)
    clock = VirtualClock()
    for w in rng.choice(np.arange(5, 2400), size=75, replace=False):
        clock.add_lateness(int(w), (rng.integers(1, 12) + 0.5) * PERIOD_S)
    rec = run_open_loop(configured_sim(), pl, PERIOD_S, lim, clock=clock, max_overrun_fraction=0.5,
                        overrun_fault_count=10_000)
    assert 0.10 < rec.overrun_fraction < 0.25
    design, _ = dp.design_from_record(rec.t_s, rec.x_m, rec.applied_a)
    assert design.gain_m_per_s2_per_a == pytest.approx(clean.gain_m_per_s2_per_a, rel=0.02)
    for e in (1e-3, 5e-3):
        assert nct_at(design, e) == pytest.approx(nct_at(clean, e), rel=0.03), e


def sim_with_stale_frames(starts: dict[int, int], flagged: bool = True) -> SimAxis:
    """A configured sim axis whose read number k (a key of `starts`) begins a burst of
    `starts[k]` stale reads (the last good position, as the hw driver within its
    bad_frame_tolerance). flagged=False hides axis.stale (the runner before 2026-12-18)."""
    ax = configured_sim()
    read, count = ax.read, [0]

    def r():
        if count[0] in starts:
            ax.drop_frames(starts[count[0]])
        count[0] += 1
        x = read()
        if not flagged:
            ax.stale = False
        return x
    ax.read = r
    return ax


def test_stale_positions_are_missing_samples_and_a_pulse_not_measured_refuses_the_design():
    pl = plan()
    lim = experiment_limits(Limits(), 20e-3)
    clean_rec = run_open_loop(configured_sim(), pl, PERIOD_S, lim, clock=VirtualClock())
    clean, _ = dp.design_from_record(clean_rec.t_s, clean_rec.x_m, clean_rec.applied_a)
    # 12 stale reads in the coast: counted, interpolated (not held), K as the clean record's
    rec = run_open_loop(sim_with_stale_frames({800: 12}), pl, PERIOD_S, lim, clock=VirtualClock())
    assert rec.stale_samples == 12 and np.count_nonzero(~rec.measured) == 12
    gap = slice(800, 812)
    assert np.all(np.diff(rec.x_m[799:813]) > 0)                       # moving on through the gap, not held
    assert np.max(np.abs(rec.x_m[gap] - clean_rec.x_m[gap])) < 1e-6
    d, _ = dp.design_from_record(rec.t_s, rec.x_m, rec.applied_a, measured=rec.measured)
    assert d.gain_m_per_s2_per_a == pytest.approx(clean.gain_m_per_s2_per_a, rel=1e-3)
    # the same 12 in the pulse (ticks 0-66; K rests on ticks 25-40): refused, naming it ...
    rec = run_open_loop(sim_with_stale_frames({30: 12}), pl, PERIOD_S, lim, clock=VirtualClock())
    with pytest.raises(DesignError, match="pulse was not measured throughout.*repeat the experiment"):
        dp.design_from_record(rec.t_s, rec.x_m, rec.applied_a, measured=rec.measured)
    # ... and also when the held positions are not marked: repair_glitches bridges them
    # (held, then a jump), and they count as filled in (before 2026-12-18: K 3-5 % off, silently)
    rec = run_open_loop(sim_with_stale_frames({30: 12}, flagged=False), pl, PERIOD_S, lim, clock=VirtualClock())
    assert rec.stale_samples == 0
    with pytest.raises(DesignError, match="pulse was not measured throughout"):
        dp.design_from_record(rec.t_s, rec.x_m, rec.applied_a)
    # and a record with more than 5 % of its samples stale is refused by the runner
    with pytest.raises(DesignError, match="samples .* were the interferometer's last good position"):
        run_open_loop(sim_with_stale_frames({200 + 100 * j: 25 for j in range(6)}), pl, PERIOD_S, lim,
                      clock=VirtualClock())


def test_too_many_overruns_refuse_the_design():
    pl = plan()
    clock = VirtualClock()
    for w in range(100, 300, 2):       # 100 late waits, each skipping one tick: ~3.7 % of 2718
        clock.add_lateness(w, 1.2 * PERIOD_S)
    ax = configured_sim()
    with pytest.raises(DesignError, match="refused to build a design: 100 of 2718 ticks"):
        run_open_loop(ax, pl, PERIOD_S, experiment_limits(Limits(), 20e-3), clock=clock,
                         overrun_fault_count=1000)
    assert ax.stage.applied_current_a == 0.0


class BeamLostAt(SimAxis):
    """Sim axis whose sensor loses the beam at read number `at`."""

    def __init__(self, at: int) -> None:
        super().__init__(StageParams())
        self.at, self.reads = at, 0

    def read(self) -> float:
        self.reads += 1
        if self.reads == self.at:
            self.inject_fault(FAULT_BEAM, "beam lost")
        return super().read()


def test_fault_mid_pulse_aborts_with_its_name_and_zero_current():
    ax = BeamLostAt(30)                # inside the 67-tick pulse
    ax.configure(PERIOD_S)
    with pytest.raises(ExperimentAborted, match="'beam' fault") as ei:
        run_open_loop(ax, plan(), PERIOD_S, experiment_limits(Limits(), 20e-3), clock=VirtualClock())
    assert ei.value.fault == "beam"
    assert ax.state == "fault" and ax.stage.applied_current_a == 0.0 and ax._pending_a == 0.0


def test_soft_travel_applies_and_following_error_does_not():
    lim = experiment_limits(Limits(soft_travel_m=20e-3, following_error_m=1e-6), 5e-3)
    assert lim.soft_travel_m == 5e-3 and lim.following_error_m == float("inf")
    ax = configured_sim()
    # a 9.4 mm pulse under a 5 mm soft travel limit (plan checked against 20 mm): tripped on the way
    with pytest.raises(ExperimentAborted, match="'travel' fault"):
        run_open_loop(ax, plan(), PERIOD_S, lim, clock=VirtualClock())
    assert 5e-3 < ax.stage.position_m < 6e-3 and ax.stage.applied_current_a == 0.0


# -- end to end: nctf emulate + nctf design --config (hw backend, the real drivers) ------------------------
@pytest.fixture
def emulator(tmp_path):
    emu_toml, link = write_configs(tmp_path)
    emu = subprocess.Popen(NCTF + ["emulate", "--config", str(emu_toml)], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    ctl = None
    try:
        ready = read_json_line(emu, 30)
        ctl = EmulatorControl("127.0.0.1", ready["control_port"], timeout_s=10)
        yield {"ctl": ctl, "config": write_service_config(tmp_path, link, ready["can_port"]), "tmp": tmp_path}
    finally:
        if ctl is not None:
            ctl.close()
        if emu.poll() is None:
            emu.kill()
        emu.wait(10)


def emu_status(ctl) -> dict:
    ans = ctl("status")
    assert ans.startswith("ok "), ans
    return json.loads(ans[3:])


def assert_drive_safe(ctl) -> dict:
    es = emu_status(ctl)
    assert es["applied_current_a"] == 0.0 and es["drive_state"] != "operation enabled", es
    assert es["last_rpdo_controlword"] == f.CW_SHUTDOWN and es["last_rpdo_current_a"] == 0.0, es
    return es


def design_cmd(env, out: Path) -> list[str]:
    return NCTF + ["design", "--config", str(env["config"]), "--out", str(out), "--figure", ""]


def run_design_repeating_after_a_stall(emulator, out: Path, tries: int = 6) -> subprocess.CompletedProcess:
    """What a user does when `nctf design` says the record shows a device stall, that
    too many ticks were skipped by overruns, or that the interferometer sent no frame in
    time (the emulator is a process too, and starves on a loaded 2-core machine): repeat
    it (the refusal itself is the tool's correct answer; on a busy shared CI machine a
    process is stalled for tens of ms now and then). The table is moved back to the start
    between tries; any other failure fails at once. The skipped-ticks limit is raised
    from 3 % to 50 % and the stale-position limit from 5 % to 50 %: with a CPU hog on
    this VM all of 6 tries skipped 3.9 % or more (2026-12-17); on 2026-12-18 (cyclictest:
    avg 82 us, max 4.9 ms wake-up latency at 400 us) two CI runs refused all 6 tries, one
    with a hog (25-26 % stale positions), one without (the last try: 24 % of the ticks
    skipped). The design's K and NCT, which the test asserts, do not depend on
    either (the drive holds the current over a gap, the record says so, and the stage
    moves on meanwhile; a stale position is interpolated as a skipped tick's is: 16 %
    skipped gives the same design, test_a_record_with_many_skipped_ticks_gives_the_same_design);
    the refusals themselves are tested under the virtual clock."""
    for _ in range(tries):
        r = subprocess.run(design_cmd(emulator, out) + ["--max-overrun-fraction", "0.5",
                                                        "--max-stale-fraction", "0.5"], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        stalled = ("device stall" in r.stderr or "Rerun on a quieter machine" in r.stderr
                   or "no frame within the timeout" in r.stderr)   # the emulator process starved of CPU
        if r.returncode == 0 or not stalled:
            return r
        assert emulator["ctl"]("set_position 0.0") == "ok"
    return r


def test_emulated_hw_design(emulator):
    out = emulator["tmp"] / "design.toml"
    r = run_design_repeating_after_a_stall(emulator, out)
    assert r.returncode == 0, r.stderr[-3000:]
    d = load_design(out)
    assert d.gain_m_per_s2_per_a == pytest.approx(K_TRUE, rel=0.05)
    for e in (1e-3, 5e-3):
        assert nct_at(d, e) == pytest.approx(nct_at(SIM_DESIGN, e), rel=0.10), e
    head = out.read_text().split("[design]")[0]
    m = re.search(r"(\d+) ticks, (\d+) overruns \((\d+) ticks skipped", head)
    assert m and "hw backend" in head, head
    es = assert_drive_safe(emulator["ctl"])
    # the pulse moved the table (9.4 mm nominal) and it stopped. Under a CPU hog the
    # emulator process, starved, latches the pulse's current late and the table goes less
    # far: 8.07-9.45 mm in 6 runs of either tree, once 7.2 mm in a CI run (2026-12-18);
    # the design above, from the same record, is what the test checks
    assert 5e-3 < es["position_m"] < 11e-3, es
    print(f"\nemulated hw: K = {d.gain_m_per_s2_per_a:.4f} (Kf/M {K_TRUE:.4f}); NCT(1 mm) = "
          f"{nct_at(d, 1e-3) * 1e3:.3f} mm/s (sim {nct_at(SIM_DESIGN, 1e-3) * 1e3:.3f}), NCT(5 mm) = "
          f"{nct_at(d, 5e-3) * 1e3:.3f} mm/s (sim {nct_at(SIM_DESIGN, 5e-3) * 1e3:.3f}); "
          f"{m.group(2)} overruns, {m.group(3)} of {m.group(1)} ticks skipped")


def test_emulated_hw_refusal_from_the_measured_start(emulator):
    ctl = emulator["ctl"]
    assert ctl("set_position 0.012") == "ok"
    out = emulator["tmp"] / "design.toml"
    r = subprocess.run(design_cmd(emulator, out), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "refused" in r.stderr and "12.0" in r.stderr, r.stderr[-3000:]
    assert not out.exists()
    es = emu_status(ctl)
    assert es["position_m"] == pytest.approx(12e-3, abs=1e-7) and es["applied_current_a"] == 0.0, es
    assert es["drive_state"] != "operation enabled"


def run_until_enabled(env, out: Path) -> subprocess.Popen:
    proc = subprocess.Popen(design_cmd(env, out), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 30
    while emu_status(env["ctl"])["drive_state"] != "operation enabled":
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < end, "the design never enabled the drive"
        time.sleep(0.01)
    return proc


def test_emulated_hw_beam_loss_aborts(emulator):
    ctl = emulator["ctl"]
    out = emulator["tmp"] / "design.toml"
    proc = run_until_enabled(emulator, out)
    assert ctl("beam_lost 1") == "ok"
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 3 and "'beam' fault" in err and "no design written" in err, err[-3000:]
    assert not out.exists()
    assert_drive_safe(ctl)


def test_emulated_hw_sigterm_aborts(emulator):
    out = emulator["tmp"] / "design.toml"
    proc = run_until_enabled(emulator, out)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 3 and "interrupted by SIGTERM" in err, err[-3000:]
    assert not out.exists()
    assert_drive_safe(emulator["ctl"])


def test_one_process_per_device_a_second_one_is_refused_before_it_sends_a_frame(emulator):
    """While one process drives the emulated devices (here this test's own HwAxis, as the
    service's core would), `nctf design` and `nctf drive` refuse at once, name the holder
    and touch nothing on the bus; once it closes them, they are free again
    (drivers/device_lock.py)."""
    from controller.deploy_config import build_axis, load
    ctl = emulator["ctl"]
    axis = build_axis(load(emulator["config"]))
    axis.configure(400e-6)
    try:
        before = emu_status(ctl)
        # (exit codes: nctf drive 2, nctf design 1 = "config or device error at start-up")
        for argv, rc in ((["drive", "inspect"], 2), (["drive", "reset"], 2),
                         (["design", "--out", str(emulator["tmp"] / "d.toml")], 1)):
            r = subprocess.run(NCTF + argv + ["--config", str(emulator["config"])], cwd=ROOT, capture_output=True,
                               text=True, timeout=60)
            assert r.returncode == rc and f"is in use by pid {os.getpid()}" in r.stderr, (argv, r.stderr[-2000:])
            assert "Traceback" not in r.stderr
        after = emu_status(ctl)
        assert after["sdo_downloads"] == before["sdo_downloads"] and after["drive_state"] == before["drive_state"]
        assert not (emulator["tmp"] / "d.toml").exists()
    finally:
        axis.close()
    r = subprocess.run(NCTF + ["drive", "inspect", "--config", str(emulator["config"])], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
