"""`nctf report --out DIR`: one document to read beside the paper. It gathers the
experiment results (`nctf experiment`, Tables 3-7, Figs. 3b/3c, 5-8) and the linear
analysis (`nctf analyze`, section 3.3-3.4, Figs. 4a-4c) into DIR/report.md and
DIR/report.html with the figures in DIR/figures/: every table and figure of the paper
the project reproduces, the paper's numbers beside ours, a sentence on each difference,
and what the analysis says about the paper's parameter choices."""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import sys
import tomllib
from pathlib import Path

from config import directory as bundled_config_dir
from controller.study import analysis_data
from controller.study import claims as C
from tools import analyze
from tools import report as xr   # the experiment tables and figure helpers

REPO = Path(__file__).resolve().parents[1]
DEFAULT_RESULTS = REPO / "docs" / "results"
DEFAULT_DESIGN = bundled_config_dir() / "design" / "sim-default.toml"
DESIGN_FIGURE = REPO / "docs" / "figures" / "design-nct.png"
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output directory (report.md, report.html, figures/)")
    p.add_argument("--results", type=Path, default=None,
                   help="`nctf experiment` output directory (default: the committed docs/results in a checkout; "
                        "installed, or with --run-experiment: run the experiment into OUT/results)")
    p.add_argument("--run-experiment", action="store_true",
                   help="run `nctf experiment` into OUT/results even where committed results exist")
    p.add_argument("--reps", type=int, default=None, help="repetitions when the experiment is run (default 5)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes when the experiment is run")
    p.add_argument("--analysis", type=Path, default=None,
                   help="`nctf analyze` output directory (default: run the analysis into OUT/analysis)")
    p.add_argument("--design", type=Path, default=None, help="NCTF design TOML (default: the committed design)")
    p.add_argument("--paper", type=Path, default=None, help="paper-results.toml (default: the bundled controller/data/paper-results.toml)")


# -- helpers ---------------------------------------------------------------------------------------
def _g(v, spec: str = ".3g") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _load(path: Path) -> dict:
    return json.loads(path.read_text())["data"]


def _copy_figure(src: Path, figdir: Path, name: str | None = None) -> str | None:
    """Copy a PNG into DIR/figures/; the relative link, or None if it does not exist."""
    if not src.is_file():
        return None
    dst = figdir / (name or src.name)
    if src.resolve() != dst.resolve():
        shutil.copyfile(src, dst)
    return f"figures/{dst.name}"


def _fig(lines: list[str], caption: str, rel: str | None) -> None:
    lines += [f"![{caption}]({rel})", ""] if rel else [f"*({caption}: figure not available)*", ""]


def identified_plant(design_path: Path) -> dict:
    """K, alpha and friction identified by `nctf design`, from the header it writes."""
    head = design_path.read_text().split("[design]")[0] if design_path.is_file() else ""
    m = re.search(r"identified K = ([\d.eE+-]+) m/s\^2/A, alpha = ([\d.eE+-]+) 1/s, friction = ([\d.eE+-]+) m/s\^2", head)
    if not m:
        return {}
    return {"k": float(m.group(1)), "alpha": float(m.group(2)), "friction_accel": float(m.group(3))}


# -- sections --------------------------------------------------------------------------------------
def section_summary(results: dict, record_s: dict, poles: list[dict], agr: list[dict]) -> list[str]:
    verdicts = [(cid, text, v) for cid, text, v, _ in C.evaluate_claims(results, record_s)]
    by = {(r["label"], r["condition"]): r for r in poles}
    ag = [r for r in agr if r["runs"]["1um frictionless"]["measured"] is not None and r["predicted"] is not None]
    ok = sum(1 for r in ag if _agrees_row(r))
    cm2_off = next(r for r in agr if r["label"] == "cm" and r["condition"] == "mass_x2")["runs"]["1mm frictionless"]
    lines = ["## Summary", "",
             "The paper's findings on the emulated stage (details in \"The paper's claims, checked\"):", ""]
    lines += [f"- **{cid}** {text}: **{v}**" for cid, text, v in verdicts]
    lines += ["", "The linear analysis (sections 3.3-3.4):", "",
              f"- CM NCTF at the paper's design point is stable but barely damped (least zeta "
              f"{by[('cm', 'default')]['min_damping']:.3f}) and unstable with the mass doubled; AR-CM (n = 3) is "
              f"stable in every condition (least zeta {by[('ar-cm n=3', 'default')]['min_damping']:.3f}, mass x2 "
              f"{by[('ar-cm n=3', 'mass_x2')]['min_damping']:.3f}).",
              f"- Near the origin with friction off, the simulation rings down or grows at the rate of the "
              f"predicted dominant pole pair: {ok} of the {len(ag)} loops that ring long enough to measure agree "
              "within 10 % in decay rate and 3 % in frequency; the unstable CM loop grows into a limit cycle.",
              "- The friction contact damps what the linear loop does not, near the origin. CM's large overshoot at "
              f"mass x2 (the paper's 42.7 %) is still not reproduced: without friction it is {cm2_off['overshoot_pct']:.1f} % "
              f"followed by a {cm2_off['last_1s']['max_abs_e_m'] * 1e6:.0f} um limit cycle, so the paper's overshoot "
              "needs more than the linear instability.", ""]
    return lines


def _agrees_row(r: dict) -> bool:
    return bool(analysis_data.agrees(r["predicted"], r["runs"]["1um frictionless"]["measured"]))


