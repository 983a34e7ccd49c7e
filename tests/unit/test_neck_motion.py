"""The neck service against a fake controller, the test being its loop: no step without the
commander holding the run, present and heard, each step of an explore decided on the loop (a
STOP, the commander's loss or its silence ends it after its step, the workspace is checked at
every one), a link lost mid-move stops the queue and faults until a run starts or the operator
acknowledges it, the emergency stop latches until released, a malformed command is answered,
the worker never dies, a flood is refused, and poses from the logger's thread are published by
the loop."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fake_rig import recording_runtime, shut_down_after

from bellabot.common.devices.abb.fake import HOME_QUAT, HOME_XYZ, FakeNeck
from bellabot.common.wire.commands import RunHolder, sender_of
from bellabot.common.wire.keys import Token
from bellabot.common.wire.messages import (
    EstopMsg,
    NeckCmdMsg,
    NeckCommand,
    NeckCtlCommand,
    NeckCtlMsg,
    NeckPoseMsg,
    NeckReplyMsg,
)
from bellabot.services.neck.service import MAX_QUEUED_MOVES, NeckConfig, NeckService

COMMANDER = Token("fake", "orchestrator", "test", "1f.a2b3c4")
STEP_MM = 2.0
SILENCE_S = 1.0


class Neck:
    def __init__(self, **config: Any) -> None:
        self.sent: list[tuple[str, Any]] = []
        self.runtime = recording_runtime(self.sent)
        self.arm = FakeNeck()
        config = {"explore_step_mm": STEP_MM, "move_timeout_s": 5.0} | config
        self.holder = RunHolder(SILENCE_S)
        self.service = NeckService(
            self.runtime, NeckConfig(**config), self.arm.device(), self.holder
        )

    def commander(self, present: bool) -> None:
        self.holder.token(COMMANDER, present, time.monotonic())
        self.service.on_commander()

    def beat(self) -> None:
        """The commander's heartbeat, as its health brings it."""
        self.holder.heard(sender_of(COMMANDER), time.monotonic())

    def fall_silent(self) -> None:
        """The commander as it is once frozen: its token (and its last heartbeat) long ago."""
        long_ago = time.monotonic() - 2 * SILENCE_S
        self.holder.token(COMMANDER, False, long_ago)
        self.holder.token(COMMANDER, True, long_ago)

    def replies(self) -> dict[int, NeckReplyMsg]:
        return {m.request_id: m for _, m in list(self.sent) if isinstance(m, NeckReplyMsg)}

    def poses(self) -> list[NeckPoseMsg]:
        return [m for _, m in list(self.sent) if isinstance(m, NeckPoseMsg)]

    def send(self, request_id: int, command: NeckCommand = NeckCommand.MOVE, **fields: Any) -> None:
        if command is NeckCommand.MOVE:
            fields = {"xyz_mm": list(HOME_XYZ), "quat": list(HOME_QUAT)} | fields
        self.beat()
        self.service.on_command(
            NeckCmdMsg(
                request_id=request_id, command=command, sender=sender_of(COMMANDER), **fields
            )
        )

    def request(self, request_id: int, command: NeckCommand) -> NeckReplyMsg:
        self.send(request_id, command)
        return self.answer(request_id)

    def answer(self, request_id: int) -> NeckReplyMsg:
        assert self.runtime.run_until(lambda: request_id in self.replies()), request_id
        return self.replies()[request_id]

    def move(self, request_id: int, dx: float = 10.0) -> NeckReplyMsg:
        target = np.array(HOME_XYZ) + np.array([dx, 0.0, 0.0])
        self.send(request_id, xyz_mm=target.tolist())
        return self.answer(request_id)

    def tick(self) -> None:
        self.beat()
        self.service.tick()
        assert self.runtime.run_until(lambda: self.service.idle)

    def fault(self) -> str:
        poses = self.poses()
        return poses[-1].fault if poses else ""


@contextmanager
def neck(commander: bool = True, **config: Any) -> Iterator[Neck]:
    rig = Neck(**config)
    if commander:
        rig.commander(True)
    with shut_down_after(rig.service, rig.arm):
        yield rig


def test_no_step_without_a_commander() -> None:
    with neck(commander=False) as rig:
        reply = rig.move(1)
        assert not reply.ok and "commander" in reply.error
        assert rig.arm.moves == 0
        rig.commander(True)
        assert rig.move(2).ok and rig.arm.moves == 1


