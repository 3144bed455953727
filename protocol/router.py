"""A Zenoh router for svvla fleets, run by the same library the edges and planners use.

Edges and planner servers in `--mode client` connect to one or more routers, which route queries,
replies, cancels and liveliness between them; routers connect to each other across sites.
"""

from __future__ import annotations

import argparse
import signal
import threading

import zenoh
from svvla.protocol.session import SessionConfig

DEFAULT_ROUTER_LISTEN = "tcp/0.0.0.0:7447"


def add_router_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        "-l",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER_LISTEN})",
    )
    parser.add_argument(
        "--connect", "-e", action="append", default=[], metavar="ENDPOINT", help="another router (repeatable)"
    )
    parser.add_argument("--config", default=None, metavar="FILE", help="zenoh json5 config (TLS, access control)")
    parser.add_argument("--no-shm", action="store_true", help="disable Zenoh shared memory")


def router_config(args: argparse.Namespace) -> SessionConfig:
    from pathlib import Path

    return SessionConfig(
        mode="router",
        listen=tuple(args.listen) or ((DEFAULT_ROUTER_LISTEN,) if not args.config else ()),
        connect=tuple(args.connect),
        config_file=Path(args.config) if args.config else None,
        shared_memory=False if args.no_shm else None,
    )


def run_router(config: SessionConfig, stop: threading.Event) -> None:
    """Route until `stop` is set; prints one line when ready."""
    session = config.open()
    try:
        where = ", ".join(config.listen) or f"the endpoints of {config.config_file}"
        print(f"svvla router {session.zid()} ready on {where}", flush=True)
        stop.wait()
    finally:
        session.close()


def main_args(args: argparse.Namespace) -> int:
    import sys

    try:
        config = router_config(args)
    except ValueError as exc:
        print(f"svvla router: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        run_router(config, stop)
    except zenoh.ZError as exc:
        print(f"svvla router: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return 2
    print("svvla router stopped", flush=True)
    return 0
