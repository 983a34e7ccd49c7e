"""The emulator's whisker bends (services/sim/rig_world.py): a contact pins the shaft, the follicle
and the tapered shaft share the turn, and the Hall signal follows the follicle's rotation. Pure
state stepped in process, sensor noise and ringing off so the signal is the mechanics alone."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError

from bellabot.common.offline.experiment import Placement
from bellabot.common.science.actuator import angle_to_voltage
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.radial import NominalWhisker
from bellabot.services.sim.rig_world import (
    ActuatorParams,
    ExploreLag,
    HallParams,
    RigWorld,
    RigWorldParams,
    WhiskerParams,
)

TRUTH = WhiskerArray.from_spec(load_array_spec())
QUIET = HallParams(
    noise_counts=0.0,
    reafferent_counts_per_deg_s=0.0,
    ring_counts_per_mm_s=0.0,
    encoder_noise_deg=0.0,
    gain_tolerance=0.0,
)
EXACT = WhiskerParams(stiffness_tolerance=0.0, follicle_tolerance=0.0)  # every whisker nominal
WHISKER = 2  # whisker 3: inner, straight
TOUCH_DEG = 0.0
STEP_S = 0.002


def quiet_world(whisker: WhiskerParams = EXACT) -> RigWorld:
    params = RigWorldParams(actuator=ActuatorParams(lag_s=0.0005), hall=QUIET, whisker=whisker)
    return RigWorld(TRUTH, params, seed=5)


def stand_ball(world: RigWorld, fraction: float, tilt_deg: float = 0.0) -> None:
    """The ball touching WHISKER at TOUCH_DEG and `fraction`, from the sweep side, its centre
    tilted `tilt_deg` from the sweep direction towards the whisk axis."""
    touch = TRUTH.shaft_point(np.array(WHISKER), np.array(TOUCH_DEG), fraction)
    sweep = TRUTH.sweep_direction(np.array(WHISKER), touch)
    tilt = np.radians(tilt_deg)
    direction = np.cos(tilt) * sweep + np.sin(tilt) * TRUTH.axes[WHISKER]
    world.ball_world = world.to_world(touch + world.params.ball_radius_mm * direction)


def turn(world: RigWorld, to_deg: float, from_deg: float = TOUCH_DEG - 2.0) -> np.ndarray:
    """Sweep WHISKER slowly from `from_deg` to `to_deg` (the others retracted) and return its Hall
    counts there, once settled."""
    hall = np.zeros(2)
    onsets = []
    steps = max(1, round(abs(to_deg - from_deg) / 0.05))
    for angle in np.linspace(from_deg, to_deg, steps + 1):
        angles = np.full(TRUTH.count, -TRUTH.whisk_range_deg)
        angles[WHISKER] = angle
        volts = angle_to_voltage(angles, TRUTH.whisk_range_deg, 4000.0)
        for _ in range(4):
            sample, new = world.step(STEP_S, volts, hv_enabled=True)
            onsets += new
            hall = sample.hall_counts[WHISKER].astype(float)
    world.onsets = onsets
    return hall


def test_a_contact_near_the_base_reads_more_per_degree_than_one_near_the_tip() -> None:
    """A rigid whisker's Hall signal grows with the contact's radius (∝ r·Δφ); a real shaft on a
    compliant follicle is the other way round: far out, the shaft bends and takes the turn."""
    signals = {}
    for fraction in (0.3, 0.95):
        world = quiet_world()
        stand_ball(world, fraction)
        signals[fraction] = np.hypot(*turn(world, TOUCH_DEG + 1.0))
    assert signals[0.95] > 500, "a tip contact must still stand out of the noise"
    assert signals[0.3] > 2 * signals[0.95]


def test_the_hall_signal_is_the_follicle_rotation_of_the_closed_form() -> None:
    """Uniform shaft, no tolerance: θ_f = Δφ / (1 + r·k_f / 3EI), times the Hall gain, on the
    sweep axis (the push comes from the ball, against the sweep)."""
    diameter, modulus, follicle = 0.8, 2000.0, 10.0
    world = quiet_world(
        WhiskerParams(
            base_diameter_mm=diameter,
            tip_diameter_mm=diameter,
            youngs_modulus_mpa=modulus,
            follicle_nmm_per_rad=follicle,
            stiffness_tolerance=0.0,
            follicle_tolerance=0.0,
        )
    )
    fraction = 0.8
    stand_ball(world, fraction)
    hall = turn(world, TOUCH_DEG + 1.5)
    r_mm = fraction * TRUTH.lengths[WHISKER]
    ei = modulus * np.pi * diameter**4 / 64
    past_touch = np.radians(1.5)
    expected = past_touch / (1 + r_mm * follicle / (3 * ei)) * world.params.hall.counts_per_rad
    assert -hall[0] == pytest.approx(expected, rel=0.03)
    assert abs(hall[1]) < 0.01 * abs(hall[0])


def test_the_contact_is_reported_where_it_happened_and_lets_go_as_the_whisker_turns_back() -> None:
    world = quiet_world()
    stand_ball(world, 0.9)
    pressed = turn(world, TOUCH_DEG + 1.0)
    assert np.hypot(*pressed) > 500
    assert len(world.onsets) == 1
    onset = world.onsets[0]
    assert onset.whisker == WHISKER
    assert onset.whisk_angle_deg == pytest.approx(TOUCH_DEG, abs=0.1)
    touch = TRUTH.shaft_point(np.array(WHISKER), np.array(TOUCH_DEG), 0.9)
    assert np.linalg.norm(onset.contact_head_mm - touch) < 0.5
    released = turn(world, TOUCH_DEG - 1.0, from_deg=TOUCH_DEG + 1.0)
    assert np.all(released == 0)
    assert np.isnan(world.pin_fraction[WHISKER])


def test_an_oblique_contact_slips_along_the_ball_under_low_friction() -> None:
    """The ball met 40° off the sweep direction: with friction enough (tan 40° < μ) the pin
    holds and the push stays along the sweep; frictionless, the pin slides around the ball and
    only the ball's normal where it has got to pushes, weaker and towards the whisk axis."""
    results = {}
    for friction in (2.0, 0.0):
        world = quiet_world(WhiskerParams(stiffness_tolerance=0.0, friction=friction))
        stand_ball(world, 0.9, tilt_deg=40.0)
        pinned_at = None
        hall = np.zeros(2)
        for target in (TOUCH_DEG + 0.2, TOUCH_DEG + 1.5):
            hall = turn(world, target, from_deg=TOUCH_DEG - 2.0 if pinned_at is None else 0.2)
            if pinned_at is None:
                pinned_at = world.pin_world[WHISKER].copy()
        slid = float(np.linalg.norm(world.pin_world[WHISKER] - pinned_at))
        normal = world.to_head(world.pin_world[WHISKER]) - world.ball_in_camera()
        sweep = TRUTH.sweep_direction(np.array(WHISKER), world.to_head(world.pin_world[WHISKER]))
        results[friction] = (hall, slid, normal @ TRUTH.axes[WHISKER] / (normal @ sweep))
    (held, held_slid, _), (free, free_slid, normal_ratio) = results[2.0], results[0.0]
    assert held_slid < 0.01
    assert free_slid > 0.2
    assert abs(held[1]) < 0.05 * abs(held[0])
    assert free[1] / free[0] == pytest.approx(normal_ratio, rel=0.02)
    assert abs(normal_ratio) > np.tan(np.radians(40.0))
    assert np.hypot(*free) < np.hypot(*held)


