"""`nctf experiment` report: DIR/results.json + DIR/traces/*.npz -> DIR/report.md with
tables in the shape of the paper's Tables 3-7 (ours next to the paper's), the paper's
claims checked on our numbers (controller.study.claims), and PNG figures like Figs.
3b/3c, 4a/4b and 5-8. Standalone: `python -m tools.report DIR [--paper paper-results.toml]`."""

from __future__ import annotations

import argparse
import os
import json
import sys
import tomllib
from importlib.resources import files
from pathlib import Path

import numpy as np

from controller.laws.filters import filtered_derivative_series
from controller.loop.recorder import FLAG_CODE_SHIFT, FLAG_FAULT
from controller.study.claims import (ALL_CONTROLLERS, BAND_M, COND_LABEL, CONDITIONS, FF_CONTROLLERS, INPUT_LABEL, LABEL,
                                     LAMBDA_SINE, LAMBDA_STEP, SINES, STEPS, evaluate_claims, find_paper_toml, fmt,
                                     mean, ordered, paper_value, present, sd, values)
from controller.study.claims import tag as _tag

COLOR = {"ar-cm": "C3", "cm": "C0", "pddo-a": "C2", "pddo-b": "C1", "ar-cm+ff": "C4", "pddo-b+ff": "C5"}
#: the note every table and figure with the * controllers carries
BEYOND = ("* beyond the paper: the law with the feedforward from the reference and the friction identified "
          "from the design's open-loop record (controller/laws/feedforward.py); the paper has no such controller")
#: positioning rows: (our metric, paper key, label, scale from SI to the shown unit)
POS_ROWS = (("tr_s", "tr", "t_r, s", 1.0), ("os_pct", "os", "OS, %", 1.0),
            ("ts_s", "ts", "t_s, s", 1.0), ("accuracy_m", None, "accuracy, nm", 1e9))


# -- tables ----------------------------------------------------------------------------
def cell(ours: float | None, paper: float | None) -> str:
    """Ours (paper's), 3 significant figures each."""
    return fmt(ours) if paper is None else f"{fmt(ours)} ({fmt(paper)})"


def md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out + [""]


def _fault_note(faulted: dict | None, key) -> str:
    names = (faulted or {}).get(key)
    return f"; **faulted: {', '.join(names)}**" if names else ""


def positioning_tables(results: dict, paper: dict | None, faulted: dict | None = None) -> list[str]:
    lines: list[str] = []
    pos = results.get("positioning", {})
    for cond in ordered(pos, CONDITIONS):
        for inp in ordered(pos[cond], STEPS):
            ctrls = ordered(pos[cond][inp], ALL_CONTROLLERS)
            n_reps = len(values(results, "positioning", cond, inp, ctrls[0], "ts_s") or [])
            lines.append(f"**Positioning, {COND_LABEL.get(cond, cond)}, {INPUT_LABEL.get(inp, inp)}** "
                         f"(ours (paper); n = {n_reps} reps"
                         f"{_fault_note(faulted, ('positioning', cond, inp))})")
            lines.append("")
            rows = []
            for metric, pkey, label, scale in POS_ROWS:
                for stat, fn, sfx in (("average", mean, ""), ("standard deviation", sd, "_sd")):
                    row = [label if stat == "average" else "", stat]
                    for c in ctrls:
                        v = fn(results, "positioning", cond, inp, c, metric)
                        row.append(cell(None if v is None else v * scale,
                                        paper_value(paper, "positioning", cond, inp, c, pkey and pkey + sfx)))
                    rows.append(row)
            lines += md_table(["index", "", *[LABEL.get(c, c) for c in ctrls]], rows)
    if any(c in FF_CONTROLLERS for c in _controllers(results)):
        lines += [BEYOND + ".", ""]
    return lines


def _controllers(results: dict) -> set[str]:
    return {c for exp in results.values() for cond in exp.values() for inp in cond.values() for c in inp}


