"""The neck's motion thread against a controller that misbehaves: it never dies, a link lost
mid-move stops the queue and puts the neck in FAULT until the controller answers again, and no
step runs without a commander."""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np
import pytest
from fake_rig import FakeRuntime
from support import wait_until

from bellabot.common.devices.abb.driver import AbbConnectionError
from bellabot.common.wire.codec import Message
from bellabot.common.wire.messages import NeckCmdMsg, NeckCommand, NeckPoseMsg, NeckReplyMsg
from bellabot.services.neck.service import NeckConfig, NeckService

HOME = (330.0, 0.0, 280.0)
QUAT = (0.0, 0.0, 1.0, 0.0)


class FakeArm:
    """An open_abb controller in memory; `failures` are raised by the next moves, in order."""

    def __init__(self) -> None:
        self.xyz = np.array(HOME)
        self.failures: list[Exception] = []
        self.moves = 0
        self.reachable = True
        self.lock = threading.Lock()

    def move_linear(self, xyz_mm: Sequence[float], quat: Sequence[float]) -> None:
        with self.lock:
            if self.failures:
                raise self.failures.pop(0)
            self.moves += 1
            self.xyz = np.asarray(xyz_mm, dtype=float)

    def get_cartesian(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.reachable:
            raise AbbConnectionError("no route to the controller")
        return self.xyz.copy(), np.array(QUAT)

    def set_speed(self, tcp_mm_s: float, ori_deg_s: float) -> None:
        pass

    def close(self) -> None:
        pass


class Neck:
    def __init__(self) -> None:
        self.sent: list[Message] = []
        self.runtime = FakeRuntime(lambda key, message: self.sent.append(message))
        self.arm = FakeArm()
        # Nothing listens on this logger port: the service polls the pose instead.
        self.service = NeckService(self.runtime, NeckConfig(logger_port=9), self.arm)

    def replies(self) -> dict[int, NeckReplyMsg]:
        return {m.request_id: m for m in list(self.sent) if isinstance(m, NeckReplyMsg)}

    def move(self, request_id: int, dx: float = 10.0) -> NeckReplyMsg:
        target = np.array(HOME) + np.array([dx, 0.0, 0.0])
        self.service.on_command(
            NeckCmdMsg(
                request_id=request_id,
                command=NeckCommand.MOVE,
                xyz_mm=target.tolist(),
                quat=list(QUAT),
            )
        )
        assert wait_until(lambda: request_id in self.replies(), 5.0), f"no reply to {request_id}"
        return self.replies()[request_id]

    def fault(self) -> str:
        poses = [m for m in list(self.sent) if isinstance(m, NeckPoseMsg)]
        return poses[-1].fault if poses else ""


@contextmanager
def neck(commander: bool = True) -> Iterator[Neck]:
    rig = Neck()
    if commander:
        rig.service.on_commander("bellabot/fake/alive/orchestrator/test", True)
    rig.service.motion.start()
    try:
        yield rig
    finally:
        rig.service.shutdown()


def test_no_step_without_a_commander() -> None:
    with neck(commander=False) as rig:
        reply = rig.move(1)
        assert not reply.ok and "commander" in reply.error
        assert rig.arm.moves == 0
        rig.service.on_commander("bellabot/fake/alive/orchestrator/test", True)
        assert rig.move(2).ok


@pytest.mark.parametrize("error", [RuntimeError("a bug"), ZeroDivisionError("float division")])
def test_an_unexpected_error_never_kills_the_motion_thread(error: Exception) -> None:
    with neck() as rig:
        rig.arm.failures.append(error)
        broken = rig.move(1)
        assert not broken.ok and "FAULT" in broken.error
        assert rig.service.motion.is_alive()
        rig.service.tick()
        assert rig.service.fault == "", "the controller answers: the fault clears"
        assert rig.move(2).ok


def test_a_link_lost_mid_move_stops_the_queue_and_faults_until_the_controller_answers() -> None:
    with neck() as rig:
        rig.arm.failures.append(AbbConnectionError("connection lost during 01"))
        rig.arm.reachable = False
        lost = rig.move(1)
        assert not lost.ok and "controller link lost" in lost.error
        assert "controller link lost" in rig.service.fault
        refused = rig.move(2)
        assert (not refused.ok and "FAULT" in refused.error) or "controller link" in refused.error
        rig.service.tick()
        assert rig.service.fault, "the controller is still unreachable"
        rig.arm.reachable = True
        rig.service.tick()
        assert rig.service.fault == "" and rig.fault() == ""
        assert rig.move(3).ok


def test_a_queue_flood_is_refused_not_kept() -> None:
    with neck() as rig:
        blocker = threading.Event()
        rig.arm.move_linear = lambda xyz, quat: blocker.wait(5.0)  # type: ignore[method-assign]
        for request_id in range(1, 40):
            rig.service.on_command(
                NeckCmdMsg(
                    request_id=request_id,
                    command=NeckCommand.MOVE,
                    xyz_mm=list(HOME),
                    quat=list(QUAT),
                )
            )
        busy = [r for r in rig.replies().values() if not r.ok and "busy" in r.error]
        assert len(busy) >= 39 - 1 - 8, len(busy)
        blocker.set()
