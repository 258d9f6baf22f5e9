"""`nctf design`: the paper's design procedure (section 3.2) on a backend: the open-loop
experiment, the NCT, the delta-block, Td, lambda and the PI gains, written as a design
file that the controller config points to; plus the Fig. 3a drawing.

Without --config the experiment runs on the in-process `sim` stage under the virtual
clock. With --config (a deployment file: config/stage-pc.toml, config/emulated.toml,
config/sim.toml) it runs on that deployment's backend, built as the service builds it,
under the real-time clock at the deployment's period (controller.design.open_loop)."""

from __future__ import annotations

import argparse
import datetime
import shlex
import sys
from pathlib import Path

import numpy as np

from controller.laws.design_data import save_design
from controller.design import procedure as dp
from hal import config as cfg
from hal.errors import DesignError, NctfError
from hal.registry import make_axis
from sim_backend.params import StageParams

DEFAULT_OUT = "config/design/sim-default.toml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--stage", default=None, help="TOML file with a [stage] table (default: the built-in emulated stage)")
    p.add_argument("--config", default=None,
                   help="deployment TOML: run the experiment on its backend (hw or sim) under the real-time clock "
                        "at its [loop] period_s, with its [limits]; without it: the sim stage, virtual clock")
    p.add_argument("--backend", default=None,
                   help="HAL backend: 'sim' without --config; with --config it must match the file's (default: the file's)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"design file to write (default {DEFAULT_OUT})")
    p.add_argument("--figure", default="docs/figures/design-nct.png", help="PNG of the NCT and delta-block (Fig. 3a)")
    p.add_argument("--record", default=None, metavar="FILE.npz",
                   help="also save the open-loop record (t_s, x_m, i_applied_a, pulse) for later re-design")
    p.add_argument("--from-record", default=None, metavar="FILE.npz",
                   help="build the design from a saved record instead of running the experiment "
                        "(new beta / n / zeta / wn without moving the stage)")
    p.add_argument("--beta", type=float, default=110.0, help="NCT slope near the origin [1/s] (paper: 110)")
    p.add_argument("--n", type=int, default=3, help="lambda = 1/(n beta) (paper: 3)")
    p.add_argument("--zeta", type=float, default=0.565, help="PI design damping ratio (paper: 0.565)")
    p.add_argument("--wn", type=float, default=45.74, help="PI design natural frequency [rad/s] (paper: 45.74)")
    p.add_argument("--peak-speed", type=float, default=0.03, help="open-loop peak speed [m/s]")
    p.add_argument("--current", type=float, default=2.0, help="open-loop pulse current [A]")
    p.add_argument("--travel-limit", type=float, default=20e-3, help="refuse an experiment predicted beyond +- this [m]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--period", type=float, default=400e-6, help="sim path only; with --config: [loop] period_s")
    p.add_argument("--delay-periods", type=int, default=None,
                   help="read->apply delay of the current in the record, in periods (eq. 3); default: the [stage] "
                        "delay_periods on sim, 1 on hw")
    p.add_argument("--max-overrun-fraction", type=float, default=0.03,
                   help="with --config: refuse to build a design if more than this share of ticks overran")


def _source() -> str:
    if sys.argv[1:2] != ["design"]:
        return f"nctf design ({datetime.date.today().isoformat()})"
    words: list[str] = []
    for a in sys.argv[2:]:
        if a == "" and words and words[-1].startswith("--"):
            words[-1] += "="     # `--figure ''` as `--figure=`: the design file's writer turns ' into "
        else:
            words.append(shlex.quote(a))
    return "nctf design " + " ".join(words) + f" ({datetime.date.today().isoformat()})"


def run_design_rt(args: argparse.Namespace) -> tuple:
    """The experiment on the deployment's backend under the real-time clock."""
    from controller import deploy_config
    from controller.design.open_loop import (ExperimentAborted, StopRequest, experiment_limits, measure_position,
                                         run_open_loop_rt)
    from controller.rt.clock import RtClock
    from controller.service.core import build_axis

    dep = deploy_config.load(args.config)
    backend = dep.loop.backend
    if args.backend not in (None, backend):
        raise DesignError(f"--backend {args.backend} contradicts {args.config} [loop] backend = {backend!r}")
    # nominal parameters for the pulse: a --stage file, else the deployment's [stage] (sim: the stage
    # itself; hw: StageParams defaults = Table 1, unless the file has a [stage] table)
    stage = cfg.load(StageParams, args.stage, section="stage") if args.stage else dep.stage
    period_s = dep.loop.period_s
    if args.delay_periods is not None:
        delay = args.delay_periods
    else:
        delay = int(round(dep.stage.delay_periods)) if backend == "sim" else 1
    if abs(args.current) > dep.limits.current_clamp_a:
        raise DesignError(f"open-loop experiment refused: pulse {args.current:g} A exceeds the deployment's "
                          f"current clamp {dep.limits.current_clamp_a:g} A ([limits] current_clamp_a)")
    limits = experiment_limits(dep.limits, args.travel_limit)
    axis = build_axis(dep)
    with StopRequest() as stop:
        axis.configure(period_s)
        try:
            start_m = measure_position(axis, period_s)
            try:
                plan = dp.plan_pulse(mass_kg=stage.m_eff_kg, force_constant_n_per_a=stage.force_constant_n_per_a,
                                     viscous_n_s_per_m=stage.cn_eff_n_s_per_m, coulomb_n=stage.fc_eff_n,
                                     peak_speed_m_per_s=args.peak_speed, current_a=args.current,
                                     start_m=start_m, travel_limit_m=limits.soft_travel_m)
            except DesignError as exc:
                raise DesignError(f"{exc} (measured start of the table: {start_m * 1e3:.3f} mm)") from None
            if stop.requested:
                raise ExperimentAborted(f"interrupted by {stop.reason} before the experiment; no design written",
                                        stop.reason)
            print(f"nctf design: open-loop pulse {plan.current_a:g} A for {plan.duration_s * 1e3:.1f} ms from "
                  f"{start_m * 1e3:.3f} mm on the {backend} backend ({dep.path}), record {plan.record_s:.2f} s at "
                  f"{period_s * 1e6:.0f} us", file=sys.stderr, flush=True)
            rec = run_open_loop_rt(axis, plan, period_s, limits, clock=RtClock(dep.rt.spin_s), delay_periods=delay,
                                   rt=dep.rt, overrun_fault_count=dep.rt.overrun_fault_count,
                                   overrun_window_s=dep.rt.overrun_window_s,
                                   overrun_fault=dep.rt.overrun_fault,
                                   max_overrun_fraction=args.max_overrun_fraction, start_m=start_m, stop=stop)
        finally:
            axis.close()
    design, info = dp.design_from_record(rec.t_s, rec.x_m, rec.applied_a, beta_1_per_s=args.beta, n=args.n,
                                         zeta=args.zeta, wn_rad_per_s=args.wn, source=_source())
    info["backend"] = backend
    info["rt"] = rec
    info["delay_periods"] = delay
    info["config"] = str(args.config)
    return design, info, plan, (rec.t_s, rec.x_m, rec.applied_a)


def save_record(path: str | Path, plan: dp.PulsePlan, record: tuple, backend: str) -> None:
    t, x, i_applied = record
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, t_s=t, x_m=x, i_applied_a=i_applied, pulse_current_a=plan.current_a,
                        pulse_duration_s=plan.duration_s, predicted_travel_m=plan.predicted_travel_m,
                        backend=backend)


