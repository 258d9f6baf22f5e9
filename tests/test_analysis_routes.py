"""Closed-loop poles of controller.study.analysis checked by routes independent of its
polynomial algebra (eq. 3 with the one-period computation delay):
1. a state-space matrix of the discretised loop written by hand from the laws'
   difference equations (exact ZOH plant by expm), eig(A) vs LoopAnalysis.poles;
2. the implemented laws simulated in their linear range: envelope rate and frequency
   of e = xr - x vs the dominant complex pole pair;
3. the -3 dB bandwidth by a simulated sine response of the implemented AR-CM law."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import linear_sum_assignment

from controller.laws.design_data import NctfDesign, load_design
from controller.laws.filters import tustin_lowpass2, tustin_lowpass2_s2
from controller.laws.nctf import NctfLaw
from controller.laws.pddo import PddoParams, load_pddo_all
from controller.study import analysis as an
from sim_backend.params import StageParams

T = an.PERIOD_S
DESIGN_TOML = "config/design/sim-default.toml"
CONDITIONS = ("default", "mass_x2", "friction_x4")
BIG_CURRENT_LIMIT_A = 1e9          # never reached: the linear loop


@pytest.fixture(scope="module")
def design() -> NctfDesign:
    return load_design(DESIGN_TOML)


@pytest.fixture(scope="module")
def pddo() -> dict[str, PddoParams]:
    return load_pddo_all()


def _design_with_n(design: NctfDesign, n: int | None) -> NctfDesign:
    """The design with lambda = 1/(n beta) (as nctf_loop_from_design(..., n=n))."""
    if n is None:
        return design
    return dataclasses.replace(design, n=n, lambda_s=1.0 / (n * design.beta_1_per_s))


# -- independent building blocks -----------------------------------------------------------

def _zoh_plant_matrices(plant: an.PlantModel, period_s: float = T) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH of M x'' = Kf i - c x', state (x, v): expm of the augmented matrix."""
    kfm, alpha = plant.kfm, plant.alpha_1_per_s
    aug = np.array([[0.0, 1.0, 0.0],
                    [0.0, -alpha, kfm],
                    [0.0, 0.0, 0.0]]) * period_s
    phi = scipy.linalg.expm(aug)
    return phi[:2, :2], phi[:2, 2]


def _tustin_q_poles(params: PddoParams, period_s: float = T) -> np.ndarray:
    """Poles of the Tustin Q(z): z = (1 + sT/2)/(1 - sT/2), s roots of s^2 + 2 zq wq s + wq^2."""
    s = np.roots([1.0, 2.0 * params.observer_damping * params.observer_bandwidth_rad_per_s,
                  params.observer_bandwidth_rad_per_s ** 2])
    return (1 + s * period_s / 2) / (1 - s * period_s / 2)


def _unit(j: int, n: int) -> np.ndarray:
    r = np.zeros(n)
    r[j] = 1.0
    return r


