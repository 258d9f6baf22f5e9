"""Control laws (controller.laws): hand-computed steps, signs, saturation and
anti-windup, bumpless reset, the analytic paper design, and one closed loop on the
emulated stage."""

from __future__ import annotations

import dataclasses
import math

import pytest

from controller.laws.curves import OddCurve
from controller.laws.design_data import NctfDesign
from controller.laws.filters import FilteredDerivative, tustin_lowpass2, tustin_lowpass2_s2
from controller.laws.nctf import NctfLaw
from controller.laws.pddo import PddoLaw, PddoParams, load_pddo, load_pddo_all
from controller.laws.registry import LAW_NAMES, _stopping_distance_m, make_law, paper_design
from hal.errors import ConfigError

T = 4e-4


def hand_design(**kw) -> NctfDesign:
    """A design with round numbers: NCT and delta-block are lines of slope 100 1/s up
    to 0.1 m/s (held beyond)."""
    d = dict(beta_1_per_s=100.0, delta_1_per_s=100.0, td_s=1e-3, n=3, lambda_s=1.0 / 300.0,
             zeta=0.5, wn_rad_per_s=40.0, gain_m_per_s2_per_a=0.5, kp_a_s_per_m=50.0, ki_a_per_m=2000.0,
             nct_e_m=[0.0, 1e-3], nct_de_m_per_s=[0.0, 0.1],
             delta_de_m_per_s=[0.0, 0.1], delta_dde_m_per_s2=[0.0, 10.0])
    d.update(kw)
    return NctfDesign(**d)


# -- FilteredDerivative ------------------------------------------------------------------

def test_filtered_derivative_first_steps_by_hand():
    d = FilteredDerivative(T, 1e-3)
    d.reset(0.0)
    # y1 = (Td*0 + (1e-6 - 0)) / (T + Td) = 1e-6 / 1.4e-3
    y1 = d.step(1e-6)
    assert y1 == pytest.approx(1e-6 / 1.4e-3, rel=1e-12)
    # y2 = (Td*y1 + 0) / 1.4e-3 = y1 / 1.4
    y2 = d.step(1e-6)
    assert y2 == pytest.approx(y1 * 1e-3 / 1.4e-3, rel=1e-12)
    # y3 = (Td*y2 + 2e-6) / 1.4e-3
    assert d.step(3e-6) == pytest.approx((1e-3 * y2 + 2e-6) / 1.4e-3, rel=1e-12)


def test_filtered_derivative_ramp_converges_to_slope_and_reset_is_bumpless():
    d = FilteredDerivative(T, 2e-3)
    d.reset(5.0)
    assert d.step(5.0) == 0.0           # first output at the reset value: 0
    for k in range(1, 200):             # ramp of slope 0.3 / s
        y = d.step(5.0 + 0.3 * k * T)
    assert y == pytest.approx(0.3, rel=1e-6)


def test_filtered_derivative_series_is_the_tick_filter_over_an_array():
    """One D(z): the array form used by the analysis and the report gives, sample for
    sample, what the law's filter gives tick by tick (started at rest at v[0])."""
    import numpy as np

    from controller.laws.filters import filtered_derivative_series
    rng = np.random.default_rng(3)
    v = np.cumsum(rng.normal(0.0, 1e-6, 500)) + 2e-3
    d = FilteredDerivative(T, 1.5e-3)
    d.reset(float(v[0]))
    by_tick = np.array([d.step(float(x)) for x in v])
    assert np.allclose(filtered_derivative_series(v, T, 1.5e-3), by_tick, rtol=1e-9, atol=1e-12)


# -- Biquads ----------------------------------------------------------------------------

def test_tustin_lowpass_coefficients_by_hand():
    # wq = 1000, zq = 0.7, T = 4e-4: c = 2/T = 5000
    # a0 = c^2 + 2 zq wq c + wq^2 = 25e6 + 7e6 + 1e6 = 33e6, a1 = 2e6 - 50e6, a2 = 25e6 - 7e6 + 1e6
    q = tustin_lowpass2(1000.0, 0.7, T)
    assert q.b0 == pytest.approx(1e6 / 33e6) and q.b1 == pytest.approx(2e6 / 33e6)
    assert q.a1 == pytest.approx(-48e6 / 33e6) and q.a2 == pytest.approx(19e6 / 33e6)
    assert q.dc_gain == pytest.approx(1.0)
    q2 = tustin_lowpass2_s2(1000.0, 0.7, T)
    assert q2.b0 == pytest.approx(1e6 * 25e6 / 33e6) and q2.b1 == pytest.approx(-2e6 * 25e6 / 33e6)
    assert q2.dc_gain == pytest.approx(0.0, abs=1e-9)


