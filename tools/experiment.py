"""`nctf experiment --out DIR`: the paper's experiments (section 4 and Fig. 3b/3c) on
the emulated stage, five repetitions with different noise seeds, farmed out to a
process pool. Writes DIR/results.json, DIR/traces/<run_id>.npz and DIR/report.md
(with figures)."""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from controller.laws.design_data import NctfDesign, load_design
from controller.study.experiments import INPUTS, RunSpec, run_closed_loop, run_metrics
from controller.laws.pddo import load_pddo_all
from controller.laws.registry import paper_design
from hal import config as cfg
from controller.laws.base import LAW_NAMES
from sim_backend.params import CONDITIONS, StageParams

DEFAULT_DESIGN = "config/design/sim-default.toml"
#: the paper's four controllers, then two beyond the paper (feedforward from the reference,
#: controller.laws.feedforward); the report marks those
PAPER_CONTROLLERS = LAW_NAMES
FF_CONTROLLERS = ("ar-cm+ff", "pddo-b+ff")
CONTROLLERS = PAPER_CONTROLLERS + FF_CONTROLLERS


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    reps: int = dataclasses.field(default=5, metadata=cfg.rng(1, 100, "repetitions per case"))
    sensor_noise_m: float = dataclasses.field(default=1.0e-9, metadata=cfg.rng(0.0, 1e-6, "interferometer noise rms"))
    period_s: float = dataclasses.field(default=400e-6, metadata=cfg.rng(1e-5, 1e-2, "sampling period"))
    conditions: list[str] = dataclasses.field(default_factory=lambda: list(CONDITIONS))
    positioning_inputs: list[str] = dataclasses.field(default_factory=lambda: ["step_1mm", "step_5mm"])
    tracking_inputs: list[str] = dataclasses.field(default_factory=lambda: ["sine_1mm_0p5hz", "sine_50um_1hz"])
    lambda_inputs: list[str] = dataclasses.field(default_factory=lambda: ["step_0p1mm", "sine_1mm_1hz"])
    lambda_n: list[int] = dataclasses.field(default_factory=lambda: [1, 2, 3])


def all_specs(ec: ExperimentConfig, controllers: tuple[str, ...] = CONTROLLERS) -> list[RunSpec]:
    specs = []
    for cond in ec.conditions:
        for exp, inputs in (("positioning", ec.positioning_inputs), ("tracking", ec.tracking_inputs)):
            for inp in inputs:
                for ctrl in controllers:
                    for rep in range(ec.reps):
                        specs.append(RunSpec(exp, cond, inp, ctrl, rep))
    for inp in ec.lambda_inputs:
        for n in ec.lambda_n:
            for rep in range(ec.reps):
                specs.append(RunSpec("lambda", "default", inp, "ar-cm", rep, n=n))
    return specs


# -- worker side (module-level for pickling) ------------------------------------------
_W: dict = {}


def _init_worker(stage: StageParams, design: NctfDesign, pddo: dict, period_s: float, traces_dir: str,
                 feedforward=None) -> None:
    _W.update(stage=stage, design=design, pddo=pddo, period_s=period_s, traces_dir=traces_dir, ff=feedforward)


def _do_run(spec: RunSpec) -> dict:
    trace = run_closed_loop(spec, _W["stage"], _W["design"], _W["pddo"], _W["period_s"], feedforward=_W["ff"])
    metrics = run_metrics(spec, trace, _W["stage"].initial_position_m)
    path = Path(_W["traces_dir"]) / f"{spec.run_id}.npz"
    np.savez_compressed(path, **{k: trace[k] for k in ("t", "xr", "x", "e", "i", "u_p1", "u_p2", "integral", "i_ff",
                                                       "flags")})
    return {**dataclasses.asdict(spec), "run_id": spec.run_id, "trace": f"traces/{path.name}", "metrics": metrics}


