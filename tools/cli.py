"""The `nctf` command line. Each subcommand is a module `tools/<module>.py` that defines
`add_arguments(parser)` and `run(args) -> int`; modules are imported only when their
subcommand runs, so `nctf --help` stays fast and a broken tool cannot break the others.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("tools.demo", "the main job on the emulated stage"),
    "design": ("tools.design", "run the open-loop experiment and build the NCTF design (section 3.2)"),
    "analyze": ("tools.analyze", "linear analysis: stability chart, poles, disturbance response (eq. 3)"),
    "experiment": ("tools.experiment", "reproduce the paper's experiments on the emulated stage"),
    "report": ("tools.paper_report", "one report beside the paper: experiment results + linear analysis (md, html)"),
    "bench": ("tools.bench", "benchmarks: law step cost, simulation speed, loop timing, drivers"),
    "serve": ("tools.serve", "run the real-time controller service"),
    "config": ("tools.config_cmd", "the bundled config files: list them, or print where they are"),
    "client": ("tools.client", "command a running service"),
    "keys": ("tools.keys", "make a CURVE key pair (zmq certificate files) for the service or a client"),
    "record": ("tools.record", "record telemetry from a running service to a file"),
    "plot": ("tools.plot", "plot a recorded telemetry file"),
    "emulate": ("tools.emulate", "run the emulated stage as devices (pty + CAN)"),
    "drive": ("tools.drive", "inspect the CiA 402 drive: identity, mode, mapping, scaling, state (read-only)"),
}


#: SIGINTs seen by the handler below: an import that swallows the KeyboardInterrupt
#: (a bare `except:` in some library) cannot make the process forget it. Commands that
#: start something long check it (`interrupted()`). (The CI run where a Ctrl-C 0.1 s
#: after `nctf serve` started was lost had, more likely, SIGINT ignored from its start:
#: see main().)
INTERRUPTED: list[int] = []


def _on_sigint(signum: int, frame: object) -> None:
    INTERRUPTED.append(signum)
    raise KeyboardInterrupt


def interrupted() -> bool:
    return bool(INTERRUPTED)


def main(argv: list[str] | None = None) -> int:
    import signal
    if signal.getsignal(signal.SIGINT) in (signal.default_int_handler, signal.SIG_IGN):
        # the same behaviour, remembered. Also when SIGINT came ignored: a shell without
        # job control starts background commands so (`nctf serve &` in a script, a CI
        # job), Python then leaves it ignored, and the launcher and `nctf design` install
        # their own SIGINT handlers anyway once started: a Ctrl-C in the first second was
        # lost while one a second later stopped the service (a CI run: a service left
        # serving after a SIGINT at 0.6 s; the likely cause of the earlier one at 0.1 s)
        signal.signal(signal.SIGINT, _on_sigint)
    try:
        return _main(argv)
    except KeyboardInterrupt:                      # Ctrl-C before the command set its own handlers
        print("nctf: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:                        # `nctf client status | head`: the reader left
        try:
            sys.stdout = open(os.devnull, "w")     # noqa: SIM115 - no flush error at exit either
        except OSError:
            pass
        return 141


def _main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="nctf", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            parser.print_usage(sys.stderr)
            print(f"nctf: unknown command {argv[0]!r}; known: {', '.join(COMMANDS)}", file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[name][0])
    if INTERRUPTED:                                # swallowed by an import: still a Ctrl-C
        raise KeyboardInterrupt
    cmd_parser = argparse.ArgumentParser(prog=f"nctf {name}", description=COMMANDS[name][1])
    module.add_arguments(cmd_parser)
    from tools.argtypes import allow_negative_numbers
    allow_negative_numbers(cmd_parser)             # `nctf client step -1e-3`
    args = cmd_parser.parse_args(rest)
    from hal.errors import NctfError
    try:
        return int(module.run(args) or 0)
    except NctfError as exc:                       # a file or value the command could not use: one line
        print(f"nctf {name}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
