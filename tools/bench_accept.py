"""`nctf bench accept`: what the real-time core spends, in the period a request
arrives, to take it from the channel and execute it (`Service._poll_channel`: receive,
decode, execute, reply with a status), for trajectories of 1,000 to 100,000 points
against a `hold` (a command that replaces the segment too). In one process, on the
real channel (controller.service.channel) and the front-end's way of sending (the
points written into a trajectory slot, controller.service.slots), the core under the
virtual clock: no scheduler in the figures, only the work. Medians and p99 over
`--repeats` requests of each kind, interleaved."""

from __future__ import annotations

import argparse
import io
import statistics
import time
from pathlib import Path

import numpy as np
import zmq

from controller import deploy_config
from controller.loop.trajectory import spline_coefficients
from controller.rt.clock import VirtualClock
from controller.service import channel as C
from controller.service import protocol as P
from controller.service.core import Service, core_logger

ROOT = Path(__file__).resolve().parents[1]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=40)
    p.add_argument("--points", type=int, nargs="+", default=[1_000, 10_000, 100_000])


def _service(runtime_dir: Path, points_max: int) -> tuple[Service, C.CoreChannel]:
    cfg = deploy_config.load(str(ROOT / "config" / "sim.toml"))
    ch = C.CoreChannel(runtime_dir, trajectory_points_max=points_max)
    writer, log = core_logger(ch, io.StringIO(), "info")        # as the core logs: packed into the channel
    svc = Service(cfg, clock=VirtualClock(), channel=ch, log=log)
    writer.service = svc
    return svc, ch


def _one(svc: Service, ch: C.CoreChannel, front: C.FrontChannel, body: dict) -> tuple[float, dict]:
    """Send, wait until the core's socket has it, then time the core's after-phase work."""
    assert front.send_request(b"bench", body)
    if not ch.pull.poll(5000):
        raise RuntimeError("the request did not arrive")
    t0 = time.perf_counter_ns()
    svc._poll_channel(svc.clock.now_ns())
    dt_us = (time.perf_counter_ns() - t0) * 1e-3
    reply = None
    while front.pull.poll(1000):                # the reply (logs and events before it are dropped)
        frames = front.pull.recv_multipart()
        if frames[0] == C.K_REP:
            reply = P.unpack(frames[2])
            break
    svc.run_ticks(2)                       # the next periods (a replaced segment is dropped there)
    if reply is None or not reply.get("ok"):
        raise RuntimeError(f"refused: {reply}")
    return dt_us, reply


def run(args: argparse.Namespace) -> int:
    from tools.bench import machine
    d = C.private_dir()
    svc, ch = _service(d, max(args.points))
    ctx = zmq.Context()
    front = C.FrontChannel(d, ctx)
    times: dict[str, list[float]] = {"hold": []} | {f"trajectory {n:,}": [] for n in args.points}
    try:
        svc.run_ticks(10)
        svc.execute(P.Request(cmd="enable", id=None, args={}))
        svc.run_ticks(100)
        x = svc.loop.x_m
        data = {}
        for n in args.points:
            pts = x + 1e-6 * np.sin(np.linspace(0.0, np.pi, n)) ** 2
            data[n] = (pts, spline_coefficients(pts)[1:])
        slots, playing = front.slots(), -1
        for _ in range(args.repeats):
            dt, _ = _one(svc, ch, front, {"cmd": "hold", "id": 0, "args": {}})
            times["hold"].append(dt)
            for n in args.points:
                slot = 1 if playing == 0 else 0
                tag = slots.write(slot, data[n][0], data[n][1], 1e-3)
                body = {"cmd": "trajectory", "id": 0, "args": {"dt": 1e-3, "slot": slot, "tag": tag, "n": n}}
                dt, _ = _one(svc, ch, front, body)
                playing = slot
                times[f"trajectory {n:,}"].append(dt)
    finally:
        svc.channel = None
        front.close()
        ctx.term()
        ch.close(0)
    print(f"# nctf bench accept --repeats {args.repeats}: the core's work for one request [us], {machine()}")
    print("| request | median | p99 | max |")
    print("|---|---|---|---|")
    for name, ts in times.items():
        ts = sorted(ts)
        p99 = ts[min(len(ts) - 1, int(round(0.99 * (len(ts) - 1))))]
        print(f"| {name} | {statistics.median(ts):.0f} | {p99:.0f} | {ts[-1]:.0f} |")
    return 0

