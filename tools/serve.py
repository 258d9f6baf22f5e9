"""`nctf serve --config config/sim.toml`: the real-time controller service
(controller.service) with the ZeroMQ endpoints of docs/protocol.md."""

from __future__ import annotations

import argparse
import dataclasses
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="config/sim.toml", help="deployment TOML file")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: until SIGINT/SIGTERM)")
    parser.add_argument("--command", default=None, help="override [zmq] command endpoint (tcp://127.0.0.1:* for any port)")
    parser.add_argument("--telemetry", default=None, help="override [zmq] telemetry endpoint")
    parser.add_argument("--log-file", default=None, help="override [log] file (JSON lines)")
    parser.add_argument("--no-rt", action="store_true", help="skip the real-time set-up (SCHED_FIFO, mlockall, ...)")


def run(args: argparse.Namespace) -> int:
    from controller import deploy_config, logs
    from hal.errors import NctfError

    try:
        cfg = deploy_config.load(args.config)
    except NctfError as exc:
        print(f"nctf serve: {exc}", file=sys.stderr)
        return 2
    z = cfg.zmq
    if args.command or args.telemetry:
        z = dataclasses.replace(z, command=args.command or z.command, telemetry=args.telemetry or z.telemetry)
    lg = cfg.log
    if args.log_file is not None:
        lg = dataclasses.replace(lg, file=args.log_file)
    cfg = dataclasses.replace(cfg, zmq=z, log=lg)
    logs.configure(cfg.log.level, cfg.log.file)
    from controller.service import Service
    log = logs.get("nctf.service")
    try:
        svc = Service(cfg, realtime=not args.no_rt, log=log)
    except Exception as exc:  # noqa: BLE001 - start-up failure: say why, exit non-zero
        log.error("startup_failed", error=str(exc), kind=type(exc).__name__)
        print(f"nctf serve: start-up failed: {exc}", file=sys.stderr)
        return 2
    svc.install_signal_handlers()
    return svc.run(seconds=args.seconds if args.seconds > 0 else None)