def test_each_whisker_is_a_little_stiffer_or_softer_seeded_by_the_sims_seed() -> None:
    params = RigWorldParams()
    moduli = {
        seed: np.array([b.youngs_modulus_mpa for b in RigWorld(TRUTH, params, seed).beams])
        for seed in (5, 6)
    }
    again = np.array([b.youngs_modulus_mpa for b in RigWorld(TRUTH, params, 5).beams])
    nominal = params.whisker.youngs_modulus_mpa
    assert np.array_equal(moduli[5], again)
    assert not np.allclose(moduli[5], moduli[6])
    for values in moduli.values():
        assert np.all(np.abs(values / nominal - 1) <= params.whisker.stiffness_tolerance)
        assert np.std(values / nominal) > 0.02


def test_a_printed_heads_follicles_and_gains_are_off_the_design_by_their_tolerances() -> None:
    """Each emulated whisker's follicle and Hall gain are drawn once from the seed within the
    head's tolerances (the offline radial world's), the same for the same seed."""
    params = RigWorldParams()
    world = RigWorld(TRUTH, params, seed=7)
    follicle, gain = params.whisker.follicle_nmm_per_rad, params.hall.counts_per_rad
    off_follicle = np.abs(world.follicles / follicle - 1.0)
    off_gain = np.abs(world.gains / gain - 1.0)
    assert off_follicle.max() <= params.whisker.follicle_tolerance
    assert off_gain.max() <= params.hall.gain_tolerance
    assert off_follicle.max() > 0.5 * params.whisker.follicle_tolerance, "they do vary"
    assert off_gain.max() > 0.5 * params.hall.gain_tolerance
    again = RigWorld(TRUTH, params, seed=7)
    assert again.follicles.tolist() == world.follicles.tolist()
    assert again.gains.tolist() == world.gains.tolist()


