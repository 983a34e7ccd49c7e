"""Fixtures the ABB device tests share: the emulated IRB120 and its RAPID server."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from bellabot.common.devices.abb.arm import ArmConfig, EmulatedArm
from bellabot.common.devices.abb.emulator import AbbServer


@pytest.fixture
def arm() -> EmulatedArm:
    return EmulatedArm(ArmConfig())


@pytest.fixture
def abb_server(arm: EmulatedArm) -> Iterator[AbbServer]:
    """The RAPID server on a free port; the arm halted before it stops (no move left pending)."""
    server = AbbServer(arm, port=0)
    server.start()
    yield server
    arm.halt()
    server.stop()
