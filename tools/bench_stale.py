"""`nctf bench stale`: what a burst of stale positions (bad frames within the driver's
`bad_frame_tolerance`: the last good position returned, `axis.stale` set) does to a
move and to the design's K, under the virtual clock (no scheduler in the figures).

Part 1, the loop (docs/service.md, "A tolerated bad frame"): the sim service runs a
2 mm move (10 mm/s, 0.5 m/s^2); at a point of the move the stage answers `burst` reads
with the last good position. The largest true error (reference minus the stage's real
position) with the loop as it is (feedback current held, the law caught up on the next
good frame) against the loop before 2026-12-18 (the flag hidden: the law runs on the
frozen position), with the feedforward on and off. Also the cost of the catch-up.

Part 2, the design record (docs/design-procedure.md): K identified from the committed
sim record with a run of L samples filled in by interpolation at the worst place of the
pulse, against K from the full record.
"""

from __future__ import annotations

import argparse
import io
import timeit
from pathlib import Path

import numpy as np

from controller import deploy_config
from controller.rt.clock import VirtualClock
from controller.service import logs
from controller.service import protocol as P
from controller.service.core import Service

ROOT = Path(__file__).resolve().parents[1]
T = 400e-6


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bursts", type=int, nargs="+", default=[5, 25, 100], help="stale reads in a row")
    p.add_argument("--at", type=float, nargs="+", default=[0.02, 0.1, 0.2],
                   help="when the burst starts, s after the move's start (end of acceleration, cruise, deceleration)")
    p.add_argument("--gaps", type=int, nargs="+", default=[1, 2, 3, 4, 6, 8, 12], help="part 2: filled-in run lengths")


def _service(ff: bool) -> Service:
    """config/sim.toml's service under the virtual clock, the feedforward on or off."""
    svc = Service(deploy_config.load(str(ROOT / "config" / "sim.toml")), clock=VirtualClock(),
                  log=logs.logger_to(io.StringIO()))
    svc.loop.set_feedforward(svc.loop.feedforward, ff)
    return svc


def _cmd(svc: Service, cmd: str, **args) -> dict:
    rep = svc.handle_raw(P.pack({"cmd": cmd, **args}))
    if not rep["ok"]:
        raise RuntimeError(f"{cmd}: {rep['error']}")
    return rep


def move_with_burst(burst: int, at_s: float, *, flagged: bool, ff: bool) -> float:
    """Largest |xr - x_true| [m] over 0.5 s of the move; a fault is reported as NaN."""
    svc = _service(ff)
    svc.run_ticks(10)
    _cmd(svc, "enable")
    _cmd(svc, "move", target=2e-3, v_max=10e-3, a_max=0.5)
    ax, loop = svc.axis, svc.loop
    if not flagged:
        read = ax.read

        def hidden() -> float:
            x = read()
            ax.stale = False
            return x
        ax.read = hidden
    worst = 0.0
    for n in range(int(0.5 / T)):
        if n == int(at_s / T) and burst:
            ax.drop_frames(burst)
        svc.run_ticks(1)
        worst = max(worst, abs(loop.xr_m - ax.stage.position_m))
    return worst if svc.state == "active" else float("nan")


def catch_up_us(svc: Service, missed: int) -> float:
    law = svc.loop.law
    n = 200
    best = min(timeit.repeat(lambda: law.catch_up(0.0, 1e-6, 0.0, 1e-6, missed, 0.1), number=n, repeat=5))
    return best / n * 1e6


def design_gap_errors(gaps: list[int]) -> dict[int, float]:
    """Worst |K / K_full - 1| over the start positions 0-69 (the pulse and its guard) of a
    run of L interpolated samples, on the sim's open-loop record (virtual clock)."""
    from controller.design import procedure as dp
    from controller.design.open_loop import experiment_limits, run_open_loop
    from controller.loop.supervisor import Limits
    from sim_backend.axis import SimAxis
    from sim_backend.params import StageParams

    p = StageParams()
    plan = dp.plan_pulse(mass_kg=p.m_eff_kg, force_constant_n_per_a=p.force_constant_n_per_a,
                         viscous_n_s_per_m=p.cn_eff_n_s_per_m, coulomb_n=p.fc_eff_n)
    ax = SimAxis(p)
    ax.configure(T)
    rec = run_open_loop(ax, plan, T, experiment_limits(Limits(), 20e-3), clock=VirtualClock())
    t, x, i = rec.t_s, rec.x_m, rec.applied_a
    k_full = dp.identify(t, x, i).gain_m_per_s2_per_a
    idx = np.arange(x.size)
    out = {}
    for length in gaps:
        worst = 0.0
        for start in range(70):
            m = np.ones(x.size, dtype=bool)
            m[start:start + length] = False
            xx = x.copy()
            xx[~m] = np.interp(idx[~m], idx[m], x[m])
            worst = max(worst, abs(dp.identify(t, xx, i).gain_m_per_s2_per_a / k_full - 1.0))
        out[length] = worst
    return out


def run(args: argparse.Namespace) -> int:
    from tools.bench import machine
    print(f"# stale positions (virtual clock), {machine()}\n")
    print("## a 2 mm move (10 mm/s, 0.5 m/s^2): largest true error [um]; NaN = a fault\n")
    print("| feedforward | burst | at | held (the loop) | law on the frozen position (before) |")
    print("|---|---|---|---|---|")
    for ff in (True, False):
        clean = move_with_burst(0, 0.0, flagged=True, ff=ff)
        print(f"| {'on' if ff else 'off'} | none | - | {clean * 1e6:.2f} | {clean * 1e6:.2f} |")
        for burst in args.bursts:
            for at in args.at:
                held = move_with_burst(burst, at, flagged=True, ff=ff)
                frozen = move_with_burst(burst, at, flagged=False, ff=ff)
                print(f"| {'on' if ff else 'off'} | {burst} | {at * 1e3:.0f} ms | {held * 1e6:.2f} | {frozen * 1e6:.2f} |",
                      flush=True)
    svc = _service(True)
    svc.run_ticks(10)
    _cmd(svc, "enable")
    costs = ", ".join(f"{m}: {catch_up_us(svc, m):.0f} us" for m in (1, 25, 100))
    print(f"\ncatch-up after a burst (best of 5 x 200, AR-CM): {costs}\n")
    print("## design: K with a filled-in run of L samples at the worst place of the pulse\n")
    print("| L | worst abs(K / K_full - 1) |\n|---|---|")
    for length, err in design_gap_errors(args.gaps).items():
        print(f"| {length} | {err * 100:.2f} % |")
    return 0