def section_tables_1_2(design, ident: dict, pddo: dict) -> list[str]:
    from sim_backend.params import StageParams
    st = StageParams()
    t1, t2 = C.paper_tables()
    si = t2["gain_per_unit_input"] / (st.force_constant_n_per_a / st.mass_kg)   # paper's unit -> A (Table 2 in SI)
    k_nom = st.force_constant_n_per_a / st.mass_kg
    lines = ["## Table 1: the stage model", "",
             "Paper's Table 1 against the emulated stage's parameters (`sim_backend/params.py`) and what the "
             "design procedure identified from its open-loop experiment on that stage (`nctf design`).", ""]
    rows = [["table mass M, kg", f"{t1['mass_kg']:g}", _g(st.mass_kg), "-"],
            ["force constant Kf, N/A", f"{t1['force_constant_n_per_a']:g}", _g(st.force_constant_n_per_a), "-"],
            ["Kf/M (K), m/s^2/A", _g(k_nom, ".4f"), _g(k_nom, ".4f"), _g(ident.get("k"), ".4f")],
            ["damping cn, N s/m (the paper prints N/m)", f"{t1['viscous_n_s_per_m']:g}", _g(st.viscous_n_s_per_m), "-"],
            ["alpha = cn/M, 1/s", _g(t1["viscous_n_s_per_m"] / t1["mass_kg"], ".4f"), _g(st.viscous_n_s_per_m / st.mass_kg, ".4f"),
             _g(ident.get("alpha"), ".4f")],
            ["maximum friction force Ffmax, N", f"{t1['coulomb_n']:g}", f"{_g(st.coulomb_n)} (Coulomb), {_g(st.static_n)} (static)",
             _g(ident["friction_accel"] * st.mass_kg, ".3f") if ident else "-"]]
    lines += xr.md_table(["parameter", "paper", "emulated stage", "identified by the design procedure"], rows)
    err = lambda a, b: abs(a / b - 1.0) * 100.0  # noqa: E731
    ident_s = (f"the identification recovers K within {err(ident['k'], k_nom):.2f} %, alpha within "
               f"{err(ident['alpha'], st.viscous_n_s_per_m / st.mass_kg):.2f} % and the Coulomb level within "
               f"{err(ident['friction_accel'] * st.mass_kg, st.coulomb_n):.1f} %" if ident else
               "the design file does not record what was identified")
    lines += [f"Difference: none in the linear part. The friction model (LuGre: static {st.static_n:g} N, Stribeck "
              f"velocity {st.stribeck_velocity_m_per_s * 1e3:g} mm/s, bristle stiffness "
              f"{st.bristle_stiffness_n_per_m:.0e} N/m and damping {st.bristle_damping_n_s_per_m:g} N s/m) is not in "
              f"the paper and was calibrated once (`docs/emulated-stage.md`); {ident_s}.", ""]
    lines += ["## Table 2: controller parameters", "",
              f"The paper's Table 2 is in its own units (K = {t2['gain_per_unit_input']:g} per unit input); ours are "
              f"SI with the current command in A. The factor between them is {si:.1f} (`docs/control-laws.md`), which keeps "
              "the loop dynamics identical.", ""]
    ar = t2["ar_cm"]
    rows = [["CM / AR-CM NCTF", "beta, 1/s", f"{ar['beta']:g}", _g(design.beta_1_per_s)],
            ["AR-CM NCTF", "lambda, s", f"{ar['lambda']:g}", f"{design.lambda_s:.5f} (1/(n beta), n = {design.n})"],
            ["CM / AR-CM NCTF", "Kp", f"{ar['kp']:g}", f"{design.kp_a_s_per_m:.2f} A s/m (= {design.kp_a_s_per_m / si:.4f})"],
            ["CM / AR-CM NCTF", "Ki", f"{ar['ki']:g}", f"{design.ki_a_per_m:.1f} A/m (= {design.ki_a_per_m / si:.3f})"]]
    for name in ("pddo-a", "pddo-b"):
        p = pddo[name]
        pk = t2[name.replace("-", "_")]
        rows += [[name.upper(), "Kp", f"{pk['kp']:g}", f"{p.kp_a_per_m:.0f} A/m (= {p.kp_a_per_m / si:.2f})"],
                 [name.upper(), "Kd", f"{pk['kd']:g}", f"{p.kd_a_s_per_m:.1f} A s/m (= {p.kd_a_s_per_m / si:.3f})"],
                 [name.upper(), "observer poles", "-0.1, -0.11 (ambiguous)",
                  f"-10, -11 rad/s (bandwidth {p.observer_bandwidth_rad_per_s:.2f} rad/s)"]]
    lines += xr.md_table(["controller", "parameter", "paper", "ours"], rows)
    lines += [f"Difference: Kp and Ki come from the identified K = {design.gain_m_per_s2_per_a:.4f} (zeta = "
              f"{design.zeta:g}, wn = {design.wn_rad_per_s:g} rad/s), so they differ from the conversion of the "
              "paper's numbers by the identification error only (< 0.1 %). lambda = 1/(3 beta) = 3.03 ms against the "
              "printed 0.003 s. The observer poles' units are not given; -10 and -11 rad/s is our reading "
              "(`docs/control-laws.md`), and the analysis below shows the DOB loop stable with it.", ""]
    return lines


def section_design(design, figdir: Path, figure: Path) -> list[str]:
    lines = ["## Fig. 3a: the NCT and the delta-block (section 3.2, steps I-III)", "",
             f"Measured on the emulated stage by `nctf design`: the NCT's line part ends at e_L = "
             f"{design.nct_e_m[1] * 1e6:.2f} um (slope beta = {design.beta_1_per_s:g} 1/s). Difference: the paper "
             "shows the curve without numbers, so only its shape can be compared (a line near the origin, then "
             "the open-loop deceleration curve).", ""]
    _fig(lines, "NCT and delta-block from the open-loop experiment (Fig. 3a)", _copy_figure(figure, figdir))
    return lines


