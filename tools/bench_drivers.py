"""Benchmark of the `hw` drivers' own cost per tick against the 400 us period of the
paper's 2.5 kHz loop: interferometer trigger + frame over the emulator's pty and the
RPDO1 + SYNC -> TPDO1 exchange over its socketcand transport, with the emulator in its
own process (`nctf emulate`). Two ways of running the same drivers, measured in the
same invocation in alternating blocks (so both see the same machine noise):

  sequential   ("before") Interferometer.sample(), then Amplifier.exchange()
  overlapped   ("after")  HwAxis.read() + write(): trigger, RPDO1 + SYNC, then one
               select() on both devices (drivers/axis.py)

Prints median / p99 / max per part and the ratios.

    nctf bench drivers --ticks 3000      (python -m tools.bench_drivers)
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


def _stats(arr: list[float]) -> dict[str, float]:
    arr = sorted(arr)
    return {"median_s": _pct(arr, 0.5), "p99_s": _pct(arr, 0.99), "max_s": arr[-1]}


def bench(ticks: int = 3000, period_s: float = 400e-6, emulator_config: str | None = None, block: int = 250) -> dict:
    """Run the emulator as a subprocess and the drivers here; returns the figures [s]."""
    from drivers import cia402_framing as f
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
        # generous timeouts: we measure the true latency, not the deadline; the mapping of
        # config/hw-emulated.toml (vendor int32 current objects)
        axis = make_hw_axis({
            "interferometer": {"port": link, "frame_timeout_s": 5e-3, "bad_frame_tolerance": 100},
            "amplifier": {"interface": "socketcand", "host": "127.0.0.1", "port": ready["can_port"],
                          "channel": ready["channel"], "tpdo_deadline_s": 5e-3, "step_timeout_s": 0.5,
                          "rpdo1_mapping": ["0x6040", "0x2071"], "tpdo1_mapping": ["0x6041", "0x2078"],
                          "target_a_per_lsb": 1e-6, "actual_a_per_lsb": 1e-6, "watchdog_timeout_s": 0.1,
                          "heartbeat_max_age_s": 2.0, "sdo_timeout_s": 0.5,
                          "tpdo_miss_tolerance": 100},
        })
        axis.configure(0.02)      # nominal period for the timeout checks; the loop below is paced at period_s
        axis.enable()
        ifm, amp = axis.interferometer, axis.amplifier
        times: dict[str, list[float]] = {"seq_read": [], "seq_write": [], "seq_total": [], "ovl_total": []}
        perf = time.perf_counter
        t_next = perf()
        warm = 200
        k = 0
        n_seq = n_ovl = 0
        while n_seq < ticks or n_ovl < ticks:
            sequential = (k // block) % 2 == 0
            if sequential and n_seq >= ticks or not sequential and n_ovl >= ticks:
                k += block - k % block
                continue
            t_next += period_s
            t0 = perf()
            if sequential:
                c1 = ifm.sample()
                t1 = perf()
                c2 = amp.exchange(f.CW_ENABLE_OPERATION, 0.0)
                t2 = perf()
                if c1 or c2:
                    raise RuntimeError(f"fault during the benchmark: {ifm.detail} {amp.detail}")
            else:
                axis.read()
                axis.write(0.0)
                t2 = perf()
                if axis.fault_code:
                    raise RuntimeError(f"fault during the benchmark: {axis.fault_detail}")
            if k >= warm:
                if sequential:
                    times["seq_read"].append(t1 - t0)
                    times["seq_write"].append(t2 - t1)
                    times["seq_total"].append(t2 - t0)
                    n_seq += 1
                else:
                    times["ovl_total"].append(t2 - t0)
                    n_ovl += 1
            k += 1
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
    out = {"ticks": ticks, "period_s": period_s, "budget_s": BUDGET_S, "block": block,
           "late_frames": info["late_frames"], "missed_tpdo": info["missed_tpdo"],
           "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cpu, Python {platform.python_version()}"}
    for name, arr in times.items():
        out[name] = _stats(arr)
        out[name + "_over_budget"] = sum(1 for t in arr if t > BUDGET_S)
    out["ratio_median"] = out["ovl_total"]["median_s"] / out["seq_total"]["median_s"]
    out["ratio_p99"] = out["ovl_total"]["p99_s"] / out["seq_total"]["p99_s"]
    return out


def run(args: argparse.Namespace) -> int:
    sched = "normal scheduling"
    if args.rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
            sched = f"SCHED_FIFO {args.rt_priority}"
        except OSError as exc:
            sched = f"SCHED_FIFO refused ({exc})"
    load0 = os.getloadavg()[0]
    res = bench(args.ticks, args.period_us * 1e-6, args.config)
    res["scheduling"] = sched
    res["load_average"] = (load0, os.getloadavg()[0])
    print(f"hw drivers against `nctf emulate` ({res['machine']}), {res['ticks']} ticks per way at "
          f"{res['period_s'] * 1e6:.0f} us in alternating blocks of {res['block']}, driver process: {sched}, "
          f"load average {load0:.2f} -> {os.getloadavg()[0]:.2f}")
    print(f"{'part':<58}{'median us':>10}{'p99 us':>10}{'max us':>10}{'> budget':>10}")
    labels = {"seq_read": "before: read = trigger + frame over the pty",
              "seq_write": "before: write = RPDO1 + SYNC -> TPDO1 over socketcand",
              "seq_total": "before: driver cost per tick (sequential)",
              "ovl_total": "after: driver cost per tick (overlapped)"}
    for key, label in labels.items():
        r = res[key]
        print(f"{label:<58}{r['median_s'] * 1e6:>10.0f}{r['p99_s'] * 1e6:>10.0f}{r['max_s'] * 1e6:>10.0f}"
              f"{res[key + '_over_budget']:>10}")
    print(f"after / before: median {res['ratio_median']:.2f}, p99 {res['ratio_p99']:.2f}; budget "
          f"{res['budget_s'] * 1e6:.0f} us; late frames {res['late_frames']}, missed TPDO1 {res['missed_tpdo']}")
    if args.json:
        print(json.dumps(res))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(prog="bench_drivers", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
