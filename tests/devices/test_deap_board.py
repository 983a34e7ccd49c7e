"""DEAP HV board: messages, driver against the emulator (limits, NAKs, watchdog, safe close)."""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import pytest
from support import wait_until

from bellabot.common.devices.deap_board import codec as deap_board
from bellabot.common.devices.deap_board.codec import (
    DeapCommand,
    DeapCommandError,
    DeapErrorCode,
    DeapStatus,
    PlainRequest,
    SetVoltagesRequest,
)
from bellabot.common.devices.deap_board.driver import (
    DeapBoardDriver,
    DeapBoardError,
    DeapLimitError,
    DeapLinkError,
)
from bellabot.common.devices.deap_board.emulator import DeapBoardEmulator
from bellabot.common.devices.framing import PacketSplitter, decode_packet, encode_packet
from bellabot.common.devices.transport import ByteLinkServer

pytestmark = pytest.mark.timeout(20)

N_CHANNELS = 4
BOARD_VMAX_V = 4000.0


@dataclass
class Rig:
    link: ByteLinkServer
    board: DeapBoardEmulator
    driver: DeapBoardDriver


def make_rig(transport: str, driver_vmax_v: float, lag_s: float = 0.02) -> Rig:
    link = ByteLinkServer(pty=transport == "pty", tcp=transport == "tcp")
    board = DeapBoardEmulator(N_CHANNELS, link, vmax_hw_v=BOARD_VMAX_V, lag_s=lag_s)
    board.start()
    driver = DeapBoardDriver(link.url, vmax_v=driver_vmax_v)
    driver.open()
    return Rig(link, board, driver)


def close_rig(rig: Rig) -> None:
    rig.driver.close()
    rig.board.stop()


@pytest.fixture
def rig() -> Iterator[Rig]:
    made = make_rig("pty", driver_vmax_v=3000.0)
    yield made
    close_rig(made)


# --- messages ------------------------------------------------------------------------------


def test_set_voltages_byte_layout() -> None:
    payload = deap_board.pack_set_voltages(7, [0, 1000, 4000])
    assert payload == struct.pack("<BBBHHH", 0x21, 7, 3, 0, 1000, 4000)


def test_status_byte_layout_and_round_trip() -> None:
    status = DeapStatus(
        hv_enabled=True,
        watchdog_tripped=True,
        vmax_v=4000,
        watchdog_ms=500,
        setpoints_v=np.array([100.0, 2000.0]),
        measured_v=np.array([99.6, 1500.2]),
    )
    payload = deap_board.pack_status(9, status)
    assert payload == struct.pack("<BBBHHB4H", 0xA0, 9, 0x03, 4000, 500, 2, 100, 2000, 100, 1500)
    tag, decoded = deap_board.parse_reply(payload)
    assert tag == 9
    assert isinstance(decoded, DeapStatus)
    assert (decoded.hv_enabled, decoded.watchdog_tripped, decoded.vmax_v) == (True, True, 4000)
    np.testing.assert_array_equal(decoded.setpoints_v, [100.0, 2000.0])
    np.testing.assert_array_equal(decoded.measured_v, [100.0, 1500.0])


def test_board_side_parsing() -> None:
    request = deap_board.parse_command(deap_board.pack_set_voltages(3, [5, 6]))
    assert isinstance(request, SetVoltagesRequest)
    np.testing.assert_array_equal(request.volts, [5, 6])
    assert deap_board.parse_command(bytes([0x24, 8])) == PlainRequest(8, DeapCommand.GET_STATUS)
    refused = [
        (bytes([0x7F, 1]), DeapErrorCode.UNKNOWN_COMMAND),
        (bytes([0x21, 1, 2, 0, 0]), DeapErrorCode.BAD_LENGTH),
        (bytes([0x22, 1, 0]), DeapErrorCode.BAD_LENGTH),
        (bytes([0x26, 1, 100]), DeapErrorCode.BAD_LENGTH),
    ]
    for payload, code in refused:
        with pytest.raises(DeapCommandError) as caught:
            deap_board.parse_command(payload)
        assert (caught.value.tag, caught.value.code) == (1, code)


# --- driver against the emulator ----------------------------------------------------------


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_voltages_round_trip(transport: str) -> None:
    rig = make_rig(transport, driver_vmax_v=BOARD_VMAX_V)
    try:
        identity = rig.driver.identify()
        assert (identity.n_channels, identity.vmax_v) == (N_CHANNELS, 4000)
        rig.driver.enable_hv()
        rig.driver.set_voltages([0.0, 1000.4, 2500.0, 4000.0])
        status = rig.driver.status()
        assert status.hv_enabled and not status.watchdog_tripped
        np.testing.assert_array_equal(status.setpoints_v, [0.0, 1000.0, 2500.0, 4000.0])
        target = [0.0, 1000.0, 2500.0, 4000.0]
        assert wait_until(lambda: np.allclose(rig.board.output()[0], target, atol=0.5))
        np.testing.assert_allclose(rig.driver.status().measured_v, target, atol=1.0)
    finally:
        close_rig(rig)


def test_measured_voltage_lags_the_setpoint() -> None:
    rig = make_rig("pty", driver_vmax_v=BOARD_VMAX_V, lag_s=0.2)
    try:
        rig.driver.enable_hv()
        rig.driver.set_voltages([2000.0] * N_CHANNELS)
        assert np.all(rig.driver.status().measured_v < 0.9 * 2000.0)
        assert wait_until(lambda: np.all(rig.driver.status().measured_v >= 0.95 * 2000.0))
    finally:
        close_rig(rig)


