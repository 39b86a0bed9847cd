"""GraspWorld app.

    python app.py [--host 127.0.0.1] [--port 7860] [--data-dir data] [--auth FILE] [--no-warm-up]

Thin by design: it parses the arguments, refuses to listen beyond this machine without auth or
on a data folder it cannot write (one line, exit status 2), and launches
``grasp_demo.app.build_demo``. Tests import ``build_demo`` without launching anything. Gradio
and torch are imported inside ``main``: the retraining's subprocesses import this script again
(multiprocessing's spawn), and need neither.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import signal
import sys

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"  # before gradio is imported: stay offline
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def get_args_parser() -> argparse.ArgumentParser:
    from grasp_demo.checkpoint import DEFAULT_WEIGHTS

    p = argparse.ArgumentParser(description="The GraspWorld demo and annotation app.")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; any other needs --auth)")
    p.add_argument("--port", type=int, default=7860, help="port (default 7860)")
    p.add_argument("--data-dir", default="data",
                   help="folder for the database, stored views, models, exports (default data)")
    p.add_argument("--auth", metavar="FILE",
                   help="users file, one 'name:password[:admin|annotator]' per line")
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS),
                   help=f"shipped model weights = version 1 (default {DEFAULT_WEIGHTS})")
    p.add_argument("--no-warm-up", dest="warm_up", action="store_false",
                   help="do not build the retraining's regression set in the background at "
                        "start (the first retraining then builds it, about 5 minutes longer)")
    return p


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def server_name(host: str) -> str:
    """The host as Gradio takes it: an IPv6 address in brackets (``[::1]``), so the URL it
    builds and checks is valid; Gradio binds to the address inside them."""
    bare = host.strip("[]")
    try:
        return f"[{bare}]" if ipaddress.ip_address(bare).version == 6 else bare
    except ValueError:
        return host


def main(argv: list[str] | None = None) -> int:
    args = get_args_parser().parse_args(argv)
    if not is_loopback(args.host) and not args.auth:
        print(f"refusing to listen on {args.host} without --auth: anyone on the network could "
              "use and change the app. Pass --auth FILE, or use --host 127.0.0.1.",
              file=sys.stderr)
        return 2
    users = None
    if args.auth:
        from grasp_demo.app.context import AuthFileError, read_auth_file
        try:
            users = read_auth_file(args.auth)
        except (OSError, AuthFileError) as exc:
            print(f"cannot use --auth {args.auth}: {exc}", file=sys.stderr)
            return 2
    from grasp_demo.app.store import DataFolderFull, DataFolderReadOnly, Store, StoreError
    folder = os.path.abspath(args.data_dir)
    try:
        Store.check_writable(folder)
    except DataFolderFull:  # reading and predicting still work; saves say why not
        print(f"warning: the data folder {folder} is full: saves will be refused until space "
              "is freed", file=sys.stderr)
    except DataFolderReadOnly:
        print(f"cannot start: the data folder {folder} is read-only; the app keeps its "
              "database, views, models and exports there. Make it writable, or give another "
              "with --data-dir", file=sys.stderr)
        return 2
    except StoreError as exc:
        print(f"cannot start: {exc}", file=sys.stderr)
        return 2
    from grasp_demo.app import build_demo, launch_kwargs, queued
    try:
        demo = build_demo(args.data_dir, weights=args.weights, users=users)
    except StoreError as exc:
        print(f"cannot start: {exc}", file=sys.stderr)
        return 2
    # SIGTERM (a service manager's stop) closes the server as Ctrl+C does, so the exit handlers
    # run and end the retraining's subprocesses quietly
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    if args.warm_up:
        demo.grasp_ctx.warm_up()  # the first retraining's regression set, built in the background
    queued(demo).launch(
        server_name=server_name(args.host), server_port=args.port, **launch_kwargs(demo))
    return 0


if __name__ == "__main__":
    sys.exit(main())
