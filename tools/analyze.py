"""`nctf analyze`: the linear analysis of eq. 3 (sections 3.3-3.4) for a design file,
and its check against the nonlinear simulation. The data come from
controller.study.analysis_data; this module writes them as JSON, Markdown and figures.

Parts (all by default; `--only` picks some), each written into --out as data + figure:
  poles        closed-loop poles (wn, zeta, |z|), -3 dB bandwidth of T(z) and margins of
               CM, AR-CM n = 1, 2, 3, PDDO-A, PDDO-B x default / mass x2 / friction x4
               -> poles.json, poles.md, step-responses.png
  stability    the (zeta, wn T) region with every pole inside the unit circle, for the
               design's beta T (and beta T x0.5, x2) -> stability.json, stability-chart.png
  disturbance  |X/F| against w/wn of CM and AR-CM with the linear NCT (Fig. 4c), at the
               design's wn and at the 25 rad/s of the paper's caption
               -> disturbance.json, disturbance-response.png
  phase-plane  CM and AR-CM 1 mm and 5 mm steps on the (e, e') plane with the NCT and a
               magnified view of the origin (Figs. 4a/4b) -> phase-plane.json, phase-plane.png
  agreement    the dominant pole pair against the ring-down (or growth) measured in the
               simulation with friction switched off, and with it on
               -> agreement.json, agreement.md, agreement.png
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from config import directory as bundled_config_dir, resolve as resolve_config
from tools.argtypes import int_at_least, positive_float
from controller.study.analysis_data import (agreement_data, agrees, design_summary, disturbance_data,
                                            phase_plane_data, pole_data, stability_data)

#: the bundled config/design/sim-default.toml and config/controllers.toml (package data)
DEFAULT_DESIGN = bundled_config_dir() / "design" / "sim-default.toml"
DEFAULT_CONTROLLERS = bundled_config_dir() / "controllers.toml"
PARTS = ("poles", "stability", "disturbance", "phase-plane", "agreement")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS), metavar="PART",
                        help=f"parts to run (default: all): {', '.join(PARTS)}")
    parser.add_argument("--design", type=Path, default=None,
                        help="NCTF design TOML (default: the bundled config/design/sim-default.toml if it exists, else paper_design())")
    parser.add_argument("--controllers", type=Path, default=DEFAULT_CONTROLLERS, help="PDDO parameters TOML")
    parser.add_argument("--grid", type=int_at_least(2), default=160, help="stability chart grid points per axis")
    parser.add_argument("--beta-t", type=positive_float, default=None, help="beta T of the stability chart (default: the design's)")


def _design(path: Path | None):
    from controller.laws.design_data import load_design
    from controller.laws.registry import paper_design
    if path is not None:
        return load_design(resolve_config(path)), str(path)
    if DEFAULT_DESIGN.exists():
        return load_design(DEFAULT_DESIGN), "config/design/sim-default.toml"
    return paper_design(), "paper_design()"


def dominant_text(row: dict) -> str:
    """'wn, zeta' of a pole row's dominant oscillatory pair, '-' if it has none."""
    d = row["dominant_pair"]
    return "-" if d is None else f"{d['wn_rad_per_s']:.1f}, {d['zeta']:.3f}"


