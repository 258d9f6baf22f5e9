"""`nctf client status|enable|disable|step|move|sine|trajectory|hold|stop|estop|reset|controller|ping`:
one command to a running service (controller.service.client), the reply printed as JSON."""

from __future__ import annotations

import argparse
import json
import os
import sys


def add_endpoint_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--command-endpoint", default="tcp://127.0.0.1:5555", help="the service's ROUTER endpoint")
    parser.add_argument("--telemetry-endpoint", default="tcp://127.0.0.1:5556", help="the service's PUB endpoint")
    parser.add_argument("--timeout", type=float, default=2.0, help="reply timeout [s]")
    parser.add_argument("--key", default=os.environ.get("NCTF_KEY"),
                        help="this client's secret certificate NAME.key_secret (a service with keys; env NCTF_KEY)")
    parser.add_argument("--server-key", default=os.environ.get("NCTF_SERVER_KEY"),
                        help="the service's public certificate SERVER.key (env NCTF_SERVER_KEY)")


def make_client(args: argparse.Namespace, **kw):
    """The Client for the endpoint and key options (an error naming the missing option)."""
    from controller.service.client import Client
    if (args.key is None) != (args.server_key is None):
        raise SystemExit("nctf: give both --key (yours, .key_secret) and --server-key (the service's .key)")
    return Client(args.command_endpoint, args.telemetry_endpoint, key=args.key, server_key=args.server_key, **kw)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_endpoint_arguments(parser)
    sub = parser.add_subparsers(dest="cmd", required=True, metavar="CMD")
    for name in ("ping", "status", "enable", "disable", "hold", "stop", "estop", "reset"):
        sub.add_parser(name, help="decelerated stop of the present motion" if name == "stop" else None)
    p = sub.add_parser("step", help="reference jumps to TARGET [m]")
    p.add_argument("target", type=float)
    p = sub.add_parser("move", help="smooth move to TARGET [m]")
    p.add_argument("target", type=float)
    p.add_argument("--v-max", type=float, default=0.01, help="m/s")
    p.add_argument("--a-max", type=float, default=0.5, help="m/s^2")
    p = sub.add_parser("sine", help="xr = offset + amplitude sin(2 pi f t)")
    p.add_argument("amplitude", type=float, help="m")
    p.add_argument("frequency", type=float, help="Hz")
    p.add_argument("--cycles", type=float, default=None)
    p.add_argument("--offset", type=float, default=None, help="m (default: the present reference)")
    p = sub.add_parser("trajectory", help="play the points of FILE [m] at spacing --dt (a cubic spline)")
    p.add_argument("file", help=".npy (one array), or text: one position per line (numpy.loadtxt)")
    p.add_argument("--dt", type=float, required=True, help="s between points, at least the loop period")
    p = sub.add_parser("controller", help="switch the control law")
    from controller.laws.base import LAW_NAMES
    p.add_argument("name", choices=LAW_NAMES)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--ff", dest="feedforward", action="store_true", default=None,
                   help="switch the feedforward from the reference on (beyond the paper)")
    g.add_argument("--no-ff", dest="feedforward", action="store_false", help="switch the feedforward off")


#: commands that need control on a service with keys: the command line takes control for
#: the one command and gives it back (a motion it started runs on; anyone can estop it)
NEEDS_CONTROL = ("enable", "disable", "hold", "stop", "reset", "step", "move", "sine", "trajectory", "controller")


def read_points(path: str):
    """A trajectory file: .npy, or text with one position [m] per line ('#' comments)."""
    import numpy as np
    from hal.errors import NctfError
    try:
        pts = np.load(path) if path.endswith(".npy") else np.loadtxt(path, ndmin=1)
    except (OSError, ValueError) as exc:
        raise NctfError(f"{path}: not a list of positions: {exc}") from None
    pts = np.asarray(pts, dtype=float)
    if pts.ndim != 1:
        raise NctfError(f"{path}: {pts.ndim}-D array of shape {pts.shape}; one position [m] per point, one column")
    return pts


def run(args: argparse.Namespace) -> int:
    from controller.service.client import ServiceError, ServiceTimeout
    from hal.errors import NctfError

    try:
        client = make_client(args, timeout_s=args.timeout)
    except (NctfError, ValueError) as exc:
        print(f"nctf client: {exc}", file=sys.stderr)
        return 2
    with client as c:
        took = False
        try:
            if args.cmd in NEEDS_CONTROL and args.key is not None:
                took = c.acquire().get("enforced", False)
            if args.cmd == "step":
                res = c.step(args.target)
            elif args.cmd == "move":
                res = c.move_to(args.target, args.v_max, args.a_max)
            elif args.cmd == "sine":
                res = c.sine(args.amplitude, args.frequency, cycles=args.cycles, offset_m=args.offset)
            elif args.cmd == "trajectory":
                res = c.trajectory(read_points(args.file), args.dt)
            elif args.cmd == "controller":
                res = c.controller(args.name, args.feedforward)
            else:
                res = c.request(args.cmd)
            if took:
                c.release()
        except ServiceError as exc:
            print(json.dumps({"ok": False, "error": {"code": exc.code, "message": exc.message}}))
            return 1
        except ServiceTimeout as exc:
            hint = ("; is the service running there? (a service with keys also answers no client without --key "
                    "and --server-key)" if args.key is None and not args.command_endpoint.startswith("ipc://")
                    else "; is the service running there?")
            print(f"nctf client: {exc}{hint}", file=sys.stderr)
            return 3
    print(json.dumps({"ok": True, "result": res}, indent=2, default=str))
    return 0
