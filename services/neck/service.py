"""The neck service: ABB IRB120 moves over the open_abb link, pose state, workspace limits.

One loop owns the neck's state (the commanders present, the fault, the pose, the moves waiting
and the one under way) and decides every step. The controller's blocking calls run on a
`Worker`, one job at a time (a MoveL returns only when the arm has stopped), and each job's
outcome comes back to the loop. A move is one job; an explore is a sequence of one-step jobs
along the head's forward axis, and after each step the loop decides whether there is another:
not if a STOP came, the commander is gone or the neck is in FAULT. Poses from the controller's
logger stream (on the logger's thread) are posted to the loop, which publishes them; while the
logger is quiet the loop polls the pose, as a job too.

Every step is a gate that stays shut unless all of these hold now: the emergency stop is not
latched, the commander holding the run (the orchestrator whose token came first; its session is
in its token and in every command) is present and was heard within `commander_silence_s`, the
target lies inside the workspace box, the head is turned no further than `max_tilt_deg` from its
home orientation, and the neck is not in FAULT. Commands from any other sender are refused and
counted. A lost controller link or any unexpected error in a job stops the arm's queue, puts the
neck in FAULT (published on its pose) and answers the command with the error; the worker goes
on, and the fault stays until a run starts (the orchestrator's `ack`) or the operator's `bellabot
ctl neck ack`, taken only while the controller answers.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from bellabot.common.devices.abb import device as abb_device
from bellabot.common.devices.abb.config import AbbConfig, EmulatedController, with_arm
from bellabot.common.devices.abb.driver import (
    AbbConnectionError,
    AbbError,
    AbbRefused,
    NeckDevice,
)
from bellabot.common.devices.abb.logger_versions import NECK_POSE_HZ
from bellabot.common.devices.abb.pose_source import PoseSource
from bellabot.common.devices.config import old_fields_validator
from bellabot.common.estop import EstopLatch
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.runtime.worker import Worker
from bellabot.common.science.orient import forward_axis
from bellabot.common.science.transforms import quat_angle_deg, unit_quat
from bellabot.common.wire import topics
from bellabot.common.wire.commands import RunHolder
from bellabot.common.wire.messages import (
    CtlReplyMsg,
    EstopMsg,
    NeckCmdMsg,
    NeckCommand,
    NeckCtlCommand,
    NeckCtlMsg,
    NeckPoseMsg,
    NeckReplyMsg,
    Quat,
    Seq,
)

# Moves waiting for the arm; more are refused (a flood cannot queue motion for later).
MAX_QUEUED_MOVES = 8
REQUEST_ID: TypeAdapter[int] = TypeAdapter(Seq)


class Workspace(BaseModel):
    """Safety: the box (robot base frame, mm) the head's camera centre must stay inside."""

    model_config = ConfigDict(extra="forbid")

    x_mm: tuple[float, float] = (150.0, 560.0)
    y_mm: tuple[float, float] = (-350.0, 350.0)
    z_mm: tuple[float, float] = (80.0, 650.0)
    # The head's orientation at the rig's start pose (robot base frame, q0 qx qy qz).
    home_quat: Quat = [0.0, 0.0, 1.0, 0.0]
    # Safety: the furthest the head may turn from home_quat (deg). Orients need up to about 66°
    # (atan(r/D) of the outer whiskers' extreme estimates, morphed maps included); beyond this
    # the head would face away from the whisker field.
    max_tilt_deg: float = Field(default=70.0, gt=0, le=120)

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        for name in ("x_mm", "y_mm", "z_mm"):
            low, high = getattr(self, name)
            if low >= high:
                raise ValueError(f"{name}: lower bound must be below upper bound")
        return self

    def violation(self, xyz: np.ndarray, quat: np.ndarray) -> str | None:
        """Why the pose is not allowed (position and orientation), or None."""
        for axis, (low, high), value in zip(
            "xyz", (self.x_mm, self.y_mm, self.z_mm), xyz, strict=True
        ):
            if not low <= value <= high:
                return f"outside workspace: {axis} = {value:.1f} mm outside [{low:.0f}, {high:.0f}]"
        tilt = quat_angle_deg(self.home_quat, quat)
        if tilt > self.max_tilt_deg:
            return (
                f"head turned {tilt:.0f}° from its home orientation, beyond "
                f"max_tilt_deg = {self.max_tilt_deg:.0f}°"
            )
        return None


class NeckConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # The ABB controller, by type: rapid (a controller running open_abb's SERVER.mod on port
    # and LOGGER.mod on logger_port), emulated (`bellabot sim`'s) or fake (in memory). Older
    # configs' host, port and logger_port still load, read into it.
    arm: AbbConfig = EmulatedController()
    workspace: Workspace = Workspace()
    # Safety: requested speeds are clamped to these (mm/s, deg/s).
    max_speed_mm_s: float = Field(default=250.0, gt=0, le=1000)
    max_ori_speed_deg_s: float = Field(default=200.0, gt=0, le=500)
    # An explore advances in steps of this length, checking for a stop between steps.
    explore_step_mm: float = Field(default=2.0, gt=0, le=50)
    # Give up on a move that has not finished in this time (s).
    move_timeout_s: float = Field(default=30.0, gt=0, le=600)
    # Pose state is published at least this often (Hz), from the logger or by polling.
    pose_hz: float = Field(default=NECK_POSE_HZ, ge=1, le=500)
    # Safety: no step while the commander holding the run has not been heard (its heartbeat)
    # for this long (s): a frozen or cut-off orchestrator leaves the arm still.
    commander_silence_s: float = Field(default=0.5, gt=0, le=1.0)
    # Safety: the emergency stop's latch is kept in this file, so a restart comes up latched;
    # None: in memory only.
    estop_file: Path | None = None

    _old_arm_fields = old_fields_validator(with_arm, "neck")


Pose = tuple[np.ndarray, np.ndarray]
NO_POSE: Pose = (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))


@dataclass
class Motion:
    """A command waiting or under way: a move (one step) or an explore (one step per job)."""

    command: NeckCmdMsg
    # A STOP, the commander's loss or a fault: an explore ends after its current step.
    stopped: bool = False
    # An explore's start pose, once the controller has said it.
    start: Pose | None = None
    travelled_mm: float = 0.0

    @property
    def explore(self) -> bool:
        return self.command.command is NeckCommand.EXPLORE


