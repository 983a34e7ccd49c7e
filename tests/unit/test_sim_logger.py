"""The emulated controller's logger plays what open_abb ships today unless a lab's version or
wait is named: the current LOGGER.mod (joints only) at its shipped loggerWaitTime, 0.01 s, so the
emulator sends the controller's real 100 messages a second, not 200."""

from __future__ import annotations

import pytest

from bellabot.common.devices.abb.logger_versions import LoggerSchedule, LoggerVersion
from bellabot.services.sim.rig import SimConfig, logger_schedule

pytestmark = pytest.mark.unit


def messages_per_second(schedule: LoggerSchedule) -> float:
    steps = schedule.steps()
    return len(steps) / sum(wait for _, wait in steps)


def test_unnamed_the_logger_is_open_abbs_current_one_at_its_shipped_wait() -> None:
    schedule = logger_schedule(SimConfig())
    assert schedule == LoggerSchedule.shipped(LoggerVersion.JOINTS)
    assert messages_per_second(schedule) == pytest.approx(100.0)


@pytest.mark.parametrize("version", list(LoggerVersion))
def test_a_named_version_plays_at_its_shipped_wait_or_the_one_given(
    version: LoggerVersion,
) -> None:
    assert logger_schedule(SimConfig(abb_logger=version)) == LoggerSchedule.shipped(version)
    tuned = SimConfig(abb_logger=version, abb_logger_wait_s=0.005)
    assert logger_schedule(tuned) == LoggerSchedule(version, 0.005)


def test_a_wait_alone_keeps_the_current_version() -> None:
    schedule = logger_schedule(SimConfig(abb_logger_wait_s=0.02))
    assert schedule == LoggerSchedule(LoggerVersion.JOINTS, 0.02)