def section_lambda(results: dict, poles: list[dict], figdir: Path, results_dir: Path) -> list[str]:
    z = {r["n"]: r["min_damping"] for r in poles if r["law"] == "ar-cm" and r["condition"] == "default"}
    z2 = {r["n"]: r["min_damping"] for r in poles if r["law"] == "ar-cm" and r["condition"] == "mass_x2"}
    lines = ["## Figs. 3b/3c: the choice of lambda (section 3.2, step IV)", "",
             "AR-CM, default condition, averages over the reps; paper values read from section 3.2's text.", ""]
    lines += xr.lambda_table(results)
    lines += [f"Difference: the paper finds the residual vibration falling from > 100 nm (n = 1) to < 10 nm (n = 3); "
              f"ours stays at 4-5 nm for every n, and the 1 mm / 1 Hz tracking error is smallest for n = 1, not 3. "
              f"The linear analysis agrees with our simulation, not with the paper: the least damping of the loop is "
              f"{z.get(1, float('nan')):.3f} / {z.get(2, float('nan')):.3f} / {z.get(3, float('nan')):.3f} for "
              f"n = 1 / 2 / 3 (mass x2: {z2.get(1, float('nan')):.3f} / {z2.get(2, float('nan')):.3f} / "
              f"{z2.get(3, float('nan')):.3f}), so a larger lambda only adds damping on a rigid stage. What makes "
              "n = 3 best on the paper's stage must be what the emulated stage leaves out (structural modes, "
              "sensor noise that the lambda e'' term amplifies).", ""]
    _fig(lines, "lambda selection: 0.1 mm step and 1 mm / 1 Hz tracking (Figs. 3b/3c)",
         _copy_figure(results_dir / "figures" / "lambda.png", figdir, "results-lambda.png"))
    return lines


def section_stability(stab: dict, poles: list[dict], figdir: Path, an_dir: Path) -> list[str]:
    b = stab["boundary"]
    d = stab["design_point"]
    lines = ["## Section 3.3: stability of the linearised loops", "",
             f"Eq. 3 with the NCT, delta- and lambda-blocks linearised at the origin (delta = beta, Td = 1/(2 beta)), "
             f"the ZOH plant Kfm/(s(s+alpha)) and one period of computation delay. The chart is for beta T = "
             f"{stab['beta_t']:.4f}; the design point is zeta = {d['zeta']:g}, wn T = {d['wn_t']:.4f}. Difference: "
             "the paper shows no chart of its own (it refers to [22]); its eq. 3 prints Gp without the alpha "
             "factors, which we restored (`docs/design-corrections.md`).", ""]
    _fig(lines, "Stability chart in the (zeta, wn T) plane", _copy_figure(an_dir / "stability-chart.png", figdir))
    rows = []
    for key, v in b.items():
        rows.append([key, "yes" if v["stable_at_design"] else "**NO**", _g(v["min_zeta_at_design_wn_t"], ".3f"),
                     _g(v["max_wn_t_at_design_zeta"], ".4f")])
    lines += ["The boundary through the design point (bisection on the pole radius):", ""]
    lines += xr.md_table(["beta T, law", "design point stable", f"least stable zeta at wn T = {d['wn_t']:.4f}",
                           f"largest stable wn T at zeta = {d['zeta']:g}"], rows)
    lines += ["Closed-loop poles, bandwidth and margins of every controller and condition (all poles in "
              "`analysis/poles.md`, data in `analysis/poles.json`):", ""]
    rows = []
    for r in poles:
        rows.append([r["label"], r["condition"], "yes" if r["stable"] else "**NO**", f"{r['max_abs_pole']:.5f}",
                     f"{r['min_damping']:.3f}", analyze.dominant_text(r),
                     _g(r["bandwidth_rad_per_s"], ".1f"), _g(r["peak_gain_db"], "+.1f"),
                     _g(r["phase_margin_deg"], ".1f")])
    lines += xr.md_table(["law", "condition", "stable", "max abs(z)", "least zeta", "dominant pair wn rad/s, zeta",
                           "-3 dB bandwidth rad/s", "peak abs(T) dB", "PM deg"], rows)
    _fig(lines, "Step responses of the linear loops", _copy_figure(an_dir / "step-responses.png", figdir))
    return lines


