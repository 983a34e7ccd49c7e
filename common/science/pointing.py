"""The orient as the rig does it, and the camera's error signal.

The map gives a 2D estimate (x, y) in the camera plane; depth is unknown, so the orient takes the
estimate at the fixed perpendicular distance D and *points* the camera at (x, y, D). The camera
then sees the ball off-centre unless the ball lies on that ray. The map point whose orient centres
a 3D point c is therefore D·(c_x, c_y)/c_z, which depends on the contact's depth: for steeply
splayed (outer-circle) whiskers that depth changes strongly with whisk angle, a non-linearity the
linear fibre code cannot fully represent.
"""

from __future__ import annotations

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
    ray = pointing_rotation(target_xy, depth_mm) @ np.array([-error_mm[0], -error_mm[1], depth_mm])
    if ray[2] <= 0.0:
        return None
    onto_ray = depth_mm * ray[:2] / ray[2] - target_xy
    jacobian = np.empty((2, 2))
    for axis in range(2):
        nudged = np.array(target_xy, dtype=float)
        nudged[axis] += _JACOBIAN_STEP_MM
        jacobian[:, axis] = (orient_error(nudged, depth_mm, ray) - error_mm) / _JACOBIAN_STEP_MM
    linear = -np.linalg.lstsq(jacobian, error_mm, rcond=None)[0]
    limit = float(np.linalg.norm(onto_ray))
    length = float(np.linalg.norm(linear))
    return linear if length <= limit else linear * (limit / length)
