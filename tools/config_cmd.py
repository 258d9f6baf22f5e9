"""`nctf config list|path [NAME]`: the bundled configuration files (package data of the
`config` package), which `--config NAME` finds from any directory; copy one to edit it."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("list", "path"),
                        help="list: the bundled files; path: the bundled directory, or the file NAME")
    parser.add_argument("name", nargs="?", default=None, help="a bundled config (sim, design/sim-default, ...)")


def run(args: argparse.Namespace) -> int:
    import config
    from hal.errors import ConfigError

    if args.action == "list":
        for n in config.names():
            print(n)
        return 0
    if args.name is None:
        print(config.directory())
        return 0
    try:
        print(config.bundled(args.name))
    except ConfigError as exc:
        print(f"nctf config: {exc}", file=sys.stderr)
        return 2
    return 0
