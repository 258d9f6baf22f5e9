"""`nctf record --seconds S --out FILE`: telemetry of a running service to a .npz file
(numpy: np.load(FILE); pandas: pd.DataFrame({k: v for k, v in np.load(FILE).items()
if v.ndim == 1 and len(v) == n})). Arrays k, t, xr, x, e, i, u_p1, u_p2, integral,
late, compute, flags (one entry per tick, in tick order) plus scalars: gaps (tlm
messages lost), batches, dt, seconds and units (a JSON string)."""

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


def record(client: Any, seconds: float, first_timeout_s: float = 5.0) -> tuple[dict[str, np.ndarray], int, int]:
    """Collect tlm batches for `seconds` (client.subscribe). Returns (trace, gaps, batches)."""
    from controller.service.client import concat
    batches = []
    gaps = 0
    t_end = None
    for b in client.subscribe(("tlm",), timeout_s=first_timeout_s if t_end is None else 1.0):
        if t_end is None:
            t_end = time.monotonic() + seconds
        batches.append(b)
        gaps += b.gap
        if time.monotonic() >= t_end:
            break
    return concat(batches), gaps, len(batches)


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
        trace, gaps, n = record(c, args.seconds)
    if not trace:
        print("nctf record: no telemetry received", file=sys.stderr)
        return 1
    dt = float(np.median(np.diff(trace["t"]))) if len(trace["t"]) > 1 else 0.0
    save(args.out, trace, gaps, n, dt, seconds=args.seconds)
    print(json.dumps({"out": args.out, "ticks": int(len(trace["k"])), "batches": n, "gaps": gaps}))
    return 0