def design_from_saved(args: argparse.Namespace) -> tuple:
    """Steps I-IV on a record saved by --record: no experiment, nothing moves."""
    try:
        with np.load(args.from_record) as z:
            t, x, i_applied = z["t_s"], z["x_m"], z["i_applied_a"]
            plan = dp.PulsePlan(current_a=float(z["pulse_current_a"]), duration_s=float(z["pulse_duration_s"]),
                                record_s=float(t[-1] + (t[1] - t[0])), predicted_peak_speed_m_per_s=float("nan"),
                                predicted_travel_m=float(z["predicted_travel_m"]))
            backend = f"{z['backend']} (saved record {args.from_record})"
    except (OSError, KeyError, ValueError) as exc:
        raise DesignError(f"{args.from_record}: not an open-loop record saved by nctf design --record ({exc})") from None
    design, info = dp.design_from_record(t, x, i_applied, beta_1_per_s=args.beta, n=args.n, zeta=args.zeta,
                                         wn_rad_per_s=args.wn, source=_source())
    info["backend"] = backend
    return design, info, plan, (t, x, i_applied)


def run_design(args: argparse.Namespace) -> tuple:
    if getattr(args, "from_record", None):
        return design_from_saved(args)
    if getattr(args, "config", None):
        return run_design_rt(args)
    stage = cfg.load(StageParams, args.stage, section="stage") if args.stage else StageParams()
    if args.backend not in (None, "sim"):
        raise DesignError("without --config the design experiment runs on the 'sim' backend under the virtual "
                          "clock; for hardware give the deployment file: nctf design --config config/stage-pc.toml")
    plan = dp.plan_pulse(mass_kg=stage.m_eff_kg, force_constant_n_per_a=stage.force_constant_n_per_a,
                         viscous_n_s_per_m=stage.cn_eff_n_s_per_m, coulomb_n=stage.fc_eff_n,
                         peak_speed_m_per_s=args.peak_speed, current_a=args.current,
                         start_m=stage.initial_position_m, travel_limit_m=args.travel_limit)
    axis = make_axis("sim", {}, params=stage, seed=args.seed)
    axis.configure(args.period)
    delay = int(round(stage.delay_periods)) if getattr(args, "delay_periods", None) is None else args.delay_periods
    try:
        t, x, i_applied = dp.open_loop_experiment(axis, plan, args.period, travel_limit_m=args.travel_limit,
                                                  delay_periods=delay)
    finally:
        axis.close()
    design, info = dp.design_from_record(t, x, i_applied, beta_1_per_s=args.beta, n=args.n, zeta=args.zeta,
                                         wn_rad_per_s=args.wn, source=_source())
    info["backend"] = "sim"
    return design, info, plan, (t, x, i_applied)


