"""`nctf bench loop --seconds S`: the service loop (controller.service.core, sim backend =
the in-process emulated stage, AR-CM holding a 1 mm / 2 Hz sine, telemetry published to
a connected subscriber) against an empty loop (same RtClock, same deadlines and
overrun policy, no work) in the same process and run, after the same real-time set-up.
Reports lateness median / p99 / p99.9 / max, compute time per tick and overruns."""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import os
import platform
from typing import Any

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="config/sim.toml")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each of the two runs")
    parser.add_argument("--no-rt", action="store_true", help="skip SCHED_FIFO / mlockall / gc.freeze")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")


def empty_loop(clock: Any, period_ns: int, n: int) -> dict[str, np.ndarray]:
    """n deadlines with nothing to do: the clock's own lateness."""
    from controller.rt.clock import schedule
    late = np.zeros(n)
    wait, now_ns = clock.wait_until, clock.now_ns
    t0 = now_ns() + period_ns
    k = 0
    overruns = 0
    skipped = 0
    for j in range(n):
        now = wait(t0 + k * period_ns)
        k_run, sk = schedule(k, now, t0, period_ns)
        if sk:
            overruns += 1
            skipped += sk
        late[j] = (now - (t0 + k_run * period_ns)) * 1e-9
        k = k_run + 1
    return {"late": late, "overruns": overruns, "skipped": skipped}


def stats_us(a: np.ndarray) -> dict[str, float]:
    a = np.asarray(a) * 1e6
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
            "p999_us": float(np.percentile(a, 99.9)), "max_us": float(np.max(a))}


def bench(config: str, seconds: float, rt: bool) -> dict[str, Any]:
    import zmq

    from controller import deploy_config

    from controller.service import logs
    from controller.service import protocol as P
    from controller.rt.clock import RtClock
    from controller.rt.setup import setup_realtime, undo_realtime
    from controller.service import channel as C
    from controller.service.core import Service

    cfg = deploy_config.load(config)
    period_s = cfg.loop.period_s
    n = int(math.ceil(seconds / period_s))
    ring = int(math.ceil(n / cfg.zmq.batch_ticks)) + 2
    cfg = dataclasses.replace(cfg, zmq=dataclasses.replace(cfg.zmq, command="tcp://127.0.0.1:*",
                                                           telemetry="tcp://127.0.0.1:*", ring_batches=ring))
    log_stream = io.StringIO()
    runtime = C.private_dir()
    ch = C.CoreChannel(runtime, out_hwm=ring + 1000)
    svc = Service(cfg, realtime=False, channel=ch, log=logs.logger_to(log_stream))
    sub_ctx = zmq.Context()
    sub = sub_ctx.socket(zmq.PULL)                # the front-end's end, read only at the end
    sub.setsockopt(zmq.RCVHWM, ring + 1000)
    sub.connect(C.endpoints(runtime)[1])
    report = setup_realtime(cfg.rt.fifo_priority, cfg.rt.cpu, cfg.rt.mlockall, cfg.rt.gc_freeze,
                            cfg.rt.cpu_latency_us) if rt else []
    try:
        svc.run_ticks(int(0.3 / period_s))       # settle, let the subscription through
        for req in ({"cmd": "enable"}, {"cmd": "sine", "amplitude": 1e-3, "frequency": 2.0}):
            rep = svc.handle_raw(P.pack(req))
            assert rep["ok"], rep
        # the two runs back to back, same clock object, same process state
        empty = empty_loop(RtClock(cfg.rt.spin_s), svc.period_ns, n)
        c0 = svc.recorder.count
        ovr0, sk0 = svc.supervisor.overruns, svc.skipped_ticks
        svc.rebase_clock()
        svc.run_ticks(n)
        tr = svc.recorder.trace()
        m = svc.recorder.count - c0
        late, comp = tr["late"][-m:], tr["compute"][-m:]
        svc_overruns, svc_skipped = svc.supervisor.overruns - ovr0, svc.skipped_ticks - sk0
        state = svc.state
        dropped = ch.dropped[C.K_TLM]
    finally:
        if rt:
            undo_realtime()
        svc.run_ticks(1)
        svc._shutdown()
        sub.close(0)
        sub_ctx.term()
        import shutil
        shutil.rmtree(runtime, ignore_errors=True)
    out = {
        "machine": {"uname": " ".join(platform.uname()), "nproc": os.cpu_count(),
                    "python": platform.python_version()},
        "seconds": seconds, "period_us": period_s * 1e6, "ticks": n, "rt_setup": report,
        "empty": {"lateness": stats_us(empty["late"]), "overruns": empty["overruns"], "skipped": empty["skipped"]},
        "service": {"lateness": stats_us(late), "compute": stats_us(comp), "overruns": svc_overruns,
                    "skipped": svc_skipped, "state_after": state, "batches_dropped": dropped},
    }
    return out


def print_table(r: dict[str, Any]) -> None:
    e, s = r["empty"], r["service"]
    print(f"# loop benchmark: {r['seconds']} s each at {r['period_us']:.0f} us, {r['machine']['uname']}, "
          f"nproc {r['machine']['nproc']}")
    print("# rt: " + ", ".join(f"{x['step']}={'applied' if x['applied'] else ('off' if x['detail'].startswith('not requested') else 'refused')}" for x in r["rt_setup"]))
    print("| loop | lateness median | p99 | p99.9 | max | overruns (skipped periods) |")
    print("|---|---|---|---|---|---|")
    for name, d in (("empty (clock only)", e), ("service tick (AR-CM, sim, telemetry)", s)):
        L = d["lateness"]
        print(f"| {name} | {L['median_us']:.2f} us | {L['p99_us']:.1f} us | {L['p999_us']:.1f} us | "
              f"{L['max_us']:.0f} us | {d['overruns']} ({d['skipped']}) |")
    C = s["compute"]
    print(f"\ncompute per tick (read + reference + law + supervisor + write + record): median {C['median_us']:.1f} us, "
          f"p99 {C['p99_us']:.1f} us, p99.9 {C['p999_us']:.1f} us, max {C['max_us']:.0f} us "
          f"({C['median_us'] / r['period_us'] * 100:.1f} % of the period at the median)")
    ratio = s["lateness"]["median_us"] - e["lateness"]["median_us"]
    print(f"median lateness, service minus empty: {ratio:+.2f} us; telemetry batches dropped: {s['batches_dropped']}; "
          f"state after: {s['state_after']}")


def run(args: argparse.Namespace) -> int:
    r = bench(args.config, args.seconds, not args.no_rt)
    print_table(r)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(r, f, indent=2)
    return 0
