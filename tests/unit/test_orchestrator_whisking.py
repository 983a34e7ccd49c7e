"""The head sets off only once the board says it whisks: on a loaded machine the explore began
up to 0.15 s before the whisking did, so an outer whisker met at rest a ball stood for its inner
neighbour. The orchestrator waits, after the whisk command, for a deap state that shows HV on in
WHISK mode, and a board that never says so fails the trial with the head still."""

from __future__ import annotations

import pytest
from fake_rig import FakeRig, running
from support import wait_until

from bellabot.common.wire.messages import (
    DeapCmdMsg,
    DeapMode,
    NeckCmdMsg,
    NeckCommand,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    TrialMsg,
    WhiskersCmdMsg,
    WhiskersCommand,
)

pytestmark = pytest.mark.unit

BOARD_LATE_S = 0.3


def start(rig: FakeRig, contacts: int) -> None:
    reply = rig.orchestrator.on_ctl(
        OrchestratorCtlMsg(command=OrchestratorCommand.START, contacts=contacts)
    )
    assert reply.ok, reply.message


def explores(rig: FakeRig) -> list[float]:
    return [s.t for s in rig.of(NeckCmdMsg) if s.message.command is NeckCommand.EXPLORE]


def test_the_head_sets_off_only_once_the_board_says_it_whisks() -> None:
    rig = FakeRig()
    rig.deap_state_after_s = BOARD_LATE_S
    with running(rig):
        start(rig, 1)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    (explore,) = explores(rig)
    whisked = rig.whisking_since
    assert whisked is not None and explore >= whisked, "the head set off before the board whisked"
    assert [t.ok for t in rig.trials()] == [True]


def test_a_board_that_never_whisks_fails_the_trial_with_the_head_still() -> None:
    rig = FakeRig(timeouts={"whisk_s": 0.5})
    rig.board_powers = False
    with running(rig):
        start(rig, 1)
        assert wait_until(lambda: bool(rig.trials()), 20.0), rig.phase()
        failed = rig.trials()[0]
        assert not explores(rig), "the head set off on a board that does not whisk"
    assert isinstance(failed, TrialMsg) and not failed.ok
    assert "the board to whisk" in failed.reason, failed.reason


def test_the_detector_arms_while_the_board_starts_whisking_not_one_after_the_other() -> None:
    """Before an explore both must hold: the detector watches and the board whisks. The two are
    asked together; the head sets off once both are answered, after the later answer."""
    rig = FakeRig()
    rig.motion_s = rig.deap_state_after_s = BOARD_LATE_S  # every answer comes this late
    with running(rig):
        start(rig, 1)
        assert wait_until(lambda: rig.phase() == "done", 60.0), rig.phase()
    (explore,) = explores(rig)
    armed = [
        s.t
        for s in rig.of(WhiskersCmdMsg)
        if s.t < explore and s.message.command is WhiskersCommand.ARM
    ][-1]
    whisk = [
        s.t
        for s in rig.of(DeapCmdMsg)
        if s.t < explore and s.message.mode is DeapMode.WHISK and s.message.arm
    ][-1]
    assert abs(whisk - armed) < BOARD_LATE_S, "one was asked only once the other was answered"
    assert explore - min(armed, whisk) >= BOARD_LATE_S, "the head set off before the answers"
