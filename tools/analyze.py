"""`nctf analyze`: the linear analysis of eq. 3 (sections 3.3-3.4) for a design file.

Writes into --out: stability-chart.png (region of (zeta, wn T) with every pole inside
the unit circle, n = 1, 2, 3 and CM, design point marked), disturbance-response.png
(|X/F| of CM vs AR-CM against w/wn, Fig. 4c), step-responses.png (linear loops) and
poles.md (poles, damping, margins of CM / AR-CM / PDDO-A / PDDO-B at default and mass x2).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DESIGN = REPO / "config" / "design" / "sim-default.toml"
DEFAULT_CONTROLLERS = REPO / "config" / "controllers.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--design", type=Path, default=None,
                        help=f"NCTF design TOML (default: {DEFAULT_DESIGN.relative_to(REPO)} if it exists, else paper_design())")
    parser.add_argument("--controllers", type=Path, default=DEFAULT_CONTROLLERS, help="PDDO parameters TOML")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--grid", type=int, default=160, help="stability chart grid points per axis")


def _design(path: Path | None):
    from controller.design_data import load_design
    from controller.laws.registry import paper_design
    if path is not None:
        return load_design(path), str(path)
    if DEFAULT_DESIGN.exists():
        return load_design(DEFAULT_DESIGN), str(DEFAULT_DESIGN.relative_to(REPO))
    return paper_design(), "paper_design()"


def loops(design, pddo: dict, mass_scales=(1.0, 2.0)):
    """{(law, mass_scale): LoopAnalysis} for the four laws."""
    from controller import analysis as an
    out = {}
    for ms in mass_scales:
        plant = an.NOMINAL.with_mass_scale(ms)
        out[("cm", ms)] = an.nctf_loop_from_design(design, False, plant)
        out[("ar-cm", ms)] = an.nctf_loop_from_design(design, True, plant)
        for name, p in pddo.items():
            out[(name, ms)] = an.pddo_loop(p, plant, name=name)
    return out


def poles_markdown(design, source: str, all_loops: dict, command: str) -> str:
    from controller import analysis as an
    lines = [
        "# Poles of the linearised loops (eq. 3 and the PDDO loop)",
        "",
        f"Design: `{source}` (beta = {design.beta_1_per_s:g} 1/s, Td = {design.td_s * 1e3:.3f} ms, "
        f"lambda = {design.lambda_s * 1e3:.3f} ms, Kp = {design.kp_a_s_per_m:.2f} A s/m, "
        f"Ki = {design.ki_a_per_m:.1f} A/m, zeta = {design.zeta:g}, wn T = {design.wn_rad_per_s * an.PERIOD_S:.4f}).",
        f"Produced by `{command}`. Gains fixed; the plant mass scaled (Kfm and alpha change).",
        "Margins: loop broken at the plant input (L includes the 1-period computation delay);",
        "GM < 0 dB means the loop is conditionally stable (it goes unstable if the gain *drops* by |GM|);",
        "vector margin = min |1 + L(e^jwT)|.",
        "",
        "| law | mass | stable | max abs(z) | smallest zeta | GM dB | PM deg | vector margin |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (name, ms), lp in all_loops.items():
        gm, pm, sm = lp.margins()
        lines.append(f"| {name} | x{ms:g} | {'yes' if lp.stable else '**NO**'} | {lp.max_abs_pole:.5f} | "
                     f"{lp.min_damping:.3f} | {gm:.1f} | {pm:.1f} | {sm:.3f} |")
    for (name, ms), lp in all_loops.items():
        lines += ["", f"## {name}, mass x{ms:g}", "", "| z | wn rad/s | zeta |", "|---|---|---|"]
        for z, wn, zeta in an.pole_table(lp):
            lines.append(f"| {z.real:.6f}{z.imag:+.6f}j | {wn:.2f} | {zeta:.3f} |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import control

    from controller import analysis as an
    from controller.laws.pddo import load_pddo_all

    design, source = _design(args.design)
    pddo = load_pddo_all(args.controllers)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t = an.PERIOD_S
    beta_t = design.beta_1_per_s * t
    wnt0 = design.wn_rad_per_s * t

    # 1. stability chart (section 3.3)
    zetas = np.linspace(0.02, 2.0, args.grid)
    wnts = np.linspace(0.0005, 0.1, args.grid)
    fig, ax = plt.subplots(figsize=(7, 5))
    styles = {0: ("k", "CM"), 1: ("tab:red", "AR-CM n=1"), 2: ("tab:orange", "AR-CM n=2"), 3: ("tab:blue", "AR-CM n=3")}
    for n, (col, label) in styles.items():
        grid = an.stability_chart(beta_t, n, zetas, wnts)
        ax.contour(wnts, zetas, grid.astype(float), levels=[0.5], colors=col)
        ax.plot([], [], color=col, label=label)
    ax.plot([wnt0], [design.zeta], "k*", ms=12, label=f"design (wnT={wnt0:.4f}, zeta={design.zeta:g})")
    ax.set_xlabel("wn T")
    ax.set_ylabel("zeta")
    ax.set_title(f"Stability boundary of eq. 3 (stable inside: above the lower branch, left of the right one)\n"
                 f"beta T = {beta_t:.3f}, delta = beta, Td = 1/(2 beta), lambda beta = 1/n", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "stability-chart.png", dpi=120)
    plt.close(fig)

    # 2. disturbance response (Fig. 4c)
    ratio = np.logspace(-1, 1, 400)
    w = ratio * design.wn_rad_per_s
    cm = an.nctf_loop_from_design(design, False)
    ar = an.nctf_loop_from_design(design, True)
    m_cm, m_ar = cm.disturbance_magnitude(w), ar.disturbance_magnitude(w)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.semilogx(ratio, 20 * np.log10(m_cm), "k--", label="CM NCTF")
    ax.semilogx(ratio, 20 * np.log10(m_ar), "tab:blue", label="AR-CM NCTF")
    ax.set_xlabel(f"w / wn  (wn = {design.wn_rad_per_s:g} rad/s)")
    ax.set_ylabel("|X/F|  [dB re 1 m/N]")
    ax.set_title("Disturbance force -> displacement, linear NCT (Fig. 4c)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "disturbance-response.png", dpi=120)
    plt.close(fig)
    excess_db = 20 * np.log10(m_ar / m_cm)

    # 3. step responses of the linear loops
    all_loops = loops(design, pddo)
    tt = np.arange(0.0, 1.0, t)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, ms in zip(axes, (1.0, 2.0)):
        for name in ("cm", "ar-cm", *pddo):
            resp = control.step_response(all_loops[(name, ms)].closed_loop, T=tt)
            y = np.squeeze(resp.outputs)
            ax.plot(tt, np.clip(y, -1.0, 3.0), label=name)
        ax.set_title(f"linear step responses, mass x{ms:g} (clipped to [-1, 3])")
        ax.set_xlabel("t [s]")
        ax.grid(True, alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("x / xr")
    fig.tight_layout()
    fig.savefig(out / "step-responses.png", dpi=120)
    plt.close(fig)

    # 4. poles.md
    command = "nctf analyze " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "nctf analyze --out " + str(out)
    text = poles_markdown(design, source, all_loops, command)
    text += ("\n## Disturbance response (Fig. 4c)\n\n"
             f"Peak |X/F|: CM {20 * np.log10(m_cm.max()):.1f} dB, AR-CM {20 * np.log10(m_ar.max()):.1f} dB re 1 m/N. "
             f"Largest AR-CM excess over CM on w/wn in [0.1, 10]: {excess_db.max():+.2f} dB at w/wn = "
             f"{ratio[excess_db.argmax()]:.2f}" + (
                 f"; AR-CM <= CM for w/wn < {ratio[np.argmax(excess_db > 0)]:.2f}.\n" if (excess_db > 0).any()
                 else "; AR-CM <= CM everywhere.\n"))
    (out / "poles.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    ns = argparse.ArgumentParser()
    add_arguments(ns)
    sys.exit(run(ns.parse_args()))
