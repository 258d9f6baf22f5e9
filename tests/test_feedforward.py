"""Issue 14: the reference carries its derivatives, the feedforward is eq. 1 along the
reference with friction identified from the open-loop record, it is switchable and
visible, it leaves the paper's laws alone when off, and the service refuses moves the
amplifier cannot drive. Physics on traces, the virtual clock throughout."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.laws.design_data import load_design
from controller.laws.feedforward import Feedforward, FeedforwardDesign, load_feedforward
from controller.laws.pddo import load_pddo_all
from controller.loop.feasibility import Feasibility
from controller.loop.trajectory import Buffered, Move, Pva, Reference, Sine
from controller.study.experiments import Input, simulate
from controller.study.metrics import sine_metrics, step_metrics
from sim_backend.params import StageParams

try:
    from tests.service_fixtures import Harness
except ImportError:  # tests/ not a package
    from service_fixtures import Harness

T = 400e-6
DESIGN = "config/design/sim-default.toml"


@pytest.fixture(scope="module")
def plant():
    return load_design(DESIGN), load_feedforward(DESIGN), load_pddo_all()


# -- 1. the reference carries its derivatives ------------------------------------------------
def _check_derivatives(seg, t0, t1, tol_v, tol_a):
    """v and a of pva() against central differences of the position."""
    out, h = Pva(), 1e-5
    for t in np.linspace(t0, t1, 97)[1:-1]:
        seg.pva(t, out)
        p, v, a = out.p_m, out.v_m_per_s, out.a_m_per_s2
        assert p == seg.sample(t)
        pp, pm = seg.sample(t + h), seg.sample(t - h)
        assert v == pytest.approx((pp - pm) / (2 * h), abs=tol_v)
        seg.pva(t + h, out)
        vp = out.v_m_per_s
        seg.pva(t - h, out)
        vm = out.v_m_per_s
        if abs(vp - vm) < 10 * tol_a * 2 * h:          # not across an acceleration switch of the move
            assert a == pytest.approx((vp - vm) / (2 * h), abs=tol_a)


def test_move_and_sine_derivatives_are_analytic():
    m = Move(0.0, 2e-3, 10e-3, 0.5, 0.1)
    _check_derivatives(m, 0.1, 0.1 + m.duration_s, 1e-9, 1e-6)
    out = Pva()
    m.pva(0.1 + 0.5 * m.t_acc_s, out)
    assert out.a_m_per_s2 == 0.5 and 0.0 < out.v_m_per_s < 10e-3
    m.pva(0.1 + m.t_acc_s + 0.5 * m.t_flat_s, out)
    assert out.a_m_per_s2 == 0.0 and out.v_m_per_s == pytest.approx(10e-3)
    m.pva(0.1 + m.duration_s - 1e-3, out)
    assert out.a_m_per_s2 == -0.5 and out.v_m_per_s > 0.0
    back = Move(2e-3, 0.0, 10e-3, 0.5, 0.0)                     # negative direction: signs flip
    back.pva(0.5 * back.t_acc_s, out)
    assert out.v_m_per_s < 0.0 and out.a_m_per_s2 == -0.5
    s = Sine(1e-3, 50e-6, 1.0, 0.0)
    _check_derivatives(s, 0.0, 2.0, 1e-9, 1e-6)
    s.pva(0.25, out)                                            # crest: v = 0, a = -A w^2
    assert out.v_m_per_s == pytest.approx(0.0, abs=1e-12)
    assert out.a_m_per_s2 == pytest.approx(-50e-6 * (2 * math.pi) ** 2)


def test_buffered_points_on_a_c2_spline():
    pts = [0.0, 1e-6, 3e-6, 6e-6, 6e-6, 2e-6]
    b = Buffered(pts, 1e-3, 0.0)
    out = Pva()
    for j, p in enumerate(pts):                                 # through every point, at rest at both ends
        b.pva(j * 1e-3, out)
        assert out.p_m == pytest.approx(p, abs=1e-15)
    b.pva(0.0 + 1e-12, out)
    assert abs(out.v_m_per_s) < 1e-9
    _check_derivatives(b, 0.0, 5e-3, 1e-6, 1e-3)   # central differences: O(h^2) of a cubic
    # velocity and acceleration continuous across the knots (C2)
    for j in range(1, 5):
        b.pva(j * 1e-3 - 1e-9, out)
        v0, a0 = out.v_m_per_s, out.a_m_per_s2
        b.pva(j * 1e-3 + 1e-9, out)
        assert out.v_m_per_s == pytest.approx(v0, abs=1e-7) and out.a_m_per_s2 == pytest.approx(a0, abs=1e-4)


def test_reference_preview_is_the_segment_ahead():
    ref = Reference(0.0)
    ref.set_preview(1.5 * T)
    ref.set(Sine(0.0, 1e-3, 1.0, 0.0))
    ref.next(10 * T)
    assert ref.now.p_m == pytest.approx(1e-3 * math.sin(2 * math.pi * 10 * T))
    assert ref.ahead.p_m == pytest.approx(1e-3 * math.sin(2 * math.pi * 11.5 * T))
    ref.set_preview(0.0)
    assert ref.ahead is ref.now


# -- 2. feedforward: designed from the record ---------------------------------------------------
def test_friction_identified_from_the_stop_of_the_open_loop_record():
    """The design procedure's own record on the emulated stage: the end of the coast and
    the spring-back after the stop give the LuGre parameters the stage was built with."""
    from tools import design as design_tool
    import argparse
    p = argparse.ArgumentParser()
    design_tool.add_arguments(p)
    _, info, _, (t, x, i) = design_tool.run_design(p.parse_args(["--out", "/dev/null", "--figure", ""]))
    fit = info["friction"]
    st = StageParams()
    assert fit.coulomb_m_per_s2 == pytest.approx(st.coulomb_n / st.mass_kg, rel=0.01)
    assert fit.static_m_per_s2 == pytest.approx(st.static_n / st.mass_kg, rel=0.02)
    assert fit.stribeck_velocity_m_per_s == pytest.approx(st.stribeck_velocity_m_per_s, rel=0.05)
    assert fit.presliding_stiffness_1_per_s2 == pytest.approx(st.bristle_stiffness_n_per_m / st.mass_kg, rel=0.02)
    assert fit.presliding_damping_1_per_s == pytest.approx(st.bristle_damping_n_s_per_m / st.mass_kg, rel=0.05)
    assert fit.t_start_s < fit.t_stop_s < fit.t_end_s and fit.springback_m > 1e-6   # the part of the record used
    # the committed design file carries what the procedure identifies today
    committed = load_feedforward(DESIGN)
    ffd = info["feedforward"]
    for f in dataclasses.fields(FeedforwardDesign):
        if f.name != "source":
            assert getattr(committed, f.name) == pytest.approx(getattr(ffd, f.name), rel=1e-6), f.name


def test_feedforward_is_eq1_along_the_reference(plant):
    _, ffd, _ = plant
    ff = Feedforward(ffd, T)
    ff.reset(0.0)
    ref = Pva()
    # steady sliding at 20 mm/s, accelerating 0.3 m/s^2: inertia + viscous + Coulomb (+ tiny Stribeck)
    for k in range(200):
        ref.p_m, ref.v_m_per_s, ref.a_m_per_s2 = 20e-3 * k * T, 20e-3, 0.3
        i = ff.current(ref)
    want = (0.3 + ffd.alpha_1_per_s * 20e-3 + ffd.coulomb_m_per_s2) / ffd.gain_m_per_s2_per_a
    assert i == pytest.approx(want, rel=1e-3)
    # at rest after the motion the model keeps the bristle's holding force (same sign, <= static)
    ref.v_m_per_s = ref.a_m_per_s2 = 0.0
    hold = ff.current(ref)
    assert 0.0 < hold * ffd.gain_m_per_s2_per_a <= ffd.static_m_per_s2 * 1.001
    # reversing: the bristle (the contact's spring) turns over within the pre-sliding distance, not at once
    x = ref.p_m
    signs = []
    for k in range(1, 400):
        ref.p_m, ref.v_m_per_s = x - 1e-3 * k * T, -1e-3
        ff.current(ref)
        signs.append((x - ref.p_m, ff.bristle_m))
    flip = next(d for d, z in signs if z < 0.0)
    assert 0.1 * ffd.presliding_distance_m < flip < 2.0 * ffd.presliding_distance_m


def test_feedforward_off_is_the_papers_law_bit_for_bit(plant):
    design, ffd, pddo = plant
    st = StageParams(sensor_noise_m=1e-9)
    sine = Input("s", "sine", amplitude_m=50e-6, frequency_hz=1.0, record_s=2.0)
    for law in ("ar-cm", "cm", "pddo-b"):
        a = simulate(law, st, design, pddo, sine, seed=3)
        b = simulate(law, st, design, pddo, sine, seed=3, feedforward=ffd)   # available, not switched on
        assert np.array_equal(a["i"], b["i"]) and np.array_equal(a["x"], b["x"]) and not np.any(b["i_ff"])


@pytest.mark.parametrize("law", ["ar-cm", "pddo-b"])
def test_targets_of_issue_14_at_the_default_condition(plant, law):
    """The default-condition moves and the paper's sines, with the feedforward (the
    benchmark's targets, docs/benchmarks.md), against the law alone in the same test."""
    design, ffd, pddo = plant
    st = StageParams(sensor_noise_m=1e-9)
    for h, v, a, max_e in ((2e-3, 10e-3, 0.5, 5e-6), (2e-3, 5e-3, 0.1, 5e-6), (10e-3, 50e-3, 1.0, 10e-6)):
        mv = Input("m", "move", height_m=h, v_max_m_per_s=v, a_max_m_per_s2=a, record_s=1.0)
        tr = simulate(law + "+ff", st, design, pddo, mv, seed=1000, feedforward=ffd)
        alone = simulate(law, st, design, pddo, mv, seed=1000)
        m = step_metrics(tr["t"], tr["xr"], tr["x"], 0.0, 0.0, h)
        assert m["os_pct"] <= 0.1 and np.max(np.abs(tr["e"])) <= max_e
        assert np.max(np.abs(tr["e"])) < 0.1 * np.max(np.abs(alone["e"]))
        assert np.abs(tr["e"][-1]) < 100e-9                      # settled in the band at the end
        # the feedforward is its own channel: (a + alpha v + fc)/K while accelerating (FF-1)
        k = int(0.5 * (v / a) / T)
        want = (a + ffd.alpha_1_per_s * 0.5 * v + ffd.coulomb_m_per_s2) / ffd.gain_m_per_s2_per_a
        assert tr["i_ff"][k] == pytest.approx(want, rel=0.05)
    if law == "ar-cm":
        for inp, (pmax, prms) in (("sine_1mm_0p5hz", (1.26e-6, 0.225e-6)), ("sine_50um_1hz", (1.13e-6, 0.341e-6))):
            from controller.study.experiments import INPUTS
            tr = simulate("ar-cm+ff", st, design, pddo, INPUTS[inp], seed=1000, feedforward=ffd)
            m = sine_metrics(tr["t"], tr["xr"], tr["x"], INPUTS[inp].frequency_hz, 0.0)
            assert m["max_err_m"] <= pmax and m["e_rms_m"] <= prms


