"""The run's training protocol is the orchestrator's: it keeps what `ctl start` asked for (and
what its run file says, for a resumed run), announces it on every state, and says it in `ctl
status`, against the in-process fake rig."""

from __future__ import annotations

import json
from pathlib import Path

from fake_rig import START_QUAT, START_XYZ, FakeRig, running
from support import wait_until

from bellabot.common.wire.messages import OrchestratorCommand, OrchestratorCtlMsg, StateMsg


def ask(rig: FakeRig, command: OrchestratorCommand, **fields: object) -> str:
    reply = rig.orchestrator.on_ctl(OrchestratorCtlMsg(command=command, **fields))
    assert reply.ok, reply.message
    return reply.message


def announced(states: list[StateMsg]) -> set[tuple[str | None, int | None]]:
    return {(state.protocol, state.taps) for state in states}


def test_ctl_start_protocol_is_announced_on_every_state_and_in_status() -> None:
    rig = FakeRig()
    with running(rig):
        assert "protocol" not in ask(rig, OrchestratorCommand.STATUS), "no run, no protocol yet"
        ask(rig, OrchestratorCommand.START, contacts=3, protocol="tapping", taps=6)
        assert wait_until(lambda: rig.phase() == "explore", 10.0), rig.phase()
        status = ask(rig, OrchestratorCommand.STATUS)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    assert "tapping" in status and "6" in status, status
    assert rig.states() and announced(rig.states()) == {("tapping", 6)}


def completed(states: list[StateMsg]) -> bool:
    return any(state.message == "run complete" for state in states)


def test_a_new_run_announces_its_own_protocol() -> None:
    rig = FakeRig()
    with running(rig):
        ask(rig, OrchestratorCommand.START, contacts=1, protocol="tapping", taps=4)
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
        second = len(rig.states())
        ask(rig, OrchestratorCommand.START, contacts=1, protocol="random")
        assert wait_until(lambda: completed(rig.states()[second:]), 20.0)
        assert "random" in ask(rig, OrchestratorCommand.STATUS)
    assert announced(rig.states()[second:]) == {("random", 15)}


def interrupted_run(path: Path, **protocol: object) -> Path:
    progress = {
        "running": True,
        "contacts_target": 2,
        "contacts_done": 1,
        "failed": 0,
        "trial": 1,
        "start_xyz": list(START_XYZ),
        "start_quat": list(START_QUAT),
        **protocol,
    }
    path.write_text(json.dumps(progress))
    return path


def test_a_resumed_run_keeps_the_protocol_of_its_run_file(tmp_path: Path) -> None:
    run_file = interrupted_run(tmp_path / "run.json", protocol="tapping", taps=5)
    rig = FakeRig(run_file=run_file)
    with running(rig):
        rig.orchestrator.resume_if_interrupted()
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
        assert "tapping" in ask(rig, OrchestratorCommand.STATUS)
    assert announced(rig.states()) == {("tapping", 5)}
    saved = json.loads(run_file.read_text())
    assert (saved["protocol"], saved["taps"]) == ("tapping", 5)


def test_a_run_file_from_before_announces_no_protocol(tmp_path: Path) -> None:
    """Nothing to say which protocol the run had: the emulator keeps to its own config."""
    rig = FakeRig(run_file=interrupted_run(tmp_path / "run.json"))
    with running(rig):
        rig.orchestrator.resume_if_interrupted()
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    assert announced(rig.states()) == {(None, None)}
