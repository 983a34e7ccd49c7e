"""An active run on the rig (issue 17, item 2): before each training trial the orchestrator asks
the learner where the ball should go, says it on its state and in `ctl status`, and explores
only once the ball stands (the emulator's word for that trial, or the operator's
`ctl ball-placed` given after the ask); its frozen trials take the ball anywhere. Against the
in-process fake rig."""

from __future__ import annotations

from fake_rig import FakeRig, running
from support import wait_until

from bellabot.common.wire.messages import (
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
    PlacementMsg,
    StateMsg,
)

TOUCHES = [
    PlacementMsg(whisker=7, angle_deg=4.0, chosen_by="variance", gain=12.0),
    PlacementMsg(whisker=13, angle_deg=-9.5, chosen_by="variance", gain=8.0),
    PlacementMsg(whisker=2, angle_deg=11.0, chosen_by="variance", gain=5.0),
]


def ask(rig: FakeRig, command: OrchestratorCommand, **fields: object) -> str:
    reply = rig.orchestrator.on_ctl(OrchestratorCtlMsg(command=command, **fields))
    assert reply.ok, reply.message
    return reply.message


def waits(states: list[StateMsg]) -> list[StateMsg]:
    return [state for state in states if state.phase is Phase.WAIT_BALL]


def test_each_training_trial_asks_the_learner_and_meets_the_ball_it_named() -> None:
    rig = FakeRig()
    rig.touches = TOUCHES
    with running(rig):
        ask(rig, OrchestratorCommand.START, contacts=3, protocol="active", eval_contacts=2)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    trials = rig.trials()
    assert [t.run_phase for t in trials] == ["eval-before"] * 2 + ["train"] * 3 + ["eval-after"] * 2
    assert all(t.ok for t in trials), [t.reason for t in trials]
    assert rig.touches_asked == 3, "the learner is asked once per training trial, never frozen"
    asked = waits(rig.states())
    assert [s.placement for s in asked] == [None, None, *TOUCHES, None, None]
    assert [s.trial for s in asked] == [t.trial for t in trials], "one ask per trial, its own"
    assert [(t.whisker, t.angle_deg) for t in trials[2:5]] == [
        (touch.whisker, touch.angle_deg) for touch in TOUCHES
    ]
    assert [t.placement for t in trials] == [None, None, *TOUCHES, None, None], "in the records"
    queries = [t.placement_query_s for t in trials]
    assert queries[:2] == [None, None] and queries[5:] == [None, None], "only an ask is timed"
    assert all(q is not None and 0.0 <= q < 20.0 for q in queries[2:5]), queries
    later = [s for s in rig.states() if s.phase is not Phase.WAIT_BALL]
    assert all(s.placement is None for s in later), "only the waiting trial names its touch"


def test_a_real_rig_waits_for_the_operator_who_reads_the_touch_in_ctl_status() -> None:
    rig = FakeRig(ball="confirm")
    rig.touches = TOUCHES[:1]
    rig.emulated_balls = False
    with running(rig):
        ask(rig, OrchestratorCommand.BALL_PLACED)  # said before the trial asked: counts not
        ask(rig, OrchestratorCommand.START, contacts=1, protocol="active")
        assert wait_until(lambda: rig.phase() == "wait_ball", 10.0), rig.phase()
        status = ask(rig, OrchestratorCommand.STATUS)
        assert "whisker 7" in status and "+4.0°" in status and "ball-placed" in status, status
        assert not wait_until(lambda: rig.phase() != "wait_ball", 0.3), "no ball, no explore"
        ask(rig, OrchestratorCommand.BALL_PLACED)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    assert [t.whisker for t in rig.trials()] == [7]


def test_an_emulated_ball_for_another_trial_does_not_release_the_wait() -> None:
    rig = FakeRig()
    rig.touches = TOUCHES[:1]
    rig.emulated_balls = False
    with running(rig):
        ask(rig, OrchestratorCommand.START, contacts=1, protocol="active")
        assert wait_until(lambda: rig.phase() == "wait_ball", 10.0), rig.phase()
        trial = rig.orchestrator.trial
        rig.place_ball(trial - 1)
        assert not wait_until(lambda: rig.phase() != "wait_ball", 0.3), "a stale ball counted"
        rig.place_ball(trial)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    assert all(t.ok for t in rig.trials())