def tracking_tables(results: dict, paper: dict | None, faulted: dict | None = None) -> list[str]:
    lines: list[str] = []
    trk = results.get("tracking", {})
    for cond in ordered(trk, CONDITIONS):
        notes = "".join(_fault_note(faulted, ("tracking", cond, i)) for i in trk[cond])
        lines += [f"**Tracking, {COND_LABEL.get(cond, cond)}** (averages over the reps, um{notes})", ""]
        rows = []
        for inp in ordered(trk[cond], SINES):
            for j, c in enumerate(ordered(trk[cond][inp], ALL_CONTROLLERS)):
                row = [INPUT_LABEL.get(inp, inp) if j == 0 else "", LABEL.get(c, c)]
                for metric, pkey in (("max_err_m", "max_err"), ("e_rms_m", "e_rms")):
                    v = mean(results, "tracking", cond, inp, c, metric)
                    row += [fmt(None if v is None else v * 1e6), fmt(paper_value(paper, "tracking", cond, inp, c, pkey))]
                rows.append(row)
        lines += md_table(["input", "controller", "max abs(xr-x) ours", "paper", "e_rms ours", "paper"], rows)
    if any(c in FF_CONTROLLERS for c in _controllers(results)):
        lines += [BEYOND + ".", ""]
    return lines


def lambda_table(results: dict) -> list[str]:
    lam = results.get("lambda", {}).get("default", {})
    if not lam:
        return ["No lambda runs.", ""]
    paper_acc = {"ar-cm_n1": "> 100", "ar-cm_n2": "~ 50", "ar-cm_n3": "< 10"}   # section 3.2 IV, Fig. 3b
    ns = sorted(set(lam.get(LAMBDA_STEP, {})) | set(lam.get(LAMBDA_SINE, {})))
    rows = []
    for c in ns:
        def m(inp, metric, scale):
            v = mean(results, "lambda", "default", inp, c, metric)
            return fmt(None if v is None else v * scale)
        rows.append([c.split("_")[-1].replace("n", "n = "), m(LAMBDA_STEP, "accuracy_m", 1e9), paper_acc.get(c, "-"),
                     m(LAMBDA_STEP, "os_pct", 1.0), m(LAMBDA_STEP, "ts_s", 1.0),
                     m(LAMBDA_SINE, "max_err_m", 1e6), m(LAMBDA_SINE, "e_rms_m", 1e6)])
    return md_table(["lambda = 1/(n beta)", "0.1 mm step accuracy, nm", "paper, nm", "OS, %", "t_s, s",
                      "1 mm 1 Hz max err, um", "e_rms, um"], rows)


# -- figures ---------------------------------------------------------------------------
def _axes(nrows: int, ncols: int, title: str, size=(11.0, 4.0)):
    import matplotlib.pyplot as plt
    fig, axs = plt.subplots(nrows, ncols, figsize=size, squeeze=False)
    fig.suptitle(title, fontsize=10)
    return fig, axs.ravel()


def _plot(ax, curves, xlabel: str, ylabel: str, title: str = "", ylim=None, xlim=None, band=None) -> None:
    """curves: [(label, x, y, color)]; band: +-value drawn dashed."""
    for label, x, y, color in curves:
        ax.plot(x, y, lw=0.9, label=label, color=color, ls="--" if label.endswith("*") else "-")
    if band is not None:
        ax.axhspan(-band, band, color="0.85", zorder=0)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    if ylim is not None:
        ax.set_ylim(*ylim)
    if xlim is not None:
        ax.set_xlim(*xlim)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.title.set_fontsize(9)


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return f"figures/{path.name}"


def _window_ylim(xs: list[np.ndarray], ys: list[np.ndarray], lo: float, hi: float) -> tuple[float, float]:
    sel = [y[(x >= lo) & (x <= hi)] for x, y in zip(xs, ys)]
    sel = [s for s in sel if s.size]
    if not sel:
        return (-1.0, 1.0)
    a, b = float(min(s.min() for s in sel)), float(max(s.max() for s in sel))
    pad = 0.1 * (b - a) or 1.0
    return a - pad, b + pad


def _reps(trs) -> str:
    reps = sorted({int(tr.get("rep", 0)) for _, tr in trs})
    return "rep " + ", ".join(map(str, reps))


def _first_period(meta: dict, inp: str) -> float:
    f_hz = float(meta.get("inputs", {}).get(inp, {}).get("frequency_hz") or 0.0)
    return 1.0 / f_hz if f_hz > 0 else 0.0


