"""`nctf bench tracking`: moves and the paper's sines on the emulated stage (1 nm
sensor noise, the committed design), each law with and without the feedforward from
the reference (controller.feedforward, beyond the paper), in the same run: the figures
of issue 14 (docs/benchmarks.md). Means over `--reps` noise seeds (1000 + rep, as
`nctf experiment`). Steps are left out: for a step the reference's derivatives are 0
and the feedforward is exactly 0 (the experiment tables show them)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from controller.experiments import INPUTS, Input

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
CONDITIONS = ("default", "mass_x2", "friction_x4")
LAWS = ("ar-cm", "pddo-b")
#: the paper's AR-CM tracking figures at the default condition (Table 5), um
PAPER_AR_CM = {"sine_1mm_0p5hz": (1.26, 0.225), "sine_50um_1hz": (1.13, 0.341)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reps", type=int, default=5, help="noise seeds per case (default 5)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--design", default="config/design/sim-default.toml")
    p.add_argument("--laws", default=",".join(LAWS), help="comma-separated laws (each with and without +ff)")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")


_W: dict = {}


def _init(design_path: str) -> None:
    from controller.design_data import load_design
    from controller.feedforward import load_feedforward
    from controller.laws.pddo import load_pddo_all
    _W.update(design=load_design(design_path), ffd=load_feedforward(design_path), pddo=load_pddo_all())


def _one(job: tuple[str, str, str, int]) -> dict:
    from controller.experiments import simulate
    from controller.metrics import sine_metrics, step_metrics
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
