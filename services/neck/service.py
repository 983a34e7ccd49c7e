"""The neck service: ABB IRB120 moves over the open_abb link, pose state, workspace limits.

Moves block on the RAPID server until the motion ends, so they run on a motion thread; an explore
is a series of short linear steps along the head's forward axis so that a contact can stop it
between steps. The pose is streamed from the controller's logger port while a move is running.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bellabot.common.messages import NeckCmdMsg, NeckCommand, NeckPoseMsg, NeckReplyMsg
from bellabot.common.orient import forward_axis
from bellabot.common.service import ServiceRuntime
from bellabot.common.transforms import unit_quat
from bellabot.services.neck.driver import AbbClient, AbbError, AbbRefused
from bellabot.services.neck.logger import AbbLogger


class Workspace(BaseModel):
    """Safety: the box (robot base frame, mm) the head's camera centre must stay inside."""

    model_config = ConfigDict(extra="forbid")

    x_mm: tuple[float, float] = (150.0, 560.0)
    y_mm: tuple[float, float] = (-350.0, 350.0)
    z_mm: tuple[float, float] = (80.0, 650.0)

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        for name in ("x_mm", "y_mm", "z_mm"):
            low, high = getattr(self, name)
            if low >= high:
                raise ValueError(f"{name}: lower bound must be below upper bound")
        return self

    def violation(self, xyz: np.ndarray) -> str | None:
        for axis, (low, high), value in zip(
            "xyz", (self.x_mm, self.y_mm, self.z_mm), xyz, strict=True
        ):
            if not low <= value <= high:
                return f"{axis} = {value:.1f} mm outside [{low:.0f}, {high:.0f}]"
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
    def __init__(self, runtime: ServiceRuntime, config: NeckConfig) -> None:
        self.runtime = runtime
        self.config = config
        self.client = AbbClient(config.host, config.port, move_timeout_s=config.move_timeout_s)
        self.replies = runtime.outlet(runtime.keys.neck_reply, block=True)
        self.poses = runtime.outlet(runtime.keys.neck_pose, block=False)
        self.jobs: queue.Queue[NeckCmdMsg | None] = queue.Queue()
        self.stop_explore = threading.Event()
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
            )
            self.last_pose_publish = time.monotonic()
        self.poses.put(message)

    def on_orchestrator_lost(self, key: str) -> None:
        """Safety: no controller, no motion. An explore ends after its current step; open_abb
        has no way to cut a single MoveL short, so a move under way finishes (it is bounded by
        the workspace and the speed clamp)."""
        self.stop_explore.set()
        while not self.jobs.empty():
            self.jobs.get_nowait()
        self.runtime.log.warning("neck: orchestrator %s gone; motion stopped", key)

    def on_command(self, command: NeckCmdMsg) -> None:
        if command.command is NeckCommand.STOP:
            self.stop_explore.set()
            return
        if command.command is NeckCommand.EXPLORE:
            self.stop_explore.clear()  # a STOP before this explore was for an earlier one
        self.jobs.put(command)

    def current(self) -> tuple[np.ndarray, np.ndarray]:
        xyz, quat = self.client.get_cartesian()
        with self.pose_lock:
            self.pose = (xyz, quat)
        return xyz, quat

    def reply(self, command: NeckCmdMsg, ok: bool, error: str = "") -> None:
        try:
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
        problem = self.config.workspace.violation(xyz)
        if problem is not None:
            raise AbbRefused(1, f"outside workspace: {problem}")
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
        while True:
            command = self.jobs.get()
            if command is None:
                return
            try:
                self.execute(command)
            except AbbRefused as exc:
                self.reply(command, ok=False, error=exc.reason or str(exc))
                continue
            except AbbError as exc:
                self.reply(command, ok=False, error=f"{type(exc).__name__}: {exc}")
                continue
            self.reply(command, ok=True)

    def tick(self) -> None:
        """Poll the pose when the logger is quiet (before it connects, or with no logger)."""
        stats = self.logger.stats()
        self.runtime.counters.extra.update(logger_poses=stats.poses, logger_up=stats.connected)
        if time.monotonic() - self.last_pose_publish < 1.0 / self.config.pose_hz or self.moving:
            return
        if not self.jobs.empty():
            return
        try:
            self.current()
        except AbbError as exc:
            self.runtime.limited.warning("abb", f"neck: controller not reachable: {exc}")
            return
        self.publish_pose()

    def shutdown(self) -> None:
        """Leave the arm still: end any explore, let the current step finish, then close."""
        self.stop_explore.set()
        while not self.jobs.empty():
            self.jobs.get_nowait()
        self.jobs.put(None)
        self.motion.join(timeout=self.config.move_timeout_s)
        self.logger.close()
        self.client.close()


def run(runtime: ServiceRuntime, config: NeckConfig) -> None:
    service = NeckService(runtime, config)
    runtime.subscribe(runtime.keys.neck_cmd, NeckCmdMsg, service.on_command)
    runtime.watch_liveliness(
        runtime.keys.alive("orchestrator", "*"), on_lost=service.on_orchestrator_lost
    )
    service.motion.start()
    try:
        runtime.run(service.tick, tick_period_s=1.0 / config.pose_hz)
    finally:
        service.shutdown()
