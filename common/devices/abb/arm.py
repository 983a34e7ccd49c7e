"""An emulated ABB IRB120: kinematics, workspace checks and real-time linear/joint motion.

Base frame at the robot base, z up, millimetres; quaternions are (q0, qx, qy, qz) like RAPID.
Motion is a pure function of the arm's clock: a move stores a segment (start, end, t0, duration)
and every reader evaluates it at `clock()`, so the world can sample `pose()` at any rate and always
sees the interpolated pose without the arm running a thread of its own.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bellabot.common.science.transforms import (
    Vector,
    matrix_pose,
    pose_matrix,
    quat_angle_deg,
    slerp,
    unit_quat,
)

logger = logging.getLogger("bellabot.sim")

# IRB120 geometry (ABB product specification), mm: shoulder height, upper arm, elbow offset,
# forearm (elbow to wrist centre) and wrist centre to flange.
D1_MM = 290.0
A2_MM = 270.0
A3_MM = 70.0
D4_MM = 302.0
D6_MM = 72.0
_FOREARM_MM = math.hypot(A3_MM, D4_MM)
_FOREARM_ANGLE = math.atan2(D4_MM, A3_MM)
# Full stretch: distance from the shoulder (J2 axis) to the wrist centre with the arm straight.
FULL_REACH_MM = A2_MM + _FOREARM_MM

Six = tuple[float, float, float, float, float, float]

_SINGULAR_SIN = 1e-9


class ArmConfig(BaseModel):
    """Emulated IRB120 set-up: the head on the flange, speeds, limits and workspace margins."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # Flange to the camera centre of the head along tool z (mm): the TCP the world samples.
    tool_offset_z_mm: float = 120.0
    # Power-on speeds of open_abb's SERVER.mod (Initialize: v_tcp 100 mm/s, v_ori 50 deg/s).
    default_tcp_speed_mm_s: float = Field(100.0, gt=0.0)
    default_ori_speed_deg_s: float = Field(50.0, gt=0.0)
    # Requested speeds are clamped to these; 1000 mm/s is well below the IRB120's peak TCP speed
    # and keeps a 20-whisker head from being swung into the table at full speed by a typo.
    max_tcp_speed_mm_s: float = Field(1000.0, gt=0.0)
    max_ori_speed_deg_s: float = Field(300.0, gt=0.0)
    # IRB120 axis speeds (deg/s, product specification): bound the duration of joint moves.
    max_joint_speed_deg_s: Six = (250.0, 250.0, 250.0, 320.0, 320.0, 420.0)
    # IRB120 axis working ranges (deg).
    joint_min_deg: Six = (-165.0, -110.0, -110.0, -160.0, -120.0, -400.0)
    joint_max_deg: Six = (165.0, 110.0, 70.0, 160.0, 120.0, 400.0)
    # Home joints at start-up: wrist bent 90° so the head looks down at the table.
    home_joints_deg: Six = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0)
    # Keep the wrist centre this far inside full stretch (elbow singularity, ~580 mm reach).
    reach_margin_mm: float = Field(10.0, ge=0.0)
    # Keep the wrist centre out of this cylinder around the J1 axis (shoulder singularity, base).
    min_wrist_radius_mm: float = Field(100.0, ge=0.0)
    # Nothing (TCP, flange, wrist centre) below this height: the base plane / table top.
    min_z_mm: float = 0.0
    # A straight line is checked for IK every step_mm of travel or step_deg of rotation ...
    path_check_step_mm: float = Field(5.0, gt=0.0)
    path_check_step_deg: float = Field(2.0, gt=0.0)
    # ... and a larger joint change between two samples means a wrist flip or singularity: refused.
    max_joint_step_deg: float = Field(15.0, gt=0.0)
    # RAPID refuses orientations that are not unit quaternions; tolerance on |q| - 1.
    quat_norm_tolerance: float = Field(1e-3, gt=0.0)

    @model_validator(mode="after")
    def _home_inside_limits(self) -> ArmConfig:
        inside = all(
            lo <= q <= hi
            for q, lo, hi in zip(
                self.home_joints_deg, self.joint_min_deg, self.joint_max_deg, strict=True
            )
        )
        if not inside:
            raise ValueError("home_joints_deg outside the joint limits")
        return self


