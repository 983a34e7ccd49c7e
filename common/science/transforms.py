"""Rigid-body helpers shared by the neck, the orchestrator and the emulator.

Quaternions are (q0, qx, qy, qz) like RAPID's; positions in mm; 4x4 homogeneous transforms.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Vector = Sequence[float] | np.ndarray


def quat_to_matrix(quat: Vector) -> np.ndarray:
    """Rotation matrix of a (q0, qx, qy, qz) quaternion (normalised first)."""
    w, x, y, z = np.asarray(quat, dtype=float) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(rotation: np.ndarray) -> np.ndarray:
    """(q0, qx, qy, qz) of a rotation matrix, with q0 >= 0."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        quat = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        quat = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        quat = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        quat = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(quat) / np.linalg.norm(quat)
    return -q if q[0] < 0.0 else q


def pose_matrix(xyz_mm: Vector, quat: Vector) -> np.ndarray:
    """4x4 homogeneous transform of a position (mm) and quaternion."""
    transform = np.eye(4)
    transform[:3, :3] = quat_to_matrix(quat)
    transform[:3, 3] = np.asarray(xyz_mm, dtype=float)
    return transform


def matrix_pose(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz mm, quat) of a 4x4 homogeneous transform."""
    return transform[:3, 3].copy(), matrix_to_quat(transform[:3, :3])


def quat_angle_deg(a: Vector, b: Vector) -> float:
    """Rotation angle between two orientations (deg), sign of the quaternions ignored."""
    dot = abs(float(np.dot(unit_quat(a), unit_quat(b))))
    return math.degrees(2.0 * math.acos(min(1.0, dot)))


def slerp(a: Vector, b: Vector, fraction: float) -> np.ndarray:
    """Shortest-path spherical interpolation between two unit quaternions."""
    qa, qb = unit_quat(a), unit_quat(b)
    dot = float(np.dot(qa, qb))
    if dot < 0.0:
        qb, dot = -qb, -dot
    if dot > 1.0 - 1e-12:
        return unit_quat(qa + fraction * (qb - qa))
    theta = math.acos(dot)
    return (math.sin((1.0 - fraction) * theta) * qa + math.sin(fraction * theta) * qb) / math.sin(
        theta
    )


def unit_quat(quat: Vector) -> np.ndarray:
    q = np.asarray(quat, dtype=float)
    return q / np.linalg.norm(q)
