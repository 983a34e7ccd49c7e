"""The neck service against a fake controller, the test being its loop: no step without a
commander, each step of an explore decided on the loop (a STOP or the commander's loss ends it
after its step, the workspace is checked at every one), a link lost mid-move stops the queue and
faults until the controller answers again, the worker never dies, a flood is refused, and poses
from the logger's thread are published by the loop."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from fake_rig import recording_runtime, shut_down_after

from bellabot.common.devices.abb.fake import HOME_QUAT, HOME_XYZ, FakeNeck
from bellabot.common.wire.messages import NeckCmdMsg, NeckCommand, NeckPoseMsg, NeckReplyMsg
from bellabot.services.neck.service import MAX_QUEUED_MOVES, NeckConfig, NeckService

COMMANDER = "bellabot/fake/alive/orchestrator/test"
STEP_MM = 2.0


class Neck:
    def __init__(self, **config: Any) -> None:
        self.sent: list[tuple[str, Any]] = []
        self.runtime = recording_runtime(self.sent)
        self.arm = FakeNeck()
        config = {"explore_step_mm": STEP_MM, "move_timeout_s": 5.0} | config
        self.service = NeckService(self.runtime, NeckConfig(**config), self.arm.device())

    def replies(self) -> dict[int, NeckReplyMsg]:
        return {m.request_id: m for _, m in list(self.sent) if isinstance(m, NeckReplyMsg)}

    def poses(self) -> list[NeckPoseMsg]:
        return [m for _, m in list(self.sent) if isinstance(m, NeckPoseMsg)]

    def send(self, request_id: int, command: NeckCommand = NeckCommand.MOVE, **fields: Any) -> None:
        if command is NeckCommand.MOVE:
            fields = {"xyz_mm": list(HOME_XYZ), "quat": list(HOME_QUAT)} | fields
        self.service.on_command(NeckCmdMsg(request_id=request_id, command=command, **fields))

    def answer(self, request_id: int) -> NeckReplyMsg:
        assert self.runtime.run_until(lambda: request_id in self.replies()), request_id
        return self.replies()[request_id]

    def move(self, request_id: int, dx: float = 10.0) -> NeckReplyMsg:
        target = np.array(HOME_XYZ) + np.array([dx, 0.0, 0.0])
        self.send(request_id, xyz_mm=target.tolist())
        return self.answer(request_id)

    def tick(self) -> None:
        self.service.tick()
        assert self.runtime.run_until(lambda: self.service.idle)

    def fault(self) -> str:
        poses = self.poses()
        return poses[-1].fault if poses else ""


@contextmanager
def neck(commander: bool = True, **config: Any) -> Iterator[Neck]:
    rig = Neck(**config)
    if commander:
        rig.service.on_commander(COMMANDER, True)
    with shut_down_after(rig.service, rig.arm):
        yield rig


def test_no_step_without_a_commander() -> None:
    with neck(commander=False) as rig:
        reply = rig.move(1)
        assert not reply.ok and "commander" in reply.error
        assert rig.arm.moves == 0
        rig.service.on_commander(COMMANDER, True)
        assert rig.move(2).ok and rig.arm.moves == 1


@pytest.mark.parametrize("error", [RuntimeError("a bug"), ZeroDivisionError("float division")])
def test_an_unexpected_error_never_kills_the_motion_thread(error: Exception) -> None:
    with neck() as rig:
        rig.arm.failures.append(error)
        broken = rig.move(1)
        assert not broken.ok and "FAULT" in broken.error
        assert type(error).__name__ in rig.service.fault
        rig.tick()
        assert rig.service.fault == "", "the controller answers: the fault clears"
        assert rig.move(2).ok, "the worker took the next job"


def test_a_link_lost_mid_move_stops_the_queue_and_faults_until_the_controller_answers() -> None:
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
        rig.arm.reachable = True
        rig.tick()
        assert rig.service.fault == "" and rig.fault() == ""
        assert rig.move(4).ok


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
        rig.service.on_commander(COMMANDER, False)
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
