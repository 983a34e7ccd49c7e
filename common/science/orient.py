"""Planning the orient (pure): point the camera at the map's target, taken at the fixed depth.

The map's target (x, y) lives in the head frame at the moment of contact; the point aimed at is
(x, y, D) in that frame. After the recoil, the camera stays where it is and turns (the shortest
rotation from its current optical axis) to look at that point.
"""

from __future__ import annotations

import math

import numpy as np

from bellabot.common.science.transforms import (
    Vector,
    matrix_to_quat,
    quat_angle_deg,
    quat_to_matrix,
    slerp,
)


def _cross_matrix(axis: tuple[float, float, float]) -> np.ndarray:
    x, y, z = axis
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def shortest_rotation(from_dir: np.ndarray, to_dir: np.ndarray) -> np.ndarray:
    """Rotation matrix turning direction from_dir onto to_dir about their common normal.

    Plain floats on purpose: it runs once per simulated orient, thousands of times a second."""
    ax, ay, az = (float(v) for v in from_dir)
    bx, by, bz = (float(v) for v in to_dir)
    na, nb = math.sqrt(ax * ax + ay * ay + az * az), math.sqrt(bx * bx + by * by + bz * bz)
    ax, ay, az, bx, by, bz = ax / na, ay / na, az / na, bx / nb, by / nb, bz / nb
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    sin = math.sqrt(cx * cx + cy * cy + cz * cz)
    cos = ax * bx + ay * by + az * bz
    if sin < 1e-12:
        if cos > 0:
            return np.eye(3)
        px, py, pz = (0.0, az, -ay) if abs(ax) < 0.9 else (-az, 0.0, ax)
        norm = math.sqrt(px * px + py * py + pz * pz)
        k = _cross_matrix((px / norm, py / norm, pz / norm))
        return np.eye(3) + 2.0 * (k @ k)
    k = _cross_matrix((cx / sin, cy / sin, cz / sin))
    return np.eye(3) + sin * k + (1.0 - cos) * (k @ k)


def target_in_world(
    contact_xyz: np.ndarray, contact_quat: np.ndarray, target_xy: np.ndarray, depth_mm: float
) -> np.ndarray:
    """The world point (x, y, D) of the head frame as it was at contact."""
    head = np.array([target_xy[0], target_xy[1], depth_mm], dtype=float)
    return quat_to_matrix(contact_quat) @ head + np.asarray(contact_xyz, dtype=float)


def orient_pose(
    camera_xyz: np.ndarray, camera_quat: np.ndarray, aim_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """(xyz, quat, depth): the camera stays at camera_xyz and turns to look at aim_world; depth is
    the distance along the new optical axis to that point (where the error is measured)."""
    rotation = quat_to_matrix(camera_quat)
    direction = np.asarray(aim_world, dtype=float) - np.asarray(camera_xyz, dtype=float)
    turned = shortest_rotation(rotation[:, 2], direction) @ rotation
    return (
        np.asarray(camera_xyz, dtype=float),
        matrix_to_quat(turned),
        float(np.linalg.norm(direction)),
    )


def forward_axis(quat: np.ndarray) -> np.ndarray:
    """The head's forward (optical, z) axis in the world."""
    return quat_to_matrix(quat)[:, 2]


def move_duration_s(
    start: tuple[np.ndarray, np.ndarray],
    end: tuple[np.ndarray, np.ndarray],
    speed_mm_s: float,
    ori_speed_deg_s: float,
) -> float:
    """The time a linear move from pose `start` to `end` (xyz mm, quaternion) physically needs
    at these speeds: the longer of the travel and the turn (a real arm adds its acceleration)."""
    travel = float(np.linalg.norm(np.asarray(end[0]) - np.asarray(start[0])))
    turn = quat_angle_deg(start[1], end[1])
    return max(travel / speed_mm_s, turn / ori_speed_deg_s)


def pose_between(
    before: tuple[int, Vector, Vector],
    after: tuple[int, Vector, Vector],
    t_ns: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The pose at t_ns between two timed poses (t_ns, xyz, quat) of a stream: the position
    along the straight line between them and the turn at the same fraction, as a MoveL goes."""
    t0, xyz0, quat0 = before
    t1, xyz1, quat1 = after
    fraction = min(max((t_ns - t0) / (t1 - t0), 0.0), 1.0) if t1 > t0 else 0.0
    xyz = np.asarray(xyz0, dtype=float) + fraction * (
        np.asarray(xyz1, dtype=float) - np.asarray(xyz0, dtype=float)
    )
    return xyz, slerp(quat0, quat1, fraction)
