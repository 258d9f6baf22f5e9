"""The figures of `nctf analyze`, drawn from the data its parts computed (controller/study/analysis_data.py):
the stability chart, Fig. 4c, Figs. 4a/4b and the linear-vs-simulation ring-down."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

NCTF_STYLE = {"cm": ("k", "CM"), "ar-cm n=1": ("tab:red", "AR-CM n=1"), "ar-cm n=2": ("tab:orange", "AR-CM n=2"),
              "ar-cm n=3": ("tab:blue", "AR-CM n=3")}


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def step_responses(out: Path, design, pddo: dict) -> None:
    """Unit step responses of the linear loops (T(z)), default and mass x2."""
    import control

    from controller.study.analysis_data import make_loop
    t = np.arange(0.0, 1.0, 400e-6)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, cond in zip(axes, ("default", "mass_x2")):
        for law, n in (("cm", None), ("ar-cm", design.n), ("pddo-a", None), ("pddo-b", None)):
            y = np.squeeze(control.step_response(make_loop(design, pddo, law, n, cond).closed_loop, T=t).outputs)
            ax.plot(t, np.clip(y, -1.0, 3.0), lw=1.0, label=law if n is None else f"{law} n={n}")
        ax.set(title=f"linear step responses x/xr, {cond} (clipped to [-1, 3])", xlabel="t, s")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("x / xr")
    _save(fig, out / "step-responses.png")


def chart_mask(rows: list[str]) -> np.ndarray:
    """stability.json's rows of '0'/'1' -> a boolean [zeta, wn T] array."""
    return np.array([[c == "1" for c in row] for row in rows], dtype=bool)