@pytest.mark.parametrize("error", [RuntimeError("a bug"), ZeroDivisionError("float division")])
def test_an_unexpected_error_never_kills_the_motion_thread(error: Exception) -> None:
    with neck() as rig:
        rig.arm.failures.append(error)
        broken = rig.move(1)
        assert not broken.ok and "FAULT" in broken.error
        assert type(error).__name__ in rig.service.fault
        rig.tick()
        assert rig.service.acknowledge("test") == "", "the controller answers: ack clears it"
        assert rig.move(2).ok, "the worker took the next job"


def test_a_link_lost_mid_move_stops_the_queue_and_faults_until_acknowledged() -> None:
    with neck() as rig:
        rig.arm.hold = threading.Event()
        rig.send(1, xyz_mm=[340.0, 0.0, 280.0])
        rig.send(2, xyz_mm=[350.0, 0.0, 280.0])
        assert rig.runtime.run_until(rig.arm.moving.is_set)
        rig.arm.reachable = False
        rig.arm.hold.set()
        lost, dropped = rig.answer(1), rig.answer(2)
        assert not lost.ok and lost.error.startswith("FAULT: controller link lost")
        assert not dropped.ok and "dropped" in dropped.error, "the queue stopped with the fault"
        assert "controller link lost" in rig.service.fault
        refused = rig.move(3)
        assert not refused.ok and "controller link lost" in refused.error
        assert rig.arm.moves == 0
        rig.tick()
        assert rig.service.fault, "the controller is still unreachable"
        assert "does not answer" in rig.service.acknowledge("test"), "no ack while it is down"
        rig.arm.reachable = True
        rig.tick()
        assert "controller link lost" in rig.fault(), "the controller answers: FAULT kept"
        refused = rig.move(4)
        assert not refused.ok and "controller link lost" in refused.error
        assert rig.arm.moves == 0, "no motion on the controller's return alone"
        ack = rig.request(1, NeckCommand.ACK)
        assert ack.ok, ack.error
        assert rig.service.fault == "" and rig.fault() == ""
        assert rig.move(5).ok


def test_the_operator_acknowledges_a_latched_fault_with_ctl() -> None:
    with neck() as rig:
        rig.arm.reachable = False
        assert not rig.move(1).ok
        rig.arm.reachable = True
        rig.tick()
        status = rig.service.on_ctl(NeckCtlMsg(command=NeckCtlCommand.STATUS))
        assert "controller link lost" in status.message
        ack = rig.service.on_ctl(NeckCtlMsg(command=NeckCtlCommand.ACK, sender="ctl@op#1.a"))
        assert ack.ok and ack.message == "neck ready", ack.message
        assert rig.move(2).ok


def test_the_estop_stops_the_arm_and_latches_until_released() -> None:
    with neck() as rig:
        rig.arm.hold = threading.Event()
        rig.send(1, NeckCommand.EXPLORE, distance_mm=20.0)
        rig.send(2)
        assert rig.runtime.run_until(rig.arm.moving.is_set)
        rig.service.on_estop(EstopMsg(engage=True))  # unstamped: an engage always counts
        assert not rig.replies()[2].ok, "what waited is dropped at once"
        rig.arm.hold.set()
        assert rig.answer(1).ok and rig.arm.moves == 1, "the explore ends after its step"
        assert rig.poses()[-1].estop and "estop" in rig.fault()
        refused = rig.move(3)
        assert not refused.ok and "estop" in refused.error and rig.arm.moves == 1
        ack = rig.request(4, NeckCommand.ACK)
        assert ack.ok and not rig.move(5).ok, "an ack is no release"
        rig.service.on_estop(EstopMsg(engage=False, sender="ctl@op#1.a"))
        assert rig.move(6).ok and not rig.poses()[-1].estop


def test_the_estop_latch_survives_a_restart(tmp_path: Path) -> None:
    latch = tmp_path / "estop.json"
    with neck(estop_file=latch) as rig:
        rig.service.on_estop(EstopMsg(engage=True, sender="ctl@op#1.a"))
    with neck(estop_file=latch) as rig:
        refused = rig.move(1)
        assert not refused.ok and "estop latched by ctl@op" in refused.error
    latch.write_text("{ not json")
    with neck(estop_file=latch) as rig:
        assert not rig.move(1).ok, "a latch that cannot be read holds"


