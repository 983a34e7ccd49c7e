"""Whisking pattern → voltage setpoints, within the DEAP board's limits (pure)."""

from __future__ import annotations

import math

import numpy as np

from bellabot.common.actuator import angle_to_voltage


def whisk_angle(t_s: float, frequency_hz: float, amplitude_deg: float, range_deg: float) -> float:
    """Symmetric sinusoidal whisking, starting retracted (−amplitude) at t = 0."""
    angle = -amplitude_deg * math.cos(2.0 * math.pi * frequency_hz * t_s)
    return float(np.clip(angle, -range_deg, range_deg))


class SetpointLimiter:
    """Clamps setpoints to [0, vmax] and their change to slew_v_per_s; remembers the last output.

    The clamp is the service's safety limit (below the board's own hardware limit); the slew limit
    protects the membranes from voltage steps."""

    def __init__(self, channels: int, vmax_v: float, slew_v_per_s: float) -> None:
        if vmax_v <= 0 or slew_v_per_s <= 0:
            raise ValueError("vmax_v and slew_v_per_s must be positive")
        self.vmax_v = vmax_v
        self.slew_v_per_s = slew_v_per_s
        self.last = np.zeros(channels)

    def step(self, wanted_v: np.ndarray, dt_s: float) -> np.ndarray:
        wanted = np.clip(np.asarray(wanted_v, dtype=float), 0.0, self.vmax_v)
        limit = self.slew_v_per_s * max(dt_s, 0.0)
        self.last = np.clip(self.last + np.clip(wanted - self.last, -limit, limit), 0, self.vmax_v)
        return self.last.copy()

    def reset(self) -> None:
        self.last[:] = 0.0


def pattern_voltages(
    t_s: float,
    channels: int,
    frequency_hz: float,
    amplitude_deg: float,
    range_deg: float,
    full_scale_v: float,
) -> np.ndarray:
    """Every whisker whisking in phase (as in the paper's explore phase)."""
    angle = whisk_angle(t_s, frequency_hz, amplitude_deg, range_deg)
    return angle_to_voltage(np.full(channels, angle), range_deg, full_scale_v)