def make_figures(out: Path, doc: dict, traces: dict) -> list[tuple[str, str]]:
    """-> [(caption, relative path)]. `traces[(exp, cond, inp, ctrl)]` = the npz arrays (t, xr, x, e,
    rep) of rep 0, or of the first rep without a fault if rep 0 faulted."""
    import matplotlib
    matplotlib.use("Agg")
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    results, meta = doc.get("results", {}), doc.get("meta", {})
    return (_step_figures(figdir, results, traces) + _tracking_figures(figdir, results, meta, traces)
            + _phase_figures(figdir, meta, traces) + _lambda_figures(figdir, meta, traces))


def _star(trs) -> str:
    return " (* beyond the paper: with feedforward)" if any(c in FF_CONTROLLERS for c, _ in trs) else ""


def _step_figures(figdir: Path, results: dict, traces: dict) -> list[tuple[str, str]]:
    """Figs. 5/6: step responses, with the +-100 nm zoom around the target."""
    figs = []
    for cond, inp in present(results, "positioning", CONDITIONS, STEPS):
        trs = [(c, traces[k]) for c in ALL_CONTROLLERS if (k := ("positioning", cond, inp, c)) in traces]
        if not trs:
            continue
        fig, (a0, a1) = _axes(1, 2, f"Step responses, {_tag(cond, inp)} ({_reps(trs)})")
        _plot(a0, [(LABEL[c], tr["t"], tr["x"] * 1e3, COLOR[c]) for c, tr in trs]
              + [("reference", trs[0][1]["t"], trs[0][1]["xr"] * 1e3, "k")], "t, s", "x, mm")
        t_in = [tr["t"][np.flatnonzero(np.abs(tr["e"]) < 20 * BAND_M)] for _, tr in trs]
        t_lo = min((float(ti[0]) for ti in t_in if ti.size), default=0.0)
        _plot(a1, [(LABEL[c], tr["t"], (tr["x"] - tr["xr"]) * 1e9, COLOR[c]) for c, tr in trs], "t, s",
              "x - xr, nm", "zoom: +-100 nm band", ylim=(-5 * BAND_M * 1e9, 5 * BAND_M * 1e9),
              xlim=(max(0.0, t_lo - 0.05), float(trs[0][1]["t"][-1])), band=BAND_M * 1e9)
        figs.append((f"Step responses, {_tag(cond, inp)}{_star(trs)}", _save(fig, figdir / f"step-{cond}-{inp}.png")))
    return figs


def _tracking_figures(figdir: Path, results: dict, meta: dict, traces: dict) -> list[tuple[str, str]]:
    """Figs. 7/8: tracking errors, the first period (not in the indexes) shaded."""
    figs = []
    for cond, inp in present(results, "tracking", CONDITIONS, SINES):
        trs = [(c, traces[("tracking", cond, inp, c)]) for c in ALL_CONTROLLERS
               if ("tracking", cond, inp, c) in traces]
        if not trs:
            continue
        fig, (a0,) = _axes(1, 1, f"Tracking error, {_tag(cond, inp)} ({_reps(trs)})", size=(8.0, 3.5))
        p1 = _first_period(meta, inp)
        _plot(a0, [(LABEL[c], tr["t"], tr["e"] * 1e6, COLOR[c]) for c, tr in trs], "t, s", "e = xr - x, um",
              ylim=_window_ylim([tr["t"] for _, tr in trs], [tr["e"] * 1e6 for _, tr in trs], p1, np.inf))
        a0.axvspan(0.0, p1, color="0.92", zorder=0, label="first period (not in the indexes)")
        figs.append((f"Tracking error, {_tag(cond, inp)}{_star(trs)}", _save(fig, figdir / f"tracking-{cond}-{inp}.png")))
    return figs