def section_agreement(agr: list[dict], figdir: Path, an_dir: Path, linear_range_m: float) -> list[str]:
    by = {(r["label"], r["condition"]): r for r in agr}
    cm2 = by.get(("cm", "mass_x2"), {}).get("runs", {})
    cm1 = by.get(("cm", "default"), {})
    lines = ["## The linear analysis against the nonlinear simulation", "",
             "Where they must agree: near the origin, inside the NCT's linear range, with friction switched off (the "
             "linearisation has no Coulomb or pre-sliding friction). The dominant pole pair z = exp((sigma +- jw) T) "
             "is compared with the decay (sigma < 0) or growth of successive half-cycles of the simulated error "
             "after a step (`controller/study/linear_check.py`).", ""]
    text = (an_dir / "agreement.md").read_text().split("\n\n", 2)
    lines += [text[2] if len(text) > 2 else "", ""]
    if cm1 and cm2:
        p = cm1["predicted"]
        lines += [
            f"What it shows: the analysis calls CM nearly unstable at the default mass (sigma = "
            f"{p['sigma_1_per_s']:+.2f} 1/s at {p['omega_rad_per_s']:.0f} rad/s) and unstable at mass x2; without "
            f"friction the simulated CM loop rings for seconds at the predicted rate and, at mass x2, grows out of "
            f"the linear range ({linear_range_m * 1e6:.2f} um) into a limit cycle of "
            f"{cm2['1mm frictionless']['last_1s']['max_abs_e_m'] * 1e6:.0f} um at "
            f"{_g(cm2['1mm frictionless']['last_1s']['omega_rad_per_s'], '.0f')} rad/s (slower than the linear pair: "
            f"beyond e_L the NCT is flatter than beta). With the friction contact the same loop is quiet within "
            f"{cm2['1mm friction']['last_1s']['max_abs_e_m'] * 1e9:.1f} nm: the pre-sliding friction adds the damping "
            "the linear loop lacks.", "",
            f"What it does not explain: even without friction, CM at mass x2 overshoots a 1 mm step by only "
            f"{cm2['1mm frictionless']['overshoot_pct']:.1f} % (with friction {cm2['1mm friction']['overshoot_pct']:.1f} %) "
            "before it settles into the limit cycle, against the paper's 42.7 %. The linear instability is a small-"
            "signal one; the paper's overshoot is a large-signal effect (how CM meets the NCT), and there the "
            "emulated stage, with the NCT measured on it, behaves better than the paper's stage did. Claim C3 stays "
            "not reproduced; friction is one reason, not the whole one.", ""]
    _fig(lines, "Error near the origin after a 1 mm step, friction off and on, with the linear prediction",
         _copy_figure(an_dir / "agreement.png", figdir))
    return lines


def section_fig4(dist: dict, phase: dict, stab_boundary: dict, figdir: Path, an_dir: Path) -> list[str]:
    runs = phase["runs"]
    lines = ["## Figs. 4a/4b: phase plane (section 3.4)", "",
             "Simulated 1 mm and 5 mm steps of CM and AR-CM on the default emulated stage (no noise), e' by the "
             "law's D(z), with the NCT and a magnified view at the origin.", ""]
    _fig(lines, "Phase plane of CM and AR-CM NCTF (Figs. 4a/4b)", _copy_figure(an_dir / "phase-plane.png", figdir))
    lines += [f"As in the paper, CM reaches the NCT before decelerating and overshoots it, AR-CM follows it to the "
              f"origin. Difference: the paper shows the overshoot; here it is small for both (CM "
              f"{runs['cm 1mm']['overshoot_pct']:.2g} % / {runs['cm 5mm']['overshoot_pct']:.2g} %, AR-CM "
              f"{runs['ar-cm 1mm']['overshoot_pct']:.2g} % / {runs['ar-cm 5mm']['overshoot_pct']:.2g} % on 1 / 5 mm), "
              f"because the friction contact damps CM's lightly damped pair (section above); without friction CM "
              f"overshoots {runs['cm 1mm frictionless']['overshoot_pct']:.2g} % / "
              f"{runs['cm 5mm frictionless']['overshoot_pct']:.2g} % and AR-CM "
              f"{runs['ar-cm 1mm frictionless']['overshoot_pct']:.2g} % / "
              f"{runs['ar-cm 5mm frictionless']['overshoot_pct']:.2g} %. The paper's text gives wn T = 0.183 for "
              "this figure; we read it as 0.0183, the value Table 2's gains imply" + (
                  " (0.183 is outside the stable region of every loop at zeta = 0.565)."
                  if not any(v.get("stable_at_printed_wn_t_0p183", True) for v in stab_boundary.values()) else "."), ""]
    lines += ["## Fig. 4c: disturbance response (section 3.4)", "",
              "|X/F| from a force at the plant input to the displacement, linear NCT, against w/wn.", ""]
    _fig(lines, "Disturbance force to displacement (Fig. 4c)", _copy_figure(an_dir / "disturbance-response.png", figdir))
    rows = [[f"{c['wn_rad_per_s']:g}", f"{c['cm_peak_db']:.1f}", f"{c['ar_cm_peak_db']:.1f}",
             _g(c["ar_cm_not_above_cm_below_ratio"], ".2f"), f"{c['ar_cm_excess_max_db']:+.2f} at {c['ar_cm_excess_at_ratio']:.2f}"]
            for c in dist["cases"].values()]
    lines += xr.md_table(["wn, rad/s", "CM peak, dB re 1 m/N", "AR-CM peak, dB", "AR-CM <= CM for w/wn below",
                           "largest AR-CM excess, dB at w/wn"], rows)
    lines += ["Difference: the paper says AR-CM is \"the same or smaller\" than CM up to w/wn = 10 (with wn = 25 "
              "rad/s, its caption); ours is smaller up to w/wn of about 3-5 and then larger by under 1 dB up to 10, "
              "which a plot on the paper's scale would not show. The resonance peak that AR-CM removes (10-15 dB) "
              "is the finding, and it is reproduced.", ""]
    return lines