def _progress(done: int, total: int, t0: float) -> None:
    width = 40
    frac = done / total
    el = time.monotonic() - t0
    eta = el / frac - el if frac > 0 else 0.0
    bar = "#" * int(width * frac) + "-" * (width - int(width * frac))
    sys.stderr.write(f"\r[{bar}] {done}/{total} runs  {el:5.1f} s elapsed, ~{eta:4.0f} s left")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def gather(runs: list[dict]) -> dict:
    """results[experiment][condition][input][controller][metric] = [values by rep]."""
    res: dict = {}
    for r in sorted(runs, key=lambda r: r["rep"]):
        ctrl = r["controller"] + (f"_n{r['n']}" if r["n"] else "")
        leaf = res.setdefault(r["experiment"], {}).setdefault(r["condition"], {}).setdefault(r["input"], {}).setdefault(ctrl, {})
        for k, v in r["metrics"].items():
            leaf.setdefault(k, []).append(v)
    return res


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--design", default=DEFAULT_DESIGN, help=f"NCTF design file (default {DEFAULT_DESIGN})")
    p.add_argument("--stage", default=None, help="TOML with a [stage] table (default: the built-in emulated stage)")
    p.add_argument("--config", default=None, help="TOML with an [experiment] table (ExperimentConfig keys)")
    p.add_argument("--controllers-config", default="config/controllers.toml", help="PDDO parameters")
    p.add_argument("--reps", type=int, default=None, help="override the repetitions (default 5)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    p.add_argument("--no-report", action="store_true", help="skip report.md and figures")


def run(args: argparse.Namespace) -> int:
    ec = cfg.load(ExperimentConfig, args.config, section="experiment") if args.config else ExperimentConfig()
    if args.reps is not None:
        ec = dataclasses.replace(ec, reps=args.reps)
    for c in ec.conditions:
        if c not in CONDITIONS:
            print(f"nctf experiment: unknown condition {c!r}; known: {', '.join(CONDITIONS)}", file=sys.stderr)
            return 2
    for i in ec.positioning_inputs + ec.tracking_inputs + ec.lambda_inputs:
        if i not in INPUTS:
            print(f"nctf experiment: unknown input {i!r}; known: {', '.join(INPUTS)}", file=sys.stderr)
            return 2
    stage = cfg.load(StageParams, args.stage, section="stage") if args.stage else StageParams()
    stage = dataclasses.replace(stage, sensor_noise_m=ec.sensor_noise_m)
    ffd = None
    from config import resolve as resolve_config
    args.design = str(resolve_config(args.design, missing_ok=True))
    args.controllers_config = str(resolve_config(args.controllers_config, missing_ok=True))
    if Path(args.design).exists():
        design = load_design(args.design)
        design_src = args.design
        from controller.laws.feedforward import load_feedforward
        ffd = load_feedforward(args.design)
    else:
        print(f"nctf experiment: {args.design} not found; using the analytic paper design", file=sys.stderr)
        design, design_src = paper_design(), "paper_design()"
    controllers = CONTROLLERS if ffd is not None else PAPER_CONTROLLERS
    if ffd is None:
        print("nctf experiment: the design has no [feedforward] table; only the paper's four controllers",
              file=sys.stderr)
    pddo = load_pddo_all(args.controllers_config)
    out = Path(args.out)
    traces = out / "traces"
    traces.mkdir(parents=True, exist_ok=True)
    specs = all_specs(ec, controllers)
    runs: list[dict] = []
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), initializer=_init_worker,
                             initargs=(stage, design, pddo, ec.period_s, str(traces), ffd)) as pool:
        futures = [pool.submit(_do_run, s) for s in specs]
        shown = 0.0
        for n_done, fut in enumerate(as_completed(futures), 1):
            runs.append(fut.result())
            now = time.monotonic()
            if now - shown >= 0.2 or n_done == len(specs):   # a few redraws a second, not one per run
                _progress(n_done, len(specs), t0)
                shown = now
    wall = time.monotonic() - t0
    runs.sort(key=lambda r: r["run_id"])
    sim_s = sum(INPUTS[r["input"]].record_s for r in runs)
    doc = {
        "version": 1,
        "units": {"tr_s": "s", "os_pct": "%", "ts_s": "s", "accuracy_m": "m", "max_err_m": "m", "e_rms_m": "m"},
        "meta": {
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": "nctf experiment " + " ".join(sys.argv[2:]),
            "design_file": design_src,
            "experiment": dataclasses.asdict(ec),
            "stage": dataclasses.asdict(stage),
            "conditions": CONDITIONS,
            "inputs": {k: dataclasses.asdict(v) for k, v in INPUTS.items()},
            "design": dataclasses.asdict(design),
            "feedforward": dataclasses.asdict(ffd) if ffd is not None else None,
            "controllers": list(controllers),
            "pddo": {k: dataclasses.asdict(v) for k, v in pddo.items()},
            "wall_s": wall,
            "simulated_s": sim_s,
            "jobs": args.jobs,
        },
        "results": gather(runs),
        "runs": runs,
    }
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    print(f"{len(runs)} runs ({sim_s:.0f} simulated s) in {wall:.1f} s wall with {args.jobs} processes; "
          f"wrote {out / 'results.json'} and {len(runs)} traces")
    if not args.no_report:
        from tools.report import write_report
        path = write_report(out)
        print(f"wrote {path}")
    return 0
