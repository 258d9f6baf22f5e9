"""`nctf bench tracking`: moves and the paper's sines on the emulated stage (1 nm
sensor noise, the committed design), each law with and without the feedforward from
the reference (controller.laws.feedforward, beyond the paper), in the same run: the figures
of issue 14 (docs/benchmarks.md). Means over `--reps` noise seeds (1000 + rep, as
`nctf experiment`). Steps are left out: for a step the reference's derivatives are 0
and the feedforward is exactly 0 (the experiment tables show them).
`--causes`: the cases where the feedforward settled slower than the law alone, re-run
with the feedforward's model corrected term by term to the condition's plant, on a
frictionless stage and with the stage's Coulomb friction scaled (law alone); PDDO-B's
d_hat after the stop split into the observer's nominal-mass tail and the rest; AR-CM's
structural t_s bound (docs/benchmarks.md: which part of the loss is which)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from sim_backend.params import CONDITIONS as _STAGE_CONDITIONS

from controller.study.experiments import INPUTS, Input

#: the moves of issue 14 and the paper's two sines
MOVES: dict[str, Input] = {
    "move_2mm_10mmps": Input("move_2mm_10mmps", "move", height_m=2e-3, v_max_m_per_s=10e-3, a_max_m_per_s2=0.5,
                             record_s=1.5),
    "move_2mm_5mmps": Input("move_2mm_5mmps", "move", height_m=2e-3, v_max_m_per_s=5e-3, a_max_m_per_s2=0.1,
                            record_s=1.5),
    "move_10mm_50mmps": Input("move_10mm_50mmps", "move", height_m=10e-3, v_max_m_per_s=50e-3, a_max_m_per_s2=1.0,
                              record_s=1.5),
}
SINES = ("sine_1mm_0p5hz", "sine_50um_1hz")
LABEL = {"move_2mm_10mmps": "move 2 mm, 10 mm/s, 0.5 m/s^2", "move_2mm_5mmps": "move 2 mm, 5 mm/s, 0.1 m/s^2",
         "move_10mm_50mmps": "move 10 mm, 50 mm/s, 1 m/s^2", "sine_1mm_0p5hz": "sine 1 mm, 0.5 Hz",
         "sine_50um_1hz": "sine 50 um, 1 Hz"}
CONDITIONS = tuple(_STAGE_CONDITIONS)      # section 4's conditions, sim_backend.params
LAWS = ("ar-cm", "pddo-b")
#: the paper's AR-CM tracking figures at the default condition (Table 5), um
PAPER_AR_CM = {"sine_1mm_0p5hz": (1.26, 0.225), "sine_50um_1hz": (1.13, 0.341)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reps", type=int, default=5, help="noise seeds per case (default 5)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--design", default="config/design/sim-default.toml")
    p.add_argument("--laws", default=",".join(LAWS), help="comma-separated laws (each with and without +ff)")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    p.add_argument("--causes", action="store_true",
                   help="instead: the cases where the feedforward settled slower, with the feedforward's model "
                        "corrected term by term to the condition's plant (one seed)")


_W: dict = {}


def _init(design_path: str) -> None:
    from controller.laws.design_data import load_design
    from controller.laws.feedforward import load_feedforward
    from controller.laws.pddo import load_pddo_all
    from config import resolve as resolve_config
    design_path = resolve_config(design_path)   # a path, or the bundled file of that name
    _W.update(design=load_design(design_path), ffd=load_feedforward(design_path), pddo=load_pddo_all())


def _one(job: tuple[str, str, str, int]) -> dict:
    from controller.study.experiments import simulate
    from controller.study.metrics import sine_metrics, step_metrics
    from sim_backend.params import StageParams
    cond, inp_name, ctrl, rep = job
    inp = MOVES.get(inp_name) or INPUTS[inp_name]
    stage = StageParams(sensor_noise_m=1e-9).with_condition(cond)
    tr = simulate(ctrl, stage, _W["design"], _W["pddo"], inp, seed=1000 + rep, feedforward=_W["ffd"])
    if inp.kind == "move":
        m = step_metrics(tr["t"], tr["xr"], tr["x"], 0.0, 0.0, inp.height_m)
        m = {"max_err_m": float(np.max(np.abs(tr["e"]))), "os_pct": m["os_pct"], "ts_s": m["ts_s"],
             "i_max_a": float(np.max(np.abs(tr["i"])))}
    else:
        m = sine_metrics(tr["t"], tr["xr"], tr["x"], inp.frequency_hz, 0.0)
    return {"condition": cond, "input": inp_name, "controller": ctrl, "rep": rep, **m}


def measure(reps: int, jobs: int, design: str, laws: tuple[str, ...]) -> dict:
    """results[cond][input][controller][metric] = mean over reps."""
    ctrls = [c for law in laws for c in (law, law + "+ff")]
    todo = [(c, i, k, r) for c in CONDITIONS for i in (*MOVES, *SINES) for k in ctrls for r in range(reps)]
    with ProcessPoolExecutor(max_workers=max(1, jobs), initializer=_init, initargs=(design,)) as pool:
        rows = list(pool.map(_one, todo, chunksize=4))
    out: dict = {}
    for r in rows:
        leaf = out.setdefault(r["condition"], {}).setdefault(r["input"], {}).setdefault(r["controller"], {})
        for k, v in r.items():
            if k not in ("condition", "input", "controller", "rep"):
                leaf.setdefault(k, []).append(v)
    for cond in out.values():
        for inp in cond.values():
            for ctrl, ms in inp.items():
                inp[ctrl] = {k: float(np.mean(v)) for k, v in ms.items()}
    return out


def table(res: dict, laws: tuple[str, ...]) -> list[str]:
    lines = ["| condition | input | law | max abs(e) um | OS % | t_s s | e_rms um | with FF: max abs(e) um | OS % | "
             "t_s s | e_rms um |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda v, s=1.0, p=".3g": "-" if v is None else format(v * s, p)  # noqa: E731
    for cond in CONDITIONS:
        for inp in (*MOVES, *SINES):
            for law in laws:
                a, b = res[cond][inp][law], res[cond][inp][law + "+ff"]
                cells = []
                for m in (a, b):
                    cells += [f(m["max_err_m"], 1e6), f(m.get("os_pct"), 1.0, ".3f") if "os_pct" in m else "-",
                              f(m.get("ts_s"), 1.0, ".3f") if "ts_s" in m else "-",
                              f(m.get("e_rms_m"), 1e6) if "e_rms_m" in m else "-"]
                lines.append(f"| {cond} | {LABEL[inp]} | {law.upper()} | " + " | ".join(cells) + " |")
    return lines


def run(args: argparse.Namespace) -> int:
    from tools.bench import machine
    laws = tuple(x for x in args.laws.split(",") if x)
    t0 = time.monotonic()
    if args.causes:
        lines = causes(args.jobs, args.design)
        print(f"# where the feedforward's t_s losses come from (emulated stage, 1 nm noise, seed 1000, {args.design}),"
              f" {machine()}, {time.monotonic() - t0:.0f} s wall")
        print("\n".join(lines))
        return 0
    res = measure(args.reps, args.jobs, args.design, laws)
    wall = time.monotonic() - t0
    print(f"# tracking with and without feedforward (emulated stage, 1 nm noise, {args.design}, mean of "
          f"{args.reps} seeds, same run), {machine()}, {wall:.0f} s wall")
    print("\n".join(table(res, laws)))
    d = res["default"]
    print("\npaper's AR-CM (Table 5, default): " + "; ".join(
        f"{LABEL[i]}: max {p[0]} um, e_rms {p[1]} um (AR-CM+FF here: {d[i]['ar-cm+ff']['max_err_m'] * 1e6:.3g}, "
        f"{d[i]['ar-cm+ff']['e_rms_m'] * 1e6:.3g} um)" for i, p in PAPER_AR_CM.items() if "ar-cm+ff" in d[i]))
    if args.json:
        Path(args.json).write_text(json.dumps({"command": "nctf bench tracking " + " ".join(sys.argv[3:]),
                                               "reps": args.reps, "results": res}, indent=1))
    return 0


# -- `--causes`: where the feedforward's losses under mass x2 / friction x4 come from -----------
#: the cases in which the feedforward settled slower than the law alone (docs/benchmarks.md)
CAUSE_CASES = (("friction_x4", "move_10mm_50mmps", "ar-cm"), ("mass_x2", "move_2mm_10mmps", "pddo-b"),
               ("mass_x2", "move_2mm_5mmps", "pddo-b"), ("mass_x2", "move_10mm_50mmps", "pddo-b"))
VARIANTS = ("off", "nominal", "no friction term", "condition's viscous", "condition's Coulomb+static",
            "condition's plant", "frictionless stage: off", "frictionless stage: nominal",
            "stage Coulomb x0.5: off", "stage Coulomb x1.5: off")


def condition_feedforward(ffd, stage) -> object:
    """The [feedforward] table the design procedure would identify on `stage` itself
    (every term per unit of the effective mass, eq. 1): the model without the error
    that the default-condition design makes under mass x2 / friction x4."""
    import dataclasses
    m = stage.m_eff_kg
    return dataclasses.replace(
        ffd, gain_m_per_s2_per_a=stage.force_constant_n_per_a / m, alpha_1_per_s=stage.cn_eff_n_s_per_m / m,
        coulomb_m_per_s2=stage.fc_eff_n / m, static_m_per_s2=stage.fs_eff_n / m,
        presliding_stiffness_1_per_s2=stage.bristle_stiffness_n_per_m / m,
        presliding_damping_1_per_s=stage.bristle_damping_n_s_per_m / m)


def _cause(job: tuple[str, str, str, str]) -> dict:
    import dataclasses
    from controller.study.experiments import simulate
    from controller.study.metrics import step_metrics
    from sim_backend.params import StageParams
    cond, inp_name, law, variant = job
    inp = MOVES[inp_name]
    stage = StageParams(sensor_noise_m=1e-9).with_condition(cond)
    ffd = _W["ffd"]
    true = condition_feedforward(ffd, stage)
    ctrl = law + "+ff"
    if variant == "off":
        ctrl = law
    elif variant == "no friction term":
        ffd = dataclasses.replace(ffd, coulomb_m_per_s2=0.0, static_m_per_s2=0.0)
    elif variant == "condition's viscous":
        ffd = dataclasses.replace(ffd, alpha_1_per_s=true.alpha_1_per_s)
    elif variant == "condition's Coulomb+static":
        ffd = dataclasses.replace(ffd, coulomb_m_per_s2=true.coulomb_m_per_s2, static_m_per_s2=true.static_m_per_s2)
    elif variant == "condition's plant":
        ffd = true
    elif variant.startswith("frictionless stage"):
        stage = dataclasses.replace(stage, coulomb_scale=0.0)
        ffd = dataclasses.replace(ffd, coulomb_m_per_s2=0.0, static_m_per_s2=0.0)
        ctrl = law if variant.endswith("off") else ctrl
    elif variant.startswith("stage Coulomb x"):
        # the law alone on a stage whose Coulomb and static friction differ from the condition's:
        # how much of its t_s is the friction's doing (the feedforward is not involved)
        scale = float(variant.split()[2][1:-1])     # "stage Coulomb x0.5: off" -> 0.5
        stage = dataclasses.replace(stage, coulomb_scale=stage.coulomb_scale * scale)
        ctrl = law
    tr = simulate(ctrl, stage, _W["design"], _W["pddo"], inp, seed=1000, feedforward=ffd)
    m = step_metrics(tr["t"], tr["xr"], tr["x"], 0.0, 0.0, inp.height_m)
    # where the stage sits 0.2 s after the reference has stopped (trapezoid: h/v + v/a)
    t_end_s = inp.height_m / inp.v_max_m_per_s + inp.v_max_m_per_s / inp.a_max_m_per_s2
    e_after = tr["e"][int(np.searchsorted(tr["t"], t_end_s + 0.2))]
    out = {"job": job, "max_err_m": float(np.max(np.abs(tr["e"]))), "os_pct": m["os_pct"], "ts_s": m["ts_s"],
           "e_after_m": float(e_after)}
    if law == "pddo-b" and variant in ("off", "nominal", "frictionless stage: off", "frictionless stage: nominal"):
        out["dob"] = dob_parts(tr, _W["pddo"][law], stage, t_end_s)
    if law == "ar-cm" and variant == "nominal":
        out["bound"] = settling_bound(tr, stage, _W["design"], ffd, inp, t_end_s)
    return out


def dob_parts(tr: dict, params, stage, t_end_s: float) -> tuple[float, float]:
    """PDDO's d_hat split after the stop: the part the observer's nominal mass leaves,
    -((M - Mn)/Kfn) Q s^2 {x}, a function of the measured motion alone (the same with
    and without feedforward), and the rest (friction and viscous force against the
    feedforward's model), each at its peak after the stop [A] (signed)."""
    from controller.laws.filters import tustin_lowpass2_s2
    period = float(tr["t"][1] - tr["t"][0])
    q = tustin_lowpass2_s2(params.observer_bandwidth_rad_per_s, params.observer_damping, period)
    q.reset(float(tr["x"][0]))
    dm = (stage.m_eff_kg - params.nominal_mass_kg) / params.nominal_force_constant_n_per_a
    inertia = -dm * np.array([q.step(float(x)) for x in tr["x"]])
    rest = tr["u_p2"] - inertia
    after = tr["t"] >= t_end_s
    pick = lambda a: float(a[after][np.argmax(np.abs(a[after]))])  # noqa: E731
    return pick(inertia), pick(rest)


def settling_bound(tr: dict, stage, design, ffd, inp: Input, t_end_s: float, band_m: float = 100e-9) -> dict:
    """AR-CM under friction x4 with the nominal feedforward: a lower bound of t_s from
    the loop's structure. The viscous force the model misses, (cn - alpha_n M) v, falls
    in the deceleration as a ramp of (cn - alpha_n M) a / Kf [A/s], which the PI on
    u_p = e' + beta e follows with the lag e_lag = ramp / (Ki beta); the table stops
    there, in pre-sliding, and comes back at the law's linear rate against the
    bristle, tau = (k_b + Kf Kp beta) / (Kf Ki beta), k_b the bristle's unloading
    stiffness (read from the trace: current change x Kf / travel). So
    t_s >= t_stop + tau ln(e_lag / band)."""
    kf = stage.force_constant_n_per_a
    dcn = stage.cn_eff_n_s_per_m - ffd.alpha_1_per_s * kf / ffd.gain_m_per_s2_per_a
    ki_beta = design.ki_a_per_m * design.beta_1_per_s
    e_lag = dcn * inp.a_max_m_per_s2 / kf / ki_beta
    t, e, i = tr["t"], tr["e"], tr["i"]
    k0, k1 = int(np.searchsorted(t, t_end_s + 0.01)), int(np.searchsorted(t, t_end_s + 0.25))
    k_b = abs((i[k0] - i[k1]) * kf / (e[k1] - e[k0]))
    tau = (k_b + kf * design.kp_a_s_per_m * design.beta_1_per_s) / (kf * ki_beta)
    e_stop = float(-np.min(e[(t > t_end_s - 0.05) & (t < t_end_s + 0.05)]))
    return {"e_lag_m": e_lag, "e_stop_m": e_stop, "k_b_n_per_m": k_b, "tau_s": tau,
            "ts_bound_s": t_end_s + tau * float(np.log(e_lag / band_m)),
            "tau_measured_s": float(-1.0 / np.polyfit(t[k0:k1], np.log(np.abs(e[k0:k1])), 1)[0])}


def causes(jobs: int, design: str) -> list[str]:
    todo = [(c, i, law, v) for c, i, law in CAUSE_CASES for v in VARIANTS]
    with ProcessPoolExecutor(max_workers=max(1, jobs), initializer=_init, initargs=(design,)) as pool:
        rows = list(pool.map(_cause, todo))
    lines = ["| condition | input | law | feedforward | max abs(e) um | OS % | t_s s | e 0.2 s after the stop um |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c, i, law, v = r["job"]
        lines.append(f"| {c} | {LABEL[i]} | {law.upper()} | {v} | {r['max_err_m'] * 1e6:.3g} | {r['os_pct']:.3f} | "
                     f"{r['ts_s']:.3f} | {r['e_after_m'] * 1e6:.3g} |")
    lines += ["", "PDDO-B, mass x2: d_hat after the stop, peak of each part, mA: the observer's nominal-mass part "
              "-((M - Mn)/Kfn) Q s^2{x} (a function of the measured motion) / the rest (friction and viscous force "
              "against the feedforward's model)", "",
              "| input | feedforward | nominal-mass part mA | rest mA |", "|---|---|---|---|"]
    for r in rows:
        if "dob" in r:
            c, i, law, v = r["job"]
            lines.append(f"| {LABEL[i]} | {v} | {r['dob'][0] * 1e3:.1f} | {r['dob'][1] * 1e3:.1f} |")
    for r in rows:
        if "bound" in r:
            b = r["bound"]
            lines += ["", f"AR-CM, friction x4, {LABEL[r['job'][1]]}, nominal feedforward: ramp lag e_lag = "
                      f"{b['e_lag_m'] * 1e6:.2f} um (stop measured {b['e_stop_m'] * 1e6:.2f} um past the target), "
                      f"bristle unloading stiffness {b['k_b_n_per_m']:.3g} N/m, tau = {b['tau_s'] * 1e3:.0f} ms "
                      f"(measured {b['tau_measured_s'] * 1e3:.0f} ms): t_s >= {b['ts_bound_s']:.3f} s "
                      f"(law alone {next(x['ts_s'] for x in rows if x['job'][:3] == r['job'][:3] and x['job'][3] == 'off'):.3f} s)"]
    return lines