def _phase_figures(figdir: Path, meta: dict, traces: dict) -> list[tuple[str, str]]:
    """Figs. 4a/4b: phase plane e vs e' (by the law's D(z)) with the NCT e' = -h(e), default condition."""
    figs = []
    design = meta.get("design") or {}
    td_s = float(design.get("td_s", 1.0 / (2 * float(design.get("beta_1_per_s", 110.0)))))
    nct_e, nct_de = np.asarray(design.get("nct_e_m", [])), np.asarray(design.get("nct_de_m_per_s", []))
    for inp in STEPS:
        trs = [(c, traces[("positioning", "default", inp, c)]) for c in ("ar-cm", "cm")
               if ("positioning", "default", inp, c) in traces]
        if not trs:
            continue
        height = max(float(np.max(np.abs(tr["e"]))) for _, tr in trs)
        es, des = [], []
        for _, tr in trs:
            period_s = float(np.median(np.diff(tr["t"]))) if tr["t"].size > 1 else 400e-6
            es.append(tr["e"])
            des.append(filtered_derivative_series(tr["e"], period_s, td_s))
        curves = [(LABEL[c], e, de, COLOR[c]) for (c, _), e, de in zip(trs, es, des)]
        if nct_e.size >= 2:
            eg = np.linspace(-height, height, 2001)
            curves.append(("NCT", eg, -np.sign(eg) * np.interp(np.abs(eg), nct_e, nct_de), "k"))
        fig, (a0, a1) = _axes(1, 2, f"Phase plane, {_tag('default', inp)} "
                                    f"({_reps(trs)}; e' by D(z), Td = {fmt(td_s)} s)")
        _plot(a0, [(lb, x * 1e3, y * 1e3, col) for lb, x, y, col in curves], "e, mm", "e', mm/s",
              xlim=(-0.05 * height * 1e3, 1.05 * height * 1e3),
              ylim=tuple(v * 1e3 for v in _window_ylim(es, des, -0.05 * height, 1.05 * height)))
        z = 0.01 * height   # zoom: 1 % of the step around the origin
        _plot(a1, [(lb, x * 1e6, y * 1e6, col) for lb, x, y, col in curves], "e, um", "e', um/s",
              "zoom near the origin", xlim=(-0.3 * z * 1e6, z * 1e6),
              ylim=tuple(v * 1e6 for v in _window_ylim(es, des, -0.3 * z, z)))
        figs.append((f"Phase plane AR-CM vs CM, {_tag('default', inp)}",
                     _save(fig, figdir / f"phase-default-{inp}.png")))
    return figs


def _lambda_figures(figdir: Path, meta: dict, traces: dict) -> list[tuple[str, str]]:
    """Figs. 3b/3c: lambda = 1/(n beta) selection, 0.1 mm step and 1 mm / 1 Hz tracking."""
    figs = []
    lam = [(c, traces[("lambda", "default", LAMBDA_STEP, c)]) for c in ("ar-cm_n1", "ar-cm_n2", "ar-cm_n3")
           if ("lambda", "default", LAMBDA_STEP, c) in traces]
    lam_s = [(c, traces[("lambda", "default", LAMBDA_SINE, c)]) for c in ("ar-cm_n1", "ar-cm_n2", "ar-cm_n3")
             if ("lambda", "default", LAMBDA_SINE, c) in traces]
    if lam or lam_s:
        fig, (a0, a1, a2) = _axes(1, 3, f"lambda = 1/(n beta) selection ({_reps(lam + lam_s)})", size=(13.0, 3.8))
        lc = {"ar-cm_n1": "C0", "ar-cm_n2": "C2", "ar-cm_n3": "C3"}
        lab = {c: c.split("_")[-1].replace("n", "n = ") for c in lc}
        if lam:
            _plot(a0, [(lab[c], tr["t"], tr["x"] * 1e3, lc[c]) for c, tr in lam], "t, s", "x, mm", "0.1 mm step")
            _plot(a1, [(lab[c], tr["t"], tr["e"] * 1e9, lc[c]) for c, tr in lam], "t, s", "e, nm",
                  "0.1 mm step, residual error", ylim=(-3 * BAND_M * 1e9, 3 * BAND_M * 1e9), band=BAND_M * 1e9)
        if lam_s:
            p1 = _first_period(meta, LAMBDA_SINE)
            _plot(a2, [(lab[c], tr["t"], tr["e"] * 1e6, lc[c]) for c, tr in lam_s], "t, s", "e, um",
                  "sine 1 mm, 1 Hz, tracking error (first period shaded)",
                  ylim=_window_ylim([tr["t"] for _, tr in lam_s], [tr["e"] * 1e6 for _, tr in lam_s], p1, np.inf))
            a2.axvspan(0.0, p1, color="0.92", zorder=0)
        figs.append(("lambda selection: 0.1 mm step and 1 mm / 1 Hz tracking (Fig. 3b/3c)",
                     _save(fig, figdir / "lambda.png")))
    return figs


