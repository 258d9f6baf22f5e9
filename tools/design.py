"""`nctf design`: the paper's design procedure (section 3.2) on a backend: the open-loop
experiment, the NCT, the delta-block, Td, lambda and the PI gains, written as a design
file that the controller config points to; plus the Fig. 3a drawing.

Without --config the experiment runs on the in-process `sim` stage under the virtual
clock. With --config (a deployment file: config/stage-pc.toml, config/emulated.toml,
config/sim.toml) it runs on that deployment's backend, built as the service builds it,
under the real-time clock at the deployment's period. This module parses the arguments,
calls controller.design.session and writes the design file, the record and the figure."""

from __future__ import annotations

import argparse
import datetime
import shlex
import sys
from pathlib import Path

import numpy as np

from controller.design import session
from controller.laws.design_data import save_design
from hal.errors import DesignError, NctfError
from hal import config as cfg
from tools.argtypes import fraction, int_at_least, positive_float
from sim_backend.params import StageParams

DEFAULT_OUT = "config/design/sim-default.toml"
DEFAULT_FIGURE = "docs/figures/design-nct.png"      # the committed design's figure (docs/design-procedure.md)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--stage", default=None, help="TOML file with a [stage] table (default: the built-in emulated stage)")
    p.add_argument("--config", default=None,
                   help="deployment TOML: run the experiment on its backend (hw or sim) under the real-time clock "
                        "at its [loop] period_s, with its [limits]; without it: the sim stage, virtual clock")
    p.add_argument("--backend", default=None,
                   help="HAL backend: 'sim' without --config; with --config it must match the file's (default: the file's)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"design file to write (default {DEFAULT_OUT})")
    p.add_argument("--figure", default=None,
                   help=f"PNG of the NCT and delta-block (Fig. 3a); default: next to --out (OUT-nct.png), "
                        f"{DEFAULT_FIGURE} for the default --out; '' = none")
    p.add_argument("--record", default=None, metavar="FILE.npz",
                   help="also save the open-loop record (t_s, x_m, i_applied_a, pulse) for later re-design")
    p.add_argument("--from-record", default=None, metavar="FILE.npz",
                   help="build the design from a saved record instead of running the experiment "
                        "(new beta / n / zeta / wn without moving the stage)")
    p.add_argument("--beta", type=positive_float, default=110.0, help="NCT slope near the origin [1/s] (paper: 110)")
    p.add_argument("--n", type=int_at_least(1), default=3, help="lambda = 1/(n beta) (paper: 3)")
    p.add_argument("--zeta", type=positive_float, default=0.565, help="PI design damping ratio (paper: 0.565)")
    p.add_argument("--wn", type=positive_float, default=45.74, help="PI design natural frequency [rad/s] (paper: 45.74)")
    p.add_argument("--peak-speed", type=positive_float, default=0.03, help="open-loop peak speed [m/s]")
    p.add_argument("--current", type=positive_float, default=2.0, help="open-loop pulse current [A]")
    p.add_argument("--travel-limit", type=positive_float, default=20e-3, help="refuse an experiment predicted beyond +- this [m]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--period", type=positive_float, default=400e-6, help="sim path only; with --config: [loop] period_s")
    p.add_argument("--delay-periods", type=int_at_least(0), default=None,
                   help="read->apply delay of the current in the record, in periods (eq. 3); default: the [stage] "
                        "delay_periods on sim, 1 on hw")
    p.add_argument("--max-overrun-fraction", type=fraction, default=0.03,
                   help="with --config: refuse to build a design if more than this share of ticks overran")
    p.add_argument("--max-stale-fraction", type=fraction, default=0.05,
                   help="with --config: refuse to build a design if more than this share of the positions were "
                        "the interferometer's last good one (bad frames within its bad_frame_tolerance)")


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


def _choices(args: argparse.Namespace) -> session.Choices:
    return session.Choices(beta_1_per_s=args.beta, n=args.n, zeta=args.zeta, wn_rad_per_s=args.wn)


def _pulse(args: argparse.Namespace) -> session.Pulse:
    return session.Pulse(current_a=args.current, peak_speed_m_per_s=args.peak_speed, travel_limit_m=args.travel_limit)


def run_design(args: argparse.Namespace) -> session.Result:
    """The arguments -> one design run (controller.design.session)."""
    if getattr(args, "from_record", None):
        return session.from_saved(args.from_record, _choices(args), _source())
    stage = cfg.load(StageParams, args.stage, section="stage") if args.stage else None
    if getattr(args, "config", None):
        from controller import deploy_config
        dep = deploy_config.load(args.config)
        result = session.on_deployment(
            dep, _pulse(args), _choices(args), _source(), stage=stage, backend=args.backend,
            delay_periods=args.delay_periods, max_overrun_fraction=args.max_overrun_fraction,
            max_stale_fraction=args.max_stale_fraction, announce=lambda text: print(f"nctf design: {text}", file=sys.stderr, flush=True))
        result[1]["config"] = str(args.config)
        return result
    if args.backend not in (None, "sim"):
        raise DesignError("without --config the design experiment runs on the 'sim' backend under the virtual "
                          "clock; for hardware give the deployment file: nctf design --config config/stage-pc.toml")
    return session.on_sim(stage or StageParams(), _pulse(args), _choices(args), _source(), period_s=args.period,
                          seed=args.seed, delay_periods=getattr(args, "delay_periods", None))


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
        refused = getattr(exc, "record", None)
        if refused is not None and getattr(args, "record", None):   # the run happened: keep it for inspection
            plan, record, backend, measured = refused
            session.save_record(args.record, plan, record, backend, measured)
            print(f"nctf design: wrote the refused run's open-loop record {args.record} (numpy.load; nctf design --from-record)",
                  file=sys.stderr)
        return 2
    except NctfError as exc:              # config or device errors at start-up
        print(f"nctf design: {exc}", file=sys.stderr)
        return 1
    header = session.describe(design, info, plan)
    if args.figure is None:               # beside the design it belongs to, never over the committed one's
        out = Path(args.out)
        args.figure = DEFAULT_FIGURE if args.out == DEFAULT_OUT else str(out.with_name(out.stem + "-nct.png"))
    save_design(design, args.out, header=header, feedforward=info["feedforward"])
    if getattr(args, "record", None):
        session.save_record(args.record, plan, record, info["backend"], info.get("measured"))
        print(f"wrote the open-loop record {args.record}")
    if args.figure:
        draw(design, info, args.figure)
    print(header)
    print(f"Kp = {design.kp_a_s_per_m:.2f} A s/m, Ki = {design.ki_a_per_m:.1f} A/m, Td = {design.td_s * 1e3:.3f} ms, "
          f"lambda = {design.lambda_s * 1e3:.3f} ms")
    print(f"wrote {args.out}" + (f" and {args.figure}" if args.figure else ""))
    return 0
