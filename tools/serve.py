"""`nctf serve --config sim` (the bundled config/sim.toml, or any deployment file): the real-time controller service as two
processes, the core (controller.service.core) and the front-end (controller.service.frontend) with
the ZeroMQ endpoints of docs/protocol.md, started and supervised by
controller.service.launcher."""

from __future__ import annotations

import argparse
import sys

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="sim",
                        help="deployment TOML file, or the name of a bundled one (sim, emulated, stage-pc; "
                             "`nctf config list`); default: sim")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: until SIGINT/SIGTERM)")
    parser.add_argument("--command", default=None, help="override [zmq] command endpoint (tcp://127.0.0.1:* for any port)")
    parser.add_argument("--telemetry", default=None, help="override [zmq] telemetry endpoint")
    parser.add_argument("--log-file", default=None, help="override [log] file (JSON lines)")
    parser.add_argument("--no-rt", action="store_true", help="skip the real-time set-up (SCHED_FIFO, mlockall, ...)")


def run(args: argparse.Namespace) -> int:
    from controller import deploy_config
    from controller.service.launcher import serve
    from hal.errors import NctfError

    from controller.deploy_config import check_endpoints
    if not (0.0 <= args.seconds < 1e9):
        print(f"nctf serve: --seconds {args.seconds!r}: give a number of seconds >= 0 (0: until SIGINT/SIGTERM)",
              file=sys.stderr)
        return 2
    try:
        cfg = deploy_config.load(args.config)  # fail here, naming file and key, before any process starts
        check_endpoints({"command": args.command or cfg.zmq.command, "telemetry": args.telemetry or cfg.zmq.telemetry},
                        bool(cfg.auth.server_key), args.config)
    except NctfError as exc:
        print(f"nctf serve: {exc}", file=sys.stderr)
        return 2
    from tools.cli import interrupted
    return serve(args.config, seconds=args.seconds, command=args.command, telemetry=args.telemetry,
                 log_file=args.log_file, realtime=not args.no_rt, interrupted=interrupted)