def test_a_malformed_command_of_the_holder_is_answered_at_once() -> None:
    with neck() as rig:
        holder = sender_of(COMMANDER)
        rig.service.on_malformed({"request_id": 7, "command": "move", "sender": holder})
        reply = rig.replies()[7]
        assert not reply.ok and "malformed" in reply.error and reply.command is NeckCommand.MOVE
        rig.service.on_malformed({"request_id": 8, "command": "warp", "sender": holder})
        assert rig.replies()[8].command is None
        rig.service.on_malformed({"request_id": 9, "sender": "orchestrator@elsewhere#2.b"})
        rig.service.on_malformed({"request_id": "x", "sender": holder})
        assert set(rig.replies()) == {7, 8}, "only the holder hears, and only by a real id"
        assert rig.arm.moves == 0


def test_a_silent_commander_stops_an_explore_after_its_step() -> None:
    with neck() as rig:
        rig.arm.hold = threading.Event()
        rig.send(1, NeckCommand.EXPLORE, distance_mm=20.0)
        rig.send(2)
        assert rig.runtime.run_until(rig.arm.moving.is_set)
        rig.fall_silent()
        rig.service.tick()
        assert not rig.replies()[2].ok, "what waited is dropped"
        rig.arm.hold.set()
        assert rig.answer(1).ok and rig.arm.moves == 1
        assert "silent" in rig.service.refusal()


def test_a_queue_flood_is_refused_not_kept() -> None:
    with neck() as rig:
        rig.arm.hold = threading.Event()
        flood = 39
        for request_id in range(1, flood + 1):
            rig.send(request_id)
        busy = [r for r in rig.replies().values() if not r.ok and "busy" in r.error]
        assert len(busy) == flood - 1 - MAX_QUEUED_MOVES, "one under way, the queue full"
        rig.arm.hold.set()
        assert rig.runtime.run_until(lambda: len(rig.replies()) == flood)
        assert sum(r.ok for r in rig.replies().values()) == 1 + MAX_QUEUED_MOVES


def test_an_explore_steps_along_the_head_axis_and_ends_after_its_step_on_stop() -> None:
    with neck() as rig:
        rig.arm.hold = threading.Event()
        rig.send(1, NeckCommand.EXPLORE, distance_mm=20.0)
        assert rig.runtime.run_until(rig.arm.moving.is_set)
        rig.send(2, NeckCommand.STOP)
        rig.arm.hold.set()
        reply = rig.answer(1)
        assert reply.ok and rig.arm.moves == 1
        forward = np.array([0.0, 0.0, -1.0])  # the home orientation looks down
        assert np.allclose(reply.xyz_mm, np.array(HOME_XYZ) + STEP_MM * forward)


def test_an_explore_runs_its_distance_in_steps_when_nothing_stops_it() -> None:
    with neck() as rig:
        rig.send(1, NeckCommand.EXPLORE, distance_mm=9.0)
        reply = rig.answer(1)
        assert reply.ok and rig.arm.moves == 5, "2+2+2+2+1 mm"
        assert reply.xyz_mm[2] == pytest.approx(HOME_XYZ[2] - 9.0)


def test_a_move_and_each_explore_step_is_one_movel_answered_with_the_fine_point_reached() -> None:
    """At a stop point the controller's reply says the arm is at the target: no pose query
    after a move or between an explore's steps (each would stall the arm for a round trip)."""
    with neck() as rig:
        reply = rig.move(1, dx=10.0)
        assert reply.ok and rig.arm.pose_queries == 0
        assert reply.xyz_mm == pytest.approx([HOME_XYZ[0] + 10.0, HOME_XYZ[1], HOME_XYZ[2]])
        rig.send(2, NeckCommand.EXPLORE, distance_mm=9.0)
        reply = rig.answer(2)
        assert reply.ok and rig.arm.moves == 1 + 5
        assert rig.arm.pose_queries == 1, "the explore's start pose only"
        assert reply.xyz_mm[2] == pytest.approx(HOME_XYZ[2] - 9.0)