def test_q_s2_of_a_parabola_is_its_acceleration():
    # x = 0.5 a t^2 with a = 0.2 m/s^2: Q s^2 {x} -> a after the filter transient
    q2 = tustin_lowpass2_s2(1000.0, 0.7, T)
    q2.reset(0.0)
    for k in range(2000):
        y = q2.step(0.5 * 0.2 * (k * T) ** 2)
    assert y == pytest.approx(0.2, rel=1e-6)


# -- OddCurve ---------------------------------------------------------------------------

def test_odd_curve_values_by_hand():
    f = OddCurve((0.0, 1.0, 3.0), (0.0, 2.0, 3.0))
    assert f(0.0) == 0.0
    assert f(0.5) == pytest.approx(1.0)        # first segment, slope 2
    assert f(1.0) == pytest.approx(2.0)        # a table point
    assert f(2.0) == pytest.approx(2.5)        # second segment: 2 + (2-1)*(3-2)/(3-1)
    assert f(-2.0) == pytest.approx(-2.5)      # odd
    assert f(10.0) == 3.0 and f(-10.0) == -3.0 # held beyond the table
    assert f.slope_at_origin() == pytest.approx(2.0)


@pytest.mark.parametrize("xs, ys", [((0.0, 1.0), (0.0,)), ((0.1, 1.0), (0.0, 1.0)), ((0.0, 1.0, 1.0), (0.0, 1.0, 2.0))])
def test_odd_curve_rejects_bad_tables(xs, ys):
    with pytest.raises(ValueError):
        OddCurve(xs, ys)


# -- the analytic paper design -------------------------------------------------------------

def test_paper_design_numbers():
    d = paper_design()
    k = 6.12 / 10.5
    assert d.kp_a_s_per_m == pytest.approx(2 * 0.565 * 45.74 / k) == pytest.approx(88.68, abs=0.01)
    assert d.ki_a_per_m == pytest.approx(45.74**2 / k) == pytest.approx(3589.5, abs=0.1)
    assert d.td_s == pytest.approx(1 / 220) and d.lambda_s == pytest.approx(1 / 330)
    # docs/control-laws.md (paper_design) sanity figures: e_L ~ 5.5 um at e' ~ 0.6 mm/s; 30 mm/s stops in ~ 9 mm
    e_l, v_l = d.nct_e_m[1], d.nct_de_m_per_s[1]
    assert v_l == pytest.approx(110.0 * e_l)
    assert 5.3e-6 < e_l < 5.8e-6 and 0.58e-3 < v_l < 0.64e-3
    assert d.nct_de_m_per_s[-1] == pytest.approx(30e-3) and 8.5e-3 < d.nct_e_m[-1] < 9.5e-3
    # small-speed limit: pure Coulomb deceleration, e_L = 2 Fc / (M beta^2)
    assert e_l == pytest.approx(2 * 0.35 / (10.5 * 110.0**2), rel=0.02)


def test_paper_nct_lookup_on_the_line_and_on_the_curve():
    d = paper_design()
    nct = OddCurve(d.nct_e_m, d.nct_de_m_per_s)
    # on the line (e < e_L): h = beta e
    assert nct(2e-6) == pytest.approx(110.0 * 2e-6, rel=1e-9)
    assert nct(-2e-6) == pytest.approx(-110.0 * 2e-6, rel=1e-9)
    # on the measured part: h inverts the stopping distance s(v) (interpolation error < 0.5 %)
    for v in (2e-3, 10e-3, 25e-3):
        e = _stopping_distance_m(v, 10.5, 9.3, 0.35)
        assert nct(e) == pytest.approx(v, rel=5e-3)
    # on a table segment: exactly the linear interpolation of its two ends
    k = 10
    e_mid = 0.5 * (d.nct_e_m[k] + d.nct_e_m[k + 1])
    assert nct(e_mid) == pytest.approx(0.5 * (d.nct_de_m_per_s[k] + d.nct_de_m_per_s[k + 1]), rel=1e-12)
    # beyond the table: the speed limit
    assert nct(20e-3) == pytest.approx(30e-3)


