"""`nctf bench upload`: what a large trajectory upload costs the real-time core: the sim
service (pinned as `nctf bench stress --pin` pins it), enabled and holding; per round an
idle stretch, then the same stretch with a 100,000-point trajectory uploaded every
`--every` seconds; the core's skipped periods by cause (status `overrun_causes`: `after`
= the work after write(), where requests are executed) for each, in one invocation.
`--tree DIR` runs the service of another checkout (an A/B of a change)."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq

from tools import bench_stress


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=6.0, help="each stretch, idle and uploading")
    p.add_argument("--every", type=float, default=0.25, help="seconds between uploads")
    p.add_argument("--points", type=int, default=100_000)
    p.add_argument("--tree", type=Path, default=None, help="run the service of this checkout (default: this one)")


def _causes(ctl) -> dict[str, int]:
    return {k: v[1] for k, v in ctl("status")["result"]["overrun_causes"].items()}


def run(args: argparse.Namespace) -> int:
    if args.tree is not None:
        bench_stress.ROOT = args.tree.resolve()      # the Stack starts `python -m tools.cli` there
    rows = []
    with tempfile.TemporaryDirectory() as d:
        stack = bench_stress.Stack("sim", Path(d), pin=True)
        ctx = zmq.Context()
        try:
            ctl = bench_stress.Ctl(ctx, stack.command)
            if not ctl("enable")["ok"]:
                raise RuntimeError("enable refused")
            time.sleep(1.0)
            x = ctl("status")["result"]["xr"]
            pts = (x + 2e-6 * np.sin(np.linspace(0, 2 * np.pi, args.points))).astype("<f8").tobytes()
            for _ in range(args.rounds):
                for case in ("idle", "uploading"):
                    c0, n, t0 = _causes(ctl), 0, time.monotonic()
                    while time.monotonic() - t0 < args.seconds:
                        if case == "uploading":
                            rep = ctl("trajectory", dt=1e-3, points=pts)
                            if not rep["ok"]:
                                raise RuntimeError(f"upload refused: {rep}")
                            n += 1
                        time.sleep(args.every)
                    c1 = _causes(ctl)
                    rows.append((case, n, {k: c1[k] - c0[k] for k in c1}))
        finally:
            ctx.destroy(0)
            stack.stop()
    tree = args.tree or Path(__file__).resolve().parents[1]
    print(f"# nctf bench upload --rounds {args.rounds} --seconds {args.seconds:g} --every {args.every:g} "
          f"--points {args.points} ({tree})")
    print("| case | uploads | skipped periods by cause `after`, per round | per upload | all causes (sum) |")
    print("|---|---|---|---|---|")
    for case in ("idle", "uploading"):
        mine = [r for r in rows if r[0] == case]
        n = sum(r[1] for r in mine)
        after = [r[2]["after"] for r in mine]
        per = f"{sum(after) / n:.2f}" if n else "-"
        print(f"| {case} | {n} | {', '.join(map(str, after))} | {per} | {sum(sum(r[2].values()) for r in mine)} |")
    return 0