class ArmRefused(Exception):
    """A motion or setting the arm will not execute; the message is the reason."""


# ---------------------------------------------------------------- rotations and poses (pure)


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# The flange frame (tool0) of ABB robots has z out of the flange; the wrist chain built below has
# the flange axis along x, so tool0 is the chain frame turned 90° about y.
_CHAIN_TO_TOOL0 = _rot_y(math.pi / 2)


# ---------------------------------------------------------------- IRB120 kinematics (pure)


def forward_kinematics(joints_deg: Vector) -> np.ndarray:
    """Flange (tool0) pose in the base frame, 4x4, for joint angles in degrees (ABB signs)."""
    t1, t2, t3, t4, t5, t6 = np.radians(np.asarray(joints_deg, dtype=float))
    t23 = t2 + t3
    radial = A2_MM * math.sin(t2) + A3_MM * math.sin(t23) + D4_MM * math.cos(t23)
    height = D1_MM + A2_MM * math.cos(t2) + A3_MM * math.cos(t23) - D4_MM * math.sin(t23)
    base_turn = _rot_z(t1)
    wrist_centre = base_turn @ np.array([radial, 0.0, height])
    chain = base_turn @ _rot_y(t23) @ _rot_x(t4) @ _rot_y(t5) @ _rot_x(t6)
    transform = np.eye(4)
    transform[:3, :3] = chain @ _CHAIN_TO_TOOL0
    transform[:3, 3] = wrist_centre + D6_MM * chain[:, 0]
    return transform


def wrist_centre(flange: np.ndarray) -> np.ndarray:
    """Wrist centre (intersection of axes 4, 5, 6) of a flange pose."""
    return flange[:3, 3] - D6_MM * flange[:3, 2]


def inverse_kinematics(
    flange: np.ndarray, joint_min_deg: Vector, joint_max_deg: Vector
) -> list[np.ndarray]:
    """Every joint solution (deg) inside the limits that puts the flange at `flange`.

    Analytic: the wrist centre fixes J1..J3 (front/back shoulder, elbow up/down), the remaining
    rotation is an X-Y-X Euler triple for J4..J6 (wrist flip); J6's ±400° adds turns of 360°.
    """
    lo, hi = np.asarray(joint_min_deg, dtype=float), np.asarray(joint_max_deg, dtype=float)
    centre = wrist_centre(flange)
    chain = flange[:3, :3] @ _CHAIN_TO_TOOL0.T
    horizontal = math.hypot(centre[0], centre[1])
    azimuth = math.atan2(centre[1], centre[0]) if horizontal > 1e-9 else 0.0
    height = centre[2] - D1_MM
    solutions: list[np.ndarray] = []
    for t1, radial in ((azimuth, horizontal), (azimuth + math.pi, -horizontal)):
        for t2, t3 in _arm_plane_solutions(radial, height):
            forearm = _rot_z(t1) @ _rot_y(t2 + t3)
            for t4, t5, t6 in _wrist_solutions(forearm.T @ chain):
                solutions += _within_limits(np.degrees([t1, t2, t3, t4, t5, t6]), lo, hi)
    return solutions


def _arm_plane_solutions(radial: float, height: float) -> list[tuple[float, float]]:
    cos_elbow = (radial**2 + height**2 - A2_MM**2 - _FOREARM_MM**2) / (2 * A2_MM * _FOREARM_MM)
    if abs(cos_elbow) > 1.0:
        return []
    direction = math.atan2(radial, height)
    result = []
    for elbow in {math.acos(cos_elbow), -math.acos(cos_elbow)}:
        shoulder = direction - math.atan2(
            _FOREARM_MM * math.sin(elbow), A2_MM + _FOREARM_MM * math.cos(elbow)
        )
        result.append((shoulder, elbow - _FOREARM_ANGLE))
    return result