def section_choices(design, stab: dict, poles: list[dict], pddo: dict) -> list[str]:
    b = stab["boundary"]
    by = {(r["label"], r["condition"]): r for r in poles}
    cm, ar = b["beta_t x1, cm"], b[f"beta_t x1, ar-cm n={design.n}"]
    bw = {k: by[(k, "default")]["bandwidth_rad_per_s"] for k in ("ar-cm n=3", "pddo-a", "pddo-b")}
    pk = {k: by[(k, "default")]["peak_gain_db"] for k in ("ar-cm n=3", "pddo-a", "pddo-b")}
    wnt = stab["design_point"]["wn_t"]
    z = {n: by[(f"ar-cm n={n}", "default")]["min_damping"] for n in (1, 2, 3)}
    lines = ["## What the analysis says about the paper's choices", "",
             f"- **beta = {design.beta_1_per_s:g} 1/s** (beta T = {stab['beta_t']:.3f}): the paper says beta T "
             f"matters much less than zeta and wn T. For AR-CM that holds: its least stable zeta at the design wn T "
             f"moves only from {b['beta_t x0.5, ar-cm n=3']['min_zeta_at_design_wn_t']:.2f} to "
             f"{b['beta_t x2, ar-cm n=3']['min_zeta_at_design_wn_t']:.2f} for beta halved or doubled. For CM it "
             f"does not: with beta halved the CM design point leaves the stable region "
             f"(least stable zeta {b['beta_t x0.5, cm']['min_zeta_at_design_wn_t']:.3f} > {design.zeta:g}).",
             f"- **zeta = {design.zeta:g}, wn T = {wnt:.4f}**: both loops are stable, but CM only just: its least "
             f"stable zeta at this wn T is {cm['min_zeta_at_design_wn_t']:.3f} (margin "
             f"{design.zeta - cm['min_zeta_at_design_wn_t']:.3f}) and its dominant pair has damping "
             f"{by[('cm', 'default')]['min_damping']:.3f}; the largest stable wn T at this zeta is "
             f"{_g(cm['max_wn_t_at_design_zeta'], '.4f')} for CM and {_g(ar['max_wn_t_at_design_zeta'], '.4f')} for "
             f"AR-CM. AR-CM moves the lower boundary down to zeta = {ar['min_zeta_at_design_wn_t']:.3f}: the AR "
             "part is what makes the paper's zeta a comfortable choice. At mass x2 (Kfm halved, same gains) CM is "
             f"unstable (max abs(z) = {by[('cm', 'mass_x2')]['max_abs_pole']:.5f}) and AR-CM stable with least "
             f"damping {by[('ar-cm n=3', 'mass_x2')]['min_damping']:.3f}: the linear analysis predicts the paper's "
             "mass-robustness finding (Table 3).",
             f"- **n = 3** (lambda = 1/(3 beta)): the linear loop is damped least by n = 3 "
             f"({z[1]:.3f} / {z[2]:.3f} / {z[3]:.3f} for n = 1 / 2 / 3) and has the narrowest bandwidth; the "
             "analysis does not favour it. The paper chose it by residual vibration on the real stage, which the "
             "linear model (and our emulated stage) cannot see (section Figs. 3b/3c above).",
             f"- **PDDO gains**: the paper designs both PDDO loops to AR-CM's bandwidth. PDDO-A does have it "
             f"({bw['pddo-a']:.0f} rad/s against AR-CM's {bw['ar-cm n=3']:.0f} rad/s). PDDO-B, which the paper says "
             f"has \"exactly the same frequency response\" as AR-CM, does not: {bw['pddo-b']:.0f} rad/s and a "
             f"{pk['pddo-b']:+.1f} dB resonance against AR-CM's {pk['ar-cm n=3']:+.1f} dB. With the -10/-11 rad/s "
             "observer both DOB loops are stable in every condition with phase margin >= "
             f"{min(r['phase_margin_deg'] for r in poles if r['law'].startswith('pddo')):.0f} deg.", ""]
    return lines


def section_experiments(results: dict, paper: dict | None, results_dir: Path, figdir: Path,
                        record_s: dict, agr: list[dict]) -> list[str]:
    lines = ["## Tables 3, 4: positioning (section 4.1)", "",
             "Each cell: ours (paper). The paper prints no positioning table for the default condition.", ""]
    lines += xr.positioning_tables(results, paper)
    lines += position_differences(results, paper, agr)
    for cond in C.CONDITIONS:
        for inp in C.STEPS:
            _fig(lines, f"Step responses, {C.tag(cond, inp)} (Figs. 5/6)",
                 _copy_figure(results_dir / "figures" / f"step-{cond}-{inp}.png", figdir, f"results-step-{cond}-{inp}.png"))
    lines += ["## Tables 5-7: tracking (section 4.2)", ""]
    lines += xr.tracking_tables(results, paper)
    lines += tracking_differences(results, paper)
    for cond in C.CONDITIONS:
        for inp in C.SINES:
            _fig(lines, f"Tracking error, {C.tag(cond, inp)} (Figs. 7/8)",
                 _copy_figure(results_dir / "figures" / f"tracking-{cond}-{inp}.png", figdir,
                              f"results-tracking-{cond}-{inp}.png"))
    lines += section_moves(REPO / "docs" / "benchmarks" / "tracking.json")
    lines += ["## The paper's claims, checked", "",
              "On our means over the reps. A claim over several conditions or inputs is **partly** when it holds "
              "in some of them only.", ""]
    for cid, text, verdict, why in C.evaluate_claims(results, record_s):
        lines.append(f"- **{cid}** {text}: **{verdict}**. {why}")
    return lines + [""]