class NeckService:
    def __init__(
        self,
        runtime: ServiceRuntime,
        config: NeckConfig,
        device: NeckDevice,
        commander: RunHolder | None = None,
    ) -> None:
        """`commander`: the run's holder the runtime follows (run() passes the runtime's;
        a test its own)."""
        self.runtime = runtime
        self.config = config
        self.commander = commander or RunHolder(config.commander_silence_s)
        self.arm = device.arm
        self.replies = runtime.publisher(topics.NECK_REPLY)
        self.poses = runtime.publisher(topics.NECK_POSE)
        # Runs the one job the loop has decided on; the moves waiting are the loop's.
        self.worker = Worker(runtime, "neck-motion", limit=1)
        self.waiting: deque[Motion] = deque()
        self.active: Motion | None = None
        self.busy = False  # a job is on the worker
        self.moving = False  # ... and it moves the arm
        # Why the neck refuses to move until a run starts or the operator acknowledges it ("" if
        # it would), and whether the controller has answered since.
        self.fault = ""
        self.controller_answers = True
        self.estop = EstopLatch(config.estop_file, runtime.log)
        self.pose: Pose | None = None
        self.pose_seq = 0
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self.last_pose_publish = 0.0
        self.pose_stream = device.stream_poses(self.on_logged_pose)
        self.pose_source = ""

    @property
    def idle(self) -> bool:
        """No job on the worker, no command under way or waiting."""
        return not self.busy and self.active is None and not self.waiting

    # ------------------------------------------------------------ the logger's thread

    def on_logged_pose(self, xyz: np.ndarray, quat: np.ndarray, t_ns: int) -> None:
        """The pose as it was at t_ns (monotonic), handed to the loop."""
        pose = (np.asarray(xyz, dtype=float), np.asarray(quat, dtype=float))
        self.runtime.post(self.logged_pose, pose, t_ns)

    # ------------------------------------------------------------ the loop

    def logged_pose(self, pose: Pose, t_ns: int) -> None:
        self.pose = pose
        self.publish_pose(t_ns + self.wall_offset_ns)

    def publish_pose(self, t_ns: int | None = None) -> None:
        if self.pose is None:
            return
        xyz, quat = self.pose
        self.pose_seq += 1
        self.last_pose_publish = time.monotonic()
        self.poses.put(
            NeckPoseMsg(
                seq=self.pose_seq,
                t_ns=t_ns if t_ns is not None else time.time_ns(),
                xyz_mm=xyz.tolist(),
                quat=unit_quat(quat).tolist(),
                moving=self.moving,
                fault=self.refusal()[:200],
                estop=self.estop.engaged,
            )
        )

    def refusal(self) -> str:
        """Why the neck would refuse a move now ("" if it would move)."""
        return self.estop.why or self.fault or self.commander.unmet(time.monotonic())

    def on_commander(self) -> None:
        """Safety: no controller, no motion. When the holder of the run goes, an explore ends
        after its current step and waiting moves are dropped; open_abb has no way to cut a
        single MoveL short, so a move under way finishes (bounded by the workspace and the
        speed clamp). Every later step is refused until a holder is back and heard."""
        if self.commander.holder is None:
            self.halt()
            self.runtime.log.warning("neck: no orchestrator holds the run; motion stopped")

    def on_estop(self, command: EstopMsg) -> None:
        """The emergency stop: engaged, the arm stops (an explore after its step, waiting moves
        dropped) and nothing moves until a release; a release moves nothing by itself."""
        if not self.estop.apply(command):
            return
        if self.estop.engaged:
            self.halt()
            self.runtime.log.warning("neck: %s: motion stopped", self.estop.why)
        else:
            self.runtime.log.warning("neck: estop released by %s", command.sender)
        self.publish_pose()

    def halt(self) -> None:
        """End any explore after its step and drop what waits (each drop answered)."""
        if self.active is not None:
            self.active.stopped = True
        while self.waiting:
            dropped = self.waiting.popleft()
            self.reply(dropped.command, ok=False, error="dropped: the neck stopped")

    def on_command(self, command: NeckCmdMsg) -> None:
        if command.command is NeckCommand.STOP:
            for motion in (self.active, *self.waiting):
                if motion is not None:
                    motion.stopped = True  # explores that came before the STOP
            return
        if command.command is NeckCommand.ACK:
            refused = self.acknowledge(command.sender)
            self.reply(command, ok=not refused, error=refused)
            return
        if len(self.waiting) >= MAX_QUEUED_MOVES:
            self.reply(command, ok=False, error=f"busy: {MAX_QUEUED_MOVES} moves already queued")
            return
        self.waiting.append(Motion(command))
        self.advance()

    def acknowledge(self, by: str) -> str:
        """Clear a latched fault if the controller answers now; "" if the neck may move again
        (as far as faults go), else why not."""
        if not self.fault:
            return ""
        if not self.controller_answers:
            return f"the controller does not answer yet: FAULT kept ({self.fault})"
        self.runtime.log.warning("neck: FAULT acknowledged by %s: %s", by, self.fault)
        self.fault = ""
        self.publish_pose()
        return ""

    def on_ctl(self, request: NeckCtlMsg) -> CtlReplyMsg:
        if request.command is NeckCtlCommand.ACK:
            refused = self.acknowledge(request.sender)
            if refused:
                return CtlReplyMsg(ok=False, message=refused)
        refusal = self.refusal()
        return CtlReplyMsg(
            ok=True, message=f"neck refuses to move: {refusal}" if refusal else "neck ready"
        )

    def on_malformed(self, fields: dict[str, Any]) -> None:
        """A command that failed validation but whose request id and sender can be read: its
        sender, if it holds the run, hears at once that it was refused (instead of waiting out
        its timeout)."""
        sender = fields.get("sender")
        try:
            request_id = REQUEST_ID.validate_python(fields.get("request_id"))
        except ValidationError:
            return
        if not isinstance(sender, str) or self.commander.refusal(sender) is not None:
            return
        command = next((c for c in NeckCommand if c.value == fields.get("command")), None)
        self.answer(request_id, command, ok=False, error="refused: the command is malformed")

    def reply(self, command: NeckCmdMsg, ok: bool, error: str = "") -> None:
        """Answer with the pose the motion left (the controller's word after the last step)."""
        self.answer(command.request_id, command.command, ok, error)

    def answer(
        self, request_id: int, command: NeckCommand | None, ok: bool, error: str = ""
    ) -> None:
        xyz, quat = self.pose or NO_POSE
        self.replies.put(
            NeckReplyMsg(
                request_id=request_id,
                command=command,
                ok=ok,
                error=error,
                xyz_mm=xyz.tolist(),
                quat=unit_quat(quat).tolist(),
                finished_t_ns=time.time_ns(),
            )
        )
        if not ok:
            self.runtime.log.warning("neck: %s %d refused: %s", command, request_id, error)

    def advance(self) -> None:
        """Decide the worker's next job (the next step of the motion under way, or the first
        of the next waiting command), answering every motion that ends here."""
        while not self.busy and (self.active is not None or self.waiting):
            if self.active is None:
                self.active = self.waiting.popleft()
            motion = self.active
            if motion.explore and motion.start is None and not motion.stopped:
                speed = self.speed(motion.command)
                self.submit(
                    lambda speed=speed: self.started(speed),
                    lambda outcome, motion=motion: self.explore_started(motion, outcome),
                )
                return
            step = self.next_step(motion)
            if step is None:
                self.finish(motion, ok=True)
                continue
            target, travelled_mm = step
            problem = self.refusal() or self.config.workspace.violation(*target)
            if problem:
                self.finish(motion, ok=False, error=problem)
                continue
            speed = None if motion.explore else self.speed(motion.command)
            self.submit(
                lambda target=target, speed=speed: self.moved(target, speed),
                lambda outcome, motion=motion, target=target, mm=travelled_mm: self.stepped(
                    motion, target, mm, outcome
                ),
                moving=True,
            )

    def next_step(self, motion: Motion) -> tuple[Pose, float] | None:
        """The motion's next target and the distance travelled once there; None when done."""
        command = motion.command
        if not motion.explore:
            return (np.array(command.xyz_mm), unit_quat(command.quat)), 0.0
        if motion.stopped or motion.start is None or motion.travelled_mm >= command.distance_mm:
            return None
        start, quat = motion.start
        travelled_mm = min(command.distance_mm, motion.travelled_mm + self.config.explore_step_mm)
        return (start + travelled_mm * forward_axis(quat), quat), travelled_mm

    def speed(self, command: NeckCmdMsg) -> tuple[float, float]:
        """Safety: the command's speeds, clamped to the configured maxima."""
        return (
            min(command.speed_mm_s, self.config.max_speed_mm_s),
            min(command.ori_speed_deg_s, self.config.max_ori_speed_deg_s),
        )

    def submit(
        self, job: Callable[[], Any], done: Callable[[Any], None], moving: bool = False
    ) -> None:
        """Run job on the worker; done(outcome) on the loop, then the next decision."""

        def logged() -> Any:
            """The job; an error that is not the controller's is logged where it happens, with
            its traceback (the loop sees only the exception)."""
            try:
                return job()
            except AbbError:
                raise
            except Exception:
                self.runtime.limited.exception("job", "neck: a controller job failed unexpectedly")
                raise

        def finished(outcome: Any) -> None:
            self.busy = self.moving = False
            done(outcome)
            self.advance()

        self.busy, self.moving = True, moving
        accepted = self.worker.submit(logged, finished)
        assert accepted, "one job at a time: the worker's queue cannot be full"

    def explore_started(self, motion: Motion, outcome: Pose | Exception) -> None:
        if isinstance(outcome, Exception):
            self.failed(motion, outcome)
            return
        self.pose = motion.start = outcome

    def stepped(
        self, motion: Motion, target: Pose, travelled_mm: float, outcome: Exception | None
    ) -> None:
        """A step's MoveL answered: at the stop point the driver keeps (a fine zone), the
        controller answers once the arm is in position, so the target is the pose it left."""
        if isinstance(outcome, Exception):
            self.failed(motion, outcome)
            return
        self.pose = target
        if motion.explore:
            motion.travelled_mm = travelled_mm
        else:
            self.finish(motion, ok=True)

    def failed(self, motion: Motion, error: Exception) -> None:
        """A job's error: a refusal is answered; anything else stops the neck in FAULT."""
        if isinstance(error, AbbRefused):
            self.finish(motion, ok=False, error=error.reason or str(error))
            return
        if isinstance(error, AbbConnectionError):
            self.stop_in_fault(f"controller link lost: {error}")
        else:
            self.stop_in_fault(f"{type(error).__name__}: {error}")
        self.finish(motion, ok=False, error=f"FAULT: {self.fault}")

    def finish(self, motion: Motion, ok: bool, error: str = "") -> None:
        self.active = None
        self.reply(motion.command, ok, error)

    def stop_in_fault(self, reason: str) -> None:
        self.fault = reason
        self.controller_answers = False
        self.halt()
        self.runtime.log.error("neck: FAULT, motion stopped: %s", reason)

    def tick(self) -> None:
        """Poll the pose when the logger is quiet (before it connects, or with no logger), and
        in FAULT, to know whether the controller answers; stop what moves once the commander
        is no longer heard."""
        stats = self.pose_stream.stats()
        self.runtime.counters.extra.update(
            logger_poses=stats.poses,
            logger_up=stats.connected,
            pose_source=stats.pose_source,
            fault=self.refusal(),
        )
        self.say_pose_source(stats.pose_source)
        silent = self.commander.unmet(time.monotonic())
        if silent and (self.active is not None or self.waiting):
            self.runtime.log.warning("neck: %s; motion stopped", silent)
            self.halt()
        quiet = time.monotonic() - self.last_pose_publish >= 1.0 / self.config.pose_hz
        if (quiet or self.fault) and self.idle:
            self.submit(self.arm.get_cartesian, self.polled)

    def say_pose_source(self, source: str) -> None:
        """One log line each time the logger's poses change source (see pose_source)."""
        if source == self.pose_source or not source:
            return
        self.pose_source = source
        how = {
            PoseSource.CARTESIAN: "LOGGER.mod's cartesian messages",
            PoseSource.JOINTS: "LOGGER.mod's joints, by the IRB120's forward kinematics (cartesian "
            "messages missing or slower)",
        }
        self.runtime.log.info("neck: pose from %s", how.get(source, source))

    def polled(self, outcome: Pose | Exception) -> None:
        if isinstance(outcome, Exception):
            self.controller_answers = False
            self.runtime.limited.warning("abb", f"neck: controller not reachable: {outcome}")
            return
        self.pose = outcome
        if self.fault and not self.controller_answers:
            self.runtime.log.warning(
                "neck: controller answers again; FAULT kept until a run starts or "
                "`bellabot ctl neck ack`"
            )
        self.controller_answers = True
        self.publish_pose()

    # ------------------------------------------------------------ the worker's thread

    def started(self, speed: tuple[float, float]) -> Pose:
        """An explore's first job: its speed, and the pose it starts from."""
        self.arm.set_speed(*speed)
        return self.arm.get_cartesian()

    def moved(self, target: Pose, speed: tuple[float, float] | None) -> None:
        """One MoveL (after the command's speed, for its first step), and nothing after it: a
        pose query between an explore's steps would hold the arm still for its round trip."""
        if speed is not None:
            self.arm.set_speed(*speed)
        self.arm.move_linear(*target)

    # ------------------------------------------------------------ shutdown

    def shutdown(self) -> None:
        """Leave the arm still: the loop has stopped deciding, so an explore ends with its
        current step; let that finish, then close."""
        self.halt()
        self.worker.close(self.config.move_timeout_s)
        self.pose_stream.close()
        self.arm.close()


def run(runtime: ServiceRuntime, config: NeckConfig) -> None:
    device = abb_device.open(config.arm, config.move_timeout_s)
    holder = RunHolder(config.commander_silence_s)
    service = NeckService(runtime, config, device, holder)
    runtime.run_actuator(
        service,
        holder,
        service.on_commander,
        commands=topics.NECK_CMD,
        ctl=topics.NECK_CTL,
        tick_hz=config.pose_hz,
        on_malformed=service.on_malformed,
    )