@pytest.mark.parametrize(
    "volts",
    [[3000.5, 0, 0, 0], [-1.0, 0, 0, 0], [float("nan"), 0, 0, 0], [], [[1.0, 2.0]]],
)
def test_driver_refuses_unsafe_setpoints_before_sending(rig: Rig, volts: list) -> None:
    rig.driver.enable_hv()
    received_before = rig.link.bytes_received
    with pytest.raises(DeapLimitError):
        rig.driver.set_voltages(volts)
    rig.driver.status()  # a later exchange proves the link is up and nothing else came before
    sent_status = len(encode_packet(deap_board.pack_command(0, DeapCommand.GET_STATUS)))
    assert rig.link.bytes_received - received_before == sent_status
    np.testing.assert_array_equal(rig.board.setpoints(), np.zeros(N_CHANNELS))


def test_board_refuses_over_its_hardware_vmax() -> None:
    rig = make_rig("pty", driver_vmax_v=5000.0)
    try:
        rig.driver.enable_hv()
        rig.driver.set_voltages([100.0] * N_CHANNELS)
        with pytest.raises(DeapBoardError) as caught:
            rig.driver.set_voltages([100.0, 4500.0, 100.0, 100.0])
        assert caught.value.code == DeapErrorCode.OVER_VOLTAGE
        np.testing.assert_array_equal(rig.board.setpoints(), [100.0] * N_CHANNELS)
    finally:
        close_rig(rig)


def test_board_refuses_voltage_while_hv_off_and_wrong_channel_count(rig: Rig) -> None:
    with pytest.raises(DeapBoardError) as hv_off:
        rig.driver.set_voltages([100.0] * N_CHANNELS)
    assert hv_off.value.code == DeapErrorCode.HV_OFF
    rig.driver.enable_hv()
    with pytest.raises(DeapBoardError) as count:
        rig.driver.set_voltages([100.0] * (N_CHANNELS + 1))
    assert count.value.code == DeapErrorCode.CHANNEL_COUNT
    with pytest.raises(DeapBoardError) as period:
        rig.driver.set_watchdog(0)
    assert period.value.code == DeapErrorCode.BAD_VALUE


def test_watchdog_holds_while_commanded_and_drops_hv_when_commands_stop(rig: Rig) -> None:
    rig.driver.set_watchdog(100)
    rig.driver.enable_hv()
    rig.driver.set_voltages([1500.0] * N_CHANNELS)
    keepalive_until = time.monotonic() + 0.4
    while time.monotonic() < keepalive_until:
        assert rig.driver.status().hv_enabled
    assert wait_until(lambda: not rig.board.hv_enabled, timeout_s=2.0)
    status = rig.driver.status()
    assert not status.hv_enabled
    assert status.watchdog_tripped
    np.testing.assert_array_equal(status.setpoints_v, np.zeros(N_CHANNELS))
    assert wait_until(lambda: np.all(rig.board.output()[0] < 1.0))
    rig.driver.enable_hv()
    assert not rig.driver.status().watchdog_tripped


def test_close_leaves_hv_off(rig: Rig) -> None:
    rig.driver.enable_hv()
    rig.driver.set_voltages([2000.0] * N_CHANNELS)
    rig.driver.close()
    assert not rig.board.hv_enabled
    assert not rig.board.watchdog_tripped  # HV went off by command, not by the watchdog
    np.testing.assert_array_equal(rig.board.setpoints(), np.zeros(N_CHANNELS))


class FlakyBoard:
    """Answers GET_STATUS, but ignores the first ``ignore`` commands it receives."""

    def __init__(self, link: ByteLinkServer, ignore: int) -> None:
        self.tags: list[int] = []
        self._link = link
        self._ignore = ignore
        self._splitter = PacketSplitter()
        link.start(self._on_bytes)

    def _on_bytes(self, data: bytes) -> None:
        for packet in self._splitter.feed(data):
            request = deap_board.parse_command(decode_packet(packet))
            self.tags.append(request.tag)
            if len(self.tags) > self._ignore:
                status = DeapStatus(False, False, 4000, 500, np.zeros(1), np.zeros(1))
                self._link.send(encode_packet(deap_board.pack_status(request.tag, status)))


@contextmanager
def flaky_board(ignore: int) -> Iterator[tuple[FlakyBoard, DeapBoardDriver]]:
    """A FlakyBoard on a pty and a driver (0.1 s reply timeout) opened on it; both closed after."""
    link = ByteLinkServer(pty=True)
    board = FlakyBoard(link, ignore=ignore)
    driver = DeapBoardDriver(link.url, timeout_s=0.1, vmax_v=1000.0)
    try:
        driver.open()
        yield board, driver
    finally:
        driver.close()
        link.close()


def test_driver_retries_once_with_a_fresh_tag() -> None:
    with flaky_board(ignore=1) as (board, driver):
        assert driver.status().vmax_v == 4000
        assert len(board.tags) == 2
        assert board.tags[0] != board.tags[1]


def test_silent_board_raises_link_error_in_bounded_time() -> None:
    with flaky_board(ignore=1000) as (board, driver):
        started = time.monotonic()
        with pytest.raises(DeapLinkError):
            driver.status()
        assert time.monotonic() - started < 1.0
        assert wait_until(lambda: len(board.tags) == 2)
