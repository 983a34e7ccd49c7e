"""Chessboard calibration of the head camera's intrinsics (OpenCV's Zhang method)."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numpy as np

from bellabot.common.devices.camera.intrinsics import Intrinsics

logger = logging.getLogger("bellabot.camera")

DEFAULT_MIN_VIEWS = 10  # fewer views leave the focal length and principal point poorly pinned
_FIND_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
# k3 stays zero: with a few dozen views of a flat board it mostly absorbs noise on normal lenses.
_CALIBRATION_FLAGS = cv2.CALIB_FIX_K3


class CalibrationError(ValueError):
    """The images cannot yield a calibration; the message says why in one line."""


def board_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """(N, 3) inner-corner positions in the board frame, row by row as OpenCV returns them."""
    columns, rows = pattern
    grid = np.mgrid[0:columns, 0:rows].T.reshape(-1, 2) * square_mm
    return np.concatenate([grid, np.zeros((len(grid), 1))], axis=1).astype(np.float32)


def find_corners(image: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners (N, 1, 2) of the chessboard, or None if it is not fully seen."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=_FIND_FLAGS)
    if not found:
        return None
    return cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), _SUBPIX_CRITERIA)


def calibrate_from_images(
    images: Sequence[np.ndarray],
    pattern: tuple[int, int] = (9, 6),
    square_mm: float = 20.0,
    min_views: int = DEFAULT_MIN_VIEWS,
) -> tuple[Intrinsics, float]:
    """Intrinsics and RMS reprojection error (px) from views of a chessboard with pattern corners.

    pattern counts inner corners (columns, rows); views where the whole board is not found are
    skipped and logged.
    """
    if pattern[0] < 2 or pattern[1] < 2:
        raise CalibrationError(f"pattern needs at least 2x2 inner corners, got {pattern}")
    if square_mm <= 0:
        raise CalibrationError(f"square size must be positive, got {square_mm} mm")
    if not images:
        raise CalibrationError("no images to calibrate from")
    height, width = images[0].shape[:2]
    object_points = board_points(pattern, square_mm)
    image_points = []
    for index, image in enumerate(images):
        if image.shape[:2] != (height, width):
            raise CalibrationError(
                f"image {index} is {image.shape[1]}x{image.shape[0]}, the first is {width}x{height}"
            )
        corners = find_corners(image, pattern)
        if corners is None:
            logger.info("calibration: image %d shows no complete %dx%d board", index, *pattern)
            continue
        image_points.append(corners)
    if len(image_points) < min_views:
        raise CalibrationError(
            f"only {len(image_points)} of {len(images)} images show the whole "
            f"{pattern[0]}x{pattern[1]} board; need at least {min_views}"
        )
    rms, matrix, dist, _, _ = cv2.calibrateCamera(
        [object_points] * len(image_points),
        image_points,
        (width, height),
        None,
        None,
        flags=_CALIBRATION_FLAGS,
    )
    intrinsics = Intrinsics(
        width=width,
        height=height,
        fx=float(matrix[0, 0]),
        fy=float(matrix[1, 1]),
        cx=float(matrix[0, 2]),
        cy=float(matrix[1, 2]),
        dist=[float(value) for value in np.ravel(dist)],
    )
    logger.info(
        "calibration from %d views: fx=%.2f fy=%.2f cx=%.2f cy=%.2f rms=%.3f px",
        len(image_points),
        intrinsics.fx,
        intrinsics.fy,
        intrinsics.cx,
        intrinsics.cy,
        rms,
    )
    return intrinsics, float(rms)
