"""``python -m grasp_demo add-user``: add a user, with an scrypt-hashed password, to a users file.

The app reads the file with ``python app.py --auth FILE``. The password is asked for twice on a
terminal, or read from standard input with ``--password-stdin`` (one line), never from the
command line where other users of the machine could see it.
"""

from __future__ import annotations

import argparse
import getpass
import sys

from ..app.auth import ROLES, AuthFileError, add_user


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--auth", required=True, metavar="FILE",
                        help="the users file (created when missing)")
    parser.add_argument("name", help="the user's login name")
    parser.add_argument("--role", choices=ROLES, default="annotator",
                        help="admin or annotator (default annotator)")
    parser.add_argument("--password-stdin", action="store_true",
                        help="read the password from standard input instead of asking")


def _password(args: argparse.Namespace) -> str:
    if args.password_stdin:
        return sys.stdin.readline().rstrip("\r\n")
    first = getpass.getpass(f"password for {args.name}: ")
    if getpass.getpass("again: ") != first:
        raise AuthFileError("the two passwords differ; nothing was written")
    return first


def main(args: argparse.Namespace) -> int:
    try:
        replaced = add_user(args.auth, args.name, _password(args), args.role)
    except (AuthFileError, OSError) as exc:
        print(f"python -m grasp_demo add-user: error: {exc}", file=sys.stderr)
        return 2
    print(f"{'replaced' if replaced else 'added'} {args.role} {args.name!r} in {args.auth}",
          file=sys.stderr)
    return 0