def test_a_learner_that_names_no_touch_fails_the_trial_in_words_and_the_run_goes_on() -> None:
    rig = FakeRig()
    with running(rig):
        ask(rig, OrchestratorCommand.START, contacts=1, protocol="active")
        assert wait_until(lambda: rig.orchestrator.failed >= 2, 20.0)
        rig.touches = TOUCHES[:1]
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    failed = [t for t in rig.trials() if not t.ok]
    assert failed and all("no placement" in t.reason for t in failed), failed
    assert [t.whisker for t in rig.trials() if t.ok] == [7]


def test_a_ball_the_emulator_cannot_stand_for_its_whisker_is_asked_for_elsewhere() -> None:
    """The rig's active runs lost a trial to each touch no ball on the asked shaft suits (an
    inner whisker fully protracted, behind the outer ring: 3 of 24 trials met by a neighbour on
    a loaded machine). When the emulator says so, the orchestrator tells the learner that
    touch is refused, asks for another and waits for that ball; the trial explores once, and
    its record names the touch it met and how many were refused before it."""
    rig = FakeRig()
    rig.touches = TOUCHES
    rig.unreachable = {(TOUCHES[0].whisker, TOUCHES[0].angle_deg)}
    with running(rig):
        ask(rig, OrchestratorCommand.START, contacts=1, protocol="active")
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    assert rig.refused == [(TOUCHES[0].whisker, TOUCHES[0].angle_deg)], rig.refused
    (trial,) = rig.trials()
    assert trial.ok, trial.reason
    assert trial.placement == TOUCHES[1] and trial.whisker == TOUCHES[1].whisker
    assert trial.unreachable_touches == 1
    asked = [s.placement for s in waits(rig.states()) if s.trial == trial.trial]
    assert asked[0] == TOUCHES[0] and asked[-1] == TOUCHES[1], asked


def test_the_operator_says_an_asked_ball_cannot_be_stood_and_gets_another_touch() -> None:
    rig = FakeRig(ball="confirm")
    rig.touches = TOUCHES
    rig.emulated_balls = False
    with running(rig):
        refused = rig.orchestrator.on_ctl(
            OrchestratorCtlMsg(command=OrchestratorCommand.BALL_UNREACHABLE)
        )
        assert not refused.ok and "no asked touch" in refused.message, refused.message
        ask(rig, OrchestratorCommand.START, contacts=1, protocol="active")
        assert wait_until(lambda: rig.phase() == "wait_ball", 10.0), rig.phase()
        ask(rig, OrchestratorCommand.BALL_UNREACHABLE)
        assert wait_until(lambda: rig.standing == TOUCHES[1], 10.0), rig.standing
        status = ask(rig, OrchestratorCommand.STATUS)
        assert "whisker 13" in status and "-9.5°" in status, status
        assert not wait_until(lambda: rig.phase() != "wait_ball", 0.3), "no ball, no explore"
        ask(rig, OrchestratorCommand.BALL_PLACED)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    assert rig.refused == [(7, 4.0)]
    (trial,) = rig.trials()
    assert (trial.whisker, trial.placement, trial.unreachable_touches) == (13, TOUCHES[1], 1)


def test_touches_refused_in_one_trial_are_bounded_then_the_ball_is_met_as_it_stands() -> None:
    """A head where no asked touch can be stood does not wait for ever: after
    `unreachable_asks` refusals in one trial the ball is taken where it stands."""
    rig = FakeRig(unreachable_asks=2)
    rig.touches = TOUCHES
    rig.unreachable = {(t.whisker, t.angle_deg) for t in TOUCHES}
    with running(rig):
        ask(rig, OrchestratorCommand.START, contacts=1, protocol="active")
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    (trial,) = rig.trials()
    assert trial.ok and trial.unreachable_touches == 2 and trial.placement == TOUCHES[2]
    assert len(rig.refused) == 2