def section_moves(path: Path) -> list[str]:
    """Beyond the paper: `nctf bench tracking`'s moves and sines with and without the
    feedforward, from the committed figures (docs/benchmarks/tracking.json)."""
    if not path.is_file():
        return []
    from tools import bench_tracking as bt
    doc = json.loads(path.read_text())
    res = doc["results"]
    laws = tuple(c for c in bt.LAWS if c in res["default"][next(iter(bt.MOVES))])
    return ["## Moves and sines with feedforward (beyond the paper)", "",
            f"`{doc.get('command', 'nctf bench tracking')}` ({doc.get('reps')} noise seeds, 1 nm noise, the committed "
            "design): each law without and with the feedforward from the reference (`controller/laws/feedforward.py`: "
            "eq. 1 along xr, xr', xr'' with the K and alpha of the design and the LuGre friction identified from the "
            "same open-loop record), in the same run. The paper has no moves and no feedforward; its AR-CM "
            "figures at the default condition are 1.26 / 0.225 um (1 mm / 0.5 Hz) and 1.13 / 0.341 um "
            "(50 um / 1 Hz), max / e_rms.", ""] + bt.table(res, laws) + ["",
            "Which part of the robustness is whose: the feedforward knows only the nominal plant, so under mass x2 "
            "and friction x4 what it does not predict is left to the feedback law; the steps (feedforward 0) show "
            "the NCTF law's own robustness unchanged, the moves and sines show the feedforward removing the "
            "nominal part of the inertia and friction (docs/benchmarks.md).", ""]


def _ratio_range(results, paper, exp, cond, inputs, ctrls, metric, pkey, scale=1.0) -> tuple[float, float] | None:
    rs = []
    for inp in inputs:
        for c in ctrls:
            ours = C.mean(results, exp, cond, inp, c, metric)
            theirs = C.paper_value(paper, exp, cond, inp, c, pkey)
            if ours is not None and theirs:
                rs.append(ours * scale / theirs)
    return (min(rs), max(rs)) if rs else None


def position_differences(results: dict, paper: dict | None, agr: list[dict]) -> list[str]:
    if paper is None:
        return ["(No paper values: no differences to state.)", ""]
    cm2_off = next(r for r in agr if r["label"] == "cm" and r["condition"] == "mass_x2")["runs"]["1mm frictionless"]
    m = lambda cond, inp, c, k: C.mean_nan(results, "positioning", cond, inp, c, k)  # noqa: E731
    nctf = ("ar-cm", "cm")
    r_tr = _ratio_range(results, paper, "positioning", "mass_x2", C.STEPS, ("ar-cm",), "tr_s", "tr")
    r_tf = _ratio_range(results, paper, "positioning", "friction_x4", C.STEPS, ("ar-cm",), "tr_s", "tr")
    os_ar = [(m(c, i, "ar-cm", "os_pct"), c, i) for c in ("mass_x2", "friction_x4") for i in C.STEPS]
    os_ar_paper = max(C.paper_value(paper, "positioning", c, i, "ar-cm", "os") or 0.0 for _, c, i in os_ar)
    worst = max(os_ar)
    pb = [C.paper_value(paper, "positioning", c, i, "pddo-b", "os") for c in ("mass_x2", "friction_x4") for i in C.STEPS]
    ts_r = [m(c, i, k, "ts_s") / C.paper_value(paper, "positioning", c, i, k, "ts")
            for c in ("mass_x2", "friction_x4") for i in C.STEPS for k in nctf
            if C.paper_value(paper, "positioning", c, i, k, "ts")]
    lines = ["Differences, sentence by sentence:", "",
             f"- **Rise time**: our AR-CM rise times are {r_tr[0]:.1f}-{r_tr[1]:.1f}x the paper's at mass x2 "
             f"and {r_tf[0]:.1f}-{r_tf[1]:.1f}x under friction x4: the NCT measured on our 0.35 N Coulomb stage is "
             "slower than the paper's. Our CM rises as slowly as AR-CM (the paper's CM rises up to 2x faster than "
             "its AR-CM, with its large overshoot)."
             if r_tr and r_tf else "- Rise time: no paper values.",
             f"- **CM overshoot at mass x2**: {m('mass_x2', 'step_1mm', 'cm', 'os_pct'):.2g} % / "
             f"{m('mass_x2', 'step_5mm', 'cm', 'os_pct'):.2g} % against the paper's 42.7 % / 58.7 %: not reproduced. "
             "The linear analysis says this CM loop is unstable, and without friction the simulated loop does fall "
             f"into a {cm2_off['last_1s']['max_abs_e_m'] * 1e6:.0f} um limit cycle, but its overshoot stays at "
             f"{cm2_off['overshoot_pct']:.1f} % (section \"The linear analysis against the nonlinear simulation\").",
             f"- **AR-CM overshoot**: at most {worst[0]:.2g} % ({C.tag(worst[1], worst[2])}) against the paper's at "
             f"most {os_ar_paper:.2g} %: " + ("the same." if worst[0] <= max(1.0, 1.5 * os_ar_paper) else "larger."),
             f"- **PDDO-B overshoot**: {m('mass_x2', 'step_1mm', 'pddo-b', 'os_pct'):.0f} / "
             f"{m('mass_x2', 'step_5mm', 'pddo-b', 'os_pct'):.0f} % at mass x2 and "
             f"{m('friction_x4', 'step_1mm', 'pddo-b', 'os_pct'):.0f} / {m('friction_x4', 'step_5mm', 'pddo-b', 'os_pct'):.0f} % "
             f"under friction x4 (1 / 5 mm), against the paper's {pb[0]:.0f} / {pb[1]:.0f} % and {pb[2]:.0f} / "
             f"{pb[3]:.0f} %: reproduced in size.",
             f"- **PDDO-A overshoot at mass x2**: {m('mass_x2', 'step_1mm', 'pddo-a', 'os_pct'):.1f} % against the "
             "paper's 0.004 %: not reproduced, cause not isolated. Our DOB uses the nominal mass and our reading of "
             "the observer poles (-10/-11 rad/s); the linear PDDO-A loop at mass x2 overshoots more still (its "
             "pair at 47 rad/s has zeta 0.70 and the derivative zero adds to it), and the friction contact "
             "reduces that in the simulation. The paper's observer is not specified well enough to say more.",
             f"- **Positioning times**: ours are {min(ts_r):.1f}-{max(ts_r):.1f}x "
             "the paper's for the NCTF laws, and PDDO settles within the 1.8 s record where the paper's PDDO "
             "often never enters the 100 nm band (ts = 1.799 s): our stage has no floor vibration, drift or "
             "structural modes (`docs/emulated-stage.md`, \"Left out\"), so everything settles better.",
             "- **Accuracy** (residual |e| over the last 0.2 s): 3-5 nm for the NCTF laws; the paper claims about "
             "10 nm but prints no numbers.", ""]
    if C.mean(results, "positioning", "default", "step_1mm", "ar-cm+ff", "os_pct") is not None:
        lines += ["- **AR-CM+FF, PDDO-B+FF** (the * columns) (beyond the paper, no paper values): for a step the reference's "
                  "velocity and acceleration are zero, so the feedforward is exactly zero and these columns equal "
                  "AR-CM's and PDDO-B's. Moves, where it matters, are in `docs/benchmarks.md` (`nctf bench tracking`).",
                  ""]
    return lines


