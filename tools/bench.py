"""`nctf bench WHAT`: benchmarks with recorded figures (never timed tests).

    laws     cost of one step() of each control law [us]
    sim      closed-loop simulation speed [simulated s per wall s] and cost per tick
    loop     the service loop's timing against an empty loop (tools/bench_loop.py)
    drivers  the hw drivers' cost per tick over the emulator (tools/bench_drivers.py)
    tracking moves and the paper's sines with and without feedforward (tools/bench_tracking.py)
    stress   what clients can do to the loop, against an idle run (tools/bench_stress.py)
    auth     what CURVE authentication costs: round trips and telemetry with and without (tools/bench_auth.py)
    upload   what 100k-point trajectory uploads cost the core: skipped periods by cause (tools/bench_upload.py)
    accept   the core's work to take one request from the channel: trajectories against a hold (tools/bench_accept.py)
    stale    stale positions (tolerated bad frames): a move's error held against the old loop, K's error (tools/bench_stale.py)

Medians over repeats measured in one run; the machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import importlib
import platform
import statistics
import sys
import time

from controller.laws.base import LAW_NAMES

WHAT = ("laws", "sim", "loop", "drivers", "tracking", "stress", "auth", "upload", "accept", "stale")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=WHAT, help="which benchmark")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="arguments of that benchmark")


def machine() -> str:
    import os
    return f"{platform.node()} {platform.machine()} {os.cpu_count()} cpus, Python {platform.python_version()}"


def bench_sim(seconds_simulated: float = 2.0, repeats: int = 5) -> dict[str, float]:
    """AR-CM closed loop on the emulated stage (1 mm step) under the virtual clock."""
    from controller.laws.design_data import load_design
    from controller.study.experiments import RunSpec, run_closed_loop
    from controller.laws.pddo import load_pddo_all
    from sim_backend.params import StageParams
    from config import resolve as resolve_config
    design_path = resolve_config("config/design/sim-default.toml", missing_ok=True)
    if design_path.exists():
        design = load_design(design_path)
    else:
        from controller.laws.registry import paper_design
        design = paper_design()
    pddo = load_pddo_all()
    stage = StageParams(sensor_noise_m=1e-9)
    results = {}
    for ctrl in LAW_NAMES:
        walls = []
        for r in range(repeats):
            spec = RunSpec("bench", "default", "step_1mm", ctrl, r)
            t0 = time.perf_counter()
            tr = run_closed_loop(spec, stage, design, pddo)
            walls.append(time.perf_counter() - t0)
        sim_s = float(tr["t"][-1] + 400e-6)
        w = statistics.median(walls)
        results[ctrl] = sim_s / w
        results[ctrl + "_us_per_tick"] = w / len(tr["t"]) * 1e6
    results.update(bench_plant())
    return results


def bench_plant(n: int = 20000, repeats: int = 7) -> dict[str, float]:
    """One FrictionStage.advance(400 us) in us: sliding at 30 mm/s and pre-sliding."""
    from sim_backend.params import StageParams
    from sim_backend.plant import FrictionStage
    out = {}
    for label, v0, current_a in (("plant_sliding_us", 0.03, 0.06), ("plant_presliding_us", 0.0, 0.03)):
        times = []
        for _ in range(repeats):
            st = FrictionStage(StageParams(), 400e-6)
            st.velocity_m_per_s = v0
            st.set_current(current_a)
            adv = st.advance
            t0 = time.perf_counter()
            for _ in range(n):
                adv(400e-6)
            times.append((time.perf_counter() - t0) / n * 1e6)
        out[label] = statistics.median(times)
    return out


def run(args: argparse.Namespace) -> int:
    if args.what == "laws":
        from tools import bench_laws
        n = int(args.rest[0]) if args.rest else 20000
        res = bench_laws.run(n)
        print(f"# law step cost, median of repeats, {machine()}")
        print("| law | us per step |\n|---|---|")
        for name, us in res.items():
            print(f"| {name} | {us:.2f} |")
        return 0
    if args.what == "sim":
        res = bench_sim()
        print(f"# closed-loop simulation speed (1 mm step, 1.8 s simulated, median of 5), {machine()}")
        print("| law | simulated s per wall s | us per tick (plant + law + loop) |\n|---|---|---|")
        for ctrl in LAW_NAMES:
            print(f"| {ctrl} | {res[ctrl]:.1f} | {res[ctrl + '_us_per_tick']:.1f} |")
        from sim_backend.params import StageParams
        print(f"\nplant: one advance(400 us) with {StageParams().substeps} sub-steps: {res['plant_sliding_us']:.2f} us sliding, "
              f"{res['plant_presliding_us']:.2f} us pre-sliding")
        return 0
    module = importlib.import_module({"loop": "tools.bench_loop", "drivers": "tools.bench_drivers",
                                     "tracking": "tools.bench_tracking", "stress": "tools.bench_stress",
                                     "auth": "tools.bench_auth", "upload": "tools.bench_upload",
                                     "accept": "tools.bench_accept", "stale": "tools.bench_stale"}[args.what])
    sub = argparse.ArgumentParser(prog=f"nctf bench {args.what}")
    module.add_arguments(sub)
    return int(module.run(sub.parse_args(args.rest)) or 0)


if __name__ == "__main__":
    sys.exit(run(argparse.Namespace(what=sys.argv[1], rest=sys.argv[2:])))
