"""The data of the linear analysis (`nctf analyze`): per law and condition the closed-loop
poles, bandwidth and margins; the stability chart of eq. 3 with its boundary; the
disturbance response of Fig. 4c; the phase plane of Figs. 4a/4b; and the dominant pole
pair against the ring-down measured in the nonlinear simulation. JSON-ready dicts; the
command writes them and draws the figures."""

from __future__ import annotations

import math

from sim_backend.params import CONDITIONS as _STAGE_CONDITIONS

#: (law, n): CM, AR-CM with lambda = 1/(n beta), the PDDO laws with their DOB
LAWS = (("cm", None), ("ar-cm", 1), ("ar-cm", 2), ("ar-cm", 3), ("pddo-a", None), ("pddo-b", None))
CONDITIONS = tuple(_STAGE_CONDITIONS)      # section 4's conditions, sim_backend.params
PAPER_FIG4C_WN_RAD_PER_S = 25.0     # section 3.4: "the used wn is 25 rad/s"


def label(law: str, n: int | None) -> str:
    """'ar-cm n=3', 'cm'."""
    return f"{law} n={n}" if n is not None else law


def make_loop(design, pddo: dict, law: str, n: int | None, condition: str):
    """The linear loop (controller.study.analysis) of a law on a condition's plant."""
    from controller.study import analysis as an
    plant = an.CONDITION_PLANTS[condition]
    if law.startswith("pddo"):
        return an.pddo_loop(pddo[law], plant, name=law)
    return an.nctf_loop_from_design(design, law == "ar-cm", plant, n=n)


def _num(v: float) -> float | None:
    """JSON-safe float (nan/inf -> None)."""
    return float(v) if math.isfinite(v) else None


def design_summary(design, source: str) -> dict:
    """The design's numbers that the analysis depends on."""
    from controller.study.analysis import PERIOD_S
    return {"source": source, "beta_1_per_s": design.beta_1_per_s, "delta_1_per_s": design.delta_1_per_s,
            "td_s": design.td_s, "n": design.n, "lambda_s": design.lambda_s, "zeta": design.zeta,
            "wn_rad_per_s": design.wn_rad_per_s, "wn_t": design.wn_rad_per_s * PERIOD_S,
            "beta_t": design.beta_1_per_s * PERIOD_S, "kp_a_s_per_m": design.kp_a_s_per_m,
            "ki_a_per_m": design.ki_a_per_m, "gain_m_per_s2_per_a": design.gain_m_per_s2_per_a}


# -- poles -----------------------------------------------------------------------------------------
def pole_data(design, pddo: dict) -> list[dict]:
    """One entry per (law, n, condition): poles, dominant pair, bandwidth, margins."""
    from controller.study import analysis as an
    from controller.study import linear_check as lc
    rows = []
    for condition in CONDITIONS:
        plant = an.CONDITION_PLANTS[condition]
        for law, n in LAWS:
            lp = make_loop(design, pddo, law, n, condition)
            gm, pm, vm = lp.margins()
            peak, w_peak = lp.peak_gain()
            pair = lc.dominant_pair(lp)
            rows.append({
                "law": law, "n": n, "label": label(law, n), "condition": condition,
                "plant": {"mass_kg": plant.mass_kg, "force_constant_n_per_a": plant.force_constant_n_per_a,
                          "viscous_n_s_per_m": plant.viscous_n_s_per_m},
                "stable": bool(lp.stable), "max_abs_pole": lp.max_abs_pole, "min_damping": lp.min_damping,
                "bandwidth_rad_per_s": _num(lp.bandwidth_rad_per_s()),
                "peak_gain_db": _num(20 * math.log10(peak)) if math.isfinite(peak) else None,
                "peak_gain_at_rad_per_s": _num(w_peak),
                "gain_margin_db": _num(gm), "phase_margin_deg": _num(pm), "vector_margin": _num(vm),
                "dominant_pair": None if pair is None else {
                    "wn_rad_per_s": math.hypot(pair.sigma_1_per_s, pair.omega_rad_per_s), "zeta": pair.zeta},
                "poles": [{"re": z.real, "im": z.imag, "abs": abs(z), "wn_rad_per_s": _num(wn), "zeta": _num(ze)}
                          for z, wn, ze in an.pole_table(lp)],
            })
    return rows