def _nctf_state_matrix(design: NctfDesign, lam_s: float, plant: an.PlantModel) -> np.ndarray:
    """Closed loop of NctfLaw (linear parts of the NCT and delta-block) with the ZOH plant
    and eq. 3's one-period delay, xr = 0. Each row is the next value of one state as a
    linear function of the current state vector, written from the law's difference
    equations (controller.laws.nctf, filters.FilteredDerivative):
        state = [x, v, i_applied, e_prev, de_prev, d2_in_prev, dde_prev, integral]
    (D1 and D2 each keep input and output memory: 2 states for a 1st-order D(z), so one
    extra eigenvalue at z = 0 each)."""
    X, V, IA, E1, Y1, V2, Y2, INT = range(8)
    n = 8
    u = lambda j: _unit(j, n)  # noqa: E731
    td = design.td_s
    a, b = td / (T + td), 1.0 / (T + td)            # y[k] = a y[k-1] + b (v[k] - v[k-1])
    beta = design.nct_de_m_per_s[1] / design.nct_e_m[1]                 # NCT slope at 0
    delta = design.delta_dde_m_per_s2[1] / design.delta_de_m_per_s[1]    # delta-block slope
    kp, ki_t = design.kp_a_s_per_m, design.ki_a_per_m * T
    ad, bd = _zoh_plant_matrices(plant)

    e = -u(X)                                        # e = xr - x, xr = 0
    de = a * u(Y1) + b * (e - u(E1))                 # e'  = D{e}
    dde = a * u(Y2) + b * (de - u(V2))               # e'' = D{e'}
    up = de + beta * e + lam_s * (dde + delta * de)  # u_p = e' - N(e) + lambda (e'' - A(e'))
    integral = u(INT) + ki_t * up                    # Ki T z/(z-1): this sample included
    current = kp * up + integral                     # Gc(z)

    A = np.zeros((n, n))
    A[X] = ad[0, 0] * u(X) + ad[0, 1] * u(V) + bd[0] * u(IA)    # plant driven by last tick's i
    A[V] = ad[1, 0] * u(X) + ad[1, 1] * u(V) + bd[1] * u(IA)
    A[IA] = current                                  # eq. 3's z^-1: applied next period
    A[E1] = e
    A[Y1] = de
    A[V2] = de
    A[Y2] = dde
    A[INT] = integral
    return A


def _biquad_rows(bq, u_in: np.ndarray, s1: np.ndarray, s2: np.ndarray):
    """Direct form II transposed, as filters.Biquad.step: (y, s1_next, s2_next)."""
    (b0, b1, b2), (_, a1, a2) = bq.coefficients()
    y = b0 * u_in + s1
    return y, b1 * u_in - a1 * y + s2, b2 * u_in - a2 * y


def _pddo_state_matrix(params: PddoParams, plant: an.PlantModel) -> np.ndarray:
    """Closed loop of PddoLaw with the ZOH plant and the one-period delay, xr = 0:
        state = [x, v, i_applied, e_prev, de_prev, qx_s1, qx_s2, qi_s1, qi_s2, i_prev]
    i_prev (the law's memory) equals i_applied (the delay): one extra eigenvalue at 0;
    e_prev another. Qx and Qi share their denominator, so of their 4 states only the
    combination feeding d_hat is seen by the loop: the other 2 are hidden modes at the
    Tustin Q poles (they never reach x)."""
    X, V, IA, E1, Y1, QX1, QX2, QI1, QI2, IP = range(10)
    n = 10
    u = lambda j: _unit(j, n)  # noqa: E731
    wq, zq = params.observer_bandwidth_rad_per_s, params.observer_damping
    q_i, q_x = tustin_lowpass2(wq, zq, T), tustin_lowpass2_s2(wq, zq, T)
    td = params.td_s
    a, b = td / (T + td), 1.0 / (T + td)
    m = params.nominal_mass_kg / params.nominal_force_constant_n_per_a
    ad, bd = _zoh_plant_matrices(plant)

    e = -u(X)
    de = a * u(Y1) + b * (e - u(E1))
    i_pd = params.kp_a_per_m * e + params.kd_a_s_per_m * de          # Kp e + Kd e'
    yx, qx1, qx2 = _biquad_rows(q_x, u(X), u(QX1), u(QX2))           # Q s^2 {x}
    yi, qi1, qi2 = _biquad_rows(q_i, u(IP), u(QI1), u(QI2))          # Q {i_prev}
    current = i_pd - (m * yx - yi)                                   # i = i_PD - d_hat

    A = np.zeros((n, n))
    A[X] = ad[0, 0] * u(X) + ad[0, 1] * u(V) + bd[0] * u(IA)
    A[V] = ad[1, 0] * u(X) + ad[1, 1] * u(V) + bd[1] * u(IA)
    A[IA] = current
    A[E1] = e
    A[Y1] = de
    A[QX1], A[QX2], A[QI1], A[QI2] = qx1, qx2, qi1, qi2
    A[IP] = current
    return A