def tracking_differences(results: dict, paper: dict | None) -> list[str]:
    if paper is None:
        return ["(No paper values: no differences to state.)", ""]
    lines = ["Differences, sentence by sentence:", ""]
    for cond in C.CONDITIONS:
        r = _ratio_range(results, paper, "tracking", cond, C.SINES, ("ar-cm", "cm"), "max_err_m", "max_err", 1e6)
        rp = _ratio_range(results, paper, "tracking", cond, C.SINES, ("pddo-a", "pddo-b"), "max_err_m", "max_err", 1e6)
        if r and rp:
            lines.append(f"- **{C.COND_LABEL[cond]}**: our maximum tracking errors are {r[0]:.1f}-{r[1]:.1f}x the "
                         f"paper's for the NCTF laws and {rp[0]:.1f}-{rp[1]:.1f}x for PDDO; the order of the laws "
                         "is mostly the paper's (see the claims).")
    cm2 = C.mean_nan(results, "tracking", "mass_x2", "sine_1mm_0p5hz", "cm", "max_err_m") * 1e6
    lines += ["- **Why larger**: the largest errors come just after the velocity reversals (0.03-0.1 periods "
              "after, where the contact sticks and breaks away); our calibrated contact (Coulomb 0.35 N with pre-sliding over 3.5 um) holds the table longer than the "
              "paper's did. A softer contact brings them towards the paper's but breaks the positioning findings "
              "(`docs/emulated-stage.md`, \"Calibration\").",
              f"- **CM at mass x2, 1 mm / 0.5 Hz**: {cm2:.0f} um against the paper's 1.9 um: the error is an "
              "oscillation at 49-57 rad/s (8-9 Hz) riding on the sine, the limit cycle that the unstable linear CM "
              "loop falls into without friction damping (section \"The linear analysis against the nonlinear "
              "simulation\": 49 rad/s); while the table slides, the pre-sliding damping that stops it in "
              "positioning is absent.", ""]
    if C.mean(results, "tracking", "default", "sine_1mm_0p5hz", "ar-cm+ff", "e_rms_m") is not None:
        m = lambda c, i, k: C.mean_nan(results, "tracking", c, i, k, "e_rms_m") * 1e6  # noqa: E731
        lines += ["- **AR-CM+FF** (the * rows) (beyond the paper: the feedforward of the reference with the friction "
                  "identified from the design's open-loop record): e_rms "
                  + ", ".join(f"{C.COND_LABEL[c]} {m(c, 'sine_1mm_0p5hz', 'ar-cm+ff'):.3g} um (AR-CM "
                              f"{m(c, 'sine_1mm_0p5hz', 'ar-cm'):.3g})" for c in C.CONDITIONS)
                  + " at 1 mm / 0.5 Hz. At the default condition it is below the paper's own AR-CM figures; the "
                    "friction model is the emulated stage's own model structure (LuGre), fitted, so on the real "
                    "stage the gain will be smaller. Under friction x4 most of the error stays: the feedforward "
                    "knows the nominal friction only, the rest is the NCTF law's.", ""]
    return lines


