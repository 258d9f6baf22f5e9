"""Benchmark of the `hw` drivers' own cost per tick against the 400 us period of the
paper's 2.5 kHz loop: interferometer trigger + frame over the emulator's pty and the
RPDO1 + SYNC (+ TPDO1) exchange over its socketcand transport, with the emulator in its
own process (`nctf emulate`). The ways of running the same drivers are measured in the
same invocation in rotating blocks (so all see the same machine noise):

  before     HwAxis.read() as at issue 10's last figure: python-can's recv/send, and the
             tick waits for the TPDO1 answering its own SYNC (tpdo_deadline_s > 0)
  raw-wait   the same wait, with the raw socketcand path (drivers/socketcand_raw.py)
  after      raw path, no CAN round trip in the tick: the TPDO1 of a SYNC is taken at
             the next tick's drain (tpdo_deadline_s = 0, tpdo_accept_late)
  after-tcp  `after` with the interferometer on the emulator's raw TCP link
             (`port = "socket://..."`, as to a serial device server) instead of its pty:
             the same board and frames, no tty layer (its kernel worker, docs/devices.md)
  tcp-nolead `after-tcp` with the emulator's plant lead off (`plant_lead 0`): it then
             integrates the plant over the period when the trigger arrives, in the
             frame's latency, instead of ahead of it (Emulator._plant_lead)
  floor      no driver: one byte to a bare Python echo process on another pty, 10 back,
             waited with select() as the driver waits (the machine's cross-process
             round trip over a pty, what `after` cannot go below)

Prints median / p99 / max of the wall time per tick (the driver cost) per way, the
driver thread's own CPU time per tick (time.thread_time: its share, less noisy than the
waits), and the ratios.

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
TARGET_P99_S = 200e-6       # issue 10: driver cost per tick at p99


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


ECHO = r"""
import os, pty, select, sys, tty
prio = int(sys.argv[1])
if prio:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError:
        pass
m, s = pty.openpty()
tty.setraw(s)
print(os.ttyname(s), flush=True)
frame = b"0123456789"
while True:
    r, _, _ = select.select([m, 0], [], [], 1.0)
    if 0 in r:
        break
    if m in r:
        os.read(m, 64)
        os.write(m, frame)
