"""The recoil backs the head off from where the contact happened, not from where the explore
stopped: the head runs on for the time the contact takes to be detected and the stop to reach
the arm, and the one world (and every offline figure) orients from the recoiled pose, the
recoil behind the contact (bellabot.common.science.world)."""

from __future__ import annotations

import numpy as np
from fake_rig import START_QUAT, START_XYZ, FakeRig, running
from support import wait_until

from bellabot.common.science.orient import forward_axis
from bellabot.common.wire.messages import (
    NeckCmdMsg,
    NeckCommand,
    OrchestratorCommand,
    OrchestratorCtlMsg,
)

RUN_ON_MM = 6.0  # how far past the contact the head is when the explore has stopped


class RunningOnRig(FakeRig):
    """A rig whose head, exploring, is still at the start pose at the contact and has run on
    RUN_ON_MM along its axis by the time it stops."""

    def on_neck(self, command: NeckCmdMsg) -> None:
        if command.command is NeckCommand.STOP and self.exploring is not None:
            xyz, quat = self.pose
            self.pose = (xyz + RUN_ON_MM * forward_axis(quat), quat)
        super().on_neck(command)


def test_the_recoil_backs_off_from_the_contact_pose_not_the_stopped_one() -> None:
    rig = RunningOnRig()
    with running(rig):
        reply = rig.orchestrator.on_ctl(
            OrchestratorCtlMsg(command=OrchestratorCommand.START, contacts=1)
        )
        assert reply.ok, reply.message
        assert wait_until(lambda: rig.phase() == "done", 20.0), rig.phase()
    commands = [s.message for s in rig.of(NeckCmdMsg)]
    stop = next(i for i, c in enumerate(commands) if c.command is NeckCommand.STOP)
    recoil = next(c for c in commands[stop:] if c.command is NeckCommand.MOVE)
    recoil_mm = rig.orchestrator.config.recoil_mm
    contact_xyz = np.array(START_XYZ)
    expected = contact_xyz - recoil_mm * forward_axis(np.array(START_QUAT))
    assert np.allclose(recoil.xyz_mm, expected, atol=1e-6), (recoil.xyz_mm, expected)
