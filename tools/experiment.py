"""`nctf experiment --out DIR`: the paper's experiments (section 4 and Fig. 3b/3c) on
the emulated stage, five repetitions with different noise seeds, farmed out to a
process pool (the plan and its runner: controller.study.plan). Writes DIR/results.json,
DIR/traces/<run_id>.npz and DIR/report.md (with figures)."""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time
from pathlib import Path

from controller.laws.design_data import load_design
from controller.laws.pddo import load_pddo_all
from controller.laws.registry import paper_design
from controller.study.experiments import CONTROLLERS, INPUTS, PAPER_CONTROLLERS
from controller.study.plan import ExperimentConfig, all_specs, gather, run_all
from hal.errors import ConfigError
from hal import config as cfg
from tools.argtypes import int_at_least
from sim_backend.params import CONDITIONS, StageParams

DEFAULT_DESIGN = "config/design/sim-default.toml"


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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--design", default=None, help=f"NCTF design file (default {DEFAULT_DESIGN}; "
                                                  f"without it: the analytic paper design)")
    p.add_argument("--stage", default=None, help="TOML with a [stage] table (default: the built-in emulated stage)")
    p.add_argument("--config", default=None, help="TOML with an [experiment] table (ExperimentConfig keys)")
    p.add_argument("--controllers-config", default="config/controllers.toml", help="PDDO parameters")
    p.add_argument("--reps", type=int_at_least(1), default=None, help="override the repetitions (default 5)")
    p.add_argument("--jobs", type=int_at_least(1), default=os.cpu_count() or 1, help="worker processes")
    p.add_argument("--no-report", action="store_true", help="skip report.md and figures")


def run(args: argparse.Namespace) -> int:
    ec = cfg.load(ExperimentConfig, args.config, section="experiment") if args.config else ExperimentConfig()
    if args.reps is not None:
        ec = dataclasses.replace(ec, reps=args.reps)
    try:
        ec.check()
    except ConfigError as exc:
        print(f"nctf experiment: {exc}", file=sys.stderr)
        return 2
    stage = cfg.load(StageParams, args.stage, section="stage") if args.stage else StageParams()
    stage = dataclasses.replace(stage, sensor_noise_m=ec.sensor_noise_m)
    ffd = None
    from config import resolve as resolve_config
    args.design_given = args.design is not None      # a path typed by hand is never replaced
    args.design = str(resolve_config(args.design or DEFAULT_DESIGN, missing_ok=True))
    args.controllers_config = str(resolve_config(args.controllers_config, missing_ok=True))
    if Path(args.design).exists():
        design = load_design(args.design)
        design_src = args.design
        from controller.laws.feedforward import load_feedforward
        ffd = load_feedforward(args.design)
    elif args.design_given:
        print(f"nctf experiment: --design {args.design}: no such file", file=sys.stderr)
        return 2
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
    t0 = time.monotonic()
    runs = run_all(specs, stage, design, pddo, ec.period_s, traces, ffd, args.jobs, _progress)
    wall = time.monotonic() - t0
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