def draw(design, info, path: str | Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    s, v = info["s_m"], info["speed_m_per_s"]
    a1.plot(s * 1e3, v * 1e3, ".", ms=2, color="0.6", label="measured (open loop)")
    a1.plot(np.array(design.nct_e_m) * 1e3, np.array(design.nct_de_m_per_s) * 1e3, "-", color="C0", label="NCT table")
    e_l = info["e_l_m"]
    a1.plot([0, e_l * 1e3], [0, design.beta_1_per_s * e_l * 1e3], "-", color="C3", lw=2, label=f"line beta = {design.beta_1_per_s:g} 1/s")
    a1.set_xlabel("error e [mm]")
    a1.set_ylabel("-e' [mm/s]")
    a1.set_title(f"NCT (e_L = {e_l * 1e6:.2f} um)")
    a1.legend(loc="lower right")
    ins = a1.inset_axes([0.55, 0.35, 0.4, 0.3])
    zoom = s < 5 * e_l
    ins.plot(s[zoom] * 1e6, v[zoom] * 1e3, ".", ms=2, color="0.6")
    ins.plot([0, e_l * 1e6], [0, design.beta_1_per_s * e_l * 1e3], "-", color="C3")
    ins.set_xlim(0, 5 * e_l * 1e6)
    ins.set_xlabel("um", fontsize=7)
    ins.tick_params(labelsize=7)
    a2.plot(v * 1e3, info["decel_m_per_s2"], ".", ms=2, color="0.6", label="measured deceleration")
    a2.plot(np.array(design.delta_de_m_per_s) * 1e3, design.delta_dde_m_per_s2, "o-", color="C1", label="delta-block (polygon)")
    a2.set_xlabel("-e' [mm/s]")
    a2.set_ylabel("e''_delta [m/s^2]")
    a2.set_title(f"delta-block (delta = {design.delta_1_per_s:g} 1/s)")
    a2.legend(loc="lower right")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from controller.design.open_loop import ExperimentAborted
    try:
        design, info, plan, record = run_design(args)
    except ExperimentAborted as exc:      # a fault, a signal: the amplifier is already disabled
        print(f"nctf design: {exc}", file=sys.stderr)
        return 3
    except DesignError as exc:            # refused (travel, overruns, clamp) or the record does not fit
        print(f"nctf design: {exc}", file=sys.stderr)
        return 2
    except NctfError as exc:              # config or device errors at start-up
        print(f"nctf design: {exc}", file=sys.stderr)
        return 1
    ident = info["identified"]
    header = (f"NCTF design produced by the paper's procedure (section 3.2) on the {info['backend']} backend.\n"
              f"Regenerate with: {design.source}\n"
              f"open-loop pulse {plan.current_a:g} A for {plan.duration_s * 1e3:.1f} ms; identified K = "
              f"{ident.gain_m_per_s2_per_a:.4f} m/s^2/A, alpha = {ident.alpha_1_per_s:.3f} 1/s, "
              f"friction = {ident.friction_m_per_s2:.4f} m/s^2; e_L = {info['e_l_m'] * 1e6:.2f} um; "
              f"{info['bridged_samples']} record samples bridged (device stalls)")
    rec = info.get("rt")
    if rec is not None:
        applied = ", ".join(r["step"] for r in rec.rt_report if r["applied"]) or "none"
        header += (f"\nreal-time run from {info['config']} at {rec.t_s[1] * 1e6:.0f} us: start {rec.start_m * 1e3:.4f} mm, "
                   f"{rec.ticks} ticks, {rec.overruns} overruns ({rec.skipped_ticks} ticks skipped, "
                   f"{100 * rec.overrun_fraction:.2f} %), max lateness {rec.late_max_s * 1e6:.0f} us; "
                   f"applied current = command delayed {info['delay_periods']} period(s) (eq. 3); "
                   f"real-time set-up applied: {applied}")
    fr = info["friction"]
    header += (f"\nfeedforward friction (beyond the paper) from the same record, {fr.t_start_s:.3f}-{fr.t_end_s:.3f} s "
               f"(end of the coast and the spring-back after the stop): Coulomb {fr.coulomb_m_per_s2:.4f}, static "
               f"{fr.static_m_per_s2:.4f} m/s^2, Stribeck speed {fr.stribeck_velocity_m_per_s * 1e3:.3f} mm/s, "
               f"pre-sliding stiffness {fr.presliding_stiffness_1_per_s2:.0f} 1/s^2 and damping "
               f"{fr.presliding_damping_1_per_s:.2f} 1/s")
    save_design(design, args.out, header=header, feedforward=info["feedforward"])
    if getattr(args, "record", None):
        save_record(args.record, plan, record, info["backend"])
        print(f"wrote the open-loop record {args.record}")
    if args.figure:
        draw(design, info, args.figure)
    print(header)
    print(f"Kp = {design.kp_a_s_per_m:.2f} A s/m, Ki = {design.ki_a_per_m:.1f} A/m, Td = {design.td_s * 1e3:.3f} ms, "
          f"lambda = {design.lambda_s * 1e3:.3f} ms")
    print(f"wrote {args.out}" + (f" and {args.figure}" if args.figure else ""))
    return 0
