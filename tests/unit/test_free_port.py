"""The ports a demo hands its emulator and router: chosen below the kernel's ephemeral range, so
that no outgoing connection of the rig's own sessions (whose local ports the kernel draws from
that range) can take one between the choice and the bind. A port drawn from the ephemeral range
was taken so once in CI: the sim could not serve, and the run never started."""

from __future__ import annotations

import socket

import pytest

from bellabot.common.config import ConfigError
from bellabot.common.runtime.session import (
    PORTS_ENV,
    ephemeral_port_range,
    free_port,
    free_ports_in_a_row,
)


def test_free_ports_lie_below_the_ephemeral_range_and_bind() -> None:
    low, _ = ephemeral_port_range()
    ports = [free_port() for _ in range(200)]
    assert all(1024 <= port < low for port in ports), sorted(ports)[-5:]
    with socket.socket() as server:
        server.bind(("127.0.0.1", ports[-1]))


def test_free_ports_are_not_handed_out_twice_by_one_process() -> None:
    ports = [free_port() for _ in range(500)]
    assert len(set(ports)) == len(ports)


def test_an_outgoing_connection_never_holds_a_chosen_port() -> None:
    """Many outgoing connections' local ports (the kernel's choice) and the chosen ports do not
    meet."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(64)
        clients = [socket.create_connection(server.getsockname()) for _ in range(50)]
        try:
            local = {client.getsockname()[1] for client in clients}
            chosen = {free_port() for _ in range(200)}
            assert not local & chosen
            low, high = ephemeral_port_range()
            assert all(low <= port <= high for port in local)
        finally:
            for client in clients:
                client.close()


def test_the_port_range_can_be_narrowed_for_one_of_several_rigs_on_a_machine(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """BELLABOT_PORTS keeps two rigs (or two test workers) on one machine out of each other's
    ports: each draws only from its own slice."""
    monkeypatch.setenv(PORTS_ENV, "24000-24099")
    ports = {free_port() for _ in range(50)}
    assert all(24000 <= port <= 24099 for port in ports), sorted(ports)


@pytest.mark.parametrize("value", ["24000", "x-y", "30000-20000", "80-90", "60000-70000"])
def test_a_bad_port_range_is_one_line_naming_the_variable(
    monkeypatch: pytest.MonkeyPatch, value: str
) -> None:
    monkeypatch.setenv(PORTS_ENV, value)
    with pytest.raises(ConfigError, match=f"^{PORTS_ENV}={value!r}: ") as raised:
        free_port()
    assert "\n" not in str(raised.value)


def test_ports_in_a_row_are_free_in_range_and_never_handed_out_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv(PORTS_ENV, "24000-24999")
    first = free_ports_in_a_row(5)
    block = set(range(first, first + 5))
    assert block <= set(range(24000, 25000))
    for port in block:
        with socket.socket() as server:
            server.bind(("127.0.0.1", port))
    second = free_ports_in_a_row(5)
    again = {free_port() for _ in range(300)} | set(range(second, second + 5))
    assert not again & block