def _match_poles(analysis_poles: np.ndarray, eigs: np.ndarray, rtol: float = 1e-6):
    """Assign each analysed pole to one eigenvalue (min total distance); assert each pair
    agrees to rtol * |pole| (+1e-9 absolute for poles near 0). Returns the unmatched
    eigenvalues."""
    cost = np.abs(analysis_poles[:, None] - eigs[None, :])
    rows, cols = linear_sum_assignment(cost)
    for r, c in zip(rows, cols):
        p, q = analysis_poles[r], eigs[c]
        assert abs(p - q) <= rtol * abs(p) + 1e-9, (p, q)
    return np.delete(eigs, cols)


def test_state_space_helpers_are_the_physics():
    """The ZOH block against the closed form, and the condition plants against the
    emulated stage's conditions (friction x4 is viscous x2 in the linear model)."""
    plant = an.NOMINAL
    ad, bd = _zoh_plant_matrices(plant)
    k, al = plant.kfm, plant.alpha_1_per_s
    ea = math.exp(-al * T)
    np.testing.assert_allclose(ad, [[1.0, (1 - ea) / al], [0.0, ea]], rtol=1e-12)
    np.testing.assert_allclose(bd, [k / al * (T - (1 - ea) / al), k * (1 - ea) / al], rtol=1e-9)
    for name in CONDITIONS:
        sp = StageParams().with_condition(name)
        pl = an.CONDITION_PLANTS[name]
        assert pl.mass_kg == pytest.approx(sp.m_eff_kg)
        assert pl.viscous_n_s_per_m == pytest.approx(sp.cn_eff_n_s_per_m)
        assert pl.force_constant_n_per_a == pytest.approx(sp.force_constant_n_per_a)


# -- 1. state-space route ------------------------------------------------------------------

@pytest.mark.parametrize("condition", CONDITIONS)
@pytest.mark.parametrize("n", [None, 1, 2, 3], ids=["cm", "ar-n1", "ar-n2", "ar-n3"])
def test_nctf_poles_equal_eig_of_hand_state_space(design, condition, n):
    plant = an.CONDITION_PLANTS[condition]
    lam = 0.0 if n is None else 1.0 / (n * design.beta_1_per_s)
    lp = an.nctf_loop_from_design(design, n is not None, plant, n=n)
    eigs = np.linalg.eigvals(_nctf_state_matrix(design, lam, plant))
    extra = _match_poles(lp.poles, eigs)          # measured: worst |dz|/|z| 3.4e-8 (all cases)
    # only the two non-minimal D(z) memories are left over, at z = 0
    assert extra.size == 2 and np.all(np.abs(extra) < 1e-7), extra
    # (CM: the analysis keeps Gn over dd^2, i.e. the pole Td/(T+Td) of the D2 filter the
    # law runs even with lambda = 0; it is a real eigenvalue of the implemented loop)


@pytest.mark.parametrize("condition", CONDITIONS)
@pytest.mark.parametrize("name", ["pddo-a", "pddo-b"])
def test_pddo_poles_equal_eig_of_hand_state_space(pddo, condition, name):
    """Hand-built state space (not ERA)."""
    plant = an.CONDITION_PLANTS[condition]
    params = pddo[name]
    lp = an.pddo_loop(params, plant, name=name)
    A = _pddo_state_matrix(params, plant)
    eigs, vecs = np.linalg.eig(A)
    extra = _match_poles(lp.poles, eigs)
    zeros = extra[np.abs(extra) < 1e-7]
    hidden = extra[np.abs(extra) >= 1e-7]
    assert zeros.size == 2, extra
    # the other two are the Tustin Q poles (computed here from s-domain roots) ...
    q = _tustin_q_poles(params)
    assert hidden.size == 2
    assert not _match_poles(q, hidden, rtol=1e-9).size
    # ... and invisible in the plant: their eigenvectors have no x, v, i component
    for h in hidden:
        w = vecs[:, np.argmin(np.abs(eigs - h))]
        assert np.max(np.abs(w[:3])) < 1e-9 * np.max(np.abs(w)), w


