"""Linear analysis (controller.study.analysis): the ZOH plant, eq. 3's loops for the paper
design, the stability chart, Fig. 4c, the PDDO loop with the DOB, and a check that
the analysed loops are the loops the laws implement."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from controller.laws.nctf import NctfLaw
from controller.laws.pddo import PddoLaw, load_pddo_all
from controller.laws.registry import paper_design
from controller.study import analysis as an

T = an.PERIOD_S
X2 = an.NOMINAL.with_mass_scale(2.0)


@pytest.fixture(scope="module")
def design():
    return paper_design()


@pytest.fixture(scope="module")
def pddo():
    return load_pddo_all()


def test_zoh_plant_matches_c2d():
    kfm, alpha = 6.12 / 10.5, 9.3 / 10.5
    num, den = an.zoh_plant(kfm, alpha, T)
    ref = control.c2d(control.tf([kfm], [1.0, alpha, 0.0]), T, method="zoh")
    w = np.array([0.5, 5.0, 50.0, 500.0])
    z = np.exp(1j * w * T)
    mine = np.polyval(num, z) / np.polyval(den, z)
    theirs = np.array([ref(zz) for zz in z]).ravel()
    np.testing.assert_allclose(mine, theirs, rtol=1e-6)
    # the seed's formula without the alpha factors would be ~1/alpha^2 off: not this one
    assert abs(np.polyval(num, 1.0 + 0j)) > 0


def test_nct_block_is_beta_plus_derivative_terms():
    gnn, gnd = an.nct_block(110.0, 110.0, 1 / 330, T, 1 / 220)
    assert np.polyval(gnn, 1.0) / np.polyval(gnd, 1.0) == pytest.approx(110.0)     # D(1) = 0
    # at low frequency Gn ~ beta + s (1 + lambda delta)
    w = 1.0
    z = np.exp(1j * w * T)
    g = np.polyval(gnn, z) / np.polyval(gnd, z)
    assert g.imag == pytest.approx(w * (1 + 110 / 330), rel=0.01)


def test_char_poly_poles_equal_feedback_poles(design):
    lp = an.nctf_loop_from_design(design, True)
    fb = control.feedback(lp.open_loop, 1)
    np.testing.assert_allclose(np.sort_complex(np.roots(np.asarray(fb.den[0][0]))),
                               np.sort_complex(lp.poles), rtol=1e-6, atol=1e-9)
    assert control.dcgain(lp.closed_loop) == pytest.approx(1.0, rel=1e-6)       # PI: no offset


def test_paper_design_loops_stable_and_ar_adds_damping(design):
    cm = an.nctf_loop_from_design(design, False)
    ar = an.nctf_loop_from_design(design, True)
    assert cm.stable and ar.stable
    assert ar.min_damping > cm.min_damping + 0.1       # found: 0.200 vs 0.033
    # the lightly damped pair near the origin (~96 rad/s) is the one the AR part damps
    wn, zeta = an.damping(cm.poles, T)
    assert 80 < wn[np.argmin(zeta)] < 110


def test_mass_x2_costs_the_cm_loop_its_margin(design):
    cm1 = an.nctf_loop_from_design(design, False)
    cm2 = an.nctf_loop_from_design(design, False, X2)
    ar2 = an.nctf_loop_from_design(design, True, X2)
    assert cm2.min_damping < cm1.min_damping
    # found: the linearised CM loop is unstable at mass x2 (zeta -0.069), AR-CM just stable
    assert not cm2.stable
    assert ar2.stable and ar2.min_damping > cm2.min_damping


@pytest.mark.parametrize("name", ["pddo-a", "pddo-b"])
@pytest.mark.parametrize("plant", [an.NOMINAL, X2], ids=["nominal", "mass_x2"])
def test_pddo_with_dob_default_is_stable_with_margin(pddo, name, plant):
    lp = an.pddo_loop(pddo[name], plant, name=name)
    assert lp.stable
    gm_db, pm_deg, vector_margin = lp.margins()
    assert vector_margin >= 0.5 and pm_deg >= 25.0   # PDDO-B is underdamped by design (Table 2: zeta 0.43)
    assert lp.min_damping > 0.25
    assert control.dcgain(lp.closed_loop) == pytest.approx(1.0, rel=1e-6)


def test_slow_observer_would_leave_pddo_b_nearly_unstable_at_mass_x2(pddo):
    """Why the default bandwidth is not lower (docs/control-laws.md)."""
    import dataclasses
    slow = dataclasses.replace(pddo["pddo-b"], observer_bandwidth_rad_per_s=200.0)
    assert an.pddo_loop(slow, X2).min_damping < 0.1
    assert an.pddo_loop(pddo["pddo-b"], X2).min_damping > 0.25


def test_stability_chart_agrees_with_direct_poles(design):
    zetas = np.array([0.2, 0.45, 0.565, 1.0])
    wnts = np.array([0.0183, 0.05, 0.09])
    k = 6.12 / 10.5
    for n in (0, 1, 3):
        grid = an.stability_chart(110 * T, n, zetas, wnts)
        for a, zeta in enumerate(zetas):
            for b, wnt in enumerate(wnts):
                wn = wnt / T
                lp = an.nctf_loop(beta=110.0, delta=110.0, lam=0.0 if n == 0 else 1 / (n * 110.0),
                                  td_s=1 / 220, kp=2 * zeta * wn / k, ki=wn**2 / k, kfm=k, alpha=9.3 / 10.5)
                assert grid[a, b] == lp.stable, (n, zeta, wnt)
    # design point stable for CM and AR-CM n=3; zeta 0.45 only with the AR part
    g_cm = an.stability_chart(110 * T, 0, zetas, wnts)
    g_ar = an.stability_chart(110 * T, 3, zetas, wnts)
    assert g_cm[2, 0] and g_ar[2, 0]
    assert not g_cm[1, 0] and g_ar[1, 0]
    assert not g_cm[2, 2] and not g_ar[2, 2]          # wn T = 0.09 is outside for both


def test_disturbance_response_units_and_fig4c(design):
    cm = an.nctf_loop_from_design(design, False)
    ar = an.nctf_loop_from_design(design, True)
    # far above the loop bandwidth the table is a free mass: |X/F| -> 1/(M w^2)
    w_hi = 3000.0
    assert cm.disturbance_magnitude(np.array([w_hi]))[0] == pytest.approx(1 / (10.5 * w_hi**2), rel=0.1)
    # integral action: |X/F| -> 0 at DC, rising 20 dB/decade
    lo = cm.disturbance_magnitude(np.array([0.01, 0.1]))
    assert lo[1] / lo[0] == pytest.approx(10.0, rel=0.05)
    # Fig. 4c: AR-CM <= CM ... found to hold for w/wn up to ~3 only
    ratio = np.logspace(-1, 1, 300)
    w = ratio * design.wn_rad_per_s
    excess_db = 20 * np.log10(ar.disturbance_magnitude(w) / cm.disturbance_magnitude(w))
    assert np.all(excess_db[ratio <= 2.9] <= 1e-9)
    # above w/wn ~ 3 AR-CM is up to ~0.8 dB *larger* than CM: the paper's "same or smaller
    # up to 10" holds only within plotting accuracy (reported, not hidden)
    assert 0.3 < excess_db.max() < 1.0
    # the resonance peak is what the AR part removes (found: -75.0 dB -> -90.0 dB)
    assert 20 * np.log10(cm.disturbance_magnitude(w).max() / ar.disturbance_magnitude(w).max()) > 10.0


# -- the analysed loop is the implemented law -----------------------------------------------------

def _zoh_sim(law, xr_m: float, n: int, kfm: float = 6.12 / 10.5, alpha: float = 9.3 / 10.5) -> np.ndarray:
    """Exact ZOH of Kfm/(s(s+alpha)) with the 1-period computation delay of eq. 3."""
    e = math.exp(-alpha * T)
    x = v = 0.0
    applied = 0.0
    law.reset(0.0, 0.0)
    out = np.empty(n)
    for k in range(n):
        out[k] = x
        i = law.step(xr_m, x)
        x, v = (x + (1 - e) / alpha * v + kfm / alpha * (T - (1 - e) / alpha) * applied,
                e * v + (1 - e) / alpha * kfm * applied)
        applied = i
    return out


@pytest.mark.parametrize("accel_reference", [False, True])
def test_nctf_law_in_its_linear_range_follows_eq3(design, accel_reference):
    step = 0.2e-6      # stays inside the line parts of the NCT (5.6 um) and delta-block (0.31 mm/s)
    n = 1500
    law = NctfLaw(design, T, 6.0, accel_reference)
    sim = _zoh_sim(law, step, n) / step
    lp = an.nctf_loop_from_design(design, accel_reference)
    ref = np.squeeze(control.step_response(lp.closed_loop, T=np.arange(n) * T).outputs)
    np.testing.assert_allclose(sim, ref, atol=1e-6)


@pytest.mark.parametrize("name", ["pddo-a", "pddo-b"])
def test_pddo_law_follows_the_analysed_loop(pddo, name):
    n = 1500
    law = PddoLaw(pddo[name], T, 1e9)
    sim = _zoh_sim(law, 1e-6, n) / 1e-6
    lp = an.pddo_loop(pddo[name])
    ref = np.squeeze(control.step_response(lp.closed_loop, T=np.arange(n) * T).outputs)
    np.testing.assert_allclose(sim, ref, atol=1e-6)


@pytest.mark.parametrize("accel_reference", [False, True])
@pytest.mark.parametrize("plant", [an.NOMINAL, X2], ids=["nominal", "mass_x2"])
def test_python_control_block_algebra_gives_the_same_loop(design, accel_reference, plant):
    """eq. 3 built from python-control blocks (c2d ZOH plant, tf algebra, feedback):
    the same poles once its cancelled/duplicated D(z) factors are removed (minreal),
    the same slowest pole and the same step response."""
    t = an.PERIOD_S
    d = control.tf([1.0, -1.0], [t + design.td_s, -design.td_s], t)
    lam = design.lambda_s if accel_reference else 0.0
    gn = design.beta_1_per_s + d + lam * d * (design.delta_1_per_s + d)
    gc = control.tf([design.kp_a_s_per_m + design.ki_a_per_m * t, -design.kp_a_s_per_m], [1.0, -1.0], t)
    gp = control.c2d(control.tf([plant.kfm], [1.0, plant.alpha_1_per_s, 0.0]), t, "zoh")
    cl = control.minreal(control.feedback(control.tf([1.0], [1.0, 0.0], t) * gn * gc * gp, 1), verbose=False)
    ours = an.nctf_loop_from_design(design, accel_reference, plant)
    theirs = np.asarray(cl.poles())
    assert np.max(np.abs(theirs)) == pytest.approx(ours.max_abs_pole, abs=1e-7)   # minreal rounding: 1e-9
    for p in theirs:                      # every library pole is one of ours
        assert np.min(np.abs(ours.poles - p)) < 1e-6
    k = np.arange(0.0, 0.5, t)
    np.testing.assert_allclose(np.squeeze(control.step_response(cl, T=k).outputs),
                               np.squeeze(control.step_response(ours.closed_loop, T=k).outputs), atol=1e-6)
