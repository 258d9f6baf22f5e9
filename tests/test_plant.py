"""Physics of the emulated stage (sim_backend.plant / sim_backend.friction): eq. 1 with
LuGre friction against analytic solutions, amplifier clamps, sensor, end stops."""

from __future__ import annotations

import dataclasses
import math
import statistics

import pytest

from sim_backend.friction import LuGreFriction, stribeck_n
from sim_backend.params import StageParams
from sim_backend.plant import FrictionStage

T = 400e-6
CONDITIONS = ["default", "mass_x2", "friction_x4"]


# The analytic checks use a stiff, well-damped contact (sigma0 = 1e6 N/m, sigma1 = 1e3
# N s/m) so that the pre-sliding transient is short against the rigid-body solutions;
# the calibrated default contact is softer (docs/emulated-stage.md) and is checked by
# the sanity-figure test and by the closed-loop tests.
STIFF = StageParams(bristle_stiffness_n_per_m=1.0e6, bristle_damping_n_s_per_m=1.0e3)


def stage_for(condition: str = "default", **overrides) -> FrictionStage:
    p = dataclasses.replace(STIFF.with_condition(condition), **overrides)
    return FrictionStage(p, T)


def run(stage: FrictionStage, duration_s: float) -> None:
    for _ in range(int(round(duration_s / T))):
        stage.advance(T)


# -- constant current from rest: v(t) = v_inf (1 - exp(-t cn/M)), v_inf = (Kf i - Fc)/cn ----
@pytest.mark.parametrize("condition", CONDITIONS)
def test_initial_acceleration_matches_eq1(condition: str) -> None:
    st = stage_for(condition)
    p = st.params
    m, kf, cn, fc = p.m_eff_kg, p.force_constant_n_per_a, p.cn_eff_n_s_per_m, p.fc_eff_n
    i = 1.0                                  # Kf i = 6.12 N >> Fs (0.42 N, 1.68 N at x4)
    st.set_current(i)
    t = 20e-3
    run(st, t)
    v_inf = (kf * i - fc) / cn
    v_exp = v_inf * (1.0 - math.exp(-t * cn / m))
    assert st.velocity_m_per_s == pytest.approx(v_exp, rel=0.02)
    # initial acceleration (Kf i - Fc)/M (the viscous term changes it by < 2 % in 20 ms)
    assert st.velocity_m_per_s / t == pytest.approx((kf * i - fc) / m, rel=0.03)
    x_exp = v_inf * (t - (m / cn) * (1.0 - math.exp(-t * cn / m)))
    assert st.position_m == pytest.approx(x_exp, rel=0.03)
    assert st.time_s == pytest.approx(t)


@pytest.mark.parametrize("condition", CONDITIONS)
def test_terminal_speed(condition: str) -> None:
    st = stage_for(condition, travel_limit_m=1.0)
    p = st.params
    m, kf, cn, fc = p.m_eff_kg, p.force_constant_n_per_a, p.cn_eff_n_s_per_m, p.fc_eff_n
    i = (fc + 0.65) / kf                     # net driving force 0.65 N
    st.set_current(i)
    duration = 7.0 * m / cn                  # 7 time constants: within 0.1 % of v_inf
    for _ in range(int(duration / 0.01)):
        st.advance(0.01)                     # long advances: sub-steps still <= T/substeps
    v_inf = (kf * i - fc) / cn
    assert st.velocity_m_per_s == pytest.approx(v_inf, rel=0.005)
    assert st.friction_n == pytest.approx(fc, rel=1e-3)   # steady sliding: F = Fc
    assert st.position_m < 1.0


@pytest.mark.parametrize("condition", CONDITIONS)
def test_below_breakaway_step_sticks(condition: str) -> None:
    st = stage_for(condition)
    p = st.params
    s0 = p.bristle_stiffness_n_per_m
    force = 0.8 * p.fc_eff_n                 # below Coulomb (and static) friction
    st.set_current(force / p.force_constant_n_per_a)
    run(st, 0.5)
    x_half = st.position_m
    run(st, 0.5)
    # a step excites the lightly damped bristle (sigma1 / 2 sqrt(sigma0 M) ~ 0.15):
    # some micro-slip past Fs/sigma0 on the overshoot, but of that order, then stuck
    assert force / s0 < st.position_m < 4.0 * p.fs_eff_n / s0
    assert abs(st.velocity_m_per_s) < 1e-7
    assert abs(st.position_m - x_half) < 1e-9        # stuck: no creep, no gross sliding
    assert st.friction_n == pytest.approx(force, rel=1e-3)  # static balance


