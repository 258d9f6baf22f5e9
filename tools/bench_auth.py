"""`nctf bench auth`: what CURVE authentication costs (issue 12), in one invocation:
the sim service without keys and with keys (CURVE + ZAP on both sockets), alternated
`--rounds` times so that the machine's drift falls on both. Per service: the round
trip of `ping` (answered by the front-end) and of `hold` (validated by the front-end,
executed by the core, answered back), sequential, one request in flight; and the
telemetry a subscriber receives for `--seconds`: ticks per second against the loop's
2500 and seq gaps."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from tools.bench_stress import Stack        # `nctf serve` in a temporary directory


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--requests", type=int, default=2000, help="round trips per command and service")
    p.add_argument("--seconds", type=float, default=10.0, help="telemetry recorded per service")
    p.add_argument("--rounds", type=int, default=2, help="plain / CURVE alternations")
    p.add_argument("--json", default="", help="write the figures here too")


def _edit(tmp: Path, keyed: bool) -> Callable[[str], str]:
    def edit(text: str) -> str:
        # the rate limit is not what is measured here
        text = text.replace("[zmq]\n", "[zmq]\nclient_rate_hz = 1e6\nclient_burst = 100000\n", 1)
        if keyed:
            text = text.replace("[log]\n", f'[auth]\nserver_key = "{tmp / "server.key_secret"}"\n'
                                           f'clients = "{tmp / "clients.toml"}"\nlease_s = 60.0\n\n[log]\n', 1)
        return text
    return edit


def _round_trips_us(client: Any, cmd: str, n: int) -> np.ndarray:
    out = np.empty(n)
    for j in range(n):
        t0 = time.perf_counter_ns()
        client.request(cmd)
        out[j] = (time.perf_counter_ns() - t0) * 1e-3
    return out


def measure(tmp: Path, keyed: bool, n: int, seconds: float) -> dict[str, Any]:
    from controller.service.client import Client, CurveKeys
    from controller.service.auth import load_public, load_secret
    keys = None
    if keyed:
        pub, sec = load_secret(tmp / "bench.key_secret")
        keys = CurveKeys(pub, sec, load_public(tmp / "server.key"))
    run_dir = tmp / f"{'curve' if keyed else 'plain'}-{time.monotonic_ns()}"
    run_dir.mkdir()
    svc = Stack("sim", run_dir, edit=_edit(tmp, keyed))
    try:
        with Client(svc.command, svc.telemetry, timeout_s=10, keys=keys) as c:
            c.acquire()
            c.enable()
            _round_trips_us(c, "ping", 200)                          # warm up
            ping = _round_trips_us(c, "ping", n)
            hold = _round_trips_us(c, "hold", n)
            c.open_subscription(("tlm",), rcvhwm=100000)
            assert c.wait_subscribed(10)
            ticks = gaps = batches = 0
            t_end = time.monotonic() + seconds
            t0 = None
            for b in c.subscribe(timeout_s=5):
                if t0 is None:                                       # counting starts after the first batch
                    t0 = time.monotonic()
                    continue
                batches += 1
                gaps += b.gap
                ticks += b.n
                if time.monotonic() >= t_end:
                    break
            elapsed = time.monotonic() - t0
            st = c.status()
            c.disable()
            c.release()
    finally:
        rc = svc.stop()
    return {"curve": keyed, "ping_us": ping.tolist(), "hold_us": hold.tolist(),
            "tlm_ticks_per_s": ticks / elapsed, "tlm_ticks": ticks,
            "tlm_batches": batches, "tlm_gaps": gaps, "batches_dropped_core": st["batches_dropped"],
            "skipped_ticks": st["skipped_ticks"], "exit_code": rc}


def run(args: argparse.Namespace) -> int:
    from controller.service.auth import new_key_pair
    tmp = Path(tempfile.mkdtemp(prefix="nctf-bench-auth-"))
    new_key_pair(tmp, "server")
    pub, _ = new_key_pair(tmp, "bench")
    (tmp / "clients.toml").write_text(f'[clients.bench]\nrole = "operator"\npublic_key = "{pub}"\n')
    runs: list[dict[str, Any]] = []
    for r in range(args.rounds):
        for keyed in (False, True):
            res = measure(tmp, keyed, args.requests, args.seconds)
            res["round"] = r
            runs.append(res)
            print(f"round {r} {'CURVE' if keyed else 'plain'}: ping median {np.median(res['ping_us']):.0f} us, "
                  f"hold median {np.median(res['hold_us']):.0f} us, telemetry {res['tlm_ticks_per_s']:.0f} ticks/s, "
                  f"{res['tlm_gaps']} gaps", flush=True)
    rows = []
    for keyed in (False, True):
        rs = [r for r in runs if r["curve"] == keyed]
        ping = np.concatenate([r["ping_us"] for r in rs])
        hold = np.concatenate([r["hold_us"] for r in rs])
        rows.append({"curve": keyed, "ping_median_us": float(np.median(ping)), "ping_p99_us": float(np.percentile(ping, 99)),
                     "hold_median_us": float(np.median(hold)), "hold_p99_us": float(np.percentile(hold, 99)),
                     "tlm_ticks_per_s": statistics.median(r["tlm_ticks_per_s"] for r in rs),
                     "tlm_gaps": sum(r["tlm_gaps"] for r in rs),
                     "tlm_batches": sum(r["tlm_batches"] for r in rs),
                     "batches_dropped_core": sum(r["batches_dropped_core"] for r in rs)})
    plain, curve = rows
    print("\n| sockets | ping median / p99 [us] | hold median / p99 [us] | telemetry [ticks/s] | tlm batches | seq gaps |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {'CURVE + ZAP' if r['curve'] else 'plain (loopback)'} | {r['ping_median_us']:.0f} / {r['ping_p99_us']:.0f} "
              f"| {r['hold_median_us']:.0f} / {r['hold_p99_us']:.0f} | {r['tlm_ticks_per_s']:.0f} | {r['tlm_batches']} "
              f"| {r['tlm_gaps']} |")
    added_ping = curve["ping_median_us"] - plain["ping_median_us"]
    added_hold = curve["hold_median_us"] - plain["hold_median_us"]
    print(f"\nCURVE adds {added_ping:.0f} us to the median ping and {added_hold:.0f} us to the median hold round trip "
          f"(target < 1000 us); telemetry gaps with CURVE: {curve['tlm_gaps']} (target 0)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "runs": runs, "added_ping_us": added_ping,
                                               "added_hold_us": added_hold, "date": time.strftime("%Y-%m-%d"),
                                               "command": "nctf bench auth " + " ".join(sys.argv[3:])}, indent=1))
    return 0
