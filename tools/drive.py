"""`nctf drive inspect`: connect to the CiA 402 drive of a deployment config and print
its identity, mode, PDO mapping, scaling, heartbeat/watchdog settings and state. Read
only: SDO uploads, no download, no NMT command, no PDO (the first thing a technician
runs on a new drive; drivers.canopen_setup.inspect).

`nctf drive reset`: clear a fault the drive latched while no service ran (its own
watchdog tripped when the service was killed, an over-current): NMT pre-operational,
fault reset by SDO on 0x6040; the drive stays disabled (drivers.canopen_setup.clear_fault).
Exit 0 when it is out of fault, 1 when the cause persists.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("inspect", "reset"),
                   help="inspect: read-only report of the drive; reset: clear a latched fault (stays disabled)")
    p.add_argument("--config", default="config/stage-pc.toml", help="deployment config (its [hw] amplifier table)")
    p.add_argument("--node-id", type=int, default=None, help="override [hw.amplifier] node_id")
    p.add_argument("--port", type=int, default=None, help="override [hw.amplifier] port (socketcand)")
    p.add_argument("--listen-s", type=float, default=0.5, help="listen this long for a heartbeat")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    from controller.deploy_config import load
    from drivers.amplifier import Amplifier
    from drivers.canopen_setup import inspect
    from hal.config import with_overrides
    from hal.errors import NctfError

    try:
        from drivers.config import hw_config
        dep = load(args.config)
        if dep.loop.backend != "hw":
            print(f"nctf drive inspect: {args.config}: [loop] backend is {dep.loop.backend!r}, not \"hw\"", file=sys.stderr)
            return 2
        cfg = hw_config(dep.hw_table, dep.hw_path).amplifier
        over = {k: v for k, v in (("node_id", args.node_id), ("port", args.port)) if v is not None}
        cfg = with_overrides(cfg, over, prefix="amplifier.")     # node_id in 1..127, ... as in the file
        amp = Amplifier(cfg)
        from drivers.device_lock import amplifier_lock
        lock = amplifier_lock(cfg, amp.device)     # not under a running service (or design)
        lock.acquire()
        amp.open()
        if args.action == "reset":
            from drivers import cia402_framing as f
            from drivers.canopen_setup import clear_fault
            before, code, after = clear_fault(cfg, amp.device, amp._open_bus(False))
            print(f"{amp.device}: statusword before {f.statusword_text(before)}"
                  + (f", error code 0x603F = 0x{code & 0xFFFF:04X} ({f.emcy_name(code)})" if f.sw_fault(before) else ""))
            if not f.sw_fault(before):
                print("not in fault: nothing done")
                return 0
            print(f"after the fault reset: {f.statusword_text(after)}")
            if f.sw_fault(after):
                print("still in fault: the cause persists (clear it on the drive, then again)", file=sys.stderr)
                return 1
            return 0
        rep = inspect(cfg, amp.device, amp._open_bus(False), listen_s=args.listen_s)
    except NctfError as exc:
        print(f"nctf drive {args.action}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        # strict JSON: what a read-only inspection does not compute is null, not NaN
        print(json.dumps({k: (None if isinstance(v, float) and v != v else v)
                          for k, v in dataclasses.asdict(rep).items()}, default=str))
    else:
        print("\n".join(rep.lines()))
    return 0
