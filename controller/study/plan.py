"""The paper's experiment plan of section 4 (and Fig. 3b/3c's lambda study) as data: which
runs, with how many noise seeds, and their execution on a process pool, each run
written as a trace and summarised by its metrics (controller.study.experiments)."""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

import numpy as np

from controller.laws.design_data import NctfDesign
from controller.study.experiments import CONTROLLERS, INPUTS, RunSpec, run_closed_loop, run_metrics
from hal.errors import ConfigError
from hal import config as cfg
from sim_backend.params import CONDITIONS, StageParams

#: the channels of a run's trace file (DIR/traces/<run_id>.npz)
TRACE_CHANNELS = ("t", "xr", "x", "e", "i", "u_p1", "u_p2", "integral", "i_ff", "flags")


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

    def check(self) -> None:
        """ConfigError naming the first unknown condition or input."""
        for c in self.conditions:
            if c not in CONDITIONS:
                raise ConfigError(f"unknown condition {c!r}; known: {', '.join(CONDITIONS)}")
        for i in self.positioning_inputs + self.tracking_inputs + self.lambda_inputs:
            if i not in INPUTS:
                raise ConfigError(f"unknown input {i!r}; known: {', '.join(INPUTS)}")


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
    np.savez_compressed(path, **{k: trace[k] for k in TRACE_CHANNELS})
    return {**dataclasses.asdict(spec), "run_id": spec.run_id, "trace": f"traces/{path.name}", "metrics": metrics}


def run_all(specs: list[RunSpec], stage: StageParams, design: NctfDesign, pddo: dict, period_s: float,
            traces_dir: Path, feedforward=None, jobs: int = 1,
            progress: Callable[[int, int, float], None] = lambda done, total, t0: None) -> list[dict]:
    """Every run on `jobs` worker processes; each run's trace goes to traces_dir. Returns
    the runs (spec, trace path, metrics) sorted by run_id. `progress(done, total, t0)` is
    called a few times a second."""
    runs: list[dict] = []
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, jobs), initializer=_init_worker,
                             initargs=(stage, design, pddo, period_s, str(traces_dir), feedforward)) as pool:
        futures = [pool.submit(_do_run, s) for s in specs]
        shown = 0.0
        for n_done, fut in enumerate(as_completed(futures), 1):
            runs.append(fut.result())
            now = time.monotonic()
            if now - shown >= 0.2 or n_done == len(specs):   # a few redraws a second, not one per run
                progress(n_done, len(specs), t0)
                shown = now
    runs.sort(key=lambda r: r["run_id"])
    return runs


def gather(runs: list[dict]) -> dict:
    """results[experiment][condition][input][controller][metric] = [values by rep]."""
    res: dict = {}
    for r in sorted(runs, key=lambda r: r["rep"]):
        ctrl = r["controller"] + (f"_n{r['n']}" if r["n"] else "")
        leaf = res.setdefault(r["experiment"], {}).setdefault(r["condition"], {}).setdefault(r["input"], {}).setdefault(ctrl, {})
        for k, v in r["metrics"].items():
            leaf.setdefault(k, []).append(v)
    return res