def test_friction_x4_settling_loss_is_the_viscous_model_error_not_the_friction_term(plant):
    """Issue 14, target 4: under friction x4 (Coulomb x4, viscous x2) the 10 mm / 50 mm/s
    move settles later with the nominal feedforward than without it (docs/benchmarks.md,
    `nctf bench tracking --causes`). The cause, checked here on the physics: the missing
    viscous force cn v falls with v in the deceleration, a ramp the NCTF integrator follows
    with a lag (about (dcn a/Kf)/(Ki beta) = 3.9 um), so the table stops a few um past the
    target, in pre-sliding, from which the law brings it back slowly. Give the feedforward
    the condition's viscous coefficient and it settles well before the law alone; give it
    the condition's Coulomb and static friction instead and t_s does not move."""
    from tools.bench_tracking import MOVES, condition_feedforward
    design, ffd, pddo = plant
    st = StageParams(sensor_noise_m=1e-9).with_condition("friction_x4")
    mv = MOVES["move_10mm_50mmps"]
    true = condition_feedforward(ffd, st)

    def run(ctrl, f=ffd):
        tr = simulate(ctrl, st, design, pddo, mv, seed=1000, feedforward=f)
        return tr, step_metrics(tr["t"], tr["xr"], tr["x"], 0.0, 0.0, mv.height_m)["ts_s"]

    _, ts_alone = run("ar-cm")
    tr_nom, ts_nom = run("ar-cm+ff")
    _, ts_visc = run("ar-cm+ff", dataclasses.replace(ffd, alpha_1_per_s=true.alpha_1_per_s))
    _, ts_fric = run("ar-cm+ff", dataclasses.replace(ffd, coulomb_m_per_s2=true.coulomb_m_per_s2,
                                                     static_m_per_s2=true.static_m_per_s2))
    stop = int(np.searchsorted(tr_nom["t"], 0.25))              # the reference stops at h/v + v/a
    assert -5e-6 < np.min(tr_nom["e"][stop - 50:stop + 50]) < -2e-6   # past the target by the ramp lag
    assert ts_visc < 0.6 * ts_alone                               # the viscous mismatch is the loss ...
    assert abs(ts_fric - ts_nom) < 5e-3                           # ... not the friction term's level


