"""A session listens only where it is told: zenoh's own default has a peer listen on tcp/[::]:0
and a router on tcp/[::]:7447, every interface of the host."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bellabot.common.runtime.session import Mode, ZenohSettings, session_config

pytestmark = pytest.mark.unit

ROUTER = "tcp/127.0.0.1:7447"


def listen_endpoints(settings: ZenohSettings) -> object:
    return json.loads(session_config(settings).get_json("listen/endpoints"))


@pytest.mark.parametrize("mode", list(Mode))
def test_a_session_told_no_listen_endpoint_listens_nowhere(mode: Mode) -> None:
    assert listen_endpoints(ZenohSettings(mode, connect=(ROUTER,))) == []


def test_a_listen_flag_is_where_the_session_listens() -> None:
    settings = ZenohSettings(Mode.PEER, connect=(ROUTER,), listen=("tcp/127.0.0.1:7450",))
    assert listen_endpoints(settings) == ["tcp/127.0.0.1:7450"]


def test_the_listen_endpoints_a_config_file_sets_are_kept(tmp_path: Path) -> None:
    config = tmp_path / "peer.json5"
    config.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7451"] } }')
    settings = ZenohSettings(Mode.PEER, connect=(ROUTER,), config_file=config)
    assert listen_endpoints(settings) == ["tcp/127.0.0.1:7451"]


def test_a_config_file_that_chooses_every_interface_is_obeyed(tmp_path: Path) -> None:
    config = tmp_path / "open.json5"
    config.write_text('{ listen: { endpoints: ["tcp/[::]:0"] } }')
    settings = ZenohSettings(Mode.PEER, connect=(ROUTER,), config_file=config)
    assert listen_endpoints(settings) == ["tcp/[::]:0"]


def test_a_config_file_that_turns_multicast_off_opens_without_waiting_for_scouting(
    tmp_path: Path,
) -> None:
    """The files `bellabot certs` writes turn multicast off themselves: nothing is scouted, so a
    session has nothing to wait for (zenoh waits 0.5 s by default)."""
    config = tmp_path / "tls.json5"
    config.write_text("{ scouting: { multicast: { enabled: false } } }")
    settings = ZenohSettings(Mode.CLIENT, connect=(ROUTER,), config_file=config)
    assert json.loads(session_config(settings).get_json("scouting/delay")) == 0


def test_a_scouting_delay_a_config_file_sets_is_kept(tmp_path: Path) -> None:
    config = tmp_path / "slow.json5"
    config.write_text("{ scouting: { delay: 250, multicast: { enabled: false } } }")
    settings = ZenohSettings(Mode.CLIENT, connect=(ROUTER,), config_file=config)
    assert json.loads(session_config(settings).get_json("scouting/delay")) == 250
