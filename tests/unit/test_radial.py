"""The radial contact estimate (issue 17, item 1, offline): the series model of follicle and
shaft agrees with the emulator's beam mechanics, the estimator inverts it, the calibration
routine fits each whisker's constants, and the offline experiment uses it only when asked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from bellabot.common.offline.experiment import ExperimentConfig, WorldParams, run_experiment
from bellabot.common.offline.radial import RadialRoutine, RadialSession, RadialWorld
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.radial import (
    NominalWhisker,
    RadialEstimator,
    follicle_slope,
    unit_compliance,
)
from bellabot.services.cli.main import experiment as experiment_command
from bellabot.services.sim.whisker_mechanics import WhiskerBeam, follicle_share, shaft_compliance

pytestmark = pytest.mark.unit

NOMINAL = NominalWhisker()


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
    session = RadialSession.start(truth, truth, RadialWorld(), seed)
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
