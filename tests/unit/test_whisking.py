"""The deap service's pure core: the whisking pattern and the setpoint limiter."""

from __future__ import annotations

import numpy as np
import pytest

from bellabot.common.science.actuator import angle_to_voltage, voltage_to_angle
from bellabot.common.science.whisking import SetpointLimiter, pattern_voltages, whisk_angle


def test_limiter_clamps_to_vmax_and_limits_slew() -> None:
    limiter = SetpointLimiter(channels=3, vmax_v=3000.0, slew_v_per_s=10_000.0, max_dt_s=0.04)
    out = limiter.step(np.array([5000.0, 500.0, -20.0]), dt_s=0.02)
    assert out == pytest.approx([200.0, 200.0, 0.0]), "each channel moves at most 200 V in 20 ms"
    for _ in range(100):
        out = limiter.step(np.array([5000.0, 500.0, -20.0]), dt_s=0.02)
    assert out == pytest.approx([3000.0, 500.0, 0.0])
    down = limiter.step(np.zeros(3), dt_s=0.01)
    assert down == pytest.approx([2900.0, 400.0, 0.0])


def test_a_stall_is_never_a_step() -> None:
    """A loop that resumes after 0.4 s slews over at most max_dt_s, not over the stall."""
    limiter = SetpointLimiter(channels=2, vmax_v=3000.0, slew_v_per_s=4000.0, max_dt_s=0.04)
    out = limiter.step(np.array([3000.0, 3000.0]), dt_s=0.4)
    assert out == pytest.approx([160.0, 160.0])
    assert limiter.max_step_v == pytest.approx(160.0)


def test_the_limiter_restarts_from_what_the_board_reports() -> None:
    limiter = SetpointLimiter(channels=2, vmax_v=3000.0, slew_v_per_s=4000.0, max_dt_s=0.04)
    for _ in range(50):
        limiter.step(np.array([3000.0, 3000.0]), dt_s=0.02)
    limiter.restart_from(np.zeros(2))
    assert limiter.step(np.array([3000.0, 3000.0]), dt_s=0.02) == pytest.approx([80.0, 80.0])


def test_pattern_sweeps_the_range_and_inverts_the_actuator() -> None:
    angles = [whisk_angle(t, 2.0, 20.0, 20.0) for t in np.linspace(0.0, 0.5, 101)]
    assert min(angles) == pytest.approx(-20.0) and max(angles) == pytest.approx(20.0)
    volts = pattern_voltages(0.125, 20, 2.0, 20.0, 20.0, 4000.0)
    assert voltage_to_angle(volts, 20.0, 4000.0) == pytest.approx(np.zeros(20), abs=1e-9)
    assert angle_to_voltage(np.array([-20.0, 20.0]), 20.0, 4000.0) == pytest.approx([0.0, 4000.0])