"""

WAYS = ("before", "raw-wait", "after", "after-tcp", "tcp-nolead", "floor")
TCP_WAYS = ("after-tcp", "tcp-nolead")


def _floor_tick(fd: int, rl: list[int], timeout_s: float) -> None:
    import select
    os.write(fd, b"P")
    got = 0
    end = time.perf_counter() + timeout_s
    while got < 10:
        left = end - time.perf_counter()
        if left <= 0:
            raise RuntimeError("floor: the echo process did not answer")
        if select.select(rl, (), (), left)[0]:
            got += len(os.read(fd, 64))


def bench(ticks: int = 3000, period_s: float = 400e-6, emulator_config: str | None = None, block: int = 250,
          echo_priority: int = 20) -> dict:
    """Run the emulator (and the floor's echo) as subprocesses and the drivers here;
    returns the figures [s]."""
    from drivers.axis import make_hw_axis
    from sim_backend.emulator import EmulatorControl

    tmp = tempfile.mkdtemp(prefix="nctf-bench-")
    link = os.path.join(tmp, "ifm")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate", "--config", emulator_config or str(ROOT / "config" / "emulator.toml"),
         "--can-port", "0", "--control-port", "0", "--pty-link", link, "--serial-tcp-port", "0"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    echo = subprocess.Popen([sys.executable, "-c", ECHO, str(echo_priority)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    echo_fd = -1
    try:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"nctf emulate did not start: {proc.stderr.read()}")
        ready = json.loads(line)
        import termios
        import tty
        echo_fd = os.open(echo.stdout.readline().strip(), os.O_RDWR | os.O_NOCTTY)
        tty.setraw(echo_fd)
        termios.tcflush(echo_fd, termios.TCIOFLUSH)
        echo_rl = [echo_fd]
        # the mapping of config/hw-emulated.toml (vendor int32 current objects); generous
        # timeouts: the ways that wait measure the true latency, not a deadline
        wait_s = 5e-3
        start_s = 0.75 * period_s      # the timeouts start-up checks against the period
        axis = make_hw_axis({
            "interferometer": {"port": link, "frame_timeout_s": start_s, "bad_frame_tolerance": 100},
            "amplifier": {"interface": "socketcand", "host": "127.0.0.1", "port": ready["can_port"],
                          "channel": ready["channel"], "tpdo_deadline_s": start_s, "tpdo_accept_late": True,
                          "step_timeout_s": 0.5,
                          "rpdo1_mapping": ["0x6040", "0x2071"], "tpdo1_mapping": ["0x6041", "0x2078"],
                          "target_a_per_lsb": 1e-6, "actual_a_per_lsb": 1e-6, "watchdog_timeout_s": 0.5,
                          "heartbeat_max_age_s": 2.0, "sdo_timeout_s": 0.5,
                          "tpdo_miss_tolerance": 100},
        })
        # configured at the period the loop is paced at: the drive's 0x1006, and so the
        # emulator's SYNC lattice (the board's sample instants), are the service's; then
        # the frame timeout is raised so that a late answer is measured, not cut off
        axis.configure(period_s)
        axis.interferometer._timeout_s = wait_s
        axis.enable()
        amp = axis.amplifier
        # after-tcp: the same axis with its interferometer on the TCP link (same board)
        from drivers.config import InterferometerConfig
        from drivers.interferometer import Interferometer
        ifm_pty = axis.interferometer
        ifm_tcp = Interferometer(InterferometerConfig(port=ready["serial_tcp"], frame_timeout_s=start_s,
                                                      bad_frame_tolerance=100))
        ifm_tcp.open(period_s)
        ifm_tcp.identify()
        ifm_tcp._timeout_s = wait_s
        control = EmulatorControl(port=ready["control_port"])
        paths = {"before": (False, wait_s), "raw-wait": (True, wait_s), "after": (True, 0.0)}
        times: dict[str, list[float]] = {w: [] for w in WAYS}
        cpu: dict[str, list[float]] = {w: [] for w in WAYS}     # this thread's CPU time per tick
        missed: dict[str, int] = {w: 0 for w in WAYS}
        perf = time.perf_counter
        warm = 50
        k = 0
        b = 0
        while any(len(times[w]) < ticks for w in WAYS):
            way = WAYS[b % len(WAYS)]
            b += 1
            if len(times[way]) >= ticks:
                continue
            if way in paths or way in TCP_WAYS:
                time.sleep(2e-3)                  # the previous block's last frames are in
                control(f"plant_lead {0 if way == 'tcp-nolead' else 1}")
                amp.use_path(*paths["after" if way in TCP_WAYS else way])
                axis.interferometer = ifm_tcp if way in TCP_WAYS else ifm_pty
                axis.interferometer.resync()      # the board numbers frames across both links
                axis._take_fds()
            m0 = amp.missed_tpdo
            arr = times[way]
            carr = cpu[way]
            cpu_now = time.thread_time
            t_next = perf()
            for j in range(block + warm):
                t_next += period_s
                c0 = cpu_now()
                t0 = perf()
                if way == "floor":
                    _floor_tick(echo_fd, echo_rl, 0.1)     # a late answer is measured, not refused
                else:
                    axis.read()
                    axis.write(0.0)
                t2 = perf()
                c2 = cpu_now()
                if way != "floor" and axis.fault_code:
                    raise RuntimeError(f"fault during the benchmark ({way}, tick {j} of the block): {axis.fault_detail}; "
                                       f"{axis.amplifier._emcy_text()}, {axis.amplifier._sw_text()}")
                if j >= warm and len(arr) < ticks:
                    arr.append(t2 - t0)
                    carr.append(c2 - c0)
                k += 1
                rest = t_next - perf()
                if rest > 0:
                    time.sleep(rest)
                else:
                    t_next = perf()   # skip missed periods, do not burst
            missed[way] += amp.missed_tpdo - m0
        axis.interferometer = ifm_pty
        info = axis.describe()
        info["late_frames"] += ifm_tcp.late_frames
        ifm_tcp.close()
        control.close()
        axis.close()
    finally:
        if echo_fd >= 0:
            os.close(echo_fd)
        try:
            echo.stdin.close()
            echo.wait(5)
        except (OSError, subprocess.TimeoutExpired):
            echo.kill()
        proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    out = {"ticks": ticks, "period_s": period_s, "budget_s": BUDGET_S, "block": block,
           "late_frames": info["late_frames"], "missed_tpdo": missed,
           "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cpu, Python {platform.python_version()}"}
    for name, arr in times.items():
        out[name] = _stats(arr)
        out[name + "_over_budget"] = sum(1 for t in arr if t > BUDGET_S)
        out[name + "_over_target"] = sum(1 for t in arr if t > TARGET_P99_S)
        out[name + "_cpu"] = _stats(cpu[name])
    out["ratio_median"] = out["after"]["median_s"] / out["before"]["median_s"]
    out["ratio_p99"] = out["after"]["p99_s"] / out["before"]["p99_s"]
    out["lead_ratio_median"] = out["after-tcp"]["median_s"] / out["tcp-nolead"]["median_s"]
    out["lead_ratio_p99"] = out["after-tcp"]["p99_s"] / out["tcp-nolead"]["p99_s"]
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
    print(f"{'way':<72}{'median us':>10}{'p99 us':>10}{'max us':>10}{'> 200 us':>10}{'> 400 us':>10}"
          f"{'CPU med us':>12}")
    labels = {"before": "before: python-can recv/send, TPDO1 of this SYNC waited in the tick",
              "raw-wait": "raw socketcand path, TPDO1 of this SYNC waited in the tick",
              "after": "after: raw path, TPDO1 taken at the next tick (no CAN round trip)",
              "after-tcp": "after, the interferometer on raw TCP (socket://) instead of the pty",
              "tcp-nolead": "after-tcp, the emulator's plant lead off",
              "floor": "floor: bare pty round trip to an echo process (no driver)"}
    for key, label in labels.items():
        r = res[key]
        print(f"{label:<72}{r['median_s'] * 1e6:>10.0f}{r['p99_s'] * 1e6:>10.0f}{r['max_s'] * 1e6:>10.0f}"
              f"{res[key + '_over_target']:>10}{res[key + '_over_budget']:>10}"
              f"{res[key + '_cpu']['median_s'] * 1e6:>12.0f}")
    print(f"after / before: median {res['ratio_median']:.2f}, p99 {res['ratio_p99']:.2f}; target p99 "
          f"{TARGET_P99_S * 1e6:.0f} us, budget {res['budget_s'] * 1e6:.0f} us; late frames {res['late_frames']}, "
          f"TPDO1 not in by the next tick: {res['missed_tpdo']}")
    print(f"plant lead (after-tcp / tcp-nolead): median {res['lead_ratio_median']:.2f}, p99 {res['lead_ratio_p99']:.2f}")
    if args.json:
        print(json.dumps(res))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(prog="bench_drivers", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