def test_ar_cm_friction_x4_settling_is_bounded_by_the_ramp_lag_and_the_bristle(plant):
    """Issue 14, target 4, the AR-CM case that stays not met (docs/benchmarks.md): a lower
    bound of t_s from the loop's structure, checked against the trace. The PI on
    u_p = e' + beta e follows the falling missing viscous force with the lag
    e_lag = (dcn a / Kf) / (Ki beta); the table stops there, in pre-sliding, and comes back
    with tau = (k_b + Kf Kp beta) / (Kf Ki beta), k_b the bristle's unloading stiffness.
    Neither term is the feedforward's to change without the condition's viscous
    coefficient (e_lag) or the stage's measured bristle state (k_b), and the bound lies
    above the law alone's t_s."""
    from tools.bench_tracking import MOVES, settling_bound
    design, ffd, pddo = plant
    st = StageParams(sensor_noise_m=1e-9).with_condition("friction_x4")
    mv = MOVES["move_10mm_50mmps"]
    t_end = mv.height_m / mv.v_max_m_per_s + mv.v_max_m_per_s / mv.a_max_m_per_s2
    tr = simulate("ar-cm+ff", st, design, pddo, mv, seed=1000, feedforward=ffd)
    alone = simulate("ar-cm", st, design, pddo, mv, seed=1000)
    ts = step_metrics(tr["t"], tr["xr"], tr["x"], 0.0, 0.0, mv.height_m)["ts_s"]
    ts_alone = step_metrics(alone["t"], alone["xr"], alone["x"], 0.0, 0.0, mv.height_m)["ts_s"]
    b = settling_bound(tr, st, design, ffd, mv, t_end)
    assert 0.8 * b["e_lag_m"] < b["e_stop_m"] < 1.1 * b["e_lag_m"]          # stops at the ramp lag
    assert 1e5 < b["k_b_n_per_m"] < 2.5e5                                    # sigma0 .. 2 sigma0: pre-sliding
    assert abs(b["tau_measured_s"] - b["tau_s"]) < 0.25 * b["tau_s"]        # returns at the linear rate
    assert ts_alone < b["ts_bound_s"] <= ts * 1.01