# -- stability chart -------------------------------------------------------------------------------
def stability_data(design, beta_t: float, grid: int) -> dict:
    """The chart on a (zeta, wn T) grid for CM and n = 1, 2, 3, and the boundary through
    the design point found by bisection: the least zeta at the design wn T and the
    largest wn T at the design zeta (also for beta T x0.5 and x2)."""
    import numpy as np

    from controller.study import analysis as an
    zetas = np.linspace(0.02, 2.0, grid)
    wn_ts = np.linspace(0.0005, 0.1, grid)
    zeta0, wnt0 = design.zeta, design.wn_rad_per_s * an.PERIOD_S
    radius = {("cm" if n == 0 else f"ar-cm n={n}"): an.pole_radius_chart(beta_t, n, zetas, wn_ts)
              for n in (0, 1, 2, 3)}
    charts = {k: r < 1.0 for k, r in radius.items()}

    def stable(bt: float, n: int, zeta: float, wnt: float) -> bool:
        return bool(an.stability_chart(bt, n, np.array([zeta]), np.array([wnt]))[0, 0])

    def switch(lo: float, hi: float, f) -> float | None:
        """Where the boolean f changes on [lo, hi] (bisection; None if f(lo) == f(hi))."""
        f_lo = f(lo)
        if f(hi) == f_lo:
            return None
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(mid) == f_lo else (lo, mid)
        return 0.5 * (lo + hi)

    boundary = {}
    for scale in (0.5, 1.0, 2.0):
        bt = beta_t * scale
        for n in (0, 1, 2, 3):
            key = f"beta_t x{scale:g}, " + ("cm" if n == 0 else f"ar-cm n={n}")
            boundary[key] = {
                "beta_t": bt, "n": n,
                "stable_at_design": stable(bt, n, zeta0, wnt0),
                # the lower zeta branch at the design wn T (zeta above it is stable)
                "min_zeta_at_design_wn_t": switch(1e-3, 5.0, lambda z: stable(bt, n, z, wnt0)),
                # the right wn T branch at the design zeta, from the design point outwards
                "max_wn_t_at_design_zeta": switch(wnt0, 0.5, lambda w: stable(bt, n, zeta0, w)),
                # section 3.4 prints wn T = 0.183 (read as a misprint of 0.0183)
                "stable_at_printed_wn_t_0p183": stable(bt, n, zeta0, 0.183),
            }
    # rows of '0'/'1' (zeta index) over wn T: 1 = every pole inside the unit circle
    charts = {k: ["".join("1" if v else "0" for v in row) for row in g] for k, g in charts.items()}
    return {"beta_t": beta_t, "alpha_t": an.NOMINAL.alpha_1_per_s * an.PERIOD_S,
            "design_point": {"zeta": zeta0, "wn_t": wnt0},
            "zetas": zetas.tolist(), "wn_ts": wn_ts.tolist(), "stable": charts, "boundary": boundary,
            "_pole_radius": radius}       # for the figure's contours; not written (large)


# -- disturbance response (Fig. 4c) ----------------------------------------------------------------
def disturbance_data(design) -> dict:
    """|X/F| [dB re 1 m/N] against w/wn for CM and AR-CM at the design's wn and at the
    paper's 25 rad/s (same zeta, beta, n; Kp = 2 zeta wn/K, Ki = wn^2/K)."""
    import numpy as np

    from controller.study import analysis as an
    ratio = np.logspace(-1, 1, 400)
    out = {"ratio": ratio.tolist(), "cases": {}}
    for wn in (design.wn_rad_per_s, PAPER_FIG4C_WN_RAD_PER_S):
        d = design.with_wn(wn)
        w = ratio * wn
        m_cm = an.nctf_loop_from_design(d, False).disturbance_magnitude(w)
        m_ar = an.nctf_loop_from_design(d, True).disturbance_magnitude(w)
        excess = 20 * np.log10(m_ar / m_cm)
        above = np.flatnonzero(excess > 1e-9)
        out["cases"][f"wn={wn:g}"] = {
            "wn_rad_per_s": wn, "cm_db": (20 * np.log10(m_cm)).tolist(), "ar_cm_db": (20 * np.log10(m_ar)).tolist(),
            "cm_peak_db": float(20 * np.log10(m_cm.max())), "ar_cm_peak_db": float(20 * np.log10(m_ar.max())),
            "ar_cm_excess_max_db": float(excess.max()), "ar_cm_excess_at_ratio": float(ratio[excess.argmax()]),
            "ar_cm_not_above_cm_below_ratio": float(ratio[above[0]]) if above.size else None,
        }
    return out


