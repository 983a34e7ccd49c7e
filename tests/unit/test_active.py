"""Active placement (issue 17, item 2, offline): the learner asks for the touch that would shrink
its uncertainty about the orient targets most; the frozen evaluation stays random; the rig says
plainly that it cannot place that way yet."""

from __future__ import annotations

import numpy as np
import pytest
import typer
from pydantic import ValidationError
from typer.testing import CliRunner

from bellabot.common.offline.experiment import (
    ExperimentConfig,
    TrainingProtocol,
    WorldParams,
    placements,
    run_experiment,
    run_placements,
)
from bellabot.common.science.active import ActivePlacement
from bellabot.common.science.belief import Belief
from bellabot.common.science.cycle import CalibrationCycle
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import make_learner
from bellabot.services.cli.ops import demo as demo_command
from bellabot.services.sim.rig import SimConfig

pytestmark = pytest.mark.unit

TRUTH = WhiskerArray.from_spec(load_array_spec())


def trained(name: str, contacts: int, seed: int = 2):
    config = ExperimentConfig(contacts=contacts, seed=seed)
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
    learner = make_learner(
        name, config.map, config.beta, orient_depth_mm=belief.depth_mm, assumed=belief.assumed()
    )
    run_experiment(config, TRUTH, learner)
    return learner, belief


def candidates(learner, belief, count: int = 12):
    rng = np.random.default_rng(5)
    whiskers = rng.integers(TRUTH.count, size=count)
    angles = rng.uniform(-12.0, 12.0, count)
    estimates = belief.assumed().assumed_tip(whiskers, angles)[:, :2]
    return learner.features(estimates, whiskers, angles)


def test_the_geometry_learners_gain_is_the_variance_one_touch_removes() -> None:
    learner, belief = trained("geometry", 15)
    features = candidates(learner, belief)
    size = learner.covariance.shape[0]
    jacobians = []
    for whisker, angle, _x, _y, fraction in features.tolist():
        tip, turned = learner._tip_and_turned(int(whisker), angle, fraction)
        projection = learner._projection(tip)
        full = np.zeros((2, size))
        full[:, 4 * int(whisker) : 4 * int(whisker) + 4] = np.hstack(
            [projection[:, :2], projection @ turned]
        )
        jacobians.append(full)
    covariance = learner.covariance

    def summed(matrix: np.ndarray) -> float:
        return sum(float(np.trace(h @ matrix @ h.T)) for h in jacobians)

    expected = []
    for h in jacobians:
        innovation = h @ covariance @ h.T + learner.noise_mm**2 * np.eye(2)
        after = covariance - covariance @ h.T @ np.linalg.solve(innovation, h @ covariance)
        expected.append(summed(covariance) - summed(after))
    np.testing.assert_allclose(learner.touch_gains(features), expected, rtol=1e-9)


def test_a_bayesian_learners_gain_is_the_variance_one_touch_removes() -> None:
    learner, belief = trained("polar", 15)
    phi = candidates(learner, belief)[:, : learner.n_basis]
    covariance = learner.covariance
    expected = []
    for row in phi:
        spread = covariance @ row
        after = covariance - np.outer(spread, spread) / (row @ spread + learner.noise_var)
        expected.append(2.0 * sum(float(p @ (covariance - after) @ p) for p in phi))
    np.testing.assert_allclose(learner.touch_gains(phi), expected, rtol=1e-9)


def test_a_learner_without_a_posterior_gets_coverage() -> None:
    """The paper's filter has no posterior: each touch is the candidate farthest from every
    earlier one, so no candidate is asked for twice before every one has been."""
    config = ExperimentConfig()
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
    cycle = CalibrationCycle(belief, make_learner("paper", config.map, config.beta))
    chooser = ActivePlacement(cycle, 12.0, np.random.default_rng(0))
    picks = [chooser.choose() for _ in range(len(chooser.whiskers))]
    assert len(set(picks)) == len(picks)


def test_an_active_run_is_evaluated_on_the_random_protocols_frozen_contacts() -> None:
    def frozen_before(protocol: TrainingProtocol) -> np.ndarray:
        config = ExperimentConfig(contacts=30, seed=3, eval_contacts=12, protocol=protocol)
        result = run_experiment(config, TRUTH)
        return result.orient_error.before.errors_mm

    np.testing.assert_array_equal(
        frozen_before(TrainingProtocol.ACTIVE), frozen_before(TrainingProtocol.RANDOM)
    )


def test_active_touches_cover_every_whisker_and_teach_the_geometry_learner() -> None:
    config = ExperimentConfig(contacts=60, seed=1, protocol=TrainingProtocol.ACTIVE)
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
    learner = make_learner(
        "geometry", config.map, config.beta, orient_depth_mm=belief.depth_mm,
        assumed=belief.assumed(),
    )  # fmt: skip
    result = run_experiment(config, TRUTH, learner)
    assert {trial.whisker for trial in result.trials} == set(range(1, TRUTH.count + 1))
    assert result.final_rms["all"] < 0.5 * result.initial_rms["all"]


def test_active_placements_cannot_be_drawn_ahead() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="active"):
        list(placements(TrainingProtocol.ACTIVE, 3, TRUTH, WorldParams(), 15, rng))
    with pytest.raises(ValueError, match="active"):
        run_placements(ExperimentConfig(protocol=TrainingProtocol.ACTIVE), TRUTH)


def test_the_rig_refuses_active_placement_in_one_line() -> None:
    with pytest.raises(ValidationError, match="offline only"):
        SimConfig(protocol="active")
    app = typer.Typer()
    app.command()(demo_command)
    refused = CliRunner().invoke(app, ["--protocol", "active"])
    assert refused.exit_code != 0
    assert "--protocol active" in refused.output and "Traceback" not in refused.output
