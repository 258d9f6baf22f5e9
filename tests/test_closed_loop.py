"""Closed loop on the emulated stage under the virtual clock: the paper's key results as
invariants on recorded traces (one design, the committed one, for every condition)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.laws.design_data import load_design
from controller.laws.pddo import load_pddo_all
from controller.study.experiments import RunSpec, run_closed_loop, run_metrics
from sim_backend.params import StageParams

STAGE = StageParams(sensor_noise_m=1e-9)
DESIGN = load_design("config/design/sim-default.toml")
PDDO = load_pddo_all()


def run(controller, inp="step_1mm", condition="default", rep=0):
    spec = RunSpec("test", condition, inp, controller, rep)
    tr = run_closed_loop(spec, STAGE, DESIGN, PDDO)
    return tr, run_metrics(spec, tr)


@pytest.fixture(scope="module")
def ar_1mm():
    return run("ar-cm")


def test_ar_cm_settles_1mm_within_100nm_and_holds(ar_1mm):
    tr, m = ar_1mm
    e = tr["e"]
    assert m["ts_s"] < 1.0
    after = tr["t"] >= m["ts_s"]
    assert np.all(np.abs(e[after]) < 100e-9)          # holds the band to the end of the record
    assert m["accuracy_m"] < 20e-9                     # ~10 nm class (1 nm noise, 1.24 nm counts)
    assert m["os_pct"] < 0.5


def test_trace_invariants(ar_1mm):
    tr, _ = ar_1mm
    assert np.all(np.abs(tr["i"]) <= 6.0)              # amplifier limit never exceeded
    assert np.all(np.diff(tr["t"]) == pytest.approx(400e-6))
    assert tr["i"][1] > 0                              # positive step -> positive current (sign)
    # the measured position is a whole number of interferometer counts
    counts = tr["x"] / STAGE.sensor_resolution_m
    assert np.allclose(counts, np.round(counts), atol=1e-6)
    # motion only towards the target: x never goes below the start
    assert tr["x"].min() > -50e-9


def test_deterministic_for_a_seed():
    a, _ = run("ar-cm", rep=3)
    b, _ = run("ar-cm", rep=3)
    c, _ = run("ar-cm", rep=4)
    assert np.array_equal(a["x"], b["x"])
    assert not np.array_equal(a["x"], c["x"])


def test_ar_cm_overshoots_less_than_cm_with_double_mass():
    _, ar = run("ar-cm", condition="mass_x2")
    _, cm = run("cm", condition="mass_x2")
    assert cm["os_pct"] > 1.5 * ar["os_pct"]        # the paper: 42.7 % vs 0.7 % (docs/results)
    assert ar["ts_s"] < cm["ts_s"]


def test_pddo_b_overshoots_strongly():
    _, m = run("pddo-b", inp="step_5mm")
    assert m["os_pct"] > 30.0


def test_tracking_ar_cm_rms_below_pddo_b():
    _, ar = run("ar-cm", inp="sine_50um_1hz")
    _, pb = run("pddo-b", inp="sine_50um_1hz")
    assert ar["e_rms_m"] < pb["e_rms_m"]


def test_eight_substeps_are_enough_in_closed_loop():
    """The default 8 sub-steps against 64 on the calibrated (soft) contact: the measured
    traces differ by at most a few interferometer counts."""
    spec = RunSpec("test", "default", "step_1mm", "ar-cm", 0)
    fine = dataclasses.replace(STAGE, sensor_noise_m=0.0, substeps=64)
    coarse = dataclasses.replace(STAGE, sensor_noise_m=0.0)
    a = run_closed_loop(spec, coarse, DESIGN, PDDO)
    b = run_closed_loop(spec, fine, DESIGN, PDDO)
    assert np.max(np.abs(a["x"] - b["x"])) <= 3 * STAGE.sensor_resolution_m   # measured: 2 counts
