"""One run of the design procedure (section 3.2, steps I-IV) from start to design:
on the in-process `sim` stage under the virtual clock, on a deployment's own backend
under the real-time clock, or from a saved open-loop record; both live paths run the
same open-loop runner (controller.design.open_loop). `nctf design` parses its arguments
into these calls and writes the files."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from controller.design import procedure as dp
from controller.design.open_loop import (ExperimentAborted, StopRequest, experiment_limits, measure_position,
                                         run_open_loop)
from controller.loop.supervisor import Limits
from controller.rt.clock import RtClock, VirtualClock
from hal.errors import DesignError
from sim_backend.params import StageParams

#: (design, info, plan, (t_s, x_m, i_applied_a)) - what every path returns
Result = tuple[Any, dict[str, Any], dp.PulsePlan, tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Choices:
    """The designer's choices of steps II-IV (the paper's values by default)."""
    beta_1_per_s: float = 110.0      # NCT slope near the origin
    n: int = 3                       # lambda = 1 / (n beta)
    zeta: float = 0.565              # PI design damping ratio
    wn_rad_per_s: float = 45.74      # PI design natural frequency


@dataclass(frozen=True)
class Pulse:
    """The open-loop experiment of step I as asked for; plan_pulse sizes its duration."""
    current_a: float = 2.0
    peak_speed_m_per_s: float = 0.03
    travel_limit_m: float = 20e-3    # refuse an experiment predicted beyond +- this


def _plan(stage: StageParams, pulse: Pulse, start_m: float, travel_limit_m: float) -> dp.PulsePlan:
    return dp.plan_pulse(mass_kg=stage.m_eff_kg, force_constant_n_per_a=stage.force_constant_n_per_a,
                         viscous_n_s_per_m=stage.cn_eff_n_s_per_m, coulomb_n=stage.fc_eff_n,
                         peak_speed_m_per_s=pulse.peak_speed_m_per_s, current_a=pulse.current_a,
                         start_m=start_m, travel_limit_m=travel_limit_m)


def _design(t: np.ndarray, x: np.ndarray, i: np.ndarray, choices: Choices, source: str,
            measured: np.ndarray | None = None, plan: dp.PulsePlan | None = None, backend: str = ""):
    """Steps II-IV. A refusal (DesignError) carries the record as `exc.record` = (plan,
    (t, x, i), backend, measured) when `plan` is given, so that --record can still save
    the run for inspection."""
    try:
        design, info = dp.design_from_record(t, x, i, beta_1_per_s=choices.beta_1_per_s, n=choices.n,
                                             zeta=choices.zeta, wn_rad_per_s=choices.wn_rad_per_s, source=source,
                                             measured=measured)
    except DesignError as exc:
        if plan is not None:
            exc.record = (plan, (t, x, i), backend, measured)
        raise
    info["measured"] = measured
    return design, info


def on_sim(stage: StageParams, pulse: Pulse, choices: Choices, source: str, *, period_s: float = 400e-6,
           seed: int = 0, delay_periods: int | None = None) -> Result:
    """Step I on the in-process emulated stage under the virtual clock, then II-IV."""
    from hal.registry import make_axis
    plan = _plan(stage, pulse, stage.initial_position_m, pulse.travel_limit_m)
    axis = make_axis("sim", {}, params=stage, seed=seed)
    axis.configure(period_s)
    delay = int(round(stage.delay_periods)) if delay_periods is None else delay_periods
    try:
        rec = run_open_loop(axis, plan, period_s, experiment_limits(Limits(), pulse.travel_limit_m),
                            clock=VirtualClock(), delay_periods=delay)
    finally:
        axis.close()
    design, info = _design(rec.t_s, rec.x_m, rec.applied_a, choices, source, rec.measured, plan, "sim")
    info["backend"] = "sim"
    return design, info, plan, (rec.t_s, rec.x_m, rec.applied_a)


def on_deployment(dep: Any, pulse: Pulse, choices: Choices, source: str, *, stage: StageParams | None = None,
                  backend: str | None = None, delay_periods: int | None = None, max_overrun_fraction: float = 0.03,
                  max_stale_fraction: float = 0.05, announce: Callable[[str], None] = lambda text: None) -> Result:
    """Step I on the backend of a deployment (controller.deploy_config.DeployConfig),
    built as the service builds it, under the real-time clock at its period and with its
    supervisor limits; then II-IV. `stage` gives the nominal plant for sizing the pulse
    (default: the deployment's [stage], Table 1 on hardware)."""
    from controller.deploy_config import build_axis
    dep_backend = dep.loop.backend
    if backend not in (None, dep_backend):
        raise DesignError(f"--backend {backend} contradicts {dep.path} [loop] backend = {dep_backend!r}")
    stage = stage if stage is not None else dep.stage
    period_s = dep.loop.period_s
    if delay_periods is not None:
        delay = delay_periods
    else:
        delay = int(round(dep.stage.delay_periods)) if dep_backend == "sim" else 1
    if abs(pulse.current_a) > dep.limits.current_clamp_a:
        raise DesignError(f"open-loop experiment refused: pulse {pulse.current_a:g} A exceeds the deployment's "
                          f"current clamp {dep.limits.current_clamp_a:g} A ([limits] current_clamp_a)")
    limits = experiment_limits(dep.limits, pulse.travel_limit_m)
    axis = build_axis(dep)
    with StopRequest() as stop:
        axis.configure(period_s)
        try:
            start_m = measure_position(axis, period_s)
            try:
                plan = _plan(stage, pulse, start_m, limits.soft_travel_m)
            except DesignError as exc:
                raise DesignError(f"{exc} (measured start of the table: {start_m * 1e3:.3f} mm)") from None
            if stop.requested:
                raise ExperimentAborted(f"interrupted by {stop.reason} before the experiment; no design written",
                                        stop.reason)
            announce(f"open-loop pulse {plan.current_a:g} A for {plan.duration_s * 1e3:.1f} ms from "
                     f"{start_m * 1e3:.3f} mm on the {dep_backend} backend ({dep.path}), record {plan.record_s:.2f} s "
                     f"at {period_s * 1e6:.0f} us")
            rt = dep.rt
            rec = run_open_loop(axis, plan, period_s, limits, clock=RtClock(rt.spin_s), delay_periods=delay, rt=rt,
                                overrun_fault_count=rt.overrun_fault_count, overrun_window_s=rt.overrun_window_s,
                                overrun_fault=rt.overrun_fault, max_overrun_fraction=max_overrun_fraction,
                                max_stale_fraction=max_stale_fraction, start_m=start_m, stop=stop)
        finally:
            axis.close()
    design, info = _design(rec.t_s, rec.x_m, rec.applied_a, choices, source, rec.measured, plan, dep_backend)
    info.update(backend=dep_backend, rt=rec, delay_periods=delay, config=str(dep.path))
    return design, info, plan, (rec.t_s, rec.x_m, rec.applied_a)


def from_saved(path: str | Path, choices: Choices, source: str) -> Result:
    """Steps II-IV on a record saved by save_record: no experiment, nothing moves."""
    try:
        with np.load(path) as z:
            t, x, i_applied = z["t_s"], z["x_m"], z["i_applied_a"]
            measured = z["measured"] if "measured" in z.files else None   # records before 2026-12-18 have none
            plan = dp.PulsePlan(current_a=float(z["pulse_current_a"]), duration_s=float(z["pulse_duration_s"]),
                                record_s=float(t[-1] + (t[1] - t[0])), predicted_peak_speed_m_per_s=float("nan"),
                                predicted_travel_m=float(z["predicted_travel_m"]))
            backend = f"{z['backend']} (saved record {path})"
    except (OSError, KeyError, ValueError) as exc:
        raise DesignError(f"{path}: not an open-loop record saved by nctf design --record ({exc})") from None
    design, info = _design(t, x, i_applied, choices, source, measured)
    info["backend"] = backend
    return design, info, plan, (t, x, i_applied)


def save_record(path: str | Path, plan: dp.PulsePlan, record: tuple, backend: str,
                measured: np.ndarray | None = None) -> None:
    """The open-loop record as .npz (t_s, x_m, i_applied_a, which samples were measured,
    and the pulse), for from_saved."""
    t, x, i_applied = record
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    extra = {} if measured is None else {"measured": np.asarray(measured, dtype=bool)}
    np.savez_compressed(path, t_s=t, x_m=x, i_applied_a=i_applied, pulse_current_a=plan.current_a,
                        pulse_duration_s=plan.duration_s, predicted_travel_m=plan.predicted_travel_m,
                        backend=backend, **extra)


def describe(design: Any, info: dict[str, Any], plan: dp.PulsePlan) -> str:
    """The design file's header: how it was made, what was identified, from which record."""
    ident = info["identified"]
    header = (f"NCTF design produced by the paper's procedure (section 3.2) on the {info['backend']} backend.\n"
              f"Regenerate with: {design.source}\n"
              f"open-loop pulse {plan.current_a:g} A for {plan.duration_s * 1e3:.1f} ms; identified K = "
              f"{ident.gain_m_per_s2_per_a:.4f} m/s^2/A, alpha = {ident.alpha_1_per_s:.3f} 1/s, "
              f"friction = {ident.friction_m_per_s2:.4f} m/s^2; e_L = {info['e_l_m'] * 1e6:.2f} um; "
              f"{info['bridged_samples']} record samples bridged (device stalls)")
    measured = info.get("measured")
    if measured is None:
        header += ("; the record does not say which samples were measured (saved before 2026-12-18): "
                   "filled-in runs near the pulse not checked")
    else:
        header += f"; {int(np.count_nonzero(~np.asarray(measured, dtype=bool)))} samples filled in (skipped ticks, stale positions)"
    rec = info.get("rt")
    if rec is not None:
        applied = ", ".join(r["step"] for r in rec.rt_report if r["applied"]) or "none"
        header += (f"\nreal-time run from {info['config']} at {rec.t_s[1] * 1e6:.0f} us: start {rec.start_m * 1e3:.4f} mm, "
                   f"{rec.ticks} ticks, {rec.overruns} overruns ({rec.skipped_ticks} ticks skipped, "
                   f"{100 * rec.overrun_fraction:.2f} %), {rec.stale_samples} stale samples interpolated, "
                   f"max lateness {rec.late_max_s * 1e6:.0f} us; "
                   f"applied current = command delayed {info['delay_periods']} period(s) (eq. 3); "
                   f"real-time set-up applied: {applied}")
    fr = info["friction"]
    header += (f"\nfeedforward friction (beyond the paper) from the same record, {fr.t_start_s:.3f}-{fr.t_end_s:.3f} s "
               f"(end of the coast and the spring-back after the stop): Coulomb {fr.coulomb_m_per_s2:.4f}, static "
               f"{fr.static_m_per_s2:.4f} m/s^2, Stribeck speed {fr.stribeck_velocity_m_per_s * 1e3:.3f} mm/s, "
               f"pre-sliding stiffness {fr.presliding_stiffness_1_per_s2:.0f} 1/s^2 and damping "
               f"{fr.presliding_damping_1_per_s:.2f} 1/s")
    return header