def test_paper_delta_block():
    d = paper_design()
    g = OddCurve(d.delta_de_m_per_s, d.delta_dde_m_per_s2)
    assert g(0.1e-3) == pytest.approx(110.0 * 0.1e-3)                  # delta |e'| near the origin
    assert g(10e-3) == pytest.approx((9.3 * 10e-3 + 0.35) / 10.5)       # free deceleration (cn v + Fc)/M
    assert g(-10e-3) == pytest.approx(-(9.3 * 10e-3 + 0.35) / 10.5)


# -- NCTF -------------------------------------------------------------------------------------

def test_nctf_steps_by_hand():
    """Two steps of AR-CM and CM for the round-number design, with xr = 1 um, x = 0."""
    d = hand_design()
    ar = NctfLaw(d, T, 6.0, accel_reference=True)
    cm = NctfLaw(d, T, 6.0, accel_reference=False)
    assert ar.name == "ar-cm" and cm.name == "cm"
    for law in (ar, cm):
        law.reset(0.0, 0.0)
    e = 1e-6
    b, a = 1 / 1.4e-3, 1e-3 / 1.4e-3            # D(z): y = a y_prev + b (v - v_prev)
    # step 1
    de1 = b * e                                   # 7.142857e-4 m/s
    dde1 = b * de1                                # 0.5102 m/s^2
    up1 = de1 + 100.0 * e                         # e' - N(e), N(e) = -100 e
    up2 = (1 / 300) * (dde1 + 100.0 * de1)        # lambda (e'' - A(e')), A(e') = -100 e'
    i_ar = 50.0 * (up1 + up2) + 2000.0 * T * (up1 + up2)
    i_cm = 50.0 * up1 + 2000.0 * T * up1
    assert ar.step(e, 0.0) == pytest.approx(i_ar, rel=1e-9)
    assert cm.step(e, 0.0) == pytest.approx(i_cm, rel=1e-9)
    assert ar.u_p1 == pytest.approx(up1) and ar.u_p2 == pytest.approx(up2) and cm.u_p2 == 0.0
    assert ar.integral == pytest.approx(2000.0 * T * (up1 + up2))
    # step 2, same error: e' decays, e'' jumps negative
    de2 = a * de1
    dde2 = a * dde1 + b * (de2 - de1)
    up_ar2 = (de2 + 100.0 * e) + (1 / 300) * (dde2 + 100.0 * de2)
    up_cm2 = de2 + 100.0 * e
    i_ar2 = 50.0 * up_ar2 + 2000.0 * T * (up1 + up2 + up_ar2)
    i_cm2 = 50.0 * up_cm2 + 2000.0 * T * (up1 + up_cm2)
    assert ar.step(e, 0.0) == pytest.approx(i_ar2, rel=1e-9)
    assert cm.step(e, 0.0) == pytest.approx(i_cm2, rel=1e-9)


def test_nctf_uses_the_nonlinear_tables_beyond_the_line():
    # NCT held at 0.1 m/s beyond e = 1 mm: a 5 mm error gives u_p1 = 0.1 m/s at rest
    law = NctfLaw(hand_design(), T, 100.0, accel_reference=False)
    law.reset(5e-3, 0.0)
    law.step(5e-3, 0.0)
    assert law.u_p1 == pytest.approx(0.1)


# -- PDDO --------------------------------------------------------------------------------------

def hand_pddo() -> PddoParams:
    return PddoParams(kp_a_per_m=1000.0, kd_a_s_per_m=10.0, td_s=1e-3, observer_bandwidth_rad_per_s=1000.0,
                      observer_damping=0.7, nominal_mass_kg=10.5, nominal_force_constant_n_per_a=6.12)


def test_pddo_steps_by_hand():
    law = PddoLaw(hand_pddo(), T, 6.0, name="pddo-x")
    law.reset(0.0, 0.0)
    b, a = 1 / 1.4e-3, 1e-3 / 1.4e-3
    # Q: b = (1, 2, 1) * 1e6/33e6; Q s^2: b = (1, -2, 1) * 1e6*25e6/33e6 (see the coefficient test)
    q_b0 = 1e6 / 33e6
    qx_b0 = 1e6 * 25e6 / 33e6
    mk = 10.5 / 6.12
    # step 1: e = 1 um, x = 0, i_prev = 0 -> d_hat = 0
    de1 = b * 1e-6
    i1 = 1000.0 * 1e-6 + 10.0 * de1
    assert law.step(1e-6, 0.0) == pytest.approx(i1, rel=1e-12)
    assert law.u_p2 == 0.0
    # step 2: x = 1 nm; both observer filters see their first non-zero input (states were 0)
    e2 = 1e-6 - 1e-9
    de2 = a * de1 + b * (e2 - 1e-6)
    i_pd2 = 1000.0 * e2 + 10.0 * de2
    d_hat2 = mk * qx_b0 * 1e-9 - q_b0 * i1     # (Mn/Kfn) Qs2{x} - Q{i_prev}
    assert law.step(1e-6, 1e-9) == pytest.approx(i_pd2 - d_hat2, rel=1e-9)
    assert law.u_p1 == pytest.approx(i_pd2) and law.u_p2 == pytest.approx(d_hat2)