def test_pddo_mass_x2_tail_is_the_observers_and_the_same_with_and_without_feedforward(plant):
    """Issue 14, target 4, the PDDO-B cases that stay not met (docs/benchmarks.md). After a
    move at mass x2 the observer still carries -((M - Mn)/Kfn) Q s^2{x}: a function of the
    measured motion only, so the same with and without the feedforward (the stage makes
    the same move either way), and on a frictionless stage t_s is the same too. The law
    alone settles faster on the stage with friction only because its own friction
    estimate (the Coulomb force it carried in the move, released at the same Q rate)
    cancels that tail: the sign of the rest of d_hat is opposite to the tail without the
    feedforward, the same with it (the feedforward has taken the friction over), and the
    law alone's t_s moves with the Coulomb level while the tail does not."""
    from tools.bench_tracking import MOVES, dob_parts
    design, ffd, pddo = plant
    mv = MOVES["move_2mm_10mmps"]
    t_end = mv.height_m / mv.v_max_m_per_s + mv.v_max_m_per_s / mv.a_max_m_per_s2
    st = StageParams(sensor_noise_m=1e-9).with_condition("mass_x2")
    flat = dataclasses.replace(st, coulomb_scale=0.0)
    no_fric = dataclasses.replace(ffd, coulomb_m_per_s2=0.0, static_m_per_s2=0.0)

    def run(ctrl, stage, f=ffd):
        tr = simulate(ctrl, stage, design, pddo, mv, seed=1000, feedforward=f)
        ts = step_metrics(tr["t"], tr["xr"], tr["x"], 0.0, 0.0, mv.height_m)["ts_s"]
        return ts, dob_parts(tr, pddo["pddo-b"], stage, t_end)

    ts_off, (tail_off, rest_off) = run("pddo-b", st)
    ts_ff, (tail_ff, rest_ff) = run("pddo-b+ff", st)
    ts_flat_off, (tail_flat_off, _) = run("pddo-b", flat)
    ts_flat_ff, (tail_flat_ff, _) = run("pddo-b+ff", flat, no_fric)
    for tail in (tail_ff, tail_flat_off, tail_flat_ff):                      # the observer's, not the feedforward's
        assert tail == pytest.approx(tail_off, rel=0.03) and tail_off > 0.03
    assert ts_flat_ff == pytest.approx(ts_flat_off, rel=0.03) and ts_flat_off > 0.7
    assert rest_off < -0.8 * tail_off and rest_ff > 0.8 * tail_off            # cancels / adds to the tail
    assert ts_off < 0.8 * ts_flat_off < ts_ff
    ts_half, _ = run("pddo-b", dataclasses.replace(st, coulomb_scale=0.5))
    assert ts_half > 1.5 * ts_off                                             # the law alone's t_s is friction's


