"""`nctf keys new NAME [--dir DIR]`: a CURVE key pair in the standard zmq certificate
format (NAME.key: the public key, to give away; NAME.key_secret: mode 0600, to keep).
The service's own pair goes in `[auth] server_key`; a client's public file goes in the
allow-list with a role (docs/deploy.md, "Network access")."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = sub.add_parser("new", help="write NAME.key and NAME.key_secret")
    p.add_argument("name", help="the key's name (the service's audit log shows it)")
    p.add_argument("--dir", default="keys", help="directory (made 0700 if new) [keys]")


def run(args: argparse.Namespace) -> int:
    from controller.service.auth import load_public, new_key_pair
    from hal.errors import NctfError
    try:
        public, secret = new_key_pair(args.dir, args.name)
    except NctfError as exc:
        print(f"nctf keys: {exc}", file=sys.stderr)
        return 2
    z85 = load_public(public).decode()
    print(f"public key  {public}  (z85 {z85})\nsecret key  {secret}  (mode 0600: keep it on this machine)\n"
          f"allow-list entry for the service:\n\n[clients.{args.name}]\nrole = \"observer\"   # or \"operator\"\n"
          f"public_key = \"{z85}\"")
    return 0