@pytest.mark.parametrize(
    ("design_field", "model", "field", "beyond"),
    [
        ("base_diameter_mm", WhiskerParams, "base_diameter_mm", 10.5),
        ("tip_diameter_mm", WhiskerParams, "tip_diameter_mm", 10.5),
        ("youngs_modulus_mpa", WhiskerParams, "youngs_modulus_mpa", 1.1e5),
        ("follicle_nmm_per_rad", WhiskerParams, "follicle_nmm_per_rad", 1.1e4),
        ("hall_counts_per_rad", HallParams, "counts_per_rad", None),
    ],
)
def test_the_emulated_whisker_takes_the_designs_values_within_the_designs_bounds(
    design_field: str, model: type[BaseModel], field: str, beyond: float | None
) -> None:
    """The head is built to the design (NominalWhisker): the same defaults, the same refusals."""
    assert getattr(model(), field) == getattr(NominalWhisker(), design_field)
    for bad in (0.0, -1.0) if beyond is None else (0.0, -1.0, beyond):
        with pytest.raises(ValidationError, match=field):
            model(**{field: bad})
        with pytest.raises(ValidationError, match=design_field):
            NominalWhisker(**{design_field: bad})


def test_an_asked_ball_is_checked_over_the_explore_lags_the_rig_has_shown() -> None:
    """On a loaded machine the head sets off later after the whisking on some explores than on
    others; a ball that the asked whisker meets first only at the median lag was met by its
    outer neighbour on the rig (whisker 6 at +6° by whisker 16, 1 trial in 24), and whisker 10
    met whisker 2's at rest 0.16 s into the explore, the whisking started late. A spot counts
    as the asked whisker's only if that whisker meets it first from the earliest lag the
    explore has shown, less a margin that lets the head set off before the whisking, to the
    latest and a margin beyond."""
    world = RigWorld(TRUTH, RigWorldParams(), seed=5)
    world.explore_lag.lags_s = [0.005, 0.012, 0.02]
    spread = world.explore_lag.spread_s()
    assert spread.tolist() == pytest.approx(
        [0.005 - ExploreLag.EARLY_MARGIN_S, 0.012, 0.02 + ExploreLag.LATE_MARGIN_S]
    )
    assert spread[0] < -0.1, "the whisking may start 0.15 s after the head set off"
    spots = [
        Placement(whisker, angle, fraction, True)
        for whisker in range(8)  # the inner ring, whose protracted tips the outer ring shades
        for angle in (0.0, 6.0)
        for fraction in (0.9, 0.93, 0.95)
    ]
    by_lag = {spot: world.first_met_by_lag(spot, spread) for spot in spots}
    at_median = {spot: met[1] for spot, met in by_lag.items()}
    differing = [s for s, met in by_lag.items() if at_median[s] == s.whisker and len(set(met)) > 1]
    steady = [s for s, met in by_lag.items() if set(met) == {s.whisker}]
    assert differing and steady, "the head has both kinds of spot"
    assert all(world.first_met(spot) != spot.whisker for spot in differing)
    assert all(world.first_met(spot) == spot.whisker for spot in steady)