def test_tick_with_feedforward_allocates_nothing_that_stays(plant):
    from tests.test_hot_path import build, tick_allocations
    loop = build("ar-cm")
    loop.set_feedforward(Feedforward(plant[1], T), True)
    for k in range(3000):
        loop.tick(k)
    kept, transient, blocks = tick_allocations(loop, 3000, 5000)
    assert kept < 1024 and transient < 4096 and blocks < 64
    assert loop.recorder.trace()["i_ff"].any()


# -- 3. moves the stage can do ----------------------------------------------------------------
def test_feasibility_from_identified_plant(plant):
    _, ffd, _ = plant
    f = Feasibility.from_design(ffd.gain_m_per_s2_per_a, ffd, 6.0, 0.8)
    a_max = f.max_accel_m_per_s2(0.01)
    # 80 % of 6 A through K = 0.583: ~2.8 m/s^2 less friction and damping
    assert 2.6 < a_max < 0.8 * 6.0 * ffd.gain_m_per_s2_per_a
    assert f.check_move(0.01, 0.99 * a_max) is None
    why = f.check_move(0.01, 1.01 * a_max)
    assert "current_clamp_a" in why and "80 %" in why and "identified K" in why


def test_a_spline_is_refused_at_its_worst_interval_as_on_the_whole_grid(plant):
    """check_spline samples 9 points of every interval one point at a time (arrays of n,
    not an (n, 9) grid: 52 -> 18 ms for 100k points). Its verdict, the interval it names
    and the speed and acceleration it quotes are those of the maximum over the whole
    (n, 9) grid of needed currents, computed here; an 80 um step-up in intervals 1700-1708 of a slow
    3000-point trajectory is the one named."""
    from controller.loop.trajectory import spline_coefficients
    _, ffd, _ = plant
    f = Feasibility.from_design(ffd.gain_m_per_s2_per_a, ffd, 6.0, 0.8)
    dt = 1e-3
    y = np.linspace(0.0, 1e-3, 3000)
    y[1701:] += 10e-6 * np.arange(1, 3000 - 1700).clip(max=8)           # 80 um more in 8 ms near 1700
    c = spline_coefficients(y)[1:]
    u = np.linspace(0.0, 1.0, 9)[None, :]
    v = (c[0][:, None] + u * (2.0 * c[1][:, None] + 3.0 * u * c[2][:, None])) / dt
    a = (2.0 * c[1][:, None] + 6.0 * u * c[2][:, None]) / (dt * dt)
    need = f.current_needed_a(v, a)
    j, k = np.unravel_index(int(np.argmax(need)), need.shape)
    assert need[j, k] > f.current_budget_a and 1695 <= j <= 1712      # the step-up is what is refused
    assert f.check_spline(c[0], c[1], c[2], dt) == f.refusal(f"trajectory (spline interval {j})",
                                                            float(v[j, k]), float(a[j, k]))
    assert f.check_spline(c[0], c[1], c[2], 10 * dt) is None              # ten times slower: fits