def test_a_stop_before_an_explore_starts_ends_only_the_explores_before_it() -> None:
    with neck() as rig:
        rig.arm.hold = threading.Event()
        rig.send(1, xyz_mm=[340.0, 0.0, 280.0])
        rig.send(2, NeckCommand.EXPLORE, distance_mm=4.0)
        rig.send(3, NeckCommand.STOP)
        rig.send(4, NeckCommand.EXPLORE, distance_mm=4.0)
        rig.arm.hold.set()
        assert rig.answer(2).ok and rig.answer(4).ok
        assert rig.arm.moves == 1 + 2, "the move, then only the second explore's two steps"


def test_the_commanders_loss_ends_an_explore_after_its_step_and_answers_what_waits() -> None:
    with neck() as rig:
        rig.arm.hold = threading.Event()
        rig.send(1, NeckCommand.EXPLORE, distance_mm=20.0)
        rig.send(2)
        rig.send(3)
        assert rig.runtime.run_until(rig.arm.moving.is_set)
        rig.commander(False)
        dropped = [rig.replies()[2], rig.replies()[3]]
        assert all(not r.ok and "dropped" in r.error for r in dropped), "answered at once"
        rig.arm.hold.set()
        assert rig.answer(1).ok and rig.arm.moves == 1
        refused = rig.move(4)
        assert not refused.ok and "commander" in refused.error


def test_every_step_of_an_explore_is_checked_against_the_workspace() -> None:
    with neck() as rig:
        rig.arm.xyz = np.array([330.0, 0.0, 85.0])  # 5 mm above the workspace's floor
        rig.send(1, NeckCommand.EXPLORE, distance_mm=20.0)
        reply = rig.answer(1)
        assert not reply.ok and "outside workspace: z" in reply.error
        assert rig.arm.moves == 2, "85 → 83 → 81; 79 is refused"


def test_a_target_turned_beyond_the_tilt_limit_is_refused_before_the_arm_is_asked() -> None:
    with neck() as rig:
        quarter_turn = [0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0]  # 90° from home
        rig.send(1, quat=quarter_turn)
        reply = rig.answer(1)
        assert not reply.ok and "max_tilt_deg" in reply.error and rig.arm.moves == 0


def test_speeds_are_clamped_to_the_configured_maxima() -> None:
    with neck(max_speed_mm_s=50.0, max_ori_speed_deg_s=20.0) as rig:
        rig.send(1, xyz_mm=[340.0, 0.0, 280.0], speed_mm_s=900.0, ori_speed_deg_s=400.0)
        assert rig.answer(1).ok
        assert rig.arm.speeds[-1] == (50.0, 20.0)


def test_a_pose_from_the_logger_thread_is_published_by_the_loop() -> None:
    with neck() as rig:
        logger = threading.Thread(target=rig.arm.emit_pose, name="fake-logger")
        logger.start()
        logger.join(5.0)
        assert not rig.poses(), "the logger's thread hands the pose over; it publishes nothing"
        rig.runtime.run_pending()
        (thread, pose), *_ = [(t, m) for t, m in rig.sent if isinstance(m, NeckPoseMsg)]
        assert thread == threading.current_thread().name, "published on the loop"
        assert pose.xyz_mm == list(HOME_XYZ) and pose.fault == ""


def test_a_quiet_logger_is_covered_by_polling_the_pose() -> None:
    with neck(commander=False) as rig:
        rig.tick()
        poses = rig.poses()
        assert len(poses) == 1 and "commander" in poses[0].fault


def test_the_neck_says_where_its_pose_comes_from(caplog, monkeypatch) -> None:
    """The logger's pose source in the neck's health, and one log line each time it changes."""
    with neck() as rig:
        real_stats = rig.arm.stats
        source = {"now": "joints"}
        monkeypatch.setattr(
            rig.arm, "stats", lambda: dataclasses.replace(real_stats(), pose_source=source["now"])
        )
        with caplog.at_level(logging.INFO, logger="bellabot.fake"):
            rig.tick()
            rig.tick()
            assert rig.runtime.counters.extra["pose_source"] == "joints"
            source["now"] = "cartesian"
            rig.tick()
        said = [r.getMessage() for r in caplog.records if "pose from" in r.getMessage()]
        assert len(said) == 2 and "forward kinematics" in said[0] and "cartesian" in said[1]
        assert rig.runtime.counters.extra["pose_source"] == "cartesian"
