"""A peer session opened the rig's way holds no listening socket unless told where: zenoh's
default would have it listen on tcp/[::]:0, on every interface of the host."""

from __future__ import annotations

import pytest
import zenoh
from support import listening_ports

from bellabot.common.runtime.session import Mode, ZenohSettings, free_port, session_config

pytestmark = pytest.mark.nodes


def test_a_peer_told_no_listen_endpoint_opens_no_port() -> None:
    before = listening_ports()
    settings = ZenohSettings(Mode.PEER, connect=(f"tcp/127.0.0.1:{free_port()}",))
    with zenoh.open(session_config(settings)):
        assert listening_ports() - before == set()


def test_a_peer_listens_on_the_loopback_port_it_was_told() -> None:
    before = listening_ports()
    port = free_port()
    settings = ZenohSettings(
        Mode.PEER, connect=(f"tcp/127.0.0.1:{free_port()}",), listen=(f"tcp/127.0.0.1:{port}",)
    )
    with zenoh.open(session_config(settings)):
        assert listening_ports() - before == {("0100007F", port)}
