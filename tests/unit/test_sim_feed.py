"""The emulated sensor board sends each world sample once, in order, at the step's own time
(services/sim/rig.py): the world thread offers every step's sample to the board as it makes it.
A board that pulled samples on its own clock repeated one when the world thread ran late under
load, and a repeated noisy sample above threshold, five times over, was a contact nobody made."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from support import unserved_sim_config

from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.services.sim.rig import RigSim
from bellabot.services.sim.rig_world import Sample

pytestmark = pytest.mark.unit

TRUTH = WhiskerArray.from_spec(load_array_spec())
STEP_S = 0.002


class CrossedWiring:
    """A stand-in wiring: every channel's Hall sign flipped, so a crossing shows."""

    def to_board(self, hall: np.ndarray, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return -hall, angle


def test_every_world_step_offers_its_own_sample_once_at_its_time_through_the_wiring() -> None:
    sim = RigSim(unserved_sim_config(), TRUTH)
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


@pytest.mark.parametrize("together", [1, 2, 3])
def test_the_world_thread_steps_each_deadline_once_in_order_never_before_it(together: int) -> None:
    """Each step is the world at its own deadline, one period after the last: the arm's pose and
    the frame's stamp are of that time, so a step may run late (with the frames it is written
    with) but never before its time has come."""
    config = unserved_sim_config(frames_per_write=together)
    sim = RigSim(config, TRUTH)
    calls: list[tuple[float, float]] = []

    def record(period_s: float, at: float | None = None) -> list:
        assert at is not None
        calls.append((at, time.monotonic()))
        if len(calls) >= 60:
            sim._stop.set()
        return []

    sim.step = record  # type: ignore[method-assign]
    runner = threading.Thread(target=sim._run)
    try:
        runner.start()
        runner.join(timeout=10.0)
        assert not runner.is_alive(), "the world thread did not stop"
    finally:
        sim._stop.set()
        sim.close()
    deadlines = np.array([at for at, _ in calls])
    ran = np.array([now for _, now in calls])
    assert len(calls) >= 60 and len(calls) % together == 0
    assert np.all(ran >= deadlines), "a step ran before its deadline"
    np.testing.assert_allclose(np.diff(deadlines), 1.0 / config.step_hz, rtol=1e-6)
