"""The performance indexes of section 4 on synthetic traces with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.study.metrics import sine_metrics, step_metrics

T = 400e-6


def test_first_order_step_rise_and_settling():
    tau, h = 0.05, 1e-3
    t = np.arange(0, 1.8, T)
    x = h * (1 - np.exp(-t / tau))
    m = step_metrics(t, np.full_like(t, h), x, 0.0, 0.0, h)
    assert m["tr_s"] == pytest.approx(tau * math.log(9.0), rel=1e-3)     # 10 % -> 90 %
    assert m["os_pct"] == 0.0
    assert m["ts_s"] == pytest.approx(tau * math.log(h / 100e-9), abs=T)  # |e| < 100 nm from then on
    assert m["accuracy_m"] < 1e-12


def test_second_order_overshoot():
    zeta, wn, h = 0.4, 60.0, 5e-3
    t = np.arange(0, 1.8, T)
    wd = wn * math.sqrt(1 - zeta**2)
    x = h * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)))
    m = step_metrics(t, np.full_like(t, h), x, 0.0, 0.0, h)
    assert m["os_pct"] == pytest.approx(100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), rel=1e-3)


def test_negative_step_and_offset_start():
    tau, start, h = 0.02, 2e-3, -1e-3
    t = np.arange(0, 1.0, T)
    x = start + h * (1 - np.exp(-t / tau))
    m = step_metrics(t, np.full_like(t, start + h), x, 0.0, start, start + h)
    assert m["tr_s"] == pytest.approx(tau * math.log(9.0), rel=1e-3)
    assert m["os_pct"] == 0.0


def test_never_settled_reports_record_length():
    t = np.arange(0, 1.8, T)
    x = 1e-3 * (1 - np.exp(-t / 0.05)) + 300e-9 * np.sin(2 * np.pi * 20 * t)   # residual vibration
    m = step_metrics(t, np.full_like(t, 1e-3), x, 0.0, 0.0, 1e-3)
    assert m["ts_s"] > t[-1] - 0.5 / 20     # leaves the band until the last half-cycle
    assert m["accuracy_m"] == pytest.approx(300e-9, rel=0.02)


def test_sine_metrics_skip_first_period():
    f, a_err = 1.0, 2e-6
    t = np.arange(0, 3.0, T)
    xr = 50e-6 * np.sin(2 * np.pi * f * t)
    e = a_err * np.sin(2 * np.pi * 3 * f * t)
    e[t < 1.0] += 1e-3               # a big transient in the first period must be ignored
    m = sine_metrics(t, xr, xr - e, f)
    assert m["max_err_m"] == pytest.approx(a_err, rel=1e-3)
    assert m["e_rms_m"] == pytest.approx(a_err / math.sqrt(2), rel=1e-3)


def test_sine_metrics_need_two_periods():
    t = np.arange(0, 1.5, T)
    with pytest.raises(ValueError):
        sine_metrics(t, t * 0, t * 0, 1.0)
