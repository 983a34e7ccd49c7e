"""The emulated sensor board sends each world sample once, in order, at the step's own time
(services/sim/rig.py): the world thread offers every step's sample to the board as it makes it.
A board that pulled samples on its own clock repeated one when the world thread ran late under
load, and a repeated noisy sample above threshold, five times over, was a contact nobody made."""

from __future__ import annotations

import numpy as np
import pytest

from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.services.sim.rig import RigSim, SimConfig
from bellabot.services.sim.rig_world import Sample

pytestmark = pytest.mark.unit

TRUTH = WhiskerArray.from_spec(load_array_spec())
STEP_S = 0.002


class CrossedWiring:
    """A stand-in wiring: every channel's Hall sign flipped, so a crossing shows."""

    def to_board(self, hall: np.ndarray, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return -hall, angle


def test_every_world_step_offers_its_own_sample_once_at_its_time_through_the_wiring() -> None:
    config = SimConfig(
        abb_port=0, abb_logger_port=0, sensor_port=0, deap_port=0, camera_port=0, pty=False
    )
    sim = RigSim(config, TRUTH)
    made: list[Sample] = []
    offered: list[tuple[np.ndarray, np.ndarray, float]] = []
    world_step = sim.world.step

    def step_and_keep(*args: object) -> tuple[Sample, list]:
        sample, onsets = world_step(*args)  # type: ignore[arg-type]
        made.append(sample)
        return sample, onsets

    sim.world.step = step_and_keep  # type: ignore[method-assign]
    sim.sensor.offer = lambda hall, angle, at: offered.append((hall, angle, at))  # type: ignore[method-assign]
    sim.wiring = CrossedWiring()  # type: ignore[assignment]
    try:
        times = [100.0 + STEP_S * i for i in range(1, 9)]
        for at in times:
            sim.step(STEP_S, at)
    finally:
        sim.close()
    assert [at for _, _, at in offered] == times
    assert len(made) == len(times)
    for (hall, angle, _), sample in zip(offered, made, strict=True):
        np.testing.assert_array_equal(hall, -sample.hall_counts)
        np.testing.assert_array_equal(angle, sample.angle_deg)