# -- simulation of the implemented laws ------------------------------------------------------

def _simulate(law, xr_m: np.ndarray, plant: an.PlantModel) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The law against the exact ZOH plant with eq. 3's one-period delay (the current
    computed at tick k is applied over [k+1, k+2)). Returns x[k], e[k] = xr[k] - x[k] and
    the largest |e| and |e'| the law saw (to check it stayed in its linear range)."""
    ad, bd = _zoh_plant_matrices(plant)
    a00, a01, a10, a11 = (float(v) for v in ad.ravel())
    b0, b1 = float(bd[0]), float(bd[1])
    x = v = applied = 0.0
    law.reset(0.0, 0.0)
    n = len(xr_m)
    xs = np.empty(n)
    e_max = de_max = 0.0
    for k in range(n):
        xs[k] = x
        i = law.step(float(xr_m[k]), x)
        if isinstance(law, NctfLaw):
            e_max = max(e_max, abs(law.e_m))
            de_max = max(de_max, abs(law.de_m_per_s))
        x, v = a00 * x + a01 * v + b0 * applied, a10 * x + a11 * v + b1 * applied
        applied = i
    return xs, xr_m - xs, e_max, de_max


def _assert_linear_range(design: NctfDesign, e_max: float, de_max: float) -> None:
    """Inside the first segments of the NCT and delta-block: the law was linear."""
    assert e_max < design.nct_e_m[1] and de_max < design.delta_de_m_per_s[1], (e_max, de_max)


def _envelope_rate_and_frequency(e: np.ndarray, k_start: int) -> tuple[float, float, int]:
    """(sigma [1/s], wd [rad/s], number of extrema) of a decaying/growing oscillation:
    local extrema of e from k_start on (parabolic refinement through 3 samples);
    sigma = slope of ln|peak| against time, wd = pi / (spacing of successive extrema)."""
    y = e[k_start:]
    d = np.diff(y)
    idx = np.nonzero(np.sign(d[:-1]) != np.sign(d[1:]))[0] + 1
    ym, y0, yp = y[idx - 1], y[idx], y[idx + 1]
    p = 0.5 * (ym - yp) / (ym - 2 * y0 + yp)          # vertex offset in samples
    peak = y0 - 0.25 * (ym - yp) * p
    t = (idx + p) * T
    sigma = np.polyfit(t, np.log(np.abs(peak)), 1)[0]
    half_period = np.polyfit(np.arange(len(t)), t, 1)[0]
    return float(sigma), float(math.pi / half_period), len(t)


def _dominant_pair(poles: np.ndarray) -> complex:
    cplx = poles[np.abs(poles.imag) > 1e-9]
    return complex(cplx[np.argmax(np.abs(cplx))])


# -- 2. simulation route: envelope of e vs the dominant pair -----------------------------------

# (AR-CM n or None for CM, condition, expected |z| of the pair, fit window [s]): the
# window starts when the faster modes (real pole ~0.987, i.e. -32 1/s) have died out
SIM_CASES = [
    (None, "default", 0.99873, (0.4, 2.0)),     # CM: lightly damped, ~96 rad/s
    (None, "mass_x2", 1.0019, (0.4, 1.0)),      # CM at mass x2: growing
    (3, "default", 0.99215, (0.4, 1.0)),        # AR-CM n = 3
    (3, "mass_x2", 0.99929, (0.4, 2.0)),        # AR-CM n = 3 at mass x2: barely stable
]


@pytest.mark.parametrize("n, condition, abs_z, window_s", SIM_CASES,
                         ids=[f"{'cm' if c[0] is None else 'ar-n3'}-{c[1]}" for c in SIM_CASES])
