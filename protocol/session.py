"""Zenoh session configuration from the common --mode/--connect/--listen/--config flags."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a planner server listens and an edge looks when neither is told otherwise."""

Mode = Literal["peer", "client", "router"]


@dataclass(frozen=True)
class SessionConfig:
    """Where a session listens and connects; everything else comes from `config_file` or Zenoh defaults."""

    mode: Mode | None = None  # None: the config file's mode, else peer
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    multicast_scouting: bool = False
    shared_memory: bool | None = None  # None: leave Zenoh's default (on)
    lease_ms: int | None = None
    extra: dict[str, str] = field(default_factory=dict)  # json5 path -> json5 value

    def __post_init__(self) -> None:
        if self.mode not in (None, "peer", "client", "router"):
            raise ValueError(f"mode must be peer, client or router, not {self.mode!r}")
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r} must look like tcp/HOST:PORT")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"zenoh config file {self.config_file} does not exist")

    def to_zenoh(self) -> zenoh.Config:
        cfg = zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        if self.mode is not None or self.config_file is None:  # flags override the file, the file the default
            cfg.insert_json5("mode", json.dumps(self.mode or "peer"))
        if self.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.config_file is None or self.multicast_scouting:  # a config file keeps its own scouting
            cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.shared_memory is not None:
            cfg.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        if self.lease_ms is not None:
            cfg.insert_json5("transport/link/tx/lease", str(int(self.lease_ms)))
        for path, value in self.extra.items():
            cfg.insert_json5(path, value)
        return cfg

    def open(self) -> zenoh.Session:
        return zenoh.open(self.to_zenoh())


def add_session_args(parser: argparse.ArgumentParser, default_mode: Mode | None = None) -> None:
    """The zenoh-python examples' common flags."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default=default_mode,
        help="Zenoh mode (default: the --config file's, else peer)",
    )
    group.add_argument(
        "--connect",
        "-e",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--listen", "-l", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on (repeatable)"
    )
    group.add_argument("--config", type=Path, default=None, metavar="FILE", help="zenoh json5 config file")
    group.add_argument(
        "--multicast-scouting",
        action="store_true",
        help="discover peers by UDP multicast (off by default: explicit endpoints)",
    )
    group.add_argument("--no-shm", action="store_true", help="disable Zenoh shared memory")


def session_config_from_args(args: argparse.Namespace, listen: Sequence[str] = ()) -> SessionConfig:
    return SessionConfig(
        mode=args.mode,
        connect=tuple(args.connect),
        listen=tuple(args.listen) or tuple(listen),
        config_file=args.config,
        multicast_scouting=args.multicast_scouting,
        shared_memory=False if args.no_shm else None,
    )