@pytest.mark.parametrize("condition", CONDITIONS)
def test_below_breakaway_quasistatic_presliding(condition: str) -> None:
    # slow ramp to F < Fs: dz/dt = v (1 - sigma0 z / Fs) and F = sigma0 z give
    # x = (Fs/sigma0) ln(1 / (1 - F/Fs))  (LuGre pre-sliding curve, v << vs)
    st = stage_for(condition)
    p = st.params
    s0, fs, kf = p.bristle_stiffness_n_per_m, p.fs_eff_n, p.force_constant_n_per_a
    force = 0.8 * p.fc_eff_n
    n = int(1.0 / T)
    for k in range(n):        # smooth ramp ending at zero rate (no dynamic overshoot)
        st.set_current(force * 0.5 * (1.0 - math.cos(math.pi * (k + 1) / n)) / kf)
        st.advance(T)
    run(st, 0.2)
    x_exp = fs / s0 * math.log(1.0 / (1.0 - force / fs))
    assert st.position_m == pytest.approx(x_exp, rel=0.01)
    assert st.bristle_m == pytest.approx(force / s0, rel=1e-3)
    assert st.position_m < 2.0 * fs / s0


def test_sign_symmetry() -> None:
    pos, neg = stage_for(), stage_for()
    pos.set_current(0.5)
    neg.set_current(-0.5)
    run(pos, 0.05)
    run(neg, 0.05)
    assert pos.position_m > 1e-4
    assert neg.position_m == pytest.approx(-pos.position_m, rel=1e-12)
    assert neg.velocity_m_per_s == pytest.approx(-pos.velocity_m_per_s, rel=1e-12)
    assert neg.friction_n == pytest.approx(-pos.friction_n, rel=1e-9)


@pytest.mark.parametrize("condition", CONDITIONS)
@pytest.mark.parametrize("v0", [0.03, -0.02])
def test_free_deceleration_distance(condition: str, v0: float) -> None:
    st = stage_for(condition)
    p = st.params
    m, cn, fc = p.m_eff_kg, p.cn_eff_n_s_per_m, p.fc_eff_n
    st.velocity_m_per_s = v0
    st.bristle_m = math.copysign(fc / p.bristle_stiffness_n_per_m, v0)  # already sliding
    run(st, 2.0)
    x_stop = st.position_m
    s0 = abs(v0)
    s = (m / cn) * (s0 - (fc / cn) * math.log(1.0 + cn * s0 / fc))
    assert math.copysign(1.0, x_stop) == math.copysign(1.0, v0)
    assert abs(x_stop) == pytest.approx(s, rel=0.02)
    run(st, 0.5)
    assert abs(st.position_m - x_stop) < 1e-9          # stays stopped
    assert abs(st.velocity_m_per_s) < 1e-7


def test_sanity_figure_of_design_note() -> None:
    # docs/control-laws.md (paper_design): from about 30 mm/s with zero input, about 9 mm
    st = stage_for()
    st.velocity_m_per_s = 0.03
    run(st, 2.0)
    assert 8.5e-3 < st.position_m < 9.5e-3


def test_stribeck_level_at_vs() -> None:
    st = stage_for()
    p = st.params
    vs = p.stribeck_velocity_m_per_s
    g = stribeck_n(vs, p.fc_eff_n, p.fs_eff_n, vs)
    assert g == pytest.approx(0.35 + 0.07 / math.e)
    st.velocity_m_per_s = vs
    st.bristle_m = g / p.bristle_stiffness_n_per_m     # steady bristle, no sigma1 kick
    st.set_current((g + p.cn_eff_n_s_per_m * vs) / p.force_constant_n_per_a)  # balance
    run(st, 4e-3)
    assert st.friction_n == pytest.approx(g, rel=5e-3)  # Coulomb alone would be 7 % lower
    assert st.velocity_m_per_s == pytest.approx(vs, rel=0.02)


@pytest.mark.parametrize("v", [0.0, 2e-5, 1e-3, -3e-3, 0.03, -0.5])
@pytest.mark.parametrize("z", [0.0, 2e-7, -3.5e-7])
def test_inlined_substep_matches_reference(v: float, z: float) -> None:
    p = StageParams(substeps=1)
    h = 50e-6
    st = FrictionStage(p, h)
    st.velocity_m_per_s = v
    st.bristle_m = z
    st.advance(h)                                      # exactly one sub-step
    z_ref, f_ref = LuGreFriction(p).substep(z, v, h)
    assert st.bristle_m == pytest.approx(z_ref, rel=1e-12, abs=1e-20)
    assert st.friction_n == pytest.approx(f_ref, rel=1e-12, abs=1e-12)


def test_split_advance_identical_and_time() -> None:
    a, b = stage_for(), stage_for()
    for st in (a, b):
        st.set_current(0.3)
    for _ in range(50):
        a.advance(T)
        b.advance(T / 2)
        b.advance(T / 2)
    assert a.position_m == b.position_m
    assert a.velocity_m_per_s == b.velocity_m_per_s
    a.advance(0.0)
    assert a.time_s == pytest.approx(50 * T)