def _f(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def poles_markdown(design: dict, rows: list[dict], command: str) -> str:
    lines = [
        "# Poles of the linearised loops (eq. 3 and the PDDO loop with its DOB)", "",
        f"Design: `{design['source']}` (beta = {design['beta_1_per_s']:g} 1/s, Td = {design['td_s'] * 1e3:.3f} ms, "
        f"Kp = {design['kp_a_s_per_m']:.2f} A s/m, Ki = {design['ki_a_per_m']:.1f} A/m, zeta = {design['zeta']:g}, "
        f"wn T = {design['wn_t']:.4f}); AR-CM with lambda = 1/(n beta), the design's n = {design['n']}.",
        f"Produced by `{command}`. Gains fixed; the plant changed by the condition (mass x2: Kfm and alpha "
        "halve; friction x4: only its viscous x2 is linear, alpha doubles).",
        "Bandwidth: the -3 dB frequency of T(z). Margins: loop broken at the plant input, with the one-period "
        "computation delay; GM < 0 dB: conditionally stable (unstable if the gain *drops* by |GM|); vector "
        "margin = min |1 + L(e^jwT)|. Dominant pair: the oscillatory pair (zeta < 0.99) of largest |z|. Peak "
        "abs(T): the resonance of the reference response xr -> x (the NCT block differentiates the error, so "
        "T(z) has derivative zeros; step commands do not excite them, see controller/laws/base.py).", "",
        "| law | condition | stable | max abs(z) | smallest zeta | dominant pair wn rad/s, zeta | "
        "bandwidth rad/s (Hz) | peak abs(T) dB at rad/s | GM dB | PM deg | vector margin |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        bw = r["bandwidth_rad_per_s"]
        dom_s = dominant_text(r)
        lines.append(
            f"| {r['label']} | {r['condition']} | {'yes' if r['stable'] else '**NO**'} | {r['max_abs_pole']:.5f} | "
            f"{r['min_damping']:.3f} | {dom_s} | "
            f"{_f(bw, '.1f')} ({_f(bw and bw / (2 * math.pi), '.1f')}) | "
            f"{_f(r['peak_gain_db'], '+.1f')} at {_f(r['peak_gain_at_rad_per_s'], '.0f')} | {_f(r['gain_margin_db'], '.1f')} | "
            f"{_f(r['phase_margin_deg'], '.1f')} | {_f(r['vector_margin'], '.3f')} |")
    lines += ["", "## All poles", ""]
    for r in rows:
        lines += [f"**{r['label']}, {r['condition']}**", "", "| z | abs(z) | wn rad/s | zeta |", "|---|---|---|---|"]
        lines += [f"| {p['re']:.6f}{p['im']:+.6f}j | {p['abs']:.5f} | {_f(p['wn_rad_per_s'], '.2f')} | "
                  f"{_f(p['zeta'], '.3f')} |" for p in r["poles"]]
        lines.append("")
    return "\n".join(lines)


def agreement_markdown(rows: list[dict], linear_range_m: float) -> str:
    def osc(m):
        return "-" if m is None else f"{m['sigma_1_per_s']:+.2f}, {m['omega_rad_per_s']:.1f} ({m['n_half_cycles']})"

    lines = [
        "# Linear analysis against the nonlinear simulation, near the origin", "",
        "sigma [1/s], w [rad/s] of the dominant pole pair z = exp((sigma +- jw) T) of eq. 3, against the same "
        "measured on the simulated error after a step: a straight-line fit of ln|peak| of successive half-cycles "
        f"against time, over the half-cycles inside the NCT's linear range ({linear_range_m * 1e6:.2f} um) and "
        "above 10-20 nm (the interferometer counts are 1.24 nm), from 50 ms after the error first enters that "
        "range; (k) = number of half-cycles used. sigma > 0: growing. '-': fewer than 4 half-cycles (too "
        "damped to ring, or the oscillation left the linear range). Simulation: the emulated stage, no noise, "
        "friction off = Coulomb, static and pre-sliding friction zero (viscous kept).", "",
        "| law | condition | linear: stable, max abs(z) | predicted sigma, w | 1 um step, friction off | "
        "agrees | 1 mm step, friction off | max abs(e) last 1 s, friction off | 1 mm step, friction on | "
        "max abs(e) last 1 s, friction on |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        p = r["predicted"]
        ru = r["runs"]
        ag = agrees(p, ru["1um frictionless"]["measured"])
        p_s = "-" if p is None else f"{p['sigma_1_per_s']:+.2f}, {p['omega_rad_per_s']:.1f}"
        lines.append(
            f"| {r['label']} | {r['condition']} | {'yes' if r['stable'] else '**NO**'}, {r['max_abs_pole']:.5f} | "
            f"{p_s} | "
            f"{osc(ru['1um frictionless']['measured'])} | {'-' if ag is None else ('yes' if ag else '**no**')} | "
            f"{osc(ru['1mm frictionless']['measured'])} | "
            f"{ru['1mm frictionless']['last_1s']['max_abs_e_m'] * 1e9:.1f} nm | "
            f"{osc(ru['1mm friction']['measured'])} | {ru['1mm friction']['last_1s']['max_abs_e_m'] * 1e9:.1f} nm |")
    return "\n".join(lines) + "\n"


# -- command ---------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    from controller.study.analysis import PERIOD_S
    from controller.laws.pddo import load_pddo_all
    from tools import analysis_figures as fig

    design, source = _design(args.design)
    pddo = load_pddo_all(resolve_config(args.controllers))
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    invoked = len(sys.argv) > 2 and sys.argv[1] == "analyze"      # not when run by `nctf report`
    command = "nctf analyze " + " ".join(sys.argv[2:]) if invoked else f"nctf analyze --out {out}"
    summary = design_summary(design, source)
    meta = {"command": command, "design": summary, "period_s": PERIOD_S}

    def dump(name: str, data) -> None:
        (out / name).write_text(json.dumps({"meta": meta, "data": data}, indent=1, allow_nan=False) + "\n")

    if "poles" in args.only:
        rows = pole_data(design, pddo)
        dump("poles.json", rows)
        (out / "poles.md").write_text(poles_markdown(summary, rows, command))
        fig.step_responses(out, design, pddo)
        print(f"poles: {len(rows)} loops -> {out / 'poles.md'}")
    if "stability" in args.only:
        beta_t = args.beta_t if args.beta_t is not None else design.beta_1_per_s * PERIOD_S
        data = stability_data(design, beta_t, args.grid)
        dump("stability.json", {k: v for k, v in data.items() if not k.startswith("_")})
        fig.stability_chart(out, data)
        print(f"stability: beta T = {beta_t:.4f} -> {out / 'stability-chart.png'}")
    if "disturbance" in args.only:
        data = disturbance_data(design)
        dump("disturbance.json", data)
        fig.disturbance(out, data)
        print(f"disturbance: -> {out / 'disturbance-response.png'}")
    if "phase-plane" in args.only:
        data = phase_plane_data(design, pddo)
        dump("phase-plane.json", data | {
            "runs": {k: {kk: vv for kk, vv in r.items() if kk not in ("t", "e_m", "de_m_per_s")}
                     for k, r in data["runs"].items()}})
        fig.phase_plane(out, data)
        print(f"phase plane: -> {out / 'phase-plane.png'}")
    if "agreement" in args.only:
        rows, traces = agreement_data(design, pddo)
        dump("agreement.json", rows)
        (out / "agreement.md").write_text(agreement_markdown(rows, float(design.nct_e_m[1])))
        fig.agreement(out, design, rows, traces)
        print(f"agreement: {len(rows)} loops -> {out / 'agreement.md'}")
    return 0


if __name__ == "__main__":
    ns = argparse.ArgumentParser()
    add_arguments(ns)
    sys.exit(run(ns.parse_args()))
