"""tools/report.py and controller/study/claims.py: tables carry our numbers next to the paper's, each claim check gives
the right verdict on numbers built to pass and to fail it, the filtered derivative of
the phase-plane figure is the D(z) of docs/control-laws.md."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from controller.laws.filters import filtered_derivative_series
from controller.study import claims as C
from tools import report as R

CONDS = ("default", "mass_x2", "friction_x4")


def _step(tr, os_, ts, acc):
    return {"tr_s": [tr, tr], "os_pct": [os_, os_], "ts_s": [ts, ts], "accuracy_m": [acc, acc]}


def _sine(max_err, e_rms):
    return {"max_err_m": [max_err, max_err], "e_rms_m": [e_rms, e_rms]}


def passing_results() -> dict:
    """Means built so that every claim C1-C8 holds (the paper's picture)."""
    res: dict = {"positioning": {}, "tracking": {}, "lambda": {"default": {}}}
    for cond in CONDS:
        fr = cond == "friction_x4"
        res["positioning"][cond] = {inp: {
            "ar-cm": _step(0.1, 0.5, 0.7, 10e-9),
            "cm": _step(0.05, 40.0 if cond == "mass_x2" else 5.0, 1.1, 20e-9),
            "pddo-a": _step(0.2, 0.01, 1.8 if fr else 1.0, 10e-9),
            "pddo-b": _step(0.03, 35.0, 1.8 if fr else 0.9, 5e-9),
        } for inp in C.STEPS}
        res["tracking"][cond] = {inp: {
            "ar-cm": _sine(0.80e-6, 0.3e-6), "cm": _sine(1.27e-6, 0.36e-6),
            "pddo-a": _sine(2.3e-6, 1.6e-6), "pddo-b": _sine(0.9e-6, 0.57e-6),
        } for inp in C.SINES}
    lam = res["lambda"]["default"]
    lam[C.LAMBDA_STEP] = {f"ar-cm_n{n}": _step(0.01, 1.0, 0.3, acc) for n, acc in ((1, 150e-9), (2, 50e-9), (3, 8e-9))}
    lam[C.LAMBDA_SINE] = {f"ar-cm_n{n}": _sine(me, me / 4) for n, me in ((1, 8e-6), (2, 6e-6), (3, 4e-6))}
    return res


def _set(res, exp, cond, inp, ctrl, metric, value):
    res[exp][cond][inp][ctrl][metric] = [value, value]


@pytest.mark.parametrize("fn", [f for _, _, f in C.CLAIMS])
def test_every_claim_reproduced_on_the_papers_picture(fn):
    verdict, why = fn(passing_results())
    assert verdict == C.REPRODUCED, why


def test_c1_fails_on_overshoot_accuracy_or_no_settling():
    res = passing_results()
    _set(res, "positioning", "mass_x2", "step_1mm", "ar-cm", "os_pct", 1.5)
    v, why = C.claim_c1(res)
    assert v == C.PARTLY and "OS >= 1 %" in why and "1.5 %" in why
    res = passing_results()
    _set(res, "positioning", "default", "step_5mm", "ar-cm", "ts_s", 1.8)    # the record end: never settled
    assert C.claim_c1(res, {"step_5mm": 1.8})[0] == C.PARTLY
    assert C.claim_c1(res, {"step_5mm": 2.5})[0] == C.REPRODUCED              # settled within a longer record
    for cond in CONDS:
        _set(res, "positioning", cond, "step_1mm", "ar-cm", "accuracy_m", 30e-9)
    v, why = C.claim_c1(res)
    assert v == C.NOT_REPRODUCED and "30 nm" in why


def test_c2_needs_both_less_overshoot_and_shorter_settling():
    res = passing_results()
    _set(res, "positioning", "default", "step_1mm", "ar-cm", "ts_s", 1.2)    # CM 1.1 s
    assert C.claim_c2(res)[0] == C.PARTLY
    for cond in CONDS:
        for inp in C.STEPS:
            _set(res, "positioning", cond, inp, "ar-cm", "os_pct", 50.0)
    assert C.claim_c2(res)[0] == C.NOT_REPRODUCED


def test_c3_mass_robustness():
    res = passing_results()
    _set(res, "positioning", "mass_x2", "step_5mm", "cm", "os_pct", 5.0)
    assert C.claim_c3(res)[0] == C.PARTLY
    _set(res, "positioning", "mass_x2", "step_1mm", "ar-cm", "os_pct", 2.0)
    v, why = C.claim_c3(res)
    assert v == C.NOT_REPRODUCED and "5 %" in why
    # the default-condition overshoot does not enter C3
    res = passing_results()
    _set(res, "positioning", "default", "step_1mm", "cm", "os_pct", 0.0)
    assert C.claim_c3(res)[0] == C.REPRODUCED


def test_c4_one_pddo_b_overshoot_of_20_percent_breaks_every_condition():
    res = passing_results()
    _set(res, "positioning", "friction_x4", "step_1mm", "pddo-b", "os_pct", 20.0)
    v, why = C.claim_c4(res)
    assert v == C.PARTLY and "20 % (<= 30)" in why
    for cond in CONDS:
        for inp in C.STEPS:
            _set(res, "positioning", cond, inp, "pddo-b", "os_pct", 10.0)
    assert C.claim_c4(res)[0] == C.NOT_REPRODUCED


def test_c5_pddo_a_overshoot_and_longest_time_under_friction():
    res = passing_results()
    _set(res, "positioning", "mass_x2", "step_5mm", "pddo-a", "os_pct", 2.0)
    assert C.claim_c5(res)[0] == C.PARTLY
    res = passing_results()
    _set(res, "positioning", "friction_x4", "step_1mm", "pddo-a", "ts_s", 0.5)   # AR-CM 0.7 s is longer
    v, why = C.claim_c5(res)
    assert v == C.PARTLY and "PDDO-A not longest" in why
    # a long PDDO-A time under the default condition does not count for the friction part
    res = passing_results()
    _set(res, "positioning", "default", "step_1mm", "pddo-a", "ts_s", 0.1)
    assert C.claim_c5(res)[0] == C.REPRODUCED


def test_c6_rms_below_pddo_b():
    res = passing_results()
    _set(res, "tracking", "mass_x2", "sine_1mm_0p5hz", "ar-cm", "e_rms_m", 0.6e-6)   # PDDO-B 0.57 um
    v, why = C.claim_c6(res)
    assert v == C.PARTLY and "0.6 vs 0.57 um FAILS" in why


def test_c7_lambda_n3_smallest():
    res = passing_results()
    _set(res, "lambda", "default", C.LAMBDA_SINE, "ar-cm_n1", "max_err_m", 3e-6)
    assert C.claim_c7(res)[0] == C.PARTLY
    _set(res, "lambda", "default", C.LAMBDA_STEP, "ar-cm_n2", "accuracy_m", 5e-9)
    assert C.claim_c7(res)[0] == C.NOT_REPRODUCED
    del res["lambda"]
    assert C.claim_c7(res)[0] == C.NOT_EVALUATED


def test_c8_reduction_percent_is_computed_on_the_default_condition():
    res = passing_results()                     # AR-CM 0.80 um vs CM 1.27 um: 37 %
    v, why = C.claim_c8(res)
    assert v == C.REPRODUCED and "reduction 37 %" in why
    _set(res, "tracking", "default", "sine_50um_1hz", "ar-cm", "max_err_m", 1.2e-6)   # 5.5 %
    v, why = C.claim_c8(res)
    assert v == C.PARTLY and "5.51 %" in why
    _set(res, "tracking", "default", "sine_50um_1hz", "ar-cm", "max_err_m", 1.5e-6)
    assert C.claim_c8(res)[0] == C.NOT_REPRODUCED


def test_fmt_three_significant_figures():
    assert C.fmt(0.0741) == "0.0741" and C.fmt(42.71) == "42.7" and C.fmt(1.799) == "1.8"
    assert C.fmt(2.5e-16) == "2.5e-16" and C.fmt(None) == "-" and C.fmt(float("nan")) == "nan"
    assert R.cell(0.11, 0.074) == "0.11 (0.074)" and R.cell(0.11, None) == "0.11"


def test_filtered_derivative_of_a_ramp_is_its_slope():
    period_s, td_s, v_m_per_s = 400e-6, 1.0 / 220.0, 2.5e-3
    t = np.arange(2000) * period_s
    de = filtered_derivative_series(v_m_per_s * t, period_s, td_s)
    assert de[0] == 0.0                                     # started at rest
    # first-order lag with pole Td / (T + Td): after 0.1 s (22 Td) it is at the slope
    np.testing.assert_allclose(de[t > 0.1], v_m_per_s, rtol=1e-6)
    k = 1
    assert de[k] == pytest.approx(v_m_per_s * period_s / (period_s + td_s))   # y[1] = dv / (T + Td)


# -- the whole report on a tiny synthetic experiment ------------------------------------
PAPER_TOML = """
[positioning.mass_x2.step_1mm]
ar_cm  = { tr = 7.40e-2,  tr_sd = 2.47e-4, os = 6.97e-1, os_sd = 8.52e-2, ts = 7.03e-1, ts_sd = 4.01e-2 }
cm     = { tr = 3.40e-2,  tr_sd = 2.19e-4, os = 4.27e1,  os_sd = 5.65e-2, ts = 1.133,   ts_sd = 7.07e-2 }
[tracking.default.sine_50um_1hz]
ar_cm  = { max_err = 1.132,  e_rms = 3.41e-1 }
cm     = { max_err = 1.274,  e_rms = 3.62e-1 }
[claims]
pddo_b = "PDDO-B overshoots strongly (> 30 %) in every condition"
"""


def _write_experiment(tmp_path):
    out = tmp_path / "exp"
    (out / "traces").mkdir(parents=True)
    period_s = 400e-6
    runs = []
    for cond in ("default", "mass_x2"):
        for exp, inp in (("positioning", "step_1mm"), ("tracking", "sine_50um_1hz")):
            for ctrl in C.CONTROLLERS:
                for rep in (0, 1):
                    runs.append(dict(experiment=exp, condition=cond, input=inp, controller=ctrl, rep=rep, n=0))
    for inp in (C.LAMBDA_STEP, C.LAMBDA_SINE):
        for n in (1, 2, 3):
            for rep in (0, 1):
                runs.append(dict(experiment="lambda", condition="default", input=inp, controller="ar-cm", rep=rep, n=n))
    t = np.arange(500) * period_s
    for r in runs:
        r["run_id"] = f"{r['experiment']}__{r['condition']}__{r['input']}__{r['controller']}" \
                      + (f"_n{r['n']}" if r["n"] else "") + f"__rep{r['rep']}"
        r["trace"] = f"traces/{r['run_id']}.npz"
        if r["input"].startswith("step"):
            xr = np.full_like(t, 1e-3)
            x = 1e-3 * (1 - np.exp(-t / 0.02))
        else:
            xr = 50e-6 * np.sin(2 * np.pi * t)
            x = 50e-6 * np.sin(2 * np.pi * (t - 0.001))
        flags = np.ones(t.size, dtype=np.uint32)
        if r["run_id"] == "positioning__default__step_1mm__cm__rep0":
            flags[100:] = 2 | (6 << 8)                    # following-error fault from t = 0.04 s
        z = {k: np.zeros_like(t) for k in ("i", "u_p1", "u_p2", "integral")}
        np.savez_compressed(out / r["trace"], t=t, xr=xr, x=x, e=xr - x, flags=flags, **z)
    res = passing_results()
    for exp in ("positioning", "tracking"):
        res[exp].pop("friction_x4")
        for cond in res[exp]:
            for inp in list(res[exp][cond]):
                if inp not in ("step_1mm", "sine_50um_1hz"):
                    del res[exp][cond][inp]
    res["positioning"]["mass_x2"]["step_1mm"]["ar-cm"]["tr_s"] = [0.1, 0.12]      # mean 0.11, sd 0.0141
    res["tracking"]["default"]["sine_50um_1hz"]["ar-cm"]["max_err_m"] = [0.81e-6, 0.83e-6]   # 0.82 um
    for r in runs:
        leaf = res[r["experiment"]][r["condition"]][r["input"]][r["controller"] + (f"_n{r['n']}" if r["n"] else "")]
        r["metrics"] = {k: v[r["rep"]] for k, v in leaf.items()}
    design = dict(beta_1_per_s=110.0, td_s=1 / 220.0, n=3, lambda_s=1 / 330.0,
                  nct_e_m=[0.0, 1e-5, 1e-3], nct_de_m_per_s=[0.0, 1e-3, 1e-2])
    meta = dict(created="2026-01-01T00:00:00+00:00", command="nctf experiment --out exp --reps 2",
                design_file="config/design/x.toml", experiment=dict(reps=2, sensor_noise_m=1e-9, period_s=period_s),
                stage=dict(mass_kg=10.5, coulomb_n=0.35), conditions={"default": {}, "mass_x2": {"mass_scale": 2.0}},
                inputs={"step_1mm": {"record_s": 0.2}, "sine_50um_1hz": {"record_s": 0.2, "frequency_hz": 1.0},
                        C.LAMBDA_STEP: {"record_s": 0.2}, C.LAMBDA_SINE: {"record_s": 0.2, "frequency_hz": 1.0}},
                design=design, wall_s=1.5, simulated_s=12.0, jobs=2)
    (out / "results.json").write_text(json.dumps({"meta": meta, "results": res, "runs": runs}))
    return out


def test_write_report_tables_claims_figures(tmp_path):
    out = _write_experiment(tmp_path)
    paper = tmp_path / "paper.toml"
    paper.write_text(PAPER_TOML)
    path = R.write_report(out, paper)
    assert path == out / "report.md" and path.is_file()
    md = path.read_text()
    # positioning, mass x2, 1 mm: ours (paper) for the mean and the sample sd of the reps
    assert "| t_r, s | average | 0.11 (0.074) | 0.05 (0.034) | 0.2 | 0.03 |" in md
    assert "|  | standard deviation | 0.0141 (0.000247) | 0 (0.000219) |" in md
    assert "| OS, % | average | 0.5 (0.697) | 40 (42.7) |" in md
    assert "| accuracy, nm | average | 10 | 20 | 10 | 5 |" in md
    # tracking in um, ours and the paper's side by side
    assert "| sine 50 um, 1 Hz | AR-CM | 0.82 | 1.13 | 0.3 | 0.341 |" in md
    assert "|  | CM | 1.27 | 1.27 | 0.36 | 0.362 |" in md
    # lambda table: accuracy in nm with the paper's figures
    assert "| n = 3 | 8 | < 10 |" in md and "| n = 1 | 150 | > 100 |" in md
    # claims with verdicts, the faulted run listed and flagged in its table
    assert "- **C4** PDDO-B overshoots strongly (> 30 %) in every condition: **reproduced**." in md
    assert "positioning__default__step_1mm__cm__rep0: fault following_error from t = 0.04 s" in md
    assert "**faulted: CM rep 0**" in md
    assert "`nctf experiment --out exp --reps 2`" in md and str(paper) in md
    # figures referenced relative to the report, all written
    for name in ("step-default-step_1mm", "step-mass_x2-step_1mm", "tracking-default-sine_50um_1hz",
                 "phase-default-step_1mm", "lambda"):
        assert f"(figures/{name}.png)" in md
        assert (out / "figures" / f"{name}.png").stat().st_size > 1000
    # the faulted rep-0 CM run is replaced by rep 1 in the figures; the others stay at rep 0
    runs = json.loads((out / "results.json").read_text())["runs"]
    picked = R.pick_traces(out, runs, R.scan_faults(out, runs))
    assert picked[("positioning", "default", "step_1mm", "cm")]["rep"] == 1
    assert picked[("positioning", "default", "step_1mm", "ar-cm")]["rep"] == 0
    assert picked[("lambda", "default", C.LAMBDA_STEP, "ar-cm_n3")]["rep"] == 0


def test_write_report_without_paper_values(tmp_path):
    out = _write_experiment(tmp_path)
    md = R.write_report(out, tmp_path / "missing.toml").read_text()
    assert "paper-results.toml not found" in md
    assert "| t_r, s | average | 0.11 | 0.05 | 0.2 | 0.03 |" in md


def test_standalone_cli(tmp_path, capsys):
    import argparse
    p = argparse.ArgumentParser()
    R.add_arguments(p)
    assert R.run(p.parse_args([str(tmp_path)])) == 2          # no results.json
    out = _write_experiment(tmp_path)
    assert R.run(p.parse_args([str(out), "--paper", str(tmp_path / "none.toml")])) == 0
    assert (out / "report.md").is_file()


def test_claims_tolerate_missing_parts():
    res = copy.deepcopy(passing_results())
    del res["tracking"]
    assert C.claim_c6(res)[0] == C.NOT_EVALUATED
    assert C.claim_c8(res)[0] == C.NOT_EVALUATED
    assert [c[2] for c in C.evaluate_claims(res)][:5] == [C.REPRODUCED] * 5