def test_simulated_envelope_matches_dominant_pole_pair(design, n, condition, abs_z, window_s):
    plant = an.CONDITION_PLANTS[condition]
    pair = _dominant_pair(an.nctf_loop_from_design(design, n is not None, plant, n=n).poles)
    assert abs(pair) == pytest.approx(abs_z, abs=5e-5)

    step_m = 0.2e-6 if abs(pair) < 1 else 0.02e-6   # the growing loop: start smaller, stay linear
    k0, k1 = (round(w / T) for w in window_s)
    law = NctfLaw(_design_with_n(design, n), T, BIG_CURRENT_LIMIT_A, n is not None)
    _, e, e_max, de_max = _simulate(law, np.full(k1, step_m), plant)
    _assert_linear_range(design, e_max, de_max)

    sigma, wd, n_extrema = _envelope_rate_and_frequency(e, k0)
    assert n_extrema >= 10
    sigma_pole = math.log(abs(pair)) / T
    wd_pole = np.angle(pair) / T
    # measured: sigma / wd = -3.18208 1/s / 96.3355 rad/s (CM default), +4.63862 / 67.0770
    # (CM x2), -19.7012 / 96.5570 (AR n=3), -1.79661 / 67.7104 (AR n=3 x2): the largest
    # deviation from the pole is 1.2e-5 in sigma and 7e-7 in wd (AR n=3 default). 0.5 %
    # and 0.1 % fail a 10 % error in ln|z|/T or angle(z)/T by far
    assert sigma == pytest.approx(sigma_pole, rel=0.005)
    assert wd == pytest.approx(wd_pole, rel=0.001)
    assert (sigma > 0) == (abs(pair) > 1)


# -- 3. the -3 dB bandwidth by a simulated sine ---------------------------------------------------

def _sine_amplitude_ratio(design: NctfDesign, w_rad_per_s: float, plant: an.PlantModel = an.NOMINAL,
                          amplitude_m: float = 0.2e-6, duration_s: float = 1.5) -> float:
    """Steady-state |x|/|xr| of the implemented AR-CM law for xr = A sin(w t): least
    squares fit of sin, cos and a constant over the last third of the run."""
    k = np.arange(round(duration_s / T))
    t = k * T
    xr = amplitude_m * np.sin(w_rad_per_s * t)
    law = NctfLaw(design, T, BIG_CURRENT_LIMIT_A, True)
    x, _, e_max, de_max = _simulate(law, xr, plant)
    _assert_linear_range(design, e_max, de_max)
    tail = k >= 2 * len(k) // 3
    basis = np.column_stack([np.sin(w_rad_per_s * t[tail]), np.cos(w_rad_per_s * t[tail]),
                             np.ones(tail.sum())])
    coef, *_ = np.linalg.lstsq(basis, x[tail], rcond=None)
    return float(math.hypot(coef[0], coef[1]) / amplitude_m)


def test_bandwidth_is_minus_3db_of_the_simulated_ar_cm_law(design):
    lp = an.nctf_loop_from_design(design, True)
    w_bw = lp.bandwidth_rad_per_s()
    assert 100.0 < w_bw < 400.0                     # found 193.53 rad/s
    # measured: |x|/|xr| * sqrt(2) = 1.00000001 at w_bw; 5.00 at w_bw/2 (the resonance of
    # the ~97 rad/s pair, zeta ~0.2, with the derivative zeros of Gn on xr); 0.253 at 2 w_bw
    ratio = _sine_amplitude_ratio(design, w_bw)
    assert ratio == pytest.approx(1 / math.sqrt(2), rel=0.005)
    assert _sine_amplitude_ratio(design, w_bw / 2) > 1 / math.sqrt(2) * 1.02
    assert _sine_amplitude_ratio(design, w_bw * 2) < 1 / math.sqrt(2) / 1.02