def test_pddo_observer_cancels_a_constant_force():
    """Linear double-integrator plant M x'' = Kf (i + d) with d = 0.5 A (in current units):
    d_hat = (Mn/Kfn) x'' - i -> d, and the position error -> 0 (the DOB's integral action)."""
    p = hand_pddo()
    law = PddoLaw(dataclasses.replace(p, kp_a_per_m=7292.0, kd_a_s_per_m=212.7, td_s=0.5e-3), T, 100.0)
    x = v = 0.0
    law.reset(0.0, 0.0)
    applied = 0.0
    d = 0.5
    for _ in range(5000):   # 2 s, 1-period computation delay, exact ZOH of 1/s^2
        i = law.step(0.0, x)
        acc = 6.12 * (applied + d) / 10.5
        x += v * T + 0.5 * acc * T * T
        v += acc * T
        applied = i
    assert law.u_p2 == pytest.approx(d, rel=1e-3)
    assert abs(x) < 1e-9


# -- every law: sign, clamp, reset ---------------------------------------------------------------

@pytest.fixture
def laws():
    d = paper_design()
    pd = load_pddo_all()
    return {n: make_law(n, design=d, pddo=pd, period_s=T, current_limit_a=6.0) for n in LAW_NAMES}


@pytest.mark.parametrize("name", LAW_NAMES)
def test_positive_error_gives_positive_current(laws, name):
    law = laws[name]
    assert law.name == name
    law.reset(0.0, 0.0)
    assert law.step(1e-6, 0.0) > 0.0          # positive step
    law.reset(0.0, 0.0)
    assert law.step(-1e-6, 0.0) < 0.0
    law.reset(2e-3, 1e-3)                       # the table behind the target
    for _ in range(5):
        assert law.step(2e-3, 1e-3) > 0.0


@pytest.mark.parametrize("name", LAW_NAMES)
def test_output_is_clamped(laws, name):
    law = laws[name]
    law.reset(0.0, 0.0)
    out = [law.step(20e-3, 0.0) for _ in range(2000)]
    assert max(out) == 6.0 and all(-6.0 <= i <= 6.0 for i in out)
    law.reset(0.0, 0.0)
    out = [law.step(-20e-3, 0.0) for _ in range(2000)]
    assert min(out) == -6.0 and all(-6.0 <= i <= 6.0 for i in out)


@pytest.mark.parametrize("name", LAW_NAMES)
def test_reset_is_bumpless_at_zero_error(laws, name):
    law = laws[name]
    law.reset(0.0, 0.0)
    for k in range(300):                         # some history
        law.step(1e-3, 1e-4 * math.sin(k * 0.05))
    law.reset(5e-3, 5e-3)
    out = [law.step(5e-3, 5e-3) for _ in range(50)]
    assert all(abs(i) < 1e-12 for i in out)
    assert abs(law.u_p1) < 1e-12 and abs(law.u_p2) < 1e-12 and abs(law.integral) < 1e-12


def test_nctf_anti_windup_holds_the_integral_while_saturated():
    d = paper_design()
    law = NctfLaw(d, T, 1.0, accel_reference=True)
    free = NctfLaw(d, T, 1e9, accel_reference=True)     # no saturation: the windup reference
    law.reset(10e-3, 0.0)                                 # at rest, 10 mm from the target
    free.reset(10e-3, 0.0)
    integrals = []
    for _ in range(3000):                                 # table stuck: 10 mm error for 1.2 s
        assert law.step(10e-3, 0.0) <= 1.0
        free.step(10e-3, 0.0)
        integrals.append(law.integral)
    # u_p = h(10 mm) = 30 mm/s (e' = 0): Kp u_p = 2.66 A saturates from the first step,
    # so nothing is ever integrated in the saturating direction
    assert law.u_p1 == pytest.approx(30e-3)
    assert all(a == 0.0 for a in integrals)
    # without the clamp: 3000 * Ki T * 30 mm/s = 129 A of wound-up integral
    assert free.integral == pytest.approx(3000 * d.ki_a_per_m * T * 30e-3, rel=1e-9)
    # leaving saturation is immediate when the error reverses
    i = law.step(-10e-3, 0.0)
    assert i < 0.0


