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

from bellabot.common.orient import shortest_rotation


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
