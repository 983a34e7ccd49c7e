"""The orchestrator's trial on every path, against the in-process fake rig: the lease is renewed
by the trial's own progress (a stalled trial lets HV go), pause is a safe state (HV off at once,
the arm still), a trial that breaks or cannot keep its record faults the run and says why, and
what arrives unasked is kept in bounded stores."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from fake_rig import FakeRig, running
from support import wait_until

from bellabot.common.wire.messages import (
    BiasMsg,
    DeapMode,
    NeckCmdMsg,
    NeckCommand,
    NeckReplyMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
)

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
        assert wait_until(lambda: rig.phase() == "reset", 20.0), rig.phase()
        rig.runtime.stop.set()
        started = time.monotonic()
        rig.orchestrator.shutdown()
        took = time.monotonic() - started
        assert took < 3.0, f"the trial thread took {took:.1f} s to stop"
        assert rig.orchestrator.worker is not None and not rig.orchestrator.worker.is_alive()
        assert rig.deap()[-1].message.mode is DeapMode.OFF