def test_nctf_anti_windup_with_integral_building_up():
    # small error: Kp u_p ~ 0.1 A < limit, the integral grows until Kp u_p + A hits 0.5 A, then stops
    d = paper_design()
    law = NctfLaw(d, T, 0.5, accel_reference=False)
    law.reset(0.0, 0.0)
    for _ in range(5000):
        i = law.step(10e-6, 0.0)
    kp_up = d.kp_a_s_per_m * law.u_p1
    # conditional integration stops one increment short of the limit
    assert 0.5 - d.ki_a_per_m * T * law.u_p1 <= i <= 0.5
    assert 0.5 - kp_up - d.ki_a_per_m * T * law.u_p1 <= law.integral <= 0.5 - kp_up + 1e-12
    a = law.integral
    for _ in range(100):
        law.step(10e-6, 0.0)
    assert law.integral == a


def test_pddo_observer_does_not_wind_up():
    law = make_law("pddo-b", design=paper_design(), pddo=load_pddo_all(), period_s=T, current_limit_a=2.0)
    law.reset(0.0, 0.0)
    dh = []
    for _ in range(10000):                  # stuck table, huge PD demand (4 s: several observer time constants)
        assert law.step(10e-3, 0.0) == 2.0
        dh.append(law.u_p2)
    # the observer sees the clamped 2 A and no motion: d_hat -> -2 A, not -(Kp e)
    assert max(abs(v) for v in dh) <= 2.0 * 1.1
    assert dh[-1] == pytest.approx(-2.0, rel=1e-6)


# -- registry and config -----------------------------------------------------------------------------

def test_unknown_law_lists_known_names():
    with pytest.raises(ConfigError) as exc:
        make_law("pid", design=paper_design(), pddo={}, period_s=T, current_limit_a=6.0)
    assert all(n in str(exc.value) for n in LAW_NAMES)
    with pytest.raises(ConfigError):
        make_law("pddo-a", design=paper_design(), pddo={}, period_s=T, current_limit_a=6.0)


def test_controllers_toml_has_table2_gains_and_is_strict(tmp_path):
    p = load_pddo_all()
    assert p["pddo-a"].kp_a_per_m == 7292.0 and p["pddo-a"].kd_a_s_per_m == 212.7
    assert p["pddo-b"].kp_a_per_m == 25017.0 and p["pddo-b"].kd_a_s_per_m == 177.3
    bad = tmp_path / "c.toml"
    bad.write_text("[pddo-a]\nkp_a_per_m = 1.0\nkd_a_s_per_m = 1.0\nobserver_bandwith_rad_per_s = 5.0\n")
    with pytest.raises(ConfigError, match="observer_bandwith_rad_per_s"):
        load_pddo(bad, "pddo-a")
    bad.write_text("[pddo-a]\nkp_a_per_m = 1.0\nkd_a_s_per_m = 1.0\nobserver_damping = -1.0\n")
    with pytest.raises(ConfigError, match="observer_damping"):
        load_pddo(bad, "pddo-a")


# -- closed loop on the emulated stage ---------------------------------------------------------------

def test_ar_cm_positions_1mm_within_100nm_in_1_8s():
    plant = pytest.importorskip("sim_backend.plant")
    from sim_backend.params import StageParams

    stage = plant.FrictionStage(StageParams(), T, seed=0)
    law = make_law("ar-cm", design=paper_design(), pddo={}, period_s=T, current_limit_a=6.0)
    law.reset(0.0, stage.measure())
    pending = 0.0                               # eq. 3's z^-1: computed now, applied next period
    errors = []
    for _ in range(int(round(1.8 / T))):
        x = stage.measure()
        i = law.step(1e-3, x)
        stage.set_current(pending)
        stage.advance(T)
        pending = i
        errors.append(1e-3 - x)
    last_out = max(k for k, e in enumerate(errors) if abs(e) >= 100e-9)
    assert (last_out + 1) * T < 1.8
    assert max(errors) <= 1e-3 and min(errors) > -10e-6      # no significant overshoot (< 1 %)
    assert all(abs(e) < 100e-9 for e in errors[-500:])
