"""Reference generators and bumpless reference steps (no derivative kick)."""

from __future__ import annotations

import math

import pytest

from controller.laws.design_data import load_design
from controller.laws.filters import FilteredDerivative
from controller.laws.pddo import load_pddo_all
from controller.laws.registry import make_law
from controller.loop.trajectory import Buffered, Move, Reference, Sine, Step

T = 400e-6


def test_step_reports_its_jump_once():
    ref = Reference(0.0)
    ref.set(Step(0.0, 1e-3, 2 * T))
    seen = []
    for k in range(5):
        xr = ref.next(k * T)
        seen.append((xr, ref.jump_m))
    assert seen == [(0.0, 0.0), (0.0, 0.0), (1e-3, 1e-3), (1e-3, 0.0), (1e-3, 0.0)]


def test_reset_is_not_a_jump_but_hold_elsewhere_is():
    ref = Reference(0.0)
    ref.reset(5e-3)
    assert ref.next(0.0) == 5e-3 and ref.jump_m == 0.0
    ref.hold(4e-3)
    assert ref.next(T) == 4e-3 and ref.jump_m == pytest.approx(-1e-3)
    assert ref.next(2 * T) == 4e-3 and ref.jump_m == 0.0


def test_continuous_segments_do_not_jump():
    ref = Reference(0.0)
    ref.set(Sine(0.0, 1e-3, 1.0, 0.0))
    ref.next(0.0)
    ref.set(Move(ref.last_m, 1e-3, 0.01, 0.1, T))
    jumps = [(ref.next(k * T), ref.jump_m)[1] for k in range(1, 2000)]
    assert max(abs(j) for j in jumps) == 0.0


def test_move_profile_limits():
    m = Move(0.0, 2e-3, 10e-3, 0.2, 0.0)
    ts = [k * T for k in range(int((m.duration_s + 0.1) / T))]
    xs = [m.sample(t) for t in ts]
    v = [(b - a) / T for a, b in zip(xs, xs[1:])]
    assert max(v) <= 10e-3 * (1 + 1e-9)
    assert xs[-1] == 2e-3 and xs[0] == 0.0
    a = [(b - a_) / T for a_, b in zip(v, v[1:])]
    assert max(abs(x) for x in a) <= 0.2 * 1.01
    tri = Move(0.0, 1e-5, 10e-3, 0.2, 0.0)       # too short to reach v_max: triangular
    assert tri.duration_s == pytest.approx(2 * math.sqrt(1e-5 / 0.2))


def test_buffered_interpolates_then_holds():
    """Through the points on a clamped cubic spline (at rest at both ends), then held;
    the derivatives are tested in tests/test_feedforward.py."""
    b = Buffered([0.0, 1e-6, 3e-6], 1e-3, 0.0)
    assert b.sample(1e-3) == pytest.approx(1e-6, abs=1e-18)
    assert 0.0 < b.sample(0.5e-3) < 0.5e-6 < b.sample(1.5e-3) - 1e-6      # starts from rest: below the chord
    assert b.sample(10.0) == 3e-6 and b.done(2e-3)


@pytest.mark.parametrize("n", [2, 3, 4, 17, 130, 131, 132, 163, 1000, 100_000])
def test_the_spline_is_scipys_clamped_cubic(n):
    """spline_coefficients against an implementation no one here wrote: scipy's
    CubicSpline(bc_type="clamped") at unit spacing, to 1e-14 of the largest coefficient,
    for the short systems (Thomas algorithm) and the long ones (two first-order
    recursions in blocks, images at the ends) on both sides of the switch-over; and what
    a spline must be: through the points, at rest at both ends, slope and curvature
    continuous at every knot."""
    import numpy as np
    from scipy.interpolate import CubicSpline

    from controller.loop.trajectory import spline_coefficients
    rng = np.random.default_rng(n)
    y = np.cumsum(rng.normal(size=n)) * 1e-6 + 1e-3
    c = spline_coefficients(y)
    ref = CubicSpline(np.arange(n, dtype=float), y, bc_type="clamped").c[::-1]
    assert c.shape == (4, n - 1) and c.dtype == np.dtype("<f8")
    assert np.max(np.abs(c - ref)) <= 1e-14 * np.max(np.abs(ref))
    end = c[0] + c[1] + c[2] + c[3]                          # p(u = 1) on each interval
    assert np.allclose(end, y[1:], rtol=0, atol=1e-18) and np.array_equal(c[0], y[:-1])
    assert c[1, 0] == 0.0 and abs(c[1, -1] + 2 * c[2, -1] + 3 * c[3, -1]) < 1e-18   # zero slope at both ends
    slope_end = c[1, :-1] + 2 * c[2, :-1] + 3 * c[3, :-1]
    curv_end = 2 * c[2, :-1] + 6 * c[3, :-1]
    assert np.allclose(slope_end, c[1, 1:], rtol=0, atol=1e-18)
    assert np.allclose(curv_end, 2 * c[2, 1:], rtol=0, atol=1e-18)


def test_a_spline_needs_two_points():
    from controller.loop.trajectory import spline_coefficients
    with pytest.raises(ValueError, match="at least 2 points, got 1"):
        spline_coefficients([1e-3])


def test_filter_shift_suppresses_the_kick():
    d = FilteredDerivative(T, 1 / 220)
    d.reset(0.0)
    d.shift_input(1e-3)          # e jumps by 1 mm by definition
    assert d.step(1e-3) == 0.0   # no kick: e' = 0 at rest
    assert d.step(1e-3 - 1e-6) == pytest.approx(-1e-6 / (T + 1 / 220))


@pytest.mark.parametrize("name", ["ar-cm", "cm", "pddo-a", "pddo-b"])
def test_laws_see_a_reference_step_without_kick(name):
    law = make_law(name, design=load_design("config/design/sim-default.toml"), pddo=load_pddo_all(),
                   period_s=T, current_limit_a=6.0)
    law.reset(0.0, 0.0)
    law.reference_jump(5e-6)
    i = law.step(5e-6, 0.0)
    # without the derivative: NCTF Kp h(e) + Ki T h(e) (the line part); PDDO Kp e
    if name in ("ar-cm", "cm"):
        d = law.design
        assert 5e-6 < d.nct_e_m[1]                 # on the NCT's line part
        up = d.beta_1_per_s * 5e-6
        assert i == pytest.approx(d.kp_a_s_per_m * up + d.ki_a_per_m * T * up, rel=1e-9)
    else:
        assert i == pytest.approx(law.params.kp_a_per_m * 5e-6, rel=1e-9)