# -- phase plane (Figs. 4a/4b) ---------------------------------------------------------------------
def phase_plane_data(design, pddo: dict) -> dict:
    """CM and AR-CM 1 mm and 5 mm steps on the default emulated stage (friction on, no
    noise), e' by the law's D(z); also with friction off."""
    import numpy as np

    from controller.study import linear_check as lc
    from sim_backend.params import StageParams
    from controller.laws.filters import filtered_derivative_series
    runs = {}
    for friction in (True, False):
        params = StageParams() if friction else lc.frictionless(StageParams())
        for height_m in (1e-3, 5e-3):
            for law in ("cm", "ar-cm"):
                tr = lc.step_trace(law, params, design, pddo, height_m, 1.8)
                de = filtered_derivative_series(tr["e"], 400e-6, design.td_s)
                runs[f"{law} {height_m * 1e3:g}mm{'' if friction else ' frictionless'}"] = {
                    "law": law, "height_m": height_m, "friction": friction, "t": tr["t"].tolist(),
                    "e_m": tr["e"].tolist(), "de_m_per_s": de.tolist(), "overshoot_pct": lc.overshoot_pct(tr, height_m),
                    "max_abs_e_last_0p5s_m": float(np.max(np.abs(tr["e"][tr["t"] >= tr["t"][-1] - 0.5]))),
                }
    return {"nct_e_m": list(design.nct_e_m), "nct_de_m_per_s": list(design.nct_de_m_per_s), "runs": runs}


# -- linear vs nonlinear ---------------------------------------------------------------------------
def agreement_data(design, pddo: dict, record_s: float = 3.0) -> tuple[list[dict], dict]:
    """Per (law, n, condition): the predicted dominant pair against the oscillation
    measured near the origin after a 1 um step (inside the NCT's linear range) and a
    1 mm step, with friction off, and after a 1 mm step with friction on. Also returns
    the 1 mm traces {(label, condition, run key): (t, e)} for the figure."""
    import numpy as np

    from controller.study import linear_check as lc
    from sim_backend.params import StageParams
    linear_range_m = float(design.nct_e_m[1])
    rows, traces = [], {}
    for condition in ("default", "mass_x2"):
        for law, n in LAWS:
            lp = make_loop(design, pddo, law, n, condition)
            pred = lc.dominant_pair(lp)
            row = {"law": law, "n": n, "label": label(law, n), "condition": condition, "stable": bool(lp.stable),
                   "max_abs_pole": lp.max_abs_pole,
                   "predicted": None if pred is None else {"sigma_1_per_s": pred.sigma_1_per_s,
                                                           "omega_rad_per_s": pred.omega_rad_per_s,
                                                           "zeta": pred.zeta},
                   "runs": {}}
            base = StageParams().with_condition(condition)
            for key, params, height_m, floor_m in (
                    ("1um frictionless", lc.frictionless(base), 1e-6, 10e-9),
                    ("1mm frictionless", lc.frictionless(base), 1e-3, 20e-9),
                    ("1mm friction", base, 1e-3, 20e-9)):
                tr = lc.step_trace(law, params, design, pddo, height_m, record_s, n)
                t, e = tr["t"], tr["e"]
                if height_m == 1e-3:
                    traces[(label(law, n), condition, key)] = (t, e)
                t0 = lc.settle_window_start(t, e, linear_range_m)
                m = lc.measure_oscillation(t, e, t0, floor_m=floor_m, ceiling_m=linear_range_m)
                late = t >= t[-1] - 1.0
                cycle = lc.measure_oscillation(t, e, t[-1] - 1.0, floor_m=floor_m)   # a limit cycle, any size
                row["runs"][key] = {
                    "height_m": height_m, "friction": params.coulomb_scale > 0, "window_from_s": t0,
                    "measured": None if m is None else {"sigma_1_per_s": m.sigma_1_per_s,
                                                        "omega_rad_per_s": m.omega_rad_per_s,
                                                        "n_half_cycles": m.n_peaks, "largest_peak_m": m.amplitude_m},
                    "last_1s": {"max_abs_e_m": float(np.max(np.abs(e[late]))),
                                "omega_rad_per_s": None if cycle is None else cycle.omega_rad_per_s,
                                "n_half_cycles": 0 if cycle is None else cycle.n_peaks},
                    "overshoot_pct": lc.overshoot_pct(tr, height_m),
                }
            rows.append(row)
    return rows, traces


def agrees(pred: dict | None, meas: dict | None) -> bool | None:
    """Measured within 10 % (+0.3 1/s) in sigma and 3 % in w of the prediction."""
    if pred is None or meas is None:
        return None
    ds = abs(meas["sigma_1_per_s"] - pred["sigma_1_per_s"])
    dw = abs(meas["omega_rad_per_s"] - pred["omega_rad_per_s"])
    return ds <= 0.1 * abs(pred["sigma_1_per_s"]) + 0.3 and dw <= 0.03 * pred["omega_rad_per_s"]