def test_eight_substeps_close_to_64() -> None:
    # a 50 ms current pulse then free deceleration and stop (break-away, sliding, sticking)
    def trace(substeps: int) -> list[float]:
        st = stage_for(substeps=substeps)
        xs = []
        for k in range(int(0.8 / T)):
            st.set_current(1.0 if k * T < 0.05 else 0.0)
            st.advance(T)
            xs.append(st.position_m)
        return xs

    ref = trace(64)
    err = max(abs(a - b) for a, b in zip(trace(8), ref))
    assert ref[-1] > 7e-3
    assert err < 0.3e-6                     # measured 0.11 um (1.4e-5 of the travel)


# -- amplifier -------------------------------------------------------------------------------
def test_current_clamp() -> None:
    st = stage_for()
    st.set_current(10.0)
    assert st.applied_current_a == 6.0 and st.commanded_current_a == 10.0
    st.advance(T)
    assert st.applied_current_a == 6.0
    st.set_current(-10.0)
    assert st.applied_current_a == -6.0
    st.set_current(float("nan"))
    assert st.applied_current_a == 0.0


def test_voltage_clamp() -> None:
    p = StageParams()
    r, ke = p.coil_resistance_ohm, p.back_emf_v_s_per_m
    st = FrictionStage(p, T)
    st.velocity_m_per_s = 3.0                            # back-emf 18.4 V
    st.set_current(6.0)
    assert st.applied_current_a == pytest.approx((40.0 - ke * 3.0) / r)   # 5.41 A
    st.set_current(-6.0)
    assert st.applied_current_a == -6.0                  # |-24 + 18.4| < 40: free

    low = FrictionStage(dataclasses.replace(p, voltage_limit_v=10.0), T)
    low.set_current(6.0)
    assert low.applied_current_a == pytest.approx(2.5)   # 10 V / 4 ohm at rest
    low.velocity_m_per_s = 1.0
    low.set_current(-6.0)
    assert low.applied_current_a == pytest.approx((-10.0 - ke) / r)
    # the clamp acts inside the integration: acceleration from 2.5 A, not 6 A
    low.reset_state()
    low.set_current(6.0)
    run(low, 0.02)
    m, kf, fc = p.m_eff_kg, p.force_constant_n_per_a, p.fc_eff_n
    assert low.velocity_m_per_s == pytest.approx((kf * 2.5 - fc) / m * 0.02, rel=0.03)
    assert low.applied_current_a == pytest.approx((10.0 - ke * low.velocity_m_per_s) / r, rel=1e-4)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_end_stops(sign: float) -> None:
    st = stage_for()
    st.set_current(sign * 6.0)
    peak = 0.0
    for _ in range(int(0.5 / T)):
        st.advance(T)
        peak = max(peak, abs(st.position_m))
    assert peak <= 22e-3
    assert st.position_m == sign * 22e-3
    assert st.velocity_m_per_s == 0.0
    st.set_current(-sign * 1.0)                          # can drive away from the stop
    run(st, 0.01)
    assert abs(st.position_m) < 22e-3


# -- sensor ---------------------------------------------------------------------------------
def test_quantisation_to_count() -> None:
    st = stage_for()
    res = st.params.sensor_resolution_m
    assert res == pytest.approx(1.2363e-9, rel=1e-4)      # lambda/512
    st.reset_state(3.7 * res)
    assert st.count() == 4
    assert st.measure() == pytest.approx(4 * res, rel=1e-12)
    st.reset_state(-3.2 * res)
    assert st.count() == -3
    st.reset_state(1e-3)
    assert st.count() == round(1e-3 / res) == 808858
    assert abs(st.measure() - 1e-3) <= res / 2


def test_noise_deterministic_per_seed() -> None:
    p = StageParams(sensor_noise_m=10e-9)
    res = p.sensor_resolution_m
    a, b, c = FrictionStage(p, T, seed=7), FrictionStage(p, T, seed=7), FrictionStage(p, T, seed=8)
    sa = [a.measure() for _ in range(2000)]
    assert sa == [b.measure() for _ in range(2000)]
    assert sa != [c.measure() for _ in range(2000)]
    assert all(abs(round(x / res) * res - x) < 1e-15 for x in sa[:50])   # still on counts
    rms = math.sqrt(statistics.fmean(x * x for x in sa))
    assert rms == pytest.approx(math.sqrt(10e-9**2 + res**2 / 12), rel=0.08)
    assert abs(statistics.fmean(sa)) < 1e-9
    quiet = FrictionStage(StageParams(), T, seed=1)
    assert {quiet.measure() for _ in range(10)} == {0.0}
