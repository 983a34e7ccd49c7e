"""The recoil backs the head off from where the contact happened, not from where the explore
stopped: the head runs on for the time the contact takes to be detected and the stop to reach
the arm, and the one world (and every offline figure) orients from the recoiled pose, the
recoil behind the contact (bellabot.common.science.world)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from fake_rig import START_QUAT, START_XYZ, FakeRig, running
from support import wait_until

from bellabot.common.science.orient import forward_axis, pose_between
from bellabot.common.wire.messages import (
    Message,
    NeckCmdMsg,
    NeckCommand,
    NeckPoseMsg,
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


class MovesOnceRig(FakeRig):
    """A rig whose head, exploring, moves ADVANCE_MM at once (its pose streamed before the
    contact can come, whatever order a loaded machine fires the fake's timers in), then stands
    still (its pose still streamed) until the contact, which comes long after."""

    def __init__(self) -> None:
        super().__init__()
        self.explore_step_mm = 0.0

    def on_neck(self, command: NeckCmdMsg) -> None:
        if command.command is NeckCommand.EXPLORE:
            xyz, quat = self.pose
            self.pose = (xyz + ADVANCE_MM * forward_axis(quat), quat)
            self.publish_pose()
        super().on_neck(command)


class StreamedRig(FakeRig):
    """A rig that keeps every pose it streams, with its time, and whose head takes one more
    step right after the contact's onset (streamed as the logger would)."""

    def __init__(self) -> None:
        super().__init__()
        self.streamed: list[tuple[int, np.ndarray, np.ndarray]] = []

    def answer(self, handler: Callable[..., None], message: Message) -> None:
        if isinstance(message, NeckPoseMsg):
            self.streamed.append((message.t_ns, np.array(message.xyz_mm), np.array(message.quat)))
        super().answer(handler, message)

    def touch(self, explore: NeckCmdMsg) -> None:
        super().touch(explore)
        if self.exploring == explore.request_id:
            self.advance(explore.request_id)


ADVANCE_MM = 0.6


def one_trial(rig: FakeRig | None = None) -> FakeRig:
    """A run of one contact on the rig (by default one whose head runs on), to its end."""
    rig = rig or RunningOnRig()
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
    longer), and for the explore its way to the contact at its speed; the rest of `phase_s` is
    software (messages, detection, capture, learning). The bench's cycle figure reads it."""
    rig = one_trial()
    record = next(s.message for s in rig.sent if isinstance(s.message, TrialMsg) and s.message.ok)
    config = rig.orchestrator.config
    recoil_mm = config.recoil_mm + RUN_ON_MM  # from where it stopped to behind the contact
    assert record.motion_s["recoil"] == pytest.approx(recoil_mm / config.move_speed_mm_s)
    assert record.motion_s["reset"] > 0.0
    assert record.motion_s["explore"] == pytest.approx(0.0), "the head met it where it stood"
    assert set(record.motion_s) <= set(record.phase_s)


def test_the_explore_needs_its_way_to_the_contact_at_its_speed_not_the_time_it_took() -> None:
    """The head went ADVANCE_MM, then stood (a start and pauses between steps are the
    software's); the contact came much later: the explore physically needed the advance at the
    explore's speed, and the rest of the phase is software."""
    rig = one_trial(MovesOnceRig())
    record = next(s.message for s in rig.sent if isinstance(s.message, TrialMsg) and s.message.ok)
    config = rig.orchestrator.config
    needed_s = ADVANCE_MM / config.explore_speed_mm_s
    assert record.motion_s["explore"] == pytest.approx(needed_s, rel=1e-3)
    assert record.phase_s["explore"] > rig.contact_after_s > 2 * needed_s


def test_the_contact_pose_lies_between_the_streamed_poses_around_its_onset() -> None:
    """The logger streams a pose every few ms while the head advances: the contact's pose is
    the one between the last before the onset and the first after it, at the onset's time."""
    rig = one_trial(StreamedRig())
    record = next(s.message for s in rig.sent if isinstance(s.message, TrialMsg) and s.message.ok)
    onset = record.onset_t_ns
    before = [p for p in rig.streamed if p[0] <= onset][-1]
    after = next(p for p in rig.streamed if p[0] > onset)
    assert not np.allclose(before[1], after[1]), "the head moved across the onset"
    assert np.allclose(before[2], after[2]), "an explore does not turn"
    fraction = (onset - before[0]) / (after[0] - before[0])
    contact_xyz, contact_quat = before[1] + fraction * (after[1] - before[1]), before[2]
    commands = [s.message for s in rig.of(NeckCmdMsg)]
    stop = next(i for i, c in enumerate(commands) if c.command is NeckCommand.STOP)
    recoil = next(c for c in commands[stop:] if c.command is NeckCommand.MOVE)
    expected = contact_xyz - rig.orchestrator.config.recoil_mm * forward_axis(contact_quat)
    assert np.allclose(recoil.xyz_mm, expected, atol=1e-6), (recoil.xyz_mm, expected)


def test_the_capture_needs_the_time_until_the_cameras_frame_after_the_orient() -> None:
    """A camera's frame comes on its own clock: the time from the orient's end to the frame the
    camera answered with (the settle and the wait for its next frame) is the hardware's, not
    software's; decoding, detection and the learner's update after it are software."""
    rig = one_trial()
    record = next(s.message for s in rig.sent if isinstance(s.message, TrialMsg) and s.message.ok)
    assert rig.frame_wait_s <= record.motion_s["capture"] <= record.phase_s["capture"]


def test_a_pose_between_two_goes_the_fraction_of_the_way_and_of_the_turn() -> None:
    quarter_turn = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]  # 90° about z
    before = (1_000, np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    after = (5_000, np.array([4.0, -8.0, 2.0]), np.array(quarter_turn))
    xyz, quat = pose_between(before, after, 2_000)
    assert np.allclose(xyz, [1.0, -2.0, 0.5])
    eighth_of_a_half = np.pi / 16  # a quarter of the 90° turn, halved in the quaternion
    assert np.allclose(quat, [np.cos(eighth_of_a_half), 0.0, 0.0, np.sin(eighth_of_a_half)])
    assert np.allclose(pose_between(before, after, 9_000)[0], after[1]), "never past the last"
