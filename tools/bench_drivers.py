"""Benchmark of the `hw` drivers' own cost per tick against the 400 us period of the
paper's 2.5 kHz loop: interferometer trigger + frame over the emulator's pty and the
RPDO1/TPDO1 exchange over its socketcand transport, with the emulator in its own
process (`nctf emulate`). Prints median / p99 / max per part.

    python -m tools.bench_drivers --ticks 3000      (or `nctf bench drivers`, when wired)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = 400e-6


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ticks", type=int, default=3000, help="ticks to measure (after 200 warm-up ticks)")
    parser.add_argument("--period-us", type=float, default=400.0, help="pacing period of the loop")
    parser.add_argument("--config", default=str(ROOT / "config" / "emulator.toml"), help="emulator config")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON line too")
    parser.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority for this process (0 = normal)")


def _pct(sorted_s: list[float], q: float) -> float:
    return sorted_s[min(len(sorted_s) - 1, int(q * len(sorted_s)))]


def bench(ticks: int = 3000, period_s: float = 400e-6, emulator_config: str | None = None) -> dict:
    """Run the emulator as a subprocess and the drivers here; returns the figures [s]."""
    from drivers.axis import make_hw_axis

    tmp = tempfile.mkdtemp(prefix="nctf-bench-")
    link = os.path.join(tmp, "ifm")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate", "--config", emulator_config or str(ROOT / "config" / "emulator.toml"),
         "--can-port", "0", "--control-port", "0", "--pty-link", link],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"nctf emulate did not start: {proc.stderr.read()}")
        ready = json.loads(line)
        # generous timeouts: we measure the true latency, not the deadline
        axis = make_hw_axis({
            "interferometer": {"port": link, "frame_timeout_s": 5e-3},
            "amplifier": {"interface": "socketcand", "host": "127.0.0.1", "port": ready["can_port"],
                          "channel": ready["channel"], "tpdo_deadline_s": 5e-3},
        })
        axis.configure(0.02)      # the budget check only; the loop below is paced at period_s
        axis.enable()
        read_s: list[float] = []
        write_s: list[float] = []
        perf = time.perf_counter
        t_next = perf()
        warm = 200
        for k in range(warm + ticks):
            t_next += period_s
            t0 = perf()
            axis.read()
            t1 = perf()
            axis.write(0.0)
            t2 = perf()
            if k >= warm:
                read_s.append(t1 - t0)
                write_s.append(t2 - t1)
            if axis.fault_code:
                raise RuntimeError(f"fault during the benchmark: {axis.fault_detail}")
            rest = t_next - perf()
            if rest > 0:
                time.sleep(rest)
            else:
                t_next = perf()   # skip missed periods, do not burst
        info = axis.describe()
        axis.close()
    finally:
        proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    total = sorted(r + w for r, w in zip(read_s, write_s))
    read_s.sort()
    write_s.sort()
    out = {"ticks": ticks, "period_s": period_s, "budget_s": BUDGET_S, "late_frames": info["late_frames"],
           "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cpu, Python {platform.python_version()}"}
    for name, arr in (("read", read_s), ("write", write_s), ("total", total)):
        out[name] = {"median_s": _pct(arr, 0.5), "p99_s": _pct(arr, 0.99), "max_s": arr[-1]}
    out["over_budget"] = sum(1 for t in total if t > BUDGET_S)
    return out


def run(args: argparse.Namespace) -> int:
    sched = "normal scheduling"
    if args.rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
            sched = f"SCHED_FIFO {args.rt_priority}"
        except OSError as exc:
            sched = f"SCHED_FIFO refused ({exc})"
    res = bench(args.ticks, args.period_us * 1e-6, args.config)
    res["scheduling"] = sched
    print(f"hw drivers against `nctf emulate` ({res['machine']}), {res['ticks']} ticks at "
          f"{res['period_s'] * 1e6:.0f} us, driver process: {sched}, load average {os.getloadavg()[0]:.2f}")
    print(f"{'part':<44}{'median us':>10}{'p99 us':>10}{'max us':>10}")
    labels = {"read": "read(): trigger + frame over the pty", "write": "write(): RPDO1 + TPDO1 over socketcand",
              "total": "driver cost per tick"}
    for key, label in labels.items():
        r = res[key]
        print(f"{label:<44}{r['median_s'] * 1e6:>10.0f}{r['p99_s'] * 1e6:>10.0f}{r['max_s'] * 1e6:>10.0f}")
    print(f"budget {res['budget_s'] * 1e6:.0f} us; ticks over budget: {res['over_budget']} of {res['ticks']}")
    if args.json:
        print(json.dumps(res))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(prog="bench_drivers", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
