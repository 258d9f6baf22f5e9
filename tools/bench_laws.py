"""Benchmark of the control laws' step() (the 400 us hot path): median microseconds per
call for each law over several repeats, with a realistic input (a table approaching a
1 mm target, so the NCT / delta-block lookups take the table path).

    python -m tools.bench_laws [--steps N] [--repeats R]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time


def _inputs(n: int) -> list[float]:
    # 1 mm approach with a decaying oscillation; precomputed so the loop measures step() only
    return [1e-3 * (1.0 - math.exp(-k / 400.0) * math.cos(k / 60.0)) for k in range(n)]


def run(n_steps: int = 20000, repeats: int = 7) -> dict[str, float]:
    """{law name: median us per step()} over `repeats` runs of `n_steps` steps."""
    from controller.laws.pddo import load_pddo_all
    from controller.laws.registry import LAW_NAMES, make_law, paper_design

    design = paper_design()
    pddo = load_pddo_all()
    xs = _inputs(n_steps)
    out: dict[str, float] = {}
    for name in LAW_NAMES:
        law = make_law(name, design=design, pddo=pddo, period_s=400e-6, current_limit_a=6.0)
        step = law.step
        times = []
        for _ in range(repeats):
            law.reset(1e-3, 0.0)
            t0 = time.perf_counter()
            for x in xs:
                step(1e-3, x)
            times.append((time.perf_counter() - t0) / n_steps * 1e6)
        out[name] = statistics.median(times)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args(argv)
    res = run(a.steps, a.repeats)
    print(f"{'law':<8} {'us/step (median)':>18}   target < 20 us, budget 400 us")
    for name, us in res.items():
        print(f"{name:<8} {us:>18.2f}")
    print(f"python {sys.version.split()[0]}, {a.steps} steps x {a.repeats} repeats")
    return 0


if __name__ == "__main__":
    sys.exit(main())