def stability_chart(out: Path, data: dict) -> None:
    wn_ts, zetas = np.asarray(data["wn_ts"]), np.asarray(data["zetas"])
    # contour the largest pole magnitude at 1 where it is there (smooth), else the mask
    fields = data.get("_pole_radius") or {k: 1.5 - chart_mask(v) for k, v in data["stable"].items()}
    d = data["design_point"]
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    for key, rho in fields.items():
        col, lab = NCTF_STYLE[key]
        ax.contour(wn_ts, zetas, rho, levels=[1.0], colors=col, linewidths=1.3)
        ax.plot([], [], color=col, label=f"{lab}: stable inside")
    ax.contourf(wn_ts, zetas, fields["ar-cm n=3"], levels=[0.0, 1.0], colors=["tab:blue"], alpha=0.08)
    ax.plot([d["wn_t"]], [d["zeta"]], "k*", ms=12, label=f"design: wn T = {d['wn_t']:.4f}, zeta = {d['zeta']:g}")
    ax.set(xlabel="wn T", ylabel="zeta", xlim=(0.0, float(wn_ts[-1])), ylim=(0.0, float(zetas[-1])))
    ax.set_title(f"Stability chart of eq. 3: every pole inside the unit circle\nbeta T = {data['beta_t']:.4f}, "
                 f"delta = beta, Td = 1/(2 beta), lambda beta = 1/n, alpha T = {data['alpha_t']:.2e}", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    # magnified view of the design point
    ins = ax.inset_axes([0.07, 0.56, 0.3, 0.38])
    for key, rho in fields.items():
        ins.contour(wn_ts, zetas, rho, levels=[1.0], colors=NCTF_STYLE[key][0], linewidths=1.0)
    ins.plot([d["wn_t"]], [d["zeta"]], "k*", ms=9)
    ins.set(xlim=(0.0, 3 * d["wn_t"]), ylim=(0.0, 2 * d["zeta"]))
    ins.tick_params(labelsize=7)
    ins.grid(alpha=0.3)
    _save(fig, out / "stability-chart.png")


def disturbance(out: Path, data: dict) -> None:
    ratio = np.asarray(data["ratio"])
    cases = list(data["cases"].values())
    fig, axes = plt.subplots(1, len(cases), figsize=(5.5 * len(cases), 4.2), sharey=True, squeeze=False)
    for ax, c in zip(axes[0], cases):
        ax.semilogx(ratio, c["cm_db"], "k--", label="CM NCTF")
        ax.semilogx(ratio, c["ar_cm_db"], "tab:blue", label="AR-CM NCTF")
        ax.set(xlabel="w / wn", title=f"wn = {c['wn_rad_per_s']:g} rad/s: AR-CM <= CM below w/wn = "
               f"{c['ar_cm_not_above_cm_below_ratio'] or float('inf'):.2f}")
        ax.title.set_fontsize(9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("|X/F|, dB re 1 m/N")
    fig.suptitle("Disturbance force -> displacement, linear NCT (Fig. 4c)", fontsize=10)
    _save(fig, out / "disturbance-response.png")


def phase_plane(out: Path, data: dict) -> None:
    nct_e, nct_de = np.asarray(data["nct_e_m"]), np.asarray(data["nct_de_m_per_s"])
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    colors = {"cm": "C0", "ar-cm": "C3"}
    for row, height_m in enumerate((1e-3, 5e-3)):
        runs = [r for r in data["runs"].values() if r["height_m"] == height_m and r["friction"]]
        eg = np.linspace(-height_m, height_m, 4001)
        nct = -np.sign(eg) * np.interp(np.abs(eg), nct_e, nct_de)
        for col, zoom in enumerate((1.0, 0.01)):
            ax = axes[row][col]
            s = 1e3 if zoom == 1.0 else 1e6
            unit = "mm" if zoom == 1.0 else "um"
            for r in runs:
                ax.plot(np.asarray(r["e_m"]) * s, np.asarray(r["de_m_per_s"]) * s, color=colors[r["law"]], lw=0.9,
                        label=f"{r['law'].upper()} NCTF (OS {r['overshoot_pct']:.2g} %)")
            ax.plot(eg * s, nct * s, "k", lw=0.8, label="NCT")
            lim = zoom * height_m * s
            ax.set(xlim=(-0.3 * lim if zoom < 1 else -0.05 * lim, lim), xlabel=f"e, {unit}", ylabel=f"e', {unit}/s")
            if zoom < 1:
                ax.set_ylim(-1.5 * float(np.interp(lim / s, nct_e, nct_de)) * s, 0.5 * float(
                    np.interp(lim / s, nct_e, nct_de)) * s)
            ax.set_title(f"{height_m * 1e3:g} mm step" + (", magnified at the origin" if zoom < 1 else ""), fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.suptitle("Phase plane of CM and AR-CM NCTF on the emulated stage (Figs. 4a/4b; friction on, no noise)",
                 fontsize=10)
    _save(fig, out / "phase-plane.png")


def agreement(out: Path, design, rows: list[dict], traces: dict) -> None:
    """e(t) near the origin after a 1 mm step, friction off and on (the traces the
    agreement part measured), with the envelope exp(sigma t) of the predicted dominant
    pair, for CM and the design's AR-CM at default and mass x2."""
    by_key = {(r["label"], r["condition"]): r for r in rows}
    ar = f"ar-cm n={design.n}"
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    linear_range_m = float(design.nct_e_m[1])
    for ax, (lab, cond) in zip(axes.ravel(), (("cm", "default"), ("cm", "mass_x2"), (ar, "default"), (ar, "mass_x2"))):
        r = by_key[(lab, cond)]
        for key, colour, what in (("1mm frictionless", "C3", "friction off"), ("1mm friction", "C0", "friction on")):
            t, e = traces[(lab, cond, key)]
            ax.plot(t, e * 1e6, color=colour, lw=0.7, label=what)
        p, m = r["predicted"], r["runs"]["1mm frictionless"]["measured"]
        if p is not None and m is not None:
            t0 = r["runs"]["1mm frictionless"]["window_from_s"]
            tt = np.linspace(t0, 3.0, 300)
            # anchored at the largest measured peak: the start of a decay, the end of a growth
            anchor = t0 if p["sigma_1_per_s"] < 0 else tt[-1]
            env = np.minimum(m["largest_peak_m"] * np.exp(p["sigma_1_per_s"] * (tt - anchor)), 10 * m["largest_peak_m"])
            ax.plot(tt, env * 1e6, "k--", lw=0.8, label=f"linear: exp({p['sigma_1_per_s']:+.2f} t)")
            ax.plot(tt, -env * 1e6, "k--", lw=0.8)
        lim = max(2.0 * linear_range_m, 1.2 * r["runs"]["1mm frictionless"]["last_1s"]["max_abs_e_m"])
        ax.set(ylim=(-lim * 1e6, lim * 1e6), xlim=(0.0, 3.0), xlabel="t, s", ylabel="e, um",
               title=f"{lab}, {cond}: linear {'stable' if r['stable'] else 'UNSTABLE'}, "
                     f"max abs(z) = {r['max_abs_pole']:.5f}")
        ax.title.set_fontsize(9)
        ax.axhspan(-linear_range_m * 1e6, linear_range_m * 1e6, color="0.93", zorder=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle("1 mm step, error near the origin: simulation (friction off / on) and the linear prediction; "
                 "grey: the NCT's linear range", fontsize=10)
    _save(fig, out / "agreement.png")
