"""`nctf record --seconds S --out FILE`: telemetry of a running service to a .npz file
(numpy: np.load(FILE); pandas: pd.DataFrame({k: v for k, v in np.load(FILE).items()
if v.ndim == 1 and len(v) == n})). Arrays k, t, xr, x, e, i, u_p1, u_p2, integral,
late, compute, flags, i_ff (one entry per tick, in tick order) plus scalars: gaps
(tlm messages lost), batches, dt (the loop period: t = k dt), units (a JSON string) and
meta (a JSON string: seconds asked, seconds_recorded, complete). Exit code 4 when the
telemetry stopped before `--seconds` (what came is saved)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tools.client import add_endpoint_arguments, make_client

from controller.loop.recorder import CHANNELS

#: channel -> unit (and meaning), written into each file: controller.loop.recorder.CHANNELS
UNITS = {name: unit for name, (_, unit) in CHANNELS.items()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_endpoint_arguments(parser)
    parser.add_argument("--seconds", type=float, required=True, help="how long to record")
    parser.add_argument("--out", required=True, help="output .npz file")


#: the telemetry stopped if no batch came for this long (batches come at ~100 Hz)
SILENCE_S = 1.0


def record(client: Any, seconds: float, first_timeout_s: float = 5.0) -> tuple[dict[str, np.ndarray], int, int, float]:
    """Collect tlm batches for `seconds` (client.subscribe): up to `first_timeout_s` for
    the first, then until `seconds` have passed or no batch came for SILENCE_S (the
    service stopped). Returns (trace, gaps, batches, the loop period dt [s] they carry)."""
    from controller.service.client import concat
    batches = []
    gaps = 0
    t_end = None
    for b in client.subscribe(("tlm",), timeout_s=SILENCE_S, first_timeout_s=first_timeout_s):
        if t_end is None:
            t_end = time.monotonic() + seconds
        batches.append(b)
        gaps += b.gap
        if time.monotonic() >= t_end:
            break
    return concat(batches), gaps, len(batches), (batches[0].dt if batches else 0.0)


def save(path: str | Path, trace: dict[str, np.ndarray], gaps: int, batches: int, dt_s: float, **meta: Any) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **trace, gaps=np.int64(gaps), batches=np.int64(batches), dt=np.float64(dt_s),
             units=np.str_(json.dumps(UNITS)), meta=np.str_(json.dumps(meta, default=str)))


def run(args: argparse.Namespace) -> int:
    from hal.errors import NctfError
    try:
        client = make_client(args)
    except NctfError as exc:
        print(f"nctf record: {exc}", file=sys.stderr)
        return 2
    with client as c:
        trace, gaps, n, dt = record(c, args.seconds)
    if not trace:
        print(f"nctf record: no telemetry from {args.telemetry_endpoint} within 5 s (is the service running, "
              f"and is this its telemetry endpoint?)", file=sys.stderr)
        return 1
    # the loop's period as the batches carry it (t = k dt on every tick; k counts
    # skipped periods too)
    k = trace["k"]
    covered_s = float((k[-1] - k[0] + 1) * dt)
    complete = covered_s >= args.seconds - max(0.05 * args.seconds, 0.1)   # a batch or two of latency
    save(args.out, trace, gaps, n, dt, seconds=args.seconds, seconds_recorded=covered_s, complete=complete)
    print(json.dumps({"out": args.out, "ticks": int(len(k)), "batches": n, "gaps": gaps,
                      "seconds_recorded": round(covered_s, 4), "complete": complete}))
    if not complete:
        print(f"nctf record: the telemetry stopped after {covered_s:.2f} s of the {args.seconds:g} s asked "
              f"(no batch for {SILENCE_S:g} s: the service stopped?); saved what came", file=sys.stderr)
        return 4
    return 0
