"""A planned run: the emulator places the balls the offline experiment draws for the same
settings, frozen contacts included, so the rig can be compared with it contact for contact."""

from __future__ import annotations

import pytest

from bellabot.common.offline.experiment import (
    ExperimentConfig,
    TrainingProtocol,
    run_experiment,
    run_placements,
)
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.morph import MorphType
from bellabot.common.wire.messages import RunPhase, TrialMsg
from bellabot.services.sim.placement import BallPlacer, PlacementRule
from bellabot.services.sim.rig import RunPlan, SimConfig

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def truth() -> WhiskerArray:
    return WhiskerArray.from_spec(load_array_spec())


@pytest.mark.parametrize(
    ("protocol", "morph", "seed"),
    [
        (TrainingProtocol.RANDOM, MorphType.EXPAND_ROTATE, 7),
        (TrainingProtocol.TAPPING, MorphType.RANDOM_TRANSLATE, 31),
        (TrainingProtocol.RANDOM, None, 57),
    ],
)
def test_the_offline_run_meets_its_planned_placements(
    truth: WhiskerArray, protocol: TrainingProtocol, morph: MorphType | None, seed: int
) -> None:
    config = ExperimentConfig(
        morph=morph, protocol=protocol, contacts=40, seed=seed, eval_contacts=6, taps=5
    )
    result = run_experiment(config, truth)
    planned = [p.whisker + 1 for p in run_placements(config, truth)]
    assert result.orient_error is not None
    before, after = result.orient_error.whiskers
    assert planned[:6] == before
    assert planned[6:46] == [trial.whisker for trial in result.trials]
    assert planned[46:] == after


def test_asking_for_frozen_contacts_changes_nothing_of_the_training(truth: WhiskerArray) -> None:
    plain = ExperimentConfig(contacts=30, seed=11)
    frozen = plain.model_copy(update={"eval_contacts": 8})
    assert run_placements(plain, truth) == run_placements(frozen, truth)[8:38]


def test_the_sims_placer_hands_out_the_plan_then_its_own_sequence(truth: WhiskerArray) -> None:
    sim = SimConfig(seed=23, plan=RunPlan(morph=MorphType.EXPAND, contacts=12, eval_contacts=3))
    assert sim.plan is not None
    planned = sim.plan.phases(sim, truth).in_order()
    offline = run_placements(
        ExperimentConfig(morph=MorphType.EXPAND, contacts=12, seed=23, eval_contacts=3), truth
    )
    assert planned == offline
    rule = PlacementRule.of(sim.protocol, sim.taps)
    placer = BallPlacer(rule, truth, sim.world.placing(), sim.seed + 1, sim.plan.phases(sim, truth))
    unplanned = BallPlacer(rule, truth, sim.world.placing(), sim.seed + 1)
    phases: list[RunPhase] = ["eval-before"] * 3 + ["train"] * 12 + ["eval-after"] * 3
    handed = []
    for trial, run_phase in enumerate([*phases, *["train"] * 5], start=1):
        handed.append(placer.next())
        placer.trial_ended(TrialMsg(trial=trial, ok=True, run_phase=run_phase))
    assert handed[: len(planned)] == planned
    assert handed[len(planned) :] == [unplanned.next() for _ in range(5)]


@pytest.mark.parametrize("protocol", [TrainingProtocol.RANDOM, TrainingProtocol.TAPPING])
def test_the_ball_plan_is_the_seeds_alone_whatever_the_map(
    truth: WhiskerArray, protocol: TrainingProtocol
) -> None:
    """The balls come from a stream of their own: no map has to be built (and thrown away) to
    line their random numbers up, and a map morphed otherwise meets the same balls."""
    plans = [
        run_placements(ExperimentConfig(morph=morph, protocol=protocol, contacts=20, seed=3), truth)
        for morph in (None, MorphType.EXPAND, MorphType.RANDOM_TRANSLATE)
    ]
    assert plans[0] == plans[1] == plans[2]


def test_an_older_plan_naming_the_morph_still_loads(truth: WhiskerArray) -> None:
    sim = SimConfig(seed=5, plan={"morph": 3, "contacts": 4, "eval_contacts": 1})
    assert sim.plan is not None
    assert sim.plan.phases(sim, truth).in_order() == run_placements(
        ExperimentConfig(contacts=4, seed=5, eval_contacts=1), truth
    )
