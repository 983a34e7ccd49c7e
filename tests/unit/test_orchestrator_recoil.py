"""The recoil backs the head off from where the contact happened, not from where the explore
stopped: the head runs on for the time the contact takes to be detected and the stop to reach
the arm, and the one world (and every offline figure) orients from the recoiled pose, the
recoil behind the contact (bellabot.common.science.world)."""

from __future__ import annotations

import numpy as np
import pytest
from fake_rig import START_QUAT, START_XYZ, FakeRig, running
from support import wait_until

from bellabot.common.science.orient import forward_axis
from bellabot.common.wire.messages import (
    NeckCmdMsg,
    NeckCommand,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    TrialMsg,
)

RUN_ON_MM = 6.0  # how far past the contact the head is when the explore has stopped


class RunningOnRig(FakeRig):
    """A rig whose head, exploring, is still at the start pose at the contact and has run on
    RUN_ON_MM along its axis by the time it stops."""

    def __init__(self) -> None:
        super().__init__()
        self.explore_step_mm = 0.0  # the contact comes before the head has moved

    def on_neck(self, command: NeckCmdMsg) -> None:
        if command.command is NeckCommand.STOP and self.exploring is not None:
            xyz, quat = self.pose
            self.pose = (xyz + RUN_ON_MM * forward_axis(quat), quat)
        super().on_neck(command)


def one_trial() -> RunningOnRig:
    """A run of one contact on the rig whose head runs on, to its end."""
    rig = RunningOnRig()
    with running(rig):
        reply = rig.orchestrator.on_ctl(
            OrchestratorCtlMsg(command=OrchestratorCommand.START, contacts=1)
        )
        assert reply.ok, reply.message
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    return rig


def test_the_recoil_backs_off_from_the_contact_pose_not_the_stopped_one() -> None:
    rig = one_trial()
    commands = [s.message for s in rig.of(NeckCmdMsg)]
    stop = next(i for i, c in enumerate(commands) if c.command is NeckCommand.STOP)
    recoil = next(c for c in commands[stop:] if c.command is NeckCommand.MOVE)
    recoil_mm = rig.orchestrator.config.recoil_mm
    contact_xyz = np.array(START_XYZ)
    expected = contact_xyz - recoil_mm * forward_axis(np.array(START_QUAT))
    assert np.allclose(recoil.xyz_mm, expected, atol=1e-6), (recoil.xyz_mm, expected)


def test_each_trial_records_the_time_its_motions_physically_need_per_phase() -> None:
    """A trial's record splits each phase's time: `motion_s` is what the arm needs for the
    phase's moves at the commanded speeds (distance / speed or rotation / speed, whichever is
    longer), and for the explore the advance until the contact; the rest of `phase_s` is
    software (messages, detection, capture, learning). The bench's cycle figure reads it."""
    rig = one_trial()
    record = next(s.message for s in rig.sent if isinstance(s.message, TrialMsg) and s.message.ok)
    config = rig.orchestrator.config
    recoil_mm = config.recoil_mm + RUN_ON_MM  # from where it stopped to behind the contact
    assert record.motion_s["recoil"] == pytest.approx(recoil_mm / config.move_speed_mm_s)
    assert record.motion_s["reset"] > 0.0
    assert 0.0 < record.motion_s["explore"] <= record.phase_s["explore"]
    assert set(record.motion_s) <= set(record.phase_s)


def test_the_capture_needs_the_time_until_the_cameras_frame_after_the_orient() -> None:
    """A camera's frame comes on its own clock: the time from the orient's end to the frame the
    camera answered with (the settle and the wait for its next frame) is the hardware's, not
    software's; decoding, detection and the learner's update after it are software."""
    rig = one_trial()
    record = next(s.message for s in rig.sent if isinstance(s.message, TrialMsg) and s.message.ok)
    assert rig.frame_wait_s <= record.motion_s["capture"] <= record.phase_s["capture"]
