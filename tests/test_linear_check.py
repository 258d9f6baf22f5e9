"""controller/study/linear_check.py: the ring-down measurement recovers a known damped or
growing oscillation, and the frictionless stage is the linear plant of eq. 3."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.laws.design_data import load_design
from controller.laws.pddo import load_pddo_all
from controller.study import analysis as an
from controller.study import linear_check as lc
from sim_backend.params import StageParams
from sim_backend.plant import FrictionStage

T = 400e-6
COUNT_M = 632.9914e-9 / 512.0


def _quantised(sigma: float, omega: float, amp_m: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * T
    e = amp_m * np.exp(sigma * t) * np.cos(omega * t + 0.3)
    return t, np.round(e / COUNT_M) * COUNT_M


@pytest.mark.parametrize("sigma, omega", [(-3.18, 96.3), (+4.64, 67.1), (-19.7, 96.6)])
def test_measure_oscillation_recovers_a_known_pair(sigma, omega):
    amp = 5e-6 if sigma < 0 else 0.2e-6
    t, e = _quantised(sigma, omega, amp, int(0.6 / T))
    m = lc.measure_oscillation(t, e, 0.0, floor_m=20e-9, ceiling_m=8.66e-6)
    assert m is not None and m.n_peaks >= 4
    assert m.sigma_1_per_s == pytest.approx(sigma, rel=0.02)
    assert m.omega_rad_per_s == pytest.approx(omega, rel=0.01)
    assert m.amplitude_m <= 8.66e-6


def test_measure_oscillation_refuses_too_few_half_cycles_and_respects_the_ceiling():
    t, e = _quantised(-200.0, 90.0, 5e-6, 2000)          # zeta ~0.9: one lobe, no ring
    assert lc.measure_oscillation(t, e, 0.0) is None
    t, e = _quantised(0.0, 90.0, 50e-6, 5000)             # a limit cycle beyond the linear range
    assert lc.measure_oscillation(t, e, 0.0, ceiling_m=8.66e-6) is None
    cyc = lc.measure_oscillation(t, e, 0.0)
    assert cyc.sigma_1_per_s == pytest.approx(0.0, abs=0.05) and cyc.amplitude_m == pytest.approx(50e-6, rel=0.01)


def test_dominant_pair_is_the_least_damped_oscillatory_pair():
    design = load_design("config/design/sim-default.toml")
    cm = an.nctf_loop_from_design(design, False)
    p = lc.dominant_pair(cm)
    z = np.exp(complex(p.sigma_1_per_s, p.omega_rad_per_s) * T)
    assert abs(z) == pytest.approx(cm.max_abs_pole, abs=1e-9)          # CM: the pair is the slowest mode
    assert p.zeta == pytest.approx(cm.min_damping, abs=1e-9)
    # PDDO-A's slowest poles are a double real observer pole split by rounding: no pair from it
    pa = lc.dominant_pair(an.pddo_loop(load_pddo_all()["pddo-a"]))
    assert pa is None or pa.omega_rad_per_s > 1.0


def test_frictionless_stage_coasts_on_viscous_damping_only():
    """eq. 1 without friction: v(t) = v0 exp(-cn t / M) with zero current."""
    params = StageParams()
    v0 = 2e-3
    for p, slows_more in ((lc.frictionless(params), False), (params, True)):
        stage = FrictionStage(p, T)
        stage.reset_state(0.0)
        stage.velocity_m_per_s = v0
        stage.set_current(0.0)
        for _ in range(250):                                  # 0.1 s
            stage.advance(T)
        expected = v0 * math.exp(-p.cn_eff_n_s_per_m / p.m_eff_kg * 0.1)
        if slows_more:
            assert stage.velocity_m_per_s < 0.5 * expected                 # Coulomb 0.35 N stops it within ~60 ms
        else:
            assert stage.velocity_m_per_s == pytest.approx(expected, rel=1e-4)
