"""The orchestrator's trial on every path, against the in-process fake rig: the lease is renewed
by the trial's own progress (a stalled trial lets HV go, and so does a service that falls
silent in a phase that waits on it: HV off, the arm stopped, the run paused in FAULT until
resumed and answered), pause is a safe state (HV off at once, the arm still), the emergency
stop pauses the run until released, a trial that breaks or cannot keep its record faults the
run and says why, and what arrives unasked is kept in bounded stores."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from fake_rig import FakeRig, running
from support import Stalls, wait_until

from bellabot.common.wire.messages import (
    BiasMsg,
    DeapMode,
    EstopMsg,
    NeckCmdMsg,
    NeckCommand,
    NeckReplyMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
)
from bellabot.services.orchestrator.config import MAX_PHASE_TIMEOUT_S, PhaseTimeouts

LEASE_S = 0.3


def control(rig: FakeRig, command: OrchestratorCommand, contacts: int = 1000) -> None:
    reply = rig.orchestrator.on_ctl(OrchestratorCtlMsg(command=command, contacts=contacts))
    assert reply.ok, reply.message


def powered(rig: FakeRig, since: float) -> list:
    """Deap commands that ask for HV (anything but off) sent since then."""
    return [s for s in rig.deap(since) if s.message.mode is not DeapMode.OFF]


def test_the_lease_is_renewed_by_the_trial_thread_only() -> None:
    rig = FakeRig(lease_s=LEASE_S)
    with running(rig):
        control(rig, OrchestratorCommand.START, contacts=5)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    renewals = powered(rig, 0.0)
    assert renewals, "no whisking at all"
    assert {s.thread for s in renewals} == {"trials"}, {s.thread for s in renewals}
    arms = [s for s in renewals if s.message.arm]
    assert arms and all(s.message.mode is DeapMode.WHISK for s in arms)


def test_a_stalled_trial_lets_the_lease_lapse() -> None:
    """The trial thread hangs on a stuck publish (the camera's): nothing renews HV any more."""
    rig = FakeRig(lease_s=LEASE_S)
    rig.stall[rig.runtime.keys.camera_cmd] = threading.Event()
    with running(rig):
        control(rig, OrchestratorCommand.START)
        assert rig.stalled.wait(10.0)
        stalled = time.monotonic()
        assert wait_until(lambda: time.monotonic() - stalled > 3 * LEASE_S, 4 * LEASE_S)
        late = powered(rig, stalled + 0.05)
        assert not late, f"{len(late)} renewals from {late[0].thread} while the trial hung"


def test_pause_turns_hv_off_at_once_and_keeps_the_arm_still() -> None:
    rig = FakeRig(lease_s=LEASE_S)
    with running(rig):
        control(rig, OrchestratorCommand.START)
        assert wait_until(lambda: rig.phase() == "explore", 10.0)
        control(rig, OrchestratorCommand.PAUSE)
        paused = time.monotonic()
        assert wait_until(lambda: rig.deap(paused) != [], 1.0), "pause sent no HV off"
        assert rig.deap(paused)[0].message.mode is DeapMode.OFF
        settled = paused + 0.2
        assert wait_until(lambda: time.monotonic() > settled + 1.0, 2.0)
        assert not powered(rig, paused), "HV asked for while paused"
        moves = [
            s
            for s in rig.of(NeckCmdMsg, settled)
            if s.message.command in (NeckCommand.MOVE, NeckCommand.EXPLORE)
        ]
        assert not moves, f"the arm moved while paused: {moves}"
        assert rig.states()[-1].phase is Phase.PAUSED
        control(rig, OrchestratorCommand.RESUME)
        done = len([t for t in rig.trials() if t.ok])
        assert wait_until(lambda: len([t for t in rig.trials() if t.ok]) > done + 2, 10.0)


def test_an_error_inside_a_trial_faults_the_run_with_hv_off_and_the_arm_stopped() -> None:
    rig = FakeRig(lease_s=LEASE_S)
    rig.breaks[rig.runtime.keys.camera_cmd] = RuntimeError("the camera outlet broke")
    with running(rig):
        control(rig, OrchestratorCommand.START)
        assert wait_until(lambda: rig.phase() == "fault", 10.0), rig.phase()
        assert "the camera outlet broke" in rig.states()[-1].message
        assert rig.deap()[-1].message.mode is DeapMode.OFF
        stops = [s for s in rig.of(NeckCmdMsg) if s.message.command is NeckCommand.STOP]
        assert stops and stops[-1].t >= rig.deap()[-1].t - 1.0
        record = rig.trials()[-1]
        assert not record.ok and "the camera outlet broke" in record.reason
        rig.breaks.clear()
        reply = rig.orchestrator.on_ctl(OrchestratorCtlMsg(command=OrchestratorCommand.RESUME))
        assert reply.ok and "resumed the faulted run" in reply.message, reply.message
        assert wait_until(lambda: sum(t.ok for t in rig.trials()) >= 2, 10.0), rig.phase()


def test_a_record_that_cannot_be_written_pauses_the_run_and_is_kept(tmp_path: Path) -> None:
    """/dev/full: every write fails with ENOSPC, as on a full disk."""
    rig = FakeRig(lease_s=LEASE_S, records_file=Path("/dev/full"))
    with running(rig):
        control(rig, OrchestratorCommand.START)
        assert wait_until(lambda: rig.phase() == "fault", 10.0), rig.phase()
        assert "records" in rig.states()[-1].message or "/dev/full" in rig.states()[-1].message
        assert rig.trials(), "the record was not published either"
        first = rig.trials()[0]
        quiet = time.monotonic()
        assert wait_until(lambda: time.monotonic() > quiet + 0.5, 1.0)
        assert not powered(rig, quiet) and len(rig.trials()) == 1, "the run went on"
        rig.orchestrator.config.records_file = tmp_path / "records.jsonl"
        control(rig, OrchestratorCommand.RESUME)
        assert wait_until(lambda: len(rig.trials()) >= 3, 10.0)
    kept = (tmp_path / "records.jsonl").read_text().splitlines()
    assert f'"trial": {first.trial},' in kept[0], "the unwritten record was lost"
    trials = [json.loads(line)["trial"] for line in kept]
    assert trials == sorted(set(trials)), f"a record kept twice: {trials}"
    published = [t.trial for t in rig.trials()]
    assert published == sorted(set(published)), f"a record published twice: {published}"


def test_what_arrives_unasked_is_kept_in_bounded_stores() -> None:
    rig = FakeRig(lease_s=LEASE_S)
    orchestrator = rig.orchestrator.rig
    for n in range(1, 5001):
        orchestrator.on_reply(
            NeckReplyMsg(
                request_id=10_000 + n,
                command=NeckCommand.MOVE,
                ok=True,
                xyz_mm=[0.0, 0.0, 0.0],
                quat=[1.0, 0.0, 0.0, 0.0],
                finished_t_ns=1,
            )
        )
        orchestrator.on_bias(
            BiasMsg(
                contact_seq=n,
                estimate_mm=[0.0, 0.0],
                bias_mm=[0.0, 0.0],
                target_mm=[0.0, 0.0],
                learner="paper",
                updates=0,
                onset_t_ns=1,
            )
        )
    mail = orchestrator.mail
    assert len(mail.neck_replies) <= 256 and len(mail.biases) <= 256


@pytest.mark.parametrize("lease_s", [0.0, 2.5, float("inf")])
def test_a_lease_beyond_its_bounds_is_refused(lease_s: float) -> None:
    with pytest.raises(ValueError, match="lease_s"):
        FakeRig(lease_s=lease_s)


def test_a_shutdown_ends_a_trial_waiting_on_a_dead_service_with_hv_off() -> None:
    """The supervisor stops every service at once: the neck may be gone while the trial waits
    for its move. Told to stop, the trial thread leaves that wait (it used to wait out the
    phase's timeout, up to three resets of 15 s, while the supervisor waits 10 s before SIGKILL,
    and a test found the orchestrator still running after the demo had gone), and HV is off."""
    rig = FakeRig(lease_s=LEASE_S)
    with running(rig):
        control(rig, OrchestratorCommand.START)
        assert wait_until(lambda: rig.phase() == "explore", 10.0), rig.phase()
        rig.neck_deaf = True
        assert wait_until(lambda: rig.phase() in ("reset", "fault"), 20.0), rig.phase()
        rig.runtime.stop.set()
        started = time.monotonic()
        rig.orchestrator.shutdown()
        took = time.monotonic() - started
        assert took < 3.0, f"the trial thread took {took:.1f} s to stop"
        assert rig.orchestrator.worker is not None and not rig.orchestrator.worker.is_alive()
        assert rig.deap()[-1].message.mode is DeapMode.OFF


def stops_since(rig: FakeRig, since: float) -> list:
    return [s for s in rig.of(NeckCmdMsg, since) if s.message.command is NeckCommand.STOP]


@pytest.mark.parametrize(
    ("service", "phase"),
    [
        ("neck", "explore"),  # its pose stops advancing, its heartbeat stops
        ("whiskers", "explore"),
        ("deap", "explore"),  # HV is on: the deap's own heartbeat is needed
        ("learner", "orient"),  # the bias never comes
        ("camera", "capture"),
    ],
)
def test_a_service_frozen_in_a_phase_that_waits_on_it_ends_hv_and_pauses_the_run_in_fault(
    service: str, phase: str
) -> None:
    """Observed on the rig: the neck SIGSTOPped mid-explore kept HV on (99 of 128 deap states,
    up to 3.9 kV) for the explore's 10 s timeout, since the trial's waits renewed the lease."""
    rig = FakeRig(lease_s=LEASE_S, silence_s=0.5)
    if phase == "explore":
        rig.contact_after_s = 30.0  # the explore goes on until something happens
    with running(rig):
        control(rig, OrchestratorCommand.START, contacts=2)
        assert wait_until(lambda: rig.phase() == "explore", 10.0), rig.phase()
        with Stalls() as stalls:
            frozen = time.monotonic()
            rig.frozen.add(service)
            assert wait_until(lambda: rig.phase() == "fault", 3.0), rig.phase()
        offs = [s for s in rig.deap(frozen) if s.message.mode is DeapMode.OFF]
        assert offs and offs[0].t - frozen < 1.0 + stalls.longest_s, (
            f"HV off within 1 s of the freeze (and the {stalls.longest_s:.2f} s this process "
            "was kept from running)"
        )
        assert not powered(rig, offs[0].t), "HV asked for again while it was silent"
        if phase == "explore":
            assert stops_since(rig, frozen), "the arm told to stop"
        fault = rig.states()[-1].message
        assert f"the {service} service fell silent" in fault and "resume" in fault, fault
        quiet = time.monotonic()
        control(rig, OrchestratorCommand.RESUME)
        assert wait_until(lambda: service in rig.states()[-1].message, 2.0)
        assert "waiting for" in rig.states()[-1].message, "resumed, it waits for the service"
        assert not powered(rig, quiet), "no HV while it waits for the service"
        rig.frozen.discard(service)
        rig.contact_after_s = 0.05
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    failed = [t for t in rig.trials() if not t.ok]
    assert len(failed) == 1 and f"the {service} service fell silent" in failed[0].reason
    assert sum(t.ok for t in rig.trials()) == 2, "the run went on to its end"


def test_waiting_on_an_arm_that_answers_but_does_not_move_renews_no_hv() -> None:
    """The neck's heartbeat alone is no progress: an explore whose pose stands still."""
    rig = FakeRig(lease_s=LEASE_S, silence_s=0.5)
    rig.contact_after_s = 30.0
    rig.explore_step_mm = 0.0
    with running(rig):
        control(rig, OrchestratorCommand.START)
        assert wait_until(lambda: rig.phase() == "explore", 10.0), rig.phase()
        exploring = time.monotonic()
        assert wait_until(lambda: rig.phase() == "fault", 3.0), rig.phase()
        offs = [s for s in rig.deap(exploring) if s.message.mode is DeapMode.OFF]
        assert offs and offs[0].t - exploring < 1.0
        assert "pose did not advance" in rig.states()[-1].message


@pytest.mark.parametrize("phase", list(PhaseTimeouts.model_fields))
def test_every_phase_timeout_is_bounded(phase: str) -> None:
    assert getattr(PhaseTimeouts(), phase) <= MAX_PHASE_TIMEOUT_S
    with pytest.raises(ValueError, match=phase):
        FakeRig(timeouts={phase: MAX_PHASE_TIMEOUT_S + 1})


def test_the_estop_pauses_the_run_and_nothing_resumes_it_until_released() -> None:
    rig = FakeRig(lease_s=LEASE_S)
    rig.contact_after_s = 30.0
    with running(rig):
        control(rig, OrchestratorCommand.START, contacts=2)
        assert wait_until(lambda: rig.phase() == "explore", 10.0), rig.phase()
        engaged = time.monotonic()
        rig.orchestrator.rig.on_estop(EstopMsg(engage=True, sender="ctl@op#1.a"))
        assert rig.deap(engaged) and rig.deap(engaged)[0].message.mode is DeapMode.OFF
        assert wait_until(lambda: "estop" in rig.states()[-1].message, 2.0)
        refused = rig.orchestrator.on_ctl(OrchestratorCtlMsg(command=OrchestratorCommand.RESUME))
        assert not refused.ok and "estop" in refused.message
        status = rig.orchestrator.on_ctl(OrchestratorCtlMsg(command=OrchestratorCommand.STATUS))
        assert "estop latched by ctl@op" in status.message
        assert not powered(rig, engaged)
        rig.orchestrator.rig.on_estop(EstopMsg(engage=False, sender="ctl@op#1.a"))
        assert not powered(rig, engaged), "a release resumes nothing by itself"
        rig.contact_after_s = 0.05
        control(rig, OrchestratorCommand.RESUME)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()


def test_an_estop_the_deap_or_neck_reports_pauses_the_run_too() -> None:
    """An orchestrator that missed the estop (it restarted) learns it from their latches."""
    rig = FakeRig(lease_s=LEASE_S)
    with running(rig):
        rig.pose_estop = True
        rig.publish_pose()
        assert wait_until(lambda: rig.orchestrator.rig.estop_latched() != "", 2.0)
        refused = rig.orchestrator.on_ctl(
            OrchestratorCtlMsg(command=OrchestratorCommand.START, contacts=1)
        )
        assert not refused.ok and "estop" in refused.message
        rig.pose_estop = False
        rig.publish_pose()
        assert wait_until(lambda: rig.orchestrator.rig.estop_latched() == "", 2.0)


def test_a_run_starts_by_acknowledging_the_necks_latched_fault() -> None:
    rig = FakeRig(lease_s=LEASE_S)
    with running(rig):
        control(rig, OrchestratorCommand.START, contacts=1)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    assert rig.of(NeckCmdMsg)[0].message.command is NeckCommand.ACK


def test_an_estop_the_neck_refuses_a_reset_for_holds_the_run_rather_than_faulting_it() -> None:
    """The neck hears the estop before the orchestrator does: the reset it refuses for the
    latch pauses the run (it used to fail its three attempts at once and end the run)."""
    rig = FakeRig(lease_s=LEASE_S)
    with running(rig):
        control(rig, OrchestratorCommand.START, contacts=2)
        assert wait_until(lambda: rig.phase() == "reset", 10.0), rig.phase()
        rig.neck_refuses = "estop latched by ctl@op#1.a at 10:00:00 UTC"
        assert wait_until(lambda: "estop" in rig.states()[-1].message, 5.0), rig.phase()
        assert rig.phase() != "fault" and not [s for s in rig.states() if s.phase is Phase.FAULT]
        rig.neck_refuses = ""
        rig.orchestrator.rig.on_estop(EstopMsg(engage=False, sender="ctl@op#1.a"))
        control(rig, OrchestratorCommand.RESUME)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
