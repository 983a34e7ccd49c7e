"""Zenoh configs the rig's way: multicast scouting off, explicit endpoints only.

A user's own config file is the base when given; multicast scouting stays off unless that file
itself sets it (a deliberate choice), and endpoints given as flags override the file's.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import zenoh

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


class Mode(StrEnum):
    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


@dataclass(frozen=True)
class ZenohSettings:
    """How a process joins the rig network."""

    mode: Mode = Mode.CLIENT
    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = ()
    config_file: Path | None = None

    @classmethod
    def from_flags(
        cls,
        mode: Mode,
        connect: Sequence[str] | None,
        listen: Sequence[str] | None,
        config_file: Path | None,
        default_connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
    ) -> ZenohSettings:
        """Flags as typer hands them: no --connect means the local router (or nothing for a
        router itself, which only listens)."""
        return cls(
            mode=mode,
            connect=tuple(connect) if connect else tuple(default_connect),
            listen=tuple(listen or ()),
            config_file=config_file,
        )


def free_port() -> int:
    """A TCP port free on loopback now, for a router or emulated device of this machine."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def session_config(settings: ZenohSettings) -> zenoh.Config:
    if settings.config_file is not None:
        config = zenoh.Config.from_file(str(settings.config_file))
        user_chose_multicast = "multicast" in settings.config_file.read_text()
    else:
        config = zenoh.Config()
        user_chose_multicast = False
    if not user_chose_multicast:
        config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("mode", json.dumps(settings.mode.value))
    if settings.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    return config


def open_when_reachable(settings: ZenohSettings, timeout_s: float) -> zenoh.Session:
    """Open a session, retrying while its endpoints are not up yet (e.g. a router starting)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(session_config(settings))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