# -- report ----------------------------------------------------------------------------
def _ctrl_key(run: dict) -> str:
    return run["controller"] + (f"_n{run['n']}" if run.get("n") else "")


def scan_faults(out: Path, runs: list[dict]) -> dict[str, str]:
    """run_id -> "fault <name> from t = .. s" for runs whose trace carries the fault flag
    (recorder bit 1, code in bits 8-15)."""
    try:
        from hal.errors import FAULT_NAMES
    except ImportError:       # the report must not depend on the rest of the tree
        FAULT_NAMES = {}
    found = {}
    for r in runs:
        p = out / r.get("trace", "")
        if not r.get("trace") or not p.is_file():
            continue
        with np.load(p) as z:
            flags = z["flags"]
            bad = np.flatnonzero(flags & FLAG_FAULT)
            if bad.size:
                code = int(flags[bad[0]]) >> FLAG_CODE_SHIFT & 0xFF
                found[r["run_id"]] = f"fault {FAULT_NAMES.get(code, code)} from t = {fmt(float(z['t'][bad[0]]))} s"
    return found


def pick_traces(out: Path, runs: list[dict], faults: dict[str, str]) -> dict:
    """(exp, cond, inp, ctrl) -> arrays of rep 0, or of the lowest rep without a fault."""
    best: dict = {}
    for r in sorted(runs, key=lambda r: r.get("rep", 0)):
        key = (r["experiment"], r["condition"], r["input"], _ctrl_key(r))
        if not r.get("trace") or not (out / r["trace"]).is_file():
            continue
        if key not in best or (best[key]["run_id"] in faults and r["run_id"] not in faults):
            best[key] = r
    traces = {}
    for key, r in best.items():
        with np.load(out / r["trace"]) as z:
            traces[key] = {k: z[k] for k in ("t", "xr", "x", "e")} | {"rep": r.get("rep", 0)}
    return traces


def _header(doc: dict, paper_path: Path | None) -> list[str]:
    meta = doc.get("meta", {})
    ec, st, ds = meta.get("experiment", {}), meta.get("stage", {}), meta.get("design", {})
    g = lambda d, k: fmt(d.get(k)) if isinstance(d.get(k), (int, float)) else str(d.get(k, "-"))  # noqa: E731
    lines = [
        "# Experiment report: AR-CM NCTF vs CM NCTF vs PDDO on the emulated stage", "",
        f"- command: `{meta.get('command', '-')}`",
        f"- created: {meta.get('created', '-')}; design file: `{meta.get('design_file', '-')}`",
        f"- repetitions: {ec.get('reps', '-')} (noise seeds 1000 + rep); interferometer noise "
        f"{fmt((ec.get('sensor_noise_m') or 0) * 1e9)} nm rms, resolution "
        f"{fmt((st.get('sensor_resolution_m') or 0) * 1e9)} nm; "
        f"period {fmt((ec.get('period_s') or 0) * 1e6)} us",
        f"- stage: mass {g(st, 'mass_kg')} kg, force constant {g(st, 'force_constant_n_per_a')} N/A, viscous "
        f"{g(st, 'viscous_n_s_per_m')} N s/m, Coulomb {g(st, 'coulomb_n')} N, static {g(st, 'static_n')} N, "
        f"Stribeck velocity {g(st, 'stribeck_velocity_m_per_s')} m/s, current limit {g(st, 'current_limit_a')} A, "
        f"delay {g(st, 'delay_periods')} periods",
        "- conditions: " + ", ".join(f"{k} {v or '(nominal)'}" for k, v in meta.get("conditions", {}).items()),
        f"- design: beta {g(ds, 'beta_1_per_s')} 1/s, n {g(ds, 'n')} (lambda {g(ds, 'lambda_s')} s), "
        f"Td {g(ds, 'td_s')} s, zeta {g(ds, 'zeta')}, wn {g(ds, 'wn_rad_per_s')} rad/s, "
        f"Kp {g(ds, 'kp_a_s_per_m')} A s/m, Ki {g(ds, 'ki_a_per_m')} A/m",
        f"- {len(doc.get('runs', []))} runs, {fmt(meta.get('simulated_s'))} simulated s "
        f"in {fmt(meta.get('wall_s'))} s wall "
        f"with {meta.get('jobs', '-')} processes",
        f"- paper values: `{shown_path(paper_path)}`" if paper_path else
        "- paper values: **paper-results.toml not found; the tables show our numbers only**",
        "",
        "Indexes (controller/study/metrics.py): t_r = 10-90 % rise time (the paper does not define it); OS = overshoot past "
        "the target in % of the step; t_s = time after which |e| stays below 100 nm (the record length if it never "
        "does, as the paper's 1.799 s); accuracy = max |e| over the last 0.2 s of the record; tracking max |xr - x| "
        "and e_rms over whole periods after the first. Standard deviations are sample (ddof = 1) over the reps.",
        "",
    ]
    return lines


