"""`bellabot demo` follows its run through a fault (issue 30's loaded checks): a run that
faults (a service starved past its silence bound on a loaded machine) keeps the rig up, says so
once, and goes on when the operator resumes; the radial calibration routine as the run does.
Against a state stream played by hand (no rig)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
from support import wait_until

from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import CtlReplyMsg, Phase, StateMsg
from bellabot.services.launch import demo
from bellabot.services.launch.demo import DemoOptions, RunLog, calibrate_radial
from bellabot.services.orchestrator.service import ROUTINE_COMPLETE

pytestmark = pytest.mark.unit

STARVED = "the deap service fell silent (nothing heard from it for more than 0.5 s); paused"


def state(phase: Phase, message: str = "", done: int = 3) -> StateMsg:
    return StateMsg(
        phase=phase,
        trial=done,
        contacts_target=80,
        contacts_done=done,
        failed_trials=0,
        t_ns=time.time_ns(),
        message=message,
    )


def play(run: RunLog, said: list[str]) -> None:
    """The orchestrator's states as a loaded machine brought them: a fault mid-routine, the
    run going on once resumed, then the routine's end; each next one once the demo has said
    what the last one asks it to (the fault, then its end)."""
    for next_state, heard in (
        (state(Phase.FAULT, STARVED), [STARVED]),
        (state(Phase.EXPLORE, done=4), [STARVED, ""]),
        (state(Phase.DONE, ROUTINE_COMPLETE, done=80), None),
    ):
        with run.condition:
            run.state = next_state
            run.condition.notify_all()
        if heard is not None:
            assert wait_until(lambda heard=heard: said == heard, 10.0), said


def routine_started(action: Callable[[], None]) -> Callable[..., CtlReplyMsg]:
    """The orchestrator's answer to `ctl calibrate-radial`: yes, and then `action` (its states
    come only once the routine started)."""

    def answer(*_: object) -> CtlReplyMsg:
        threading.Thread(target=action, daemon=True).start()
        return CtlReplyMsg(ok=True, message="ok")

    return answer


def test_the_radial_routine_waits_out_a_fault_and_goes_on_when_resumed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A loaded machine starved the deap service mid-routine: the demo ended ("the radial
    routine did not complete") where the run itself would have waited for `ctl resume`."""
    run = RunLog()
    said: list[str] = []
    monkeypatch.setattr(demo, "control", routine_started(lambda: play(run, said)))
    calibrate_radial(None, RigKeys("fake"), run, DemoOptions(run_timeout_s=60.0), None, said.append)  # type: ignore[arg-type]
    assert said == [STARVED, ""], said


def test_a_fault_in_the_radial_routine_ends_a_demo_nobody_can_resume(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    run = RunLog()

    def fault() -> None:
        with run.condition:
            run.state = state(Phase.FAULT, STARVED)
            run.condition.notify_all()

    monkeypatch.setattr(demo, "control", routine_started(fault))
    with pytest.raises(RuntimeError, match="stopped with a fault"):
        calibrate_radial(None, RigKeys("fake"), run, DemoOptions(run_timeout_s=20.0), None)  # type: ignore[arg-type]
