"""Opening zenoh sessions the rig's way: multicast scouting off, explicit endpoints only."""

from __future__ import annotations

import json
from collections.abc import Sequence
from enum import StrEnum
from pathlib import Path

import zenoh

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


class Mode(StrEnum):
    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


def session_config(
    mode: Mode = Mode.CLIENT,
    connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
    listen: Sequence[str] = (),
    config_file: Path | None = None,
) -> zenoh.Config:
    """A zenoh config; a config file is the base, but multicast scouting stays off unless that
    file itself turns it on (a user's deliberate choice)."""
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    if config_file is None or "multicast" not in config_file.read_text():
        config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("mode", json.dumps(mode.value))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    return zenoh.open(config)