def _wrist_solutions(rotation: np.ndarray) -> list[tuple[float, float, float]]:
    bend = math.acos(max(-1.0, min(1.0, rotation[0, 0])))
    if math.sin(bend) < _SINGULAR_SIN:
        # J4 and J6 are coaxial: only their sum is defined; put it all on J6.
        if rotation[0, 0] < 0.0:
            return []
        return [(0.0, 0.0, math.atan2(-rotation[1, 2], rotation[1, 1]))]
    t4 = math.atan2(rotation[1, 0], -rotation[2, 0])
    t6 = math.atan2(rotation[0, 1], rotation[0, 2])
    return [(t4, bend, t6), (t4 + math.pi, -bend, t6 + math.pi)]


def _within_limits(joints_deg: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """All equivalents of a solution (each joint ±360°) that lie inside the limits."""
    wrapped = ((joints_deg + 180.0) % 360.0 - 180.0).tolist()
    low, high = lo.tolist(), hi.tolist()  # plain floats: numpy scalars compare 10x slower
    options = [
        [angle + turn for turn in (-360.0, 0.0, 360.0) if low[i] <= angle + turn <= high[i]]
        for i, angle in enumerate(wrapped)
    ]
    return [np.array(combo) for combo in itertools.product(*options)]


def nearest_solution(solutions: Sequence[np.ndarray], reference_deg: Vector) -> np.ndarray:
    """The solution with the smallest largest-joint change from `reference_deg`."""
    reference = np.asarray(reference_deg, dtype=float)
    return min(solutions, key=lambda q: float(np.max(np.abs(q - reference))))


# ---------------------------------------------------------------- the emulated arm


@dataclass(frozen=True)
class _Segment:
    """One motion: TCP poses and joints at both ends, timing, and the checked joint path."""

    start_time: float
    duration_s: float
    start_xyz: np.ndarray
    start_quat: np.ndarray
    end_xyz: np.ndarray
    end_quat: np.ndarray
    joint_path: np.ndarray  # (samples, 6): IK along a line, or the two ends of a joint move
    linear: bool
    # Whether the orientation changes along it (a straight advance or recoil keeps it: the head's
    # pose is asked 500 times a second, and a slerp between equal ends returns the end).
    turns: bool


class EmulatedArm:
    """An IRB120 carrying the head: thread-safe pose/joints, refusing unreachable motions."""

    def __init__(
        self, config: ArmConfig | None = None, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.config = config or ArmConfig()
        self._clock = clock
        self._changed = threading.Condition()
        self._tool = pose_matrix([0.0, 0.0, self.config.tool_offset_z_mm], [1.0, 0.0, 0.0, 0.0])
        # Its inverse, for the joints of every logger message while the arm moves on a line.
        self._tool_inverse = np.linalg.inv(self._tool)
        self._tcp_speed_mm_s = self.config.default_tcp_speed_mm_s
        self._ori_speed_deg_s = self.config.default_ori_speed_deg_s
        self._rest_joints = np.array(self.config.home_joints_deg, dtype=float)
        self._rest_xyz, self._rest_quat = matrix_pose(
            forward_kinematics(self._rest_joints) @ self._tool
        )
        self._segment: _Segment | None = None

    # ------------------------------------------------------------ readers

    def pose(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """TCP (head) position (mm) and quaternion in the base frame, and whether it is moving."""
        with self._changed:
            return self._pose_locked(self._clock())

    def remaining_s(self) -> float:
        """What is left of the motion in progress (s); 0 when the arm is still."""
        with self._changed:
            now = self._clock()
            self._pose_locked(now)
            segment = self._segment
            return 0.0 if segment is None else segment.start_time + segment.duration_s - now

    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray, bool]:
        """pose() at time `t` of the arm's clock (at most now): where the head was when a world
        step that runs late (its thread kept from the CPU) stands."""
        with self._changed:
            return self._pose_locked(min(t, self._clock()))

    def joints(self) -> np.ndarray:
        """Joint angles (deg) at this instant."""
        with self._changed:
            return self._joints_locked(self._clock())

    def tool(self) -> tuple[np.ndarray, np.ndarray]:
        """Tool frame (TCP in the flange frame): xyz mm and quaternion."""
        with self._changed:
            return matrix_pose(self._tool)

    # ------------------------------------------------------------ settings

    def set_speed(self, tcp_mm_s: float, ori_deg_s: float) -> tuple[float, float]:
        """Set the move speeds, clamped to the configured maxima; returns what was applied."""
        if not (tcp_mm_s > 0.0 and ori_deg_s > 0.0):
            raise ArmRefused(f"speeds must be positive, got {tcp_mm_s} mm/s, {ori_deg_s} deg/s")
        with self._changed:
            self._tcp_speed_mm_s = min(tcp_mm_s, self.config.max_tcp_speed_mm_s)
            self._ori_speed_deg_s = min(ori_deg_s, self.config.max_ori_speed_deg_s)
            if self._tcp_speed_mm_s < tcp_mm_s or self._ori_speed_deg_s < ori_deg_s:
                logger.warning(
                    "speed clamped to %.1f mm/s %.1f deg/s",
                    self._tcp_speed_mm_s,
                    self._ori_speed_deg_s,
                )
            return self._tcp_speed_mm_s, self._ori_speed_deg_s

    def set_tool(self, xyz_mm: Vector, quat: Vector) -> None:
        """Set the TCP relative to the flange; the flange stays where it is."""
        self._check_quat(quat)
        with self._changed:
            self._require_still(self._clock())
            self._tool = pose_matrix(xyz_mm, unit_quat(quat))
            self._tool_inverse = np.linalg.inv(self._tool)
            self._rest_xyz, self._rest_quat = matrix_pose(
                forward_kinematics(self._rest_joints) @ self._tool
            )

    # ------------------------------------------------------------ motion

    def start_linear_move(self, xyz_mm: Vector, quat: Vector) -> float:
        """Start a straight-line TCP move with slerped orientation; returns its duration (s).

        Raises ArmRefused (and does not move) if the arm is moving, the target or any point of the
        line is outside the workspace, or no continuous IK path exists inside the joint limits.
        """
        self._check_quat(quat)
        end_xyz, end_quat = np.asarray(xyz_mm, dtype=float), unit_quat(quat)
        if end_xyz.shape != (3,) or not np.all(np.isfinite(end_xyz)):
            raise ArmRefused(f"bad target position {xyz_mm!r}")
        with self._changed:
            now = self._clock()
            self._require_still(now)
            distance = float(np.linalg.norm(end_xyz - self._rest_xyz))
            angle = quat_angle_deg(self._rest_quat, end_quat)
            path = self._checked_line(end_xyz, end_quat, distance, angle)
            duration = max(distance / self._tcp_speed_mm_s, angle / self._ori_speed_deg_s)
            self._begin(now, duration, end_xyz, end_quat, path, linear=True)
            return duration

    def start_joint_move(self, joints_deg: Vector) -> float:
        """Start a move interpolated in joint space (MoveAbsJ); returns its duration (s)."""
        target = np.asarray(joints_deg, dtype=float)
        if target.shape != (6,) or not np.all(np.isfinite(target)):
            raise ArmRefused(f"bad joint target {joints_deg!r}")
        lo, hi = np.array(self.config.joint_min_deg), np.array(self.config.joint_max_deg)
        outside = [i + 1 for i in range(6) if not lo[i] <= target[i] <= hi[i]]
        if outside:
            raise ArmRefused(f"joint limits: axis {outside} outside the working range")
        with self._changed:
            now = self._clock()
            self._require_still(now)
            change = np.abs(target - self._rest_joints)
            steps = max(1, math.ceil(float(np.max(change)) / self.config.path_check_step_deg))
            for i in range(1, steps + 1):
                joints = self._rest_joints + (i / steps) * (target - self._rest_joints)
                flange = forward_kinematics(joints)
                problem = self._workspace_problem(flange, flange @ self._tool)
                if problem:
                    raise ArmRefused(f"path: {problem} at {100.0 * i / steps:.0f}% of the move")
            end_xyz, end_quat = matrix_pose(forward_kinematics(target) @ self._tool)
            chord = float(np.linalg.norm(end_xyz - self._rest_xyz))
            duration = max(
                chord / self._tcp_speed_mm_s,
                float(np.max(change / np.array(self.config.max_joint_speed_deg_s))),
            )
            self._begin(
                now,
                duration,
                end_xyz,
                end_quat,
                np.stack([self._rest_joints, target]),
                linear=False,
            )
            return duration

    def move_linear(self, xyz_mm: Vector, quat: Vector, timeout_s: float | None = None) -> None:
        """Linear move that returns when the motion has ended (or raises TimeoutError)."""
        duration = self.start_linear_move(xyz_mm, quat)
        limit = duration + 1.0 if timeout_s is None else timeout_s
        if not self.wait_until_still(limit):
            raise TimeoutError(f"motion of {duration:.2f} s not finished within {limit:.2f} s")

    def wait_until_still(
        self, timeout_s: float, cancelled: Callable[[], bool] | None = None, lead_s: float = 0.0
    ) -> bool:
        """Block until no motion is in progress, or until the one in progress has at most
        `lead_s` left; False on timeout or when `cancelled()` says so.

        Waits on the motion's end time; `wake_waiters()` makes waiters re-check `cancelled`.
        """
        deadline = self._clock() + timeout_s
        with self._changed:
            while True:
                if cancelled is not None and cancelled():
                    return False
                now = self._clock()
                self._pose_locked(now)
                if self._segment is None:
                    return True
                due = self._segment.start_time + self._segment.duration_s - lead_s
                if now >= due:
                    return True
                if now >= deadline:
                    return False
                self._changed.wait(min(due, deadline) - now)

    def halt(self) -> None:
        """Stop at once where the arm is (emergency stop); waiters of the motion are released."""
        with self._changed:
            now = self._clock()
            if self._segment is None:
                return
            self._rest_joints = self._joints_locked(now)
            self._rest_xyz, self._rest_quat, _ = self._pose_locked(now)
            self._segment = None
            self._changed.notify_all()
            logger.warning("halted at %s", np.round(self._rest_xyz, 2).tolist())

    def wake_waiters(self) -> None:
        """Make `wait_until_still` callers re-evaluate their `cancelled` predicate."""
        with self._changed:
            self._changed.notify_all()

    # ------------------------------------------------------------ internals (lock held)

    def _pose_locked(self, now: float) -> tuple[np.ndarray, np.ndarray, bool]:
        segment = self._segment
        if segment is None:
            return self._rest_xyz.copy(), self._rest_quat.copy(), False
        fraction = (now - segment.start_time) / segment.duration_s
        if fraction >= 1.0:
            self._rest_xyz, self._rest_quat = segment.end_xyz, segment.end_quat
            self._rest_joints = segment.joint_path[-1].copy()
            self._segment = None
            self._changed.notify_all()
            return self._rest_xyz.copy(), self._rest_quat.copy(), False
        fraction = max(0.0, fraction)
        if segment.linear:
            xyz = segment.start_xyz + fraction * (segment.end_xyz - segment.start_xyz)
            if not segment.turns:
                return xyz, segment.end_quat.copy(), True
            return xyz, slerp(segment.start_quat, segment.end_quat, fraction), True
        joints = segment.joint_path[0] + fraction * (segment.joint_path[1] - segment.joint_path[0])
        xyz, quat = matrix_pose(forward_kinematics(joints) @ self._tool)
        return xyz, quat, True

    def _joints_locked(self, now: float) -> np.ndarray:
        xyz, quat, _ = self._pose_locked(now)
        segment = self._segment
        if segment is None:
            return self._rest_joints.copy()
        fraction = min(1.0, max(0.0, (now - segment.start_time) / segment.duration_s))
        start, end = segment.joint_path[0], segment.joint_path[-1]
        if fraction >= 1.0:
            # Arrived: the path's last joints are the IK of the target, worked out when the move
            # was checked (the logger asks 100 times a second, mostly of an arm at rest).
            return end.copy()
        if not segment.linear:
            return start + fraction * (end - start)
        sample = segment.joint_path[round(fraction * (len(segment.joint_path) - 1))]
        return self._ik_near(pose_matrix(xyz, quat) @ self._tool_inverse, sample)

    def _begin(
        self,
        now: float,
        duration: float,
        end_xyz: np.ndarray,
        end_quat: np.ndarray,
        path: np.ndarray,
        linear: bool,
    ) -> None:
        if duration <= 0.0:
            self._rest_joints = path[-1].copy()
            self._rest_xyz, self._rest_quat = end_xyz, end_quat
            return
        turns = not np.array_equal(self._rest_quat, end_quat)
        self._segment = _Segment(
            now, duration, self._rest_xyz, self._rest_quat, end_xyz, end_quat, path, linear, turns
        )
        self._changed.notify_all()
        logger.info(
            "%s move to %s in %.2f s",
            "linear" if linear else "joint",
            np.round(end_xyz, 2).tolist(),
            duration,
        )

    def _require_still(self, now: float) -> None:
        self._pose_locked(now)
        if self._segment is not None:
            raise ArmRefused("busy: a motion is in progress")

    def _checked_line(
        self, end_xyz: np.ndarray, end_quat: np.ndarray, distance: float, angle: float
    ) -> np.ndarray:
        """Joint samples along the line, refusing on workspace, limit or continuity problems."""
        tool_inverse = self._tool_inverse
        steps = max(
            1,
            math.ceil(distance / self.config.path_check_step_mm),
            math.ceil(angle / self.config.path_check_step_deg),
        )
        path = [self._rest_joints.copy()]
        for i in range(1, steps + 1):
            fraction = i / steps
            tcp = pose_matrix(
                self._rest_xyz + fraction * (end_xyz - self._rest_xyz),
                slerp(self._rest_quat, end_quat, fraction),
            )
            flange = tcp @ tool_inverse
            where = "target" if i == steps else f"path at {100.0 * fraction:.0f}% of the line"
            problem = self._workspace_problem(flange, tcp)
            if problem:
                raise ArmRefused(f"{problem} ({where})")
            solutions = inverse_kinematics(
                flange, self.config.joint_min_deg, self.config.joint_max_deg
            )
            if not solutions:
                raise ArmRefused(f"joint limits: no IK solution inside the limits ({where})")
            joints = nearest_solution(solutions, path[-1])
            jump = float(np.max(np.abs(joints - path[-1])))
            if jump > self.config.max_joint_step_deg:
                raise ArmRefused(f"singularity: joints jump {jump:.0f} deg ({where})")
            path.append(joints)
        return np.stack(path)

    def _workspace_problem(self, flange: np.ndarray, tcp: np.ndarray) -> str | None:
        centre = wrist_centre(flange)
        lowest = min(float(tcp[2, 3]), float(flange[2, 3]), float(centre[2]))
        if lowest < self.config.min_z_mm:
            return f"below floor: z {lowest:.1f} mm < {self.config.min_z_mm:.1f} mm"
        radius = math.hypot(centre[0], centre[1])
        if radius < self.config.min_wrist_radius_mm:
            return (
                f"too close to the base: wrist radius {radius:.1f} mm "
                f"< {self.config.min_wrist_radius_mm:.1f} mm"
            )
        reach = float(np.linalg.norm(centre - np.array([0.0, 0.0, D1_MM])))
        limit = FULL_REACH_MM - self.config.reach_margin_mm
        if reach > limit:
            return f"unreachable: wrist centre {reach:.1f} mm from the shoulder > {limit:.1f} mm"
        return None

    def _ik_near(self, flange: np.ndarray, reference: np.ndarray) -> np.ndarray:
        solutions = inverse_kinematics(flange, self.config.joint_min_deg, self.config.joint_max_deg)
        return nearest_solution(solutions, reference) if solutions else reference.copy()

    def _check_quat(self, quat: Vector) -> None:
        q = np.asarray(quat, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise ArmRefused(f"bad quaternion {quat!r}")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > self.config.quat_norm_tolerance:
            raise ArmRefused(f"bad quaternion: norm {norm:.4f} is not 1")
