"""The neck service: ABB IRB120 moves over the open_abb link, pose state, workspace limits.

Moves block on the RAPID server until the motion ends, so they run on a motion thread; an explore
is a series of short linear steps along the head's forward axis so that a contact can stop it
between steps. The pose is streamed from the controller's logger port while a move is running.

Every step is a gate that stays shut unless all of these hold now: a commander (the
orchestrator's liveliness token) is present, the target lies inside the workspace box, the head
is turned no further than `max_tilt_deg` from its home orientation, and the neck is not in FAULT.
The motion thread never dies: a lost controller link or any unexpected error stops the arm's
queue, puts the neck in FAULT (published on its pose) and answers with the error; the fault clears
once the controller answers again.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bellabot.common.devices.abb.driver import (
    AbbClient,
    AbbConnectionError,
    AbbError,
    AbbRefused,
    Neck,
)
from bellabot.common.devices.abb.logger import AbbLogger
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.orient import forward_axis
from bellabot.common.science.transforms import quat_angle_deg, unit_quat
from bellabot.common.wire.messages import NeckCmdMsg, NeckCommand, NeckPoseMsg, NeckReplyMsg, Quat

# Moves waiting for the arm; more are refused (a flood cannot queue motion for later).
MAX_QUEUED_MOVES = 8
NO_COMMANDER = "no commander: the orchestrator's liveliness token is absent"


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
    # The ABB controller running open_abb's SERVER.mod (and LOGGER.mod on port + 1).
    host: str = "127.0.0.1"
    port: int = Field(default=5000, ge=1, le=65535)
    logger_port: int = Field(default=5001, ge=1, le=65535)
    workspace: Workspace = Workspace()
    # Safety: requested speeds are clamped to these (mm/s, deg/s).
    max_speed_mm_s: float = Field(default=250.0, gt=0, le=1000)
    max_ori_speed_deg_s: float = Field(default=200.0, gt=0, le=500)
    # An explore advances in steps of this length, checking for a stop between steps.
    explore_step_mm: float = Field(default=2.0, gt=0, le=50)
    # Give up on a move that has not finished in this time (s).
    move_timeout_s: float = Field(default=30.0, gt=0, le=600)
    # Pose state is published at least this often (Hz), from the logger or by polling.
    pose_hz: float = Field(default=50.0, ge=1, le=500)


class NeckService:
    def __init__(self, runtime: ServiceRuntime, config: NeckConfig, client: Neck) -> None:
        self.runtime = runtime
        self.config = config
        self.client = client
        self.replies = runtime.outlet(runtime.keys.neck_reply, block=True)
        self.poses = runtime.outlet(runtime.keys.neck_pose, block=False)
        self.jobs: queue.Queue[NeckCmdMsg | None] = queue.Queue(maxsize=MAX_QUEUED_MOVES)
        self.stop_explore = threading.Event()
        # Liveliness keys of the commanders present now (kept by the loop, read by motion).
        self.commanders: set[str] = set()
        # Why the neck refuses to move until the controller answers again ("" if it would).
        self.fault = ""
        self.pose_lock = threading.Lock()
        self.pose: tuple[np.ndarray, np.ndarray] | None = None
        self.pose_seq = 0
        self.moving = False
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self.motion = threading.Thread(target=self.motion_loop, name="neck-motion", daemon=True)
        self.last_pose_publish = 0.0
        self.logger = AbbLogger(config.host, config.logger_port, on_pose=self.on_logged_pose)

    def on_logged_pose(self, xyz: np.ndarray, quat: np.ndarray, t_ns: int) -> None:
        """From the controller's logger stream (its thread): the pose as it was at t_ns."""
        with self.pose_lock:
            self.pose = (np.asarray(xyz, dtype=float), np.asarray(quat, dtype=float))
        self.publish_pose(t_ns + self.wall_offset_ns)

    def publish_pose(self, t_ns: int | None = None) -> None:
        with self.pose_lock:
            if self.pose is None:
                return
            xyz, quat = self.pose
            self.pose_seq += 1
            message = NeckPoseMsg(
                seq=self.pose_seq,
                t_ns=t_ns if t_ns is not None else time.time_ns(),
                xyz_mm=xyz.tolist(),
                quat=unit_quat(quat).tolist(),
                moving=self.moving,
                fault=self.refusal()[:200],
            )
            self.last_pose_publish = time.monotonic()
        self.poses.put(message)

    def refusal(self) -> str:
        """Why the neck would refuse a move now ("" if it would move)."""
        if self.fault:
            return self.fault
        return "" if self.commanders else NO_COMMANDER

    def on_commander(self, key: str, present: bool) -> None:
        """Safety: no controller, no motion. When the last commander goes, an explore ends
        after its current step and queued moves are dropped; open_abb has no way to cut a
        single MoveL short, so a move under way finishes (bounded by the workspace and the
        speed clamp). Every later step is refused until a commander is back."""
        if present:
            self.commanders.add(key)
            return
        self.commanders.discard(key)
        if not self.commanders:
            self.halt()
            self.runtime.log.warning("neck: orchestrator %s gone; motion stopped", key)

    def halt(self) -> None:
        """End any explore and drop what is queued (the drop is answered as refused)."""
        self.stop_explore.set()
        while True:
            try:
                dropped = self.jobs.get_nowait()
            except queue.Empty:
                return
            if dropped is not None:
                self.reply(dropped, ok=False, error="dropped: the neck stopped", fresh=False)

    def on_command(self, command: NeckCmdMsg) -> None:
        if command.command is NeckCommand.STOP:
            self.stop_explore.set()
            return
        if command.command is NeckCommand.EXPLORE:
            self.stop_explore.clear()  # a STOP before this explore was for an earlier one
        try:
            self.jobs.put_nowait(command)
        except queue.Full:
            self.reply(command, ok=False, error=f"busy: {MAX_QUEUED_MOVES} moves already queued")

    def current(self) -> tuple[np.ndarray, np.ndarray]:
        xyz, quat = self.client.get_cartesian()
        with self.pose_lock:
            self.pose = (xyz, quat)
        return xyz, quat

    def reply(self, command: NeckCmdMsg, ok: bool, error: str = "", fresh: bool = True) -> None:
        """Answer with the pose the move left (`fresh`: asked of the controller; otherwise the
        last known, for answers given while the motion thread may hold the controller)."""
        try:
            if not fresh:
                raise AbbError("not asked")
            xyz, quat = self.current()
        except AbbError:
            with self.pose_lock:
                xyz, quat = self.pose or (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        self.replies.put(
            NeckReplyMsg(
                request_id=command.request_id,
                command=command.command,
                ok=ok,
                error=error,
                xyz_mm=xyz.tolist(),
                quat=unit_quat(quat).tolist(),
                finished_t_ns=time.time_ns(),
            )
        )
        if not ok:
            self.runtime.log.warning(
                "neck: %s %d refused: %s", command.command, command.request_id, error
            )

    def move_checked(self, xyz: np.ndarray, quat: np.ndarray) -> None:
        """One MoveL, if every condition for motion holds now (checked for each step)."""
        problem = self.refusal() or self.config.workspace.violation(xyz, quat)
        if problem:
            raise AbbRefused(1, problem)
        self.moving = True
        try:
            self.client.move_linear(xyz, quat)
        finally:
            self.moving = False

    def set_speed(self, command: NeckCmdMsg) -> None:
        self.client.set_speed(
            min(command.speed_mm_s, self.config.max_speed_mm_s),
            min(command.ori_speed_deg_s, self.config.max_ori_speed_deg_s),
        )

    def execute(self, command: NeckCmdMsg) -> None:
        self.set_speed(command)
        if command.command is NeckCommand.MOVE:
            self.move_checked(np.array(command.xyz_mm), unit_quat(command.quat))
            return
        start, quat = self.current()
        forward = forward_axis(quat)
        travelled = 0.0
        step = self.config.explore_step_mm
        while travelled < command.distance_mm and not self.stop_explore.is_set():
            travelled = min(command.distance_mm, travelled + step)
            self.move_checked(start + travelled * forward, quat)

    def motion_loop(self) -> None:
        """Runs until shutdown whatever a move raises: every command gets its reply."""
        while True:
            command = self.jobs.get()
            if command is None:
                return
            try:
                self.execute(command)
            except AbbRefused as exc:
                self.reply(command, ok=False, error=exc.reason or str(exc))
                continue
            except AbbConnectionError as exc:
                self.stop_in_fault(f"controller link lost: {exc}")
                self.reply(command, ok=False, error=f"FAULT: {self.fault}")
                continue
            except Exception as exc:
                self.runtime.limited.exception("motion", "neck: a move failed unexpectedly")
                self.stop_in_fault(f"{type(exc).__name__}: {exc}")
                self.reply(command, ok=False, error=f"FAULT: {self.fault}")
                continue
            self.reply(command, ok=True)

    def stop_in_fault(self, reason: str) -> None:
        self.fault = reason
        self.halt()
        self.runtime.log.error("neck: FAULT, motion stopped: %s", reason)

    def tick(self) -> None:
        """Poll the pose when the logger is quiet (before it connects, or with no logger); a
        fault clears once the controller answers again."""
        stats = self.logger.stats()
        self.runtime.counters.extra.update(
            logger_poses=stats.poses, logger_up=stats.connected, fault=self.refusal()
        )
        quiet = time.monotonic() - self.last_pose_publish >= 1.0 / self.config.pose_hz
        if not (quiet or self.fault) or self.moving or not self.jobs.empty():
            return
        try:
            self.current()
        except AbbError as exc:
            self.runtime.limited.warning("abb", f"neck: controller not reachable: {exc}")
            return
        if self.fault:
            self.runtime.log.warning("neck: controller answers again; FAULT cleared")
            self.fault = ""
        self.publish_pose()

    def shutdown(self) -> None:
        """Leave the arm still: end any explore, let the current step finish, then close."""
        self.halt()
        self.jobs.put(None)
        self.motion.join(timeout=self.config.move_timeout_s)
        self.logger.close()
        self.client.close()


def run(runtime: ServiceRuntime, config: NeckConfig) -> None:
    client = AbbClient(config.host, config.port, move_timeout_s=config.move_timeout_s)
    service = NeckService(runtime, config, client)
    runtime.subscribe(runtime.keys.neck_cmd, NeckCmdMsg, service.on_command)
    runtime.track_liveliness(runtime.keys.alive("orchestrator", "*"), service.on_commander)
    service.motion.start()
    try:
        runtime.run(service.tick, tick_period_s=1.0 / config.pose_hz)
    finally:
        service.shutdown()
