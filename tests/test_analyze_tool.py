"""`nctf analyze`: every part writes its data and figure, and the data says what the
linear analysis and the simulation say (the numbers were checked against
tests/test_analysis.py and tests/test_analysis_routes.py)."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from tools import analyze

LAWS = {"cm", "ar-cm n=1", "ar-cm n=2", "ar-cm n=3", "pddo-a", "pddo-b"}


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    d = tmp_path_factory.mktemp("analysis")
    parser = argparse.ArgumentParser()
    analyze.add_arguments(parser)
    assert analyze.run(parser.parse_args(["--out", str(d), "--grid", "40"])) == 0
    return d


def _data(out, name):
    # allow_nan=False when written: a nan would not parse as strict JSON here
    return json.loads((out / name).read_text(), parse_constant=lambda c: pytest.fail(f"{name}: {c}"))["data"]


def test_every_part_writes_data_and_figure(out):
    for f in ("poles.json", "poles.md", "step-responses.png", "stability.json", "stability-chart.png",
              "disturbance.json", "disturbance-response.png", "phase-plane.json", "phase-plane.png",
              "agreement.json", "agreement.md", "agreement.png"):
        assert (out / f).stat().st_size > 0, f


def test_poles_cover_every_law_and_condition_consistently(out):
    rows = _data(out, "poles.json")
    assert {(r["label"], r["condition"]) for r in rows} == {
        (law, c) for law in LAWS for c in ("default", "mass_x2", "friction_x4")}
    for r in rows:
        assert r["stable"] == (r["max_abs_pole"] < 1.0)
        assert max(p["abs"] for p in r["poles"]) == pytest.approx(r["max_abs_pole"])
        assert (r["bandwidth_rad_per_s"] is None) == (not r["stable"])
    by = {(r["label"], r["condition"]): r for r in rows}
    # only CM at mass x2 is linearly unstable
    assert [k for k, r in by.items() if not r["stable"]] == [("cm", "mass_x2")]
    # the AR part damps the pair near the origin; n = 1 damps most (least ringing in the linear loop)
    z = {law: by[(law, "default")]["min_damping"] for law in LAWS}
    assert z["ar-cm n=1"] > z["ar-cm n=2"] > z["ar-cm n=3"] > z["cm"] + 0.1
    # PDDO-A was tuned to AR-CM's bandwidth (section 4): within 5 %; PDDO-B is wider
    bw = {law: by[(law, "default")]["bandwidth_rad_per_s"] for law in LAWS}
    assert bw["pddo-a"] == pytest.approx(bw["ar-cm n=3"], rel=0.05)
    assert bw["pddo-b"] > 1.2 * bw["ar-cm n=3"]
    text = (out / "poles.md").read_text()
    assert "| cm | mass_x2 | **NO** |" in text


def test_stability_boundary_around_the_design_point(out):
    d = _data(out, "stability.json")
    b = d["boundary"]
    zeta0 = d["design_point"]["zeta"]
    cm, ar3 = b["beta_t x1, cm"], b["beta_t x1, ar-cm n=3"]
    assert cm["stable_at_design"] and ar3["stable_at_design"]
    # CM: the design zeta 0.565 is close above the lower branch (found 0.510), AR-CM far (0.356)
    assert 0.45 < cm["min_zeta_at_design_wn_t"] < zeta0
    assert ar3["min_zeta_at_design_wn_t"] < cm["min_zeta_at_design_wn_t"] - 0.1
    assert ar3["max_wn_t_at_design_zeta"] > 2 * cm["max_wn_t_at_design_zeta"] > 2 * d["design_point"]["wn_t"]
    # half the beta puts the CM design point outside; AR-CM stays inside for beta T x0.5 .. x2
    assert not b["beta_t x0.5, cm"]["stable_at_design"]
    assert all(b[f"beta_t x{s}, ar-cm n={n}"]["stable_at_design"] for s in ("0.5", "1", "2") for n in (1, 2, 3))
    grid = d["stable"]["cm"]
    assert len(grid) == len(d["zetas"]) and all(len(row) == len(d["wn_ts"]) for row in grid)


def test_disturbance_ar_cm_removes_the_resonance_at_both_wn(out):
    cases = _data(out, "disturbance.json")["cases"]
    assert set(cases) == {"wn=45.74", "wn=25"}
    for c in cases.values():
        assert c["cm_peak_db"] - c["ar_cm_peak_db"] > 10.0
        assert c["ar_cm_not_above_cm_below_ratio"] > 2.5      # the paper: "same or smaller up to 10"
        assert 0.0 < c["ar_cm_excess_max_db"] < 1.0


def test_phase_plane_ar_cm_overshoots_less(out):
    runs = _data(out, "phase-plane.json")["runs"]
    for h in ("1mm", "5mm"):
        assert runs[f"ar-cm {h}"]["overshoot_pct"] < runs[f"cm {h}"]["overshoot_pct"]
        assert runs[f"ar-cm {h}"]["max_abs_e_last_0p5s_m"] < 20e-9


def test_agreement_linear_prediction_matches_the_frictionless_simulation(out):
    rows = {(r["label"], r["condition"]): r for r in _data(out, "agreement.json")}
    linear_range_m = 8.66e-6
    for key in (("cm", "default"), ("cm", "mass_x2"), ("ar-cm n=3", "mass_x2"), ("ar-cm n=2", "mass_x2")):
        r = rows[key]
        p, m = r["predicted"], r["runs"]["1um frictionless"]["measured"]
        assert m is not None and m["n_half_cycles"] >= 10, key
        assert m["sigma_1_per_s"] == pytest.approx(p["sigma_1_per_s"], rel=0.03, abs=0.1), key
        assert m["omega_rad_per_s"] == pytest.approx(p["omega_rad_per_s"], rel=0.02), key
    # the unstable loop: after a 1 mm step it oscillates out of the NCT's linear range and stays there
    cm2 = rows[("cm", "mass_x2")]["runs"]
    assert cm2["1mm frictionless"]["last_1s"]["max_abs_e_m"] > linear_range_m
    # ... as a limit cycle slower than the linear pair (found 49 vs 67 rad/s): outside the linear range the
    # NCT is flatter than beta, so the effective loop gain is lower
    assert 0.5 * 67.1 < cm2["1mm frictionless"]["last_1s"]["omega_rad_per_s"] < 67.1
    # the nearly unstable one rings for seconds without friction; the stable AR-CM does not
    assert rows[("cm", "default")]["runs"]["1mm frictionless"]["measured"]["n_half_cycles"] >= 20
    assert rows[("ar-cm n=3", "default")]["runs"]["1mm frictionless"]["last_1s"]["max_abs_e_m"] < 5e-9
    # with the friction contact every loop is quiet after 2 s: friction damps what the linear loop would not
    for r in rows.values():
        assert r["runs"]["1mm friction"]["last_1s"]["max_abs_e_m"] < 20e-9, r["label"]
    assert math.isfinite(rows[("cm", "default")]["predicted"]["sigma_1_per_s"])
