"""Session config from flags: flags override a Zenoh config file, the file overrides the defaults."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from svvla.protocol.session import SessionConfig


def read(cfg: SessionConfig, key: str) -> object:
    return json.loads(cfg.to_zenoh().get_json(key))


def test_defaults_are_peer_without_multicast() -> None:
    cfg = SessionConfig(listen=("tcp/127.0.0.1:7447",))
    assert read(cfg, "mode") == "peer" and read(cfg, "scouting/multicast/enabled") is False
    assert read(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]


def test_a_config_file_keeps_its_settings_unless_a_flag_says_otherwise(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text(
        '{ mode: "client", scouting: { multicast: { enabled: true } }, connect: { endpoints: ["tcp/10.0.0.1:7447"] } }'
    )
    assert read(SessionConfig(config_file=path), "mode") == "client"
    assert read(SessionConfig(config_file=path), "scouting/multicast/enabled") is True
    assert read(SessionConfig(config_file=path), "connect/endpoints") == ["tcp/10.0.0.1:7447"]
    flags = SessionConfig(config_file=path, mode="peer", connect=("tcp/127.0.0.1:1",), shared_memory=False)
    assert read(flags, "mode") == "peer" and read(flags, "connect/endpoints") == ["tcp/127.0.0.1:1"]
    assert read(flags, "transport/shared_memory/enabled") is False


@pytest.mark.parametrize("kwargs", [{"mode": "mesh"}, {"connect": ("localhost",)}, {"config_file": Path("/nope")}])
def test_bad_settings_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        SessionConfig(**kwargs)
