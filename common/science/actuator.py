"""The DEAP whisker actuator model the controller and the emulator share.

A dielectric elastomer's strain grows with the square of the applied voltage (electrostatic
pressure), so the whisk angle is quadratic in voltage: 0 V = full retraction (−range),
full-scale volts = full protraction (+range). The controller inverts it to turn an angle pattern
into voltage setpoints; the emulator applies it (plus a lag) to move its whiskers.
"""

from __future__ import annotations

import numpy as np

from bellabot.common.science.clamp import clamp

# Safety: the DEAP board's hardware limit, which the membranes are built for (V). Every voltage
# field and flag is bounded by it; a config's vmax_v is at most this.
BOARD_MAX_V = 4000.0


def voltage_to_angle(volts: np.ndarray, range_deg: float, full_scale_v: float) -> np.ndarray:
    fraction = clamp(np.asarray(volts, dtype=float) / full_scale_v, 0.0, 1.0) ** 2
    return -range_deg + 2.0 * range_deg * fraction


def angle_to_voltage(angle_deg: np.ndarray, range_deg: float, full_scale_v: float) -> np.ndarray:
    fraction = np.clip((np.asarray(angle_deg, dtype=float) + range_deg) / (2.0 * range_deg), 0, 1)
    return full_scale_v * np.sqrt(fraction)
