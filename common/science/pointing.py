"""The orient as the rig does it, and the camera's error signal.

The map gives a 2D estimate (x, y) in the camera plane; depth is unknown, so the orient takes the
estimate at the fixed perpendicular distance D and *points* the camera at (x, y, D). The camera
then sees the ball off-centre unless the ball lies on that ray. The map point whose orient centres
a 3D point c is therefore D·(c_x, c_y)/c_z, which depends on the contact's depth: for steeply
splayed (outer-circle) whiskers that depth changes strongly with whisk angle, a non-linearity the
linear fibre code cannot fully represent.
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np

from bellabot.common.science.orient import shortest_rotation


class OrientModel(StrEnum):
    """POINT turns the camera towards (x, y, D), as the rig's neck does; TRANSLATE slides the head
    in the camera plane instead (a control: it makes the fixed depth a mere rescaling)."""

    POINT = "point"
    TRANSLATE = "translate"


def pointing_rotation(target_xy: np.ndarray, depth_mm: float) -> np.ndarray:
    """Rotation (columns: the camera's axes in the head frame) that aims the optical axis at
    (x, y, depth), turning about the axis perpendicular to both (the shortest rotation)."""
    aim = np.array([target_xy[0], target_xy[1], depth_mm], dtype=float)
    return shortest_rotation(np.array([0.0, 0.0, 1.0]), aim)


# The shortest turn of the optical axis z onto an aim (x, y, D), as (k_x, k_y, cos, sin): about
# the unit axis (k_x, k_y, 0) ∝ z × aim (for an aim along ±z, the y axis), by the angle whose
# cosine and sine are given. Plain floats: the offline loop turns the camera several times per
# contact, and NumPy's per-call cost on 3-vectors outweighs the arithmetic many times over.
AimTurn = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


def aim_turn(target_x: float, target_y: float, depth_mm: float) -> AimTurn:
    """The turn of `pointing_rotation(target, depth)`, in plain floats."""
    norm = math.sqrt(target_x * target_x + target_y * target_y + depth_mm * depth_mm)
    bx, by, cos = target_x / norm, target_y / norm, depth_mm / norm
    sin = math.sqrt(bx * bx + by * by)
    if sin < 1e-12:
        return 0.0, 1.0, (1.0 if cos > 0 else -1.0), 0.0
    return -by / sin, bx / sin, cos, sin


def turned(turn: AimTurn, vector: Vec3, inverse: bool = False) -> Vec3:
    """R·v (R^T·v if inverse: a head-frame point in the turned camera's frame), by Rodrigues:
    v cos ± (k × v) sin + k (k · v)(1 − cos)."""
    kx, ky, cos, sin = turn
    vx, vy, vz = vector
    sin = -sin if inverse else sin
    along = (kx * vx + ky * vy) * (1.0 - cos)
    return (
        vx * cos + ky * vz * sin + kx * along,
        vy * cos - kx * vz * sin + ky * along,
        vz * cos + (kx * vy - ky * vx) * sin,
    )


def ball_offset_mm(rotation: np.ndarray, ball_head: np.ndarray, depth_mm: float) -> np.ndarray:
    """Where the ball appears in the camera after the orient, as mm at the fixed depth."""
    in_camera = rotation.T @ ball_head
    return depth_mm * in_camera[:2] / in_camera[2]


def orient_error(
    target_xy: np.ndarray,
    depth_mm: float,
    ball_head: np.ndarray,
    model: OrientModel = OrientModel.POINT,
) -> np.ndarray:
    """Error e = desired (image centre) − observed ball position, mm in the camera plane."""
    if model is OrientModel.TRANSLATE:
        return -depth_mm * (ball_head[:2] - target_xy) / ball_head[2]
    return -ball_offset_mm(pointing_rotation(target_xy, depth_mm), ball_head, depth_mm)


def ideal_map_point(
    points_head: np.ndarray, depth_mm: float, model: OrientModel = OrientModel.POINT
) -> np.ndarray:
    """The map point(s) whose orient would centre each 3D point: D·(x, y)/z when pointing,
    (x, y) when translating."""
    points_head = np.asarray(points_head, dtype=float)
    if model is OrientModel.TRANSLATE:
        return points_head[..., :2].copy()
    return depth_mm * points_head[..., :2] / points_head[..., 2:3]


# Finite-difference step for the orient's Jacobian (mm in the map; the orient is smooth).
_JACOBIAN_STEP_MM = 0.5
# A Jacobian whose determinant is below this fraction of its largest entry squared is treated
# as singular (solved by least squares rather than inverted).
_SINGULAR = 1e-12


def map_miss(
    target_xy: np.ndarray, error_mm: np.ndarray, depth_mm: float, orient: OrientModel
) -> np.ndarray | None:
    """How far the orient target should have moved to cancel the error: −J⁻¹e, or None if the
    error says nothing usable (the ball's ray points behind the head).

    Pointing: the camera looked at (target, D) and saw the ball at −e (mm at D), so the ball lies
    on the ray R(target)·(−e, D); J = ∂e/∂target is taken by differences with the ball on that
    ray. Linearising (rather than moving the target onto the ray) keeps the average over many
    contacts where the camera's error averages to zero, which stays nearer the tip when contacts
    land far down the shaft. The step never exceeds the move onto the ray, which bounds it where
    J is nearly singular (far off the optical axis). Translating: e is already the miss, negated.
    """
    error_mm = np.asarray(error_mm, dtype=float)
    if orient is OrientModel.TRANSLATE:
        return -error_mm
    tx, ty = float(target_xy[0]), float(target_xy[1])
    ex, ey = float(error_mm[0]), float(error_mm[1])
    ray = turned(aim_turn(tx, ty, depth_mm), (-ex, -ey, depth_mm))
    if ray[2] <= 0.0:
        return None
    onto_x, onto_y = depth_mm * ray[0] / ray[2] - tx, depth_mm * ray[1] / ray[2] - ty
    columns = []
    for nx, ny in ((tx + _JACOBIAN_STEP_MM, ty), (tx, ty + _JACOBIAN_STEP_MM)):
        # orient_error(nudged, depth, ray): −(the ray's point as seen from the nudged orient).
        sx, sy, sz = turned(aim_turn(nx, ny, depth_mm), ray, inverse=True)
        columns.append(
            (
                (-depth_mm * sx / sz - ex) / _JACOBIAN_STEP_MM,
                (-depth_mm * sy / sz - ey) / _JACOBIAN_STEP_MM,
            )
        )
    (j00, j10), (j01, j11) = columns
    det = j00 * j11 - j01 * j10
    if abs(det) > _SINGULAR * max(abs(j00), abs(j01), abs(j10), abs(j11)) ** 2:
        # J⁻¹e in closed form; a (nearly) singular J takes the least-squares solution.
        linear = -np.array([(j11 * ex - j01 * ey) / det, (j00 * ey - j10 * ex) / det])
    else:
        jacobian = np.array([[j00, j01], [j10, j11]])
        linear = -np.linalg.lstsq(jacobian, error_mm, rcond=None)[0]
    limit = math.hypot(onto_x, onto_y)
    length = math.hypot(float(linear[0]), float(linear[1]))
    return linear if length <= limit else linear * (limit / length)
