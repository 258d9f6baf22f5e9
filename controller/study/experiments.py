"""Closed-loop runs on the emulated stage under the virtual clock: the paper's
positioning (step) and tracking (sine) experiments of section 4, one run at a time.
A run is fully described by a `RunSpec`, so that it can be farmed out to a process
pool and re-run exactly (the seed fixes the sensor noise)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.laws.base import LAW_NAMES
from controller.laws.design_data import NctfDesign
from controller.laws.feedforward import Feedforward, FeedforwardDesign
from controller.laws.registry import make_law
from controller.loop.recorder import Recorder
from controller.loop.supervisor import Limits, Supervisor
from controller.loop.tick import ControlLoop, run_virtual
from controller.loop.trajectory import Move, Reference, Sine, Step
from controller.study.metrics import sine_metrics, step_metrics
from hal.registry import make_axis
from sim_backend.params import StageParams


#: the suffix of a controller name that switches the feedforward on ("ar-cm+ff")
FF_SUFFIX = "+ff"
#: the paper's four controllers, then two beyond the paper (feedforward from the reference,
#: controller.laws.feedforward); reports mark those
PAPER_CONTROLLERS = LAW_NAMES
FF_CONTROLLERS = ("ar-cm" + FF_SUFFIX, "pddo-b" + FF_SUFFIX)
CONTROLLERS = PAPER_CONTROLLERS + FF_CONTROLLERS


def split_controller(name: str) -> tuple[str, bool]:
    """"ar-cm+ff" -> ("ar-cm", True); "ar-cm" -> ("ar-cm", False)."""
    if name.endswith(FF_SUFFIX):
        return name[: -len(FF_SUFFIX)], True
    return name, False


@dataclass(frozen=True)
class Input:
    """A reference input: kind "step" (height_m), "sine" (amplitude_m, frequency_hz)
    or "move" (height_m with v_max_m_per_s and a_max_m_per_s2: a trapezoidal move)."""
    name: str
    kind: str
    height_m: float = 0.0
    amplitude_m: float = 0.0
    frequency_hz: float = 0.0
    record_s: float = 1.8
    v_max_m_per_s: float = 0.0
    a_max_m_per_s2: float = 0.0


#: the paper's inputs (section 4, Fig. 3b/3c)
INPUTS: dict[str, Input] = {
    "step_1mm": Input("step_1mm", "step", height_m=1e-3, record_s=1.8),
    "step_5mm": Input("step_5mm", "step", height_m=5e-3, record_s=1.8),
    "sine_1mm_0p5hz": Input("sine_1mm_0p5hz", "sine", amplitude_m=1e-3, frequency_hz=0.5, record_s=6.0),
    "sine_50um_1hz": Input("sine_50um_1hz", "sine", amplitude_m=50e-6, frequency_hz=1.0, record_s=3.0),
    "step_0p1mm": Input("step_0p1mm", "step", height_m=0.1e-3, record_s=1.0),
    "sine_1mm_1hz": Input("sine_1mm_1hz", "sine", amplitude_m=1e-3, frequency_hz=1.0, record_s=3.0),
}


@dataclass(frozen=True)
class RunSpec:
    experiment: str      # "positioning", "tracking", "lambda"
    condition: str       # "default", "mass_x2", "friction_x4"
    input: str           # key of INPUTS
    controller: str      # law name
    rep: int             # repetition index; the noise seed
    n: int = 0           # lambda = 1/(n beta) override for the lambda study (0: the design's)

    @property
    def run_id(self) -> str:
        n = f"_n{self.n}" if self.n else ""
        return f"{self.experiment}__{self.condition}__{self.input}__{self.controller}{n}__rep{self.rep}"


def run_closed_loop(spec: RunSpec, stage: StageParams, design: NctfDesign, pddo: dict,
                    period_s: float = 400e-6, settle_s: float = 0.0,
                    feedforward: FeedforwardDesign | None = None) -> dict[str, np.ndarray]:
    """One closed-loop run of the paper's experiments (`spec`: condition, input, law,
    rep = noise seed 1000 + rep). Returns the trace from the instant the input starts."""
    if spec.n:
        design = design.with_n(spec.n)
    return simulate(spec.controller, stage.with_condition(spec.condition), design, pddo,
                    INPUTS[spec.input], seed=1000 + spec.rep, period_s=period_s, settle_s=settle_s,
                    feedforward=feedforward)


def simulate(controller: str, params: StageParams, design: NctfDesign, pddo: dict, inp: Input,
             seed: int = 0, period_s: float = 400e-6, settle_s: float = 0.0,
             feedforward: FeedforwardDesign | None = None) -> dict[str, np.ndarray]:
    """A closed-loop run of law `controller` on the emulated stage `params` (any
    StageParams, e.g. with friction switched off) under the virtual clock. Returns the
    trace (SI arrays t, xr, x, e, i, u_p1, u_p2, integral, i_ff, flags) from the instant
    the input starts (t = 0). A controller name ending in "+ff" ("ar-cm+ff") is that law
    with the feedforward of `feedforward` switched on (beyond the paper)."""
    law_name, with_ff = split_controller(controller)
    if with_ff and feedforward is None:
        raise ValueError(f"{controller}: no feedforward design given (the design file has no [feedforward])")
    axis = make_axis("sim", {}, params=params, seed=seed)
    axis.configure(period_s)
    law = make_law(law_name, design=design, pddo=pddo, period_s=period_s,
                   current_limit_a=params.current_limit_a)
    n_settle = int(round(settle_s / period_s))
    n_run = int(round(inp.record_s / period_s))
    rec = Recorder(n_settle + n_run + 1)
    ref = Reference(0.0)
    # a step input is a following error by design: the limit only guards against runaway here
    sup = Supervisor(axis, Limits(following_error_m=15e-3))
    loop = ControlLoop(axis, law, ref, sup, rec, period_s)
    if with_ff:
        loop.set_feedforward(Feedforward(feedforward, period_s), True)
    loop.enable()
    t0 = n_settle * period_s
    x0 = params.initial_position_m
    if inp.kind == "step":
        ref.set(Step(x0, x0 + inp.height_m, t0))
    elif inp.kind == "move":
        ref.set(Move(x0, x0 + inp.height_m, inp.v_max_m_per_s, inp.a_max_m_per_s2, t0))
    else:
        ref.set(Sine(x0, inp.amplitude_m, inp.frequency_hz, t0))
    try:
        run_virtual(loop, n_settle + n_run + 1)
    finally:
        axis.close()
    tr = rec.trace()
    keep = tr["t"] >= t0 - 1e-12
    out = {k: v[keep] for k, v in tr.items()}
    out["t"] = out["t"] - t0
    return out


def run_metrics(spec: RunSpec, trace: dict[str, np.ndarray], x0_m: float = 0.0) -> dict[str, float]:
    inp = INPUTS[spec.input]
    if inp.kind == "step":
        return step_metrics(trace["t"], trace["xr"], trace["x"], 0.0, x0_m, x0_m + inp.height_m)
    return sine_metrics(trace["t"], trace["xr"], trace["x"], inp.frequency_hz, 0.0)