def shown_path(path) -> str:
    """Package files relative to the install (controller/data/...); others as given."""
    root = Path(str(files("controller"))).parent
    p = Path(path).resolve()
    if p.is_relative_to(root):
        return os.path.relpath(p, root)
    return str(path)


def write_report(out_dir: Path | str, paper_toml: Path | str | None = None) -> Path:
    out = Path(out_dir)
    doc = json.loads((out / "results.json").read_text())
    results, runs, meta = doc.get("results", {}), doc.get("runs", []), doc.get("meta", {})
    paper_path = Path(paper_toml) if paper_toml is not None else find_paper_toml()
    paper = tomllib.loads(paper_path.read_text()) if paper_path is not None and paper_path.is_file() else None
    if paper is None:
        paper_path = None
    record_s = {k: float(v["record_s"]) for k, v in meta.get("inputs", {}).items() if "record_s" in v}

    faults = scan_faults(out, runs)
    faulted_cases: dict = {}
    for r in runs:
        if r["run_id"] in faults:
            faulted_cases.setdefault((r["experiment"], r["condition"], r["input"]), []).append(
                f"{LABEL.get(_ctrl_key(r), _ctrl_key(r))} rep {r.get('rep')}")
    figs = make_figures(out, doc, pick_traces(out, runs, faults))

    lines = _header(doc, paper_path)
    lines += ["## Positioning (Tables 3, 4)", "",
              "Each cell: ours (paper). The paper prints no positioning table for the default condition and no "
              "accuracy values.", ""]
    lines += positioning_tables(results, paper, faulted_cases)
    lines += ["## Tracking (Tables 5-7)", ""] + tracking_tables(results, paper, faulted_cases)
    lines += ["## lambda selection (Fig. 3b/3c, section 3.2 IV)", "",
              "AR-CM, default condition, averages over the reps.", ""]
    lines += lambda_table(results)
    lines += ["## Claims of the paper", "",
              "Evaluated on our means over the reps. A claim quantified over several conditions/inputs is "
              "**partly** when it holds in some of them only.", ""]
    claims_text = (paper or {}).get("claims", {})
    if claims_text:
        lines += ["Paper statements: " + "; ".join(f"{k}: {v}" for k, v in claims_text.items()), ""]
    for cid, text, verdict, why in evaluate_claims(results, record_s):
        lines.append(f"- **{cid}** {text}: **{verdict}**. {why}")
    lines += [""]
    lines += ["## Runs with a fault", "", "Their indexes are in the means above (a faulted run counts as it "
              "recorded); figures use the lowest rep without a fault.", ""]
    lines += [f"- {rid}: {why}" for rid, why in sorted(faults.items())] or ["None."]
    lines += [""]
    lines += ["## Figures", ""]
    for caption, rel in figs:
        lines += [f"### {caption}", "", f"![{caption}]({rel})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="experiment output directory (with results.json and traces/)")
    p.add_argument("--paper", default=None, help="paper-results.toml (default: the bundled controller/data/paper-results.toml)")


def run(args: argparse.Namespace) -> int:
    if not (Path(args.dir) / "results.json").is_file():
        print(f"nctf report: {Path(args.dir) / 'results.json'} not found", file=sys.stderr)
        return 2
    print(f"wrote {write_report(args.dir, args.paper)}")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m tools.report", description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