def test_service_refuses_a_move_beyond_the_amplifier_and_accepts_the_issues_moves():
    h = Harness()
    h.ticks(10)
    h.cmd("enable")
    r = h.cmd("move", target=2e-3, v_max=0.01, a_max=4.0)          # within [commands] a_max 5, not the amplifier
    assert not r["ok"] and r["error"]["code"] == "out_of_range"
    assert "current_clamp_a" in r["error"]["message"]
    assert h.svc.reference.segment.done(0.0)                       # nothing changed
    r = h.cmd("trajectory", dt=2e-3, points=[0.0, 0.0, 2e-4, 2e-4])  # a 0.2 mm jump in 2 ms: ~150 m/s^2 spline
    assert not r["ok"] and r["error"]["code"] == "out_of_range" and "spline" in r["error"]["message"]
    r = h.cmd("sine", amplitude=5e-3, frequency=5.0)
    assert not r["ok"] and r["error"]["code"] == "out_of_range"
    assert h.cmd("move", target=2e-3, v_max=0.01, a_max=0.5)["ok"]
    h.ticks(int(0.8 / T))
    tr = h.trace()
    assert h.svc.status()["feedforward"] is True                  # config/sim.toml's default
    assert np.max(np.abs(tr["e"][-int(0.7 / T):])) < 5e-6 and np.max(tr["x"]) - 2e-3 < 2e-6
    assert tr["i_ff"].any()


def test_controller_command_switches_the_feedforward():
    h = Harness(loop={"feedforward": False})
    h.ticks(10)
    h.cmd("enable")
    h.ticks(10)
    assert h.svc.status()["feedforward"] is False
    r = h.cmd("controller", name="ar-cm", feedforward=True)
    assert r["ok"] and r["result"]["feedforward"] is True
    assert h.cmd("controller", name="ar-cm", feedforward=1)["error"]["code"] == "bad_argument"
    h.cmd("move", target=1e-3, v_max=0.01, a_max=0.5)
    h.ticks(20)
    r = h.cmd("controller", name="ar-cm", feedforward=False)        # moving: refused, nothing changes
    assert r["error"]["code"] == "wrong_state" and h.svc.status()["feedforward"] is True
    h.ticks(int(0.6 / T))
    assert h.cmd("controller", name="pddo-b", feedforward=False)["ok"]
    assert h.svc.loop.law.ff_a == 0.0 and h.svc.status()["feedforward"] is False