# -- the document ----------------------------------------------------------------------------------
def write(out: Path, results_dir: Path, an_dir: Path, design_path: Path, paper_path: Path | None,
          command: str) -> Path:
    from controller.laws.design_data import load_design
    from controller.laws.pddo import load_pddo_all
    from tools.report_html import write_html

    out.mkdir(parents=True, exist_ok=True)
    figdir = out / "figures"
    figdir.mkdir(exist_ok=True)
    design = load_design(design_path)
    pddo = load_pddo_all()
    doc = json.loads((results_dir / "results.json").read_text())
    results = doc.get("results", {})
    record_s = {k: float(v["record_s"]) for k, v in doc.get("meta", {}).get("inputs", {}).items() if "record_s" in v}
    paper = tomllib.loads(paper_path.read_text()) if paper_path is not None and paper_path.is_file() else None
    poles, stab = _load(an_dir / "poles.json"), _load(an_dir / "stability.json")
    dist, phase, agr = _load(an_dir / "disturbance.json"), _load(an_dir / "phase-plane.json"), _load(an_dir / "agreement.json")

    body: list[str] = []
    body += section_summary(results, record_s, poles, agr)
    body += section_tables_1_2(design, identified_plant(design_path), pddo)
    body += section_design(design, figdir, _design_figure(design_path, figdir))
    body += section_lambda(results, poles, figdir, results_dir)
    body += section_stability(stab, poles, figdir, an_dir)
    body += section_agreement(agr, figdir, an_dir, float(design.nct_e_m[1]))
    body += section_fig4(dist, phase, stab["boundary"], figdir, an_dir)
    body += section_choices(design, stab, poles, pddo)
    body += section_experiments(results, paper, results_dir, figdir, record_s, agr)

    meta = doc.get("meta", {})
    head = ["# AR-CM NCTF on the emulated stage, read beside the paper", "",
            f"- produced by `{command}`",
            f"- experiment results: `{_shown(results_dir)}` (`{meta.get('command', '-')}`, "
            f"{meta.get('created', '-')}, {len(doc.get('runs', []))} runs, "
            f"{meta.get('experiment', {}).get('reps', '-')} reps, interferometer noise "
            f"{_g((meta.get('experiment', {}).get('sensor_noise_m') or 0) * 1e9)} nm rms)",
            f"- linear analysis: `{_shown(an_dir)}`; design: `{_shown(design_path)}`",
            f"- paper values: `{_shown(paper_path)}`" if paper else
            "- paper values: **paper-results.toml not found: tables show ours only**",
            "- indexes (`controller/study/metrics.py`): t_r 10-90 % (the paper does not define it), OS past the target, "
            "t_s = time after which |e| stays below 100 nm (the record length if never), tracking max |xr - x| and "
            "e_rms over whole periods after the first",
            "", "Contents:", ""]
    head += [f"- [{h[3:]}](#{_slug(h[3:])})" for h in body if h.startswith("## ")]
    head += [""]
    path = out / "report.md"
    path.write_text("\n".join(head + body) + "\n")
    write_html(path)
    return path


def _shown(path: Path | None) -> str:
    """A path inside the checkout relative to it; ../shared as such; others as given."""
    if path is None:
        return "-"
    p = Path(path).resolve()
    if p.is_relative_to(REPO):
        return str(p.relative_to(REPO))
    return xr.shown_path(path)


def _slug(text: str) -> str:
    from tools.report_html import slug
    return slug(text)


def _run_experiment(args: argparse.Namespace) -> Path | None:
    """`nctf experiment` into OUT/results (with its figures); None if it failed."""
    from tools import experiment
    parser = argparse.ArgumentParser()
    experiment.add_arguments(parser)
    out = args.out / "results"
    argv = ["--out", str(out), "--jobs", str(args.jobs)]
    argv += (["--reps", str(args.reps)] if args.reps else []) + (["--design", str(args.design)] if args.design else [])
    print(f"nctf report: running the experiment into {out} (nctf experiment {' '.join(argv)})", file=sys.stderr)
    return out if experiment.run(parser.parse_args(argv)) == 0 else None


def _design_figure(design_path: Path, out: Path) -> Path:
    """Fig. 3a: the committed docs/figures/design-nct.png in a checkout; else drawn from a
    new run of the design's open-loop experiment on the emulated stage (about a second)."""
    if DESIGN_FIGURE.is_file():
        return DESIGN_FIGURE
    from controller.design import session
    from controller.laws.design_data import load_design
    from sim_backend.params import StageParams
    from tools.design import draw
    d = load_design(design_path)
    choices = session.Choices(beta_1_per_s=d.beta_1_per_s, n=d.n, zeta=d.zeta, wn_rad_per_s=d.wn_rad_per_s)
    design, info, _, _ = session.on_sim(StageParams(), session.Pulse(), choices, "nctf report (Fig. 3a)")
    path = out / "design-nct.png"
    draw(design, info, path)
    return path


def run(args: argparse.Namespace) -> int:
    results_dir = args.results
    if results_dir is None:
        committed = DEFAULT_RESULTS / "results.json"
        results_dir = DEFAULT_RESULTS if committed.is_file() and not args.run_experiment else _run_experiment(args)
        if results_dir is None:
            return 1
    if not (results_dir / "results.json").is_file():
        print(f"nctf report: {results_dir / 'results.json'} not found; run `nctf experiment --out {results_dir}` "
              "first, or pass --results DIR", file=sys.stderr)
        return 2
    an_dir = args.analysis
    if an_dir is None:
        an_dir = args.out / "analysis"
        parser = argparse.ArgumentParser()
        analyze.add_arguments(parser)
        an_args = ["--out", str(an_dir)] + (["--design", str(args.design)] if args.design else [])
        if analyze.run(parser.parse_args(an_args)) != 0:
            return 1
    missing = [f for f in ("poles.json", "stability.json", "disturbance.json", "phase-plane.json", "agreement.json",
                           "agreement.md") if not (an_dir / f).is_file()]
    if missing:
        print(f"nctf report: {an_dir} lacks {', '.join(missing)}; run `nctf analyze --out {an_dir}`", file=sys.stderr)
        return 2
    paper_path = args.paper if args.paper is not None else C.find_paper_toml()
    invoked = len(sys.argv) > 2 and sys.argv[1] == "report"
    command = "nctf report " + " ".join(sys.argv[2:]) if invoked else f"nctf report --out {args.out}"
    path = write(args.out, results_dir, an_dir, args.design or DEFAULT_DESIGN, paper_path, command)
    print(f"wrote {path} and {path.with_suffix('.html')}")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m tools.paper_report", description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
