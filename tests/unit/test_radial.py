"""The radial contact estimate (issue 17, item 1, offline): the series model of follicle and
shaft agrees with the emulator's beam mechanics, the estimator inverts it, the calibration
routine fits each whisker's constants, and the offline experiment uses it only when asked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from bellabot.common.devices.sensor_board.codec import HALL_FULL_SCALE_COUNTS
from bellabot.common.offline.experiment import ExperimentConfig, WorldParams, run_experiment
from bellabot.common.offline.radial import RadialRoutine, RadialSession, RadialWorld
from bellabot.common.science.actuator import angle_to_voltage
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.radial import (
    NominalWhisker,
    RadialEstimator,
    follicle_slope,
    slope_from_frames,
    unit_compliance,
)
from bellabot.services.cli.main import experiment as experiment_command
from bellabot.services.sim.whisker_mechanics import WhiskerBeam, follicle_share, shaft_compliance
from bellabot.services.sim.world import RigWorld, RigWorldParams

pytestmark = pytest.mark.unit

NOMINAL = NominalWhisker()
TRUTH = WhiskerArray.from_spec(load_array_spec())
STEP_S = 0.002  # the emulator's 500 Hz


@pytest.mark.parametrize(("base", "tip"), [(1.3, 0.3), (1.0, 0.6), (0.8, 0.8)])
def test_the_closed_form_compliance_is_the_emulators_integrated_beam(base: float, tip: float):
    beam = WhiskerBeam(base_diameter_mm=base, tip_diameter_mm=tip, youngs_modulus_mpa=1.0)
    for r in (5.0, 40.0, 66.0, 99.0, 110.0):
        expected = shaft_compliance(beam, r)
        assert unit_compliance(np.array(r), 110.0, base, tip) == pytest.approx(expected, rel=1e-7)


def test_the_slope_is_the_follicles_share_of_the_turn_times_the_gain() -> None:
    beam = WhiskerBeam()
    radii = np.array([30.0, 66.0, 99.0])
    slopes = follicle_slope(radii, 110.0, 1.3, 0.3, 2000.0, 10.0, 2.0e6)
    shares = [follicle_share(beam, 10.0, float(r)) for r in radii]
    np.testing.assert_allclose(slopes / 2.0e6, shares, rtol=1e-7)
    assert np.all(np.diff(slopes) < 0)  # the farther out, the more the shaft bends instead


def test_with_the_true_constants_the_estimate_inverts_the_slope() -> None:
    estimator = RadialEstimator(np.full(2, 110.0), NOMINAL)
    for r in (20.0, 55.0, 80.0, 104.0):
        slope = float(follicle_slope(np.array(r), 110.0, 1.3, 0.3, 2000.0, 10.0, 2.0e6))
        assert estimator.estimate(1, slope).r_mm == pytest.approx(r, abs=0.01)


def _errors(seed: int, routine: RadialRoutine) -> np.ndarray:
    truth = WhiskerArray.from_spec(load_array_spec())
    session = RadialSession.start(truth, Belief.of(truth.spec, None), RadialWorld(), seed)
    session.run_routine(routine)
    rng = np.random.default_rng(seed + 1000)
    for _ in range(200):
        session.estimate(int(rng.integers(truth.count)), float(rng.uniform(0.6, 1.0)))
    return np.array(session.errors_mm)


def test_the_routine_fits_constants_off_nominal_over_many_seeds() -> None:
    """Gains ±15 %, follicles ±20 %, moduli ±10 % off nominal and 5 % slope noise: after the
    routine's 80 presses the median error stays under 3 mm and the 90th percentile under 8 mm
    on every one of 10 seeds, where the nominal constants alone do worse on the median."""
    fitted = [_errors(seed, RadialRoutine()) for seed in range(10)]
    nominal = [_errors(seed, RadialRoutine(taps=0)) for seed in range(10)]
    for errors in fitted:
        assert np.median(errors) < 3.0 and np.percentile(errors, 90) < 8.0
    assert np.median([np.median(e) for e in nominal]) > 1.5 * np.median(
        [np.median(e) for e in fitted]
    )


def test_a_calibration_slope_must_be_positive() -> None:
    estimator = RadialEstimator(np.full(1, 110.0), NOMINAL)
    with pytest.raises(ValueError, match="positive"):
        estimator.calibrate(0, 90.0, 0.0)


def test_the_experiment_uses_the_estimate_only_when_asked() -> None:
    truth = WhiskerArray.from_spec(load_array_spec())
    world = WorldParams(contact_fraction_min=0.6, contact_fraction_max=1.0)
    plain = run_experiment(ExperimentConfig(contacts=60, seed=4, world=world), truth)
    radial = run_experiment(ExperimentConfig(contacts=60, seed=4, world=world, radial=True), truth)
    assert plain.summary()["radial_error_mm"] is None and plain.summary()["radial"] is False
    # The same balls (the estimate's noise has a stream of its own), a different map estimate.
    assert [t.whisker for t in plain.trials] == [t.whisker for t in radial.trials]
    summary = radial.summary()["radial_error_mm"]
    assert summary["estimates"] == 60 and summary["routine_contacts"] == truth.count * 2 * 2
    assert 0 < summary["median"] <= summary["p90"]
    assert radial.final_rms != plain.final_rms


def test_the_cli_takes_radial_and_shaft_range_and_names_a_bad_one(tmp_path: Path) -> None:
    app = typer.Typer()
    app.command()(experiment_command)
    runner = CliRunner()
    bad = runner.invoke(app, ["--shaft-range", "0.6", "--out", str(tmp_path)])
    assert bad.exit_code != 0 and "--shaft-range" in bad.output
    bad = runner.invoke(app, ["--shaft-range", "0.9,1.5", "--out", str(tmp_path)])
    assert bad.exit_code != 0 and "contact_fraction_max" in bad.output
    done = runner.invoke(
        app,
        ["--radial", "--shaft-range", "0.6,1.0", "--contacts", "30", "--eval-contacts", "4",
         "--out", str(tmp_path)],
    )  # fmt: skip
    assert done.exit_code == 0, done.output
    assert "radial estimate error" in done.output


def _emulated_errors(seed: int, speed_deg_s: float, contacts: int = 30) -> np.ndarray:
    """Contacts on the emulator's whiskers (its numerical beam, friction, ringing, noise and
    per-shaft moduli) at random fractions of 60-100 %, each whisker swept through its ball at a
    steady speed; the slope from the 25 frames after onset, the radius from nominal constants."""
    rng = np.random.default_rng(seed)
    estimator = RadialEstimator(TRUTH.lengths, NOMINAL)
    errors = []
    while len(errors) < contacts:
        whisker, fraction = int(rng.integers(TRUTH.count)), float(rng.uniform(0.6, 1.0))
        touch_deg = float(rng.uniform(-10.0, 10.0))
        world = RigWorld(TRUTH, RigWorldParams(), seed=int(rng.integers(2**31)))
        point = TRUTH.shaft_point(np.array(whisker), np.array(touch_deg), fraction)
        sweep = TRUTH.sweep_direction(np.array(whisker), point)
        world.ball_world = world.to_world(point + world.params.ball_radius_mm * sweep)
        hall, angles, touched = [], [], False
        angle = touch_deg - 3.0
        for _ in range(2000):
            angle += speed_deg_s * STEP_S
            commanded = np.full(TRUTH.count, -TRUTH.whisk_range_deg)
            commanded[whisker] = angle
            volts = angle_to_voltage(commanded, TRUTH.whisk_range_deg, 4000.0)
            sample, onsets = world.step(STEP_S, volts, hv_enabled=True)
            touched = touched or any(onset.whisker == whisker for onset in onsets)
            if touched:
                hall.append(sample.hall_counts[whisker])
                angles.append(sample.angle_deg[whisker])
            if len(hall) == 25:
                break
        slope = slope_from_frames(np.array(hall), np.array(angles), HALL_FULL_SCALE_COUNTS)
        assert slope is not None, "a contact swept into must give a slope"
        estimate = estimator.estimate(whisker, slope)
        errors.append(abs(estimate.r_mm - fraction * float(TRUTH.lengths[whisker])))
    return np.array(errors)


@pytest.mark.parametrize(("seed", "speed_deg_s"), [(1, 100.0), (2, 250.0), (3, 250.0)])
def test_the_emulators_stream_gives_the_radius_from_nominal_constants(
    seed: int, speed_deg_s: float
) -> None:
    """The independent check: the emulator's mechanics are not the estimator's series model
    (numerical beam, friction and slip, ringing at onset, Hall and encoder noise), yet the
    slope of its stream gives the radius within the issue's bounds. Its Hall gain and follicle
    are the design's nominal values and its moduli ±10 % off, so nothing is calibrated here.
    Measured over seeds 1-5 (30 contacts each, 50-250 °/s): medians 1.2-2.0 mm, p90 3.3-5.5 mm."""
    errors = _emulated_errors(seed, speed_deg_s)
    assert np.median(errors) <= 4.0 and np.percentile(errors, 90) <= 10.0
