"""`nctf emulate`: run the emulated stage (plant of eq. 1 with LuGre friction) in real
time as devices: the interferometer on a pty, the amplifier on a socketcand server on
127.0.0.1, fault injection on a line-protocol TCP port. Runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="config/emulator.toml", help="emulator TOML ([emulator] and [stage])")
    parser.add_argument("--can-port", type=int, default=None, help="override [emulator] can_port (0 = any free)")
    parser.add_argument("--control-port", type=int, default=None, help="override [emulator] control_port (0 = any free)")
    parser.add_argument("--pty-link", default=None, help="override [emulator] pty_link ('' = none)")
    parser.add_argument("--serial-tcp-port", type=int, default=None,
                        help="override [emulator] serial_tcp_port: the board on raw TCP too (-1 = off, 0 = any free)")
    parser.add_argument("--condition", default=None, help="stage condition: default, mass_x2, friction_x4")


def run(args: argparse.Namespace) -> int:
    from hal.config import with_overrides
    from hal.errors import NctfError
    from sim_backend.emulator import Emulator, load_emulator_config

    try:
        conf = load_emulator_config(args.config)
        cfg = conf.emulator
        overrides = {k: v for k, v in (("can_port", args.can_port), ("control_port", args.control_port),
                                        ("pty_link", args.pty_link),
                                        ("serial_tcp_port", args.serial_tcp_port)) if v is not None}
        cfg = with_overrides(cfg, overrides, prefix="emulator.")    # ranges and types as in the file
        params = conf.stage.with_condition(args.condition) if args.condition else conf.stage
        emu = Emulator(cfg, params)
    except NctfError as exc:
        print(f"nctf emulate: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        done.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    emu.start()
    for _ in range(100):
        if emu.rt_applied != "not started":
            break
        threading.Event().wait(0.01)
    # one JSON line on stdout: what a test or a person needs to connect
    print(json.dumps({"event": "emulator_ready", **emu.endpoints(), "can_port": emu.can_port,
                      "control_port": emu.control_port, "serial_tcp_port": emu.serial_tcp_port,
                      "channel": cfg.can_channel, "node_id": cfg.node_id,
                      "scheduling": emu.rt_applied}),
          flush=True)
    code = 0
    try:
        while not done.wait(0.5):
            if not emu.alive():        # its loop raised (the traceback is on stderr): a dead
                print("nctf emulate: the emulator's loop stopped on an error; exiting", file=sys.stderr)
                code = 1               # emulator must not look alive to the service
                break
    finally:
        emu.close()
        print(json.dumps({"event": "emulator_stopped", "exit_code": code}), flush=True)
    return code
