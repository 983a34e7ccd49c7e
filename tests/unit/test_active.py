"""Active placement (issue 17, item 2): the learner asks for the touch that would shrink its
uncertainty about the orient targets most; the frozen evaluation stays random; the rig's learner
service names the touch as the offline chooser does."""

from __future__ import annotations

import itertools
import tracemalloc
from collections.abc import Callable

import numpy as np
import pytest
from fake_rig import KeepingRuntime
from support import teach

from bellabot.common.offline.experiment import (
    ExperimentConfig,
    TrainingProtocol,
    WorldParams,
    placements,
    run_experiment,
    run_learner,
    run_placements,
)
from bellabot.common.science.active import (
    ActivePlacement,
    conditioned,
    gains_of,
    planned_touch,
    touch_plan,
)
from bellabot.common.science.belief import Belief
from bellabot.common.science.criteria import PlacementCriterion
from bellabot.common.science.cycle import CalibrationCycle
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import make_learner
from bellabot.common.wire.messages import PlacementMsg, TouchRefusedMsg
from bellabot.services.learner.service import LearnerConfig, LearnerService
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
        first = 4 * int(whisker)
        full[:, first : first + 4] = np.hstack([projection[:, :2], projection @ turned])
        # Its residual's coefficients, after every whisker's geometry, move the target by
        # their terms in x and y alike.
        terms = learner._residual_terms(angle, fraction)
        first = learner.n_geometry + terms.size * 2 * int(whisker)
        full[:, first : first + 2 * terms.size] = np.kron(terms, np.eye(2))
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


def test_active_placements_cannot_be_drawn_ahead_but_its_frozen_ones_can() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="active"):
        list(placements(TrainingProtocol.ACTIVE, 3, TRUTH, WorldParams(), 15, rng))
    config = ExperimentConfig(protocol=TrainingProtocol.ACTIVE, contacts=9, eval_contacts=4)
    random = config.model_copy(update={"protocol": TrainingProtocol.RANDOM})
    frozen = run_placements(random, TRUTH)
    assert run_placements(config, TRUTH) == frozen[:4] + frozen[-4:]


def test_the_sim_places_an_active_runs_balls() -> None:
    assert SimConfig(protocol="active").protocol is TrainingProtocol.ACTIVE


@pytest.mark.parametrize("name", ["geometry", "paper"])
def test_the_learner_service_names_each_whisker_once_then_its_second_design_angle(
    name: str,
) -> None:
    """The rig's learner scores the touches as the offline chooser does, from the contacts it
    learned from (wherever the ball was asked for): every whisker once first; then, for a
    learner with a posterior, a whisker's second touch at least half the range from its
    first; asking alone changes nothing."""
    belief = Belief.of(TRUTH.spec, None)
    service = LearnerService(KeepingRuntime("active"), LearnerConfig(learner=name), belief)
    reach = WorldParams().placement_range_deg(TRUTH.whisk_range_deg)
    named: dict[int, list[float]] = {}
    for seq in range(1, TRUTH.count + 4):
        touch = service.on_placement()
        assert abs(touch.angle_deg) <= reach + 1e-9
        assert touch.chosen_by == ("variance" if name == "geometry" else "coverage")
        if seq <= TRUTH.count:
            assert touch.whisker not in named, f"whisker {touch.whisker} named twice"
        elif name == "geometry":
            (first,) = named[touch.whisker]
            assert abs(touch.angle_deg - first) >= reach - 1e-9
        named.setdefault(touch.whisker, []).append(touch.angle_deg)
        updates = service.learner.updates
        assert service.on_placement().gain == pytest.approx(touch.gain, rel=1e-12)
        assert service.learner.updates == updates, "asking teaches nothing"
        teach(service, seq, touch.whisker, touch.angle_deg, [4.0, -3.0])
    assert len(named) == TRUTH.count


def test_what_active_placement_keeps_of_its_touches_is_bounded() -> None:
    """The learner service tells its placement of every contact it learns from, in every run:
    what it keeps must not grow with them (it kept each touch's estimate, about 330 bytes a
    trial in the learner's RSS over a 2,000-trial soak)."""
    config = ExperimentConfig()
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
    cycle = CalibrationCycle(belief, make_learner("paper", config.map, config.beta))
    chooser = ActivePlacement(cycle, 12.0, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    touches = [
        (int(w), float(a))
        for w, a in zip(rng.integers(20, size=5000), rng.uniform(-12, 12, 5000), strict=True)
    ]
    tracemalloc.start()
    try:
        for whisker, angle in touches:
            chooser.touched_at(whisker, angle)
        held, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert held < 50_000, f"{held} bytes kept after {len(touches)} touches"


def random_covariance(count: int, axes: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    factor = rng.normal(size=(count * axes, count * axes + 3))
    return factor @ factor.T / (count * axes)


@pytest.mark.parametrize("axes", [1, 2])
def test_a_candidates_gain_is_the_variance_one_contact_there_removes(axes: int) -> None:
    count = 7
    flat = random_covariance(count, axes, 3)
    noise = 0.3 * np.eye(axes)
    expected = []
    for candidate in range(count):
        rows = slice(candidate * axes, (candidate + 1) * axes)
        cross = flat[:, rows]
        after = flat - cross @ np.linalg.inv(flat[rows, rows] + noise) @ cross.T
        expected.append(np.trace(flat) - np.trace(after))
    np.testing.assert_allclose(gains_of(flat, noise), expected, rtol=1e-9)


def test_a_plans_touches_condition_the_covariance_as_one_contact_after_another() -> None:
    count, axes = 6, 2
    flat = random_covariance(count, axes, 4)
    noise = 0.5 * np.eye(axes)
    one_by_one = flat
    for touch in (4, 1, 4):
        one_by_one = conditioned(one_by_one, noise, [touch])
    np.testing.assert_allclose(conditioned(flat, noise, [4, 1, 4]), one_by_one, atol=1e-10)


@pytest.mark.parametrize("seed", range(6))
def test_the_planned_touch_is_allowed_and_its_plan_removes_no_less_than_the_greedy_one(
    seed: int,
) -> None:
    """The plan is greedy, then exchanged only where that removes more: the set it asks from
    removes at least what the greedy set of the same size does (brute force over every set)."""
    count, axes, horizon = 8, 2, 3
    flat = random_covariance(count, axes, 10 + seed)
    noise = 0.4 * np.eye(axes)
    allowed = np.ones(count, dtype=bool)
    allowed[seed % count] = False
    pick, gain = planned_touch(
        flat.reshape(count, axes, count, axes), noise, allowed, horizon, np.random.default_rng(0)
    )
    assert allowed[pick]
    assert gain == pytest.approx(gains_of(flat, noise)[pick], rel=1e-9)

    def removed(touches: list[int]) -> float:
        return float(np.trace(flat) - np.trace(conditioned(flat, noise, touches)))

    greedy: list[int] = []
    for _ in range(horizon):
        left = [c for c in np.flatnonzero(allowed) if c not in greedy]
        greedy.append(max(left, key=lambda c: removed([*greedy, c])))
    best = max(
        (list(s) for s in itertools.combinations(np.flatnonzero(allowed), horizon)), key=removed
    )
    plan, _ = touch_plan(flat, noise, allowed, horizon, np.random.default_rng(0))
    assert pick in plan and all(allowed[plan])
    assert removed(plan) >= removed(greedy) - 1e-9
    assert removed(plan) <= removed(best) + 1e-9


def test_the_plans_design_gives_each_whisker_two_well_separated_angles_first() -> None:
    """Offline, geometry learner: the first 20 touches name every whisker once, the next 20
    give each a second at least half the span from its first, the whisker its first touch
    moved most first."""
    config = ExperimentConfig(contacts=2 * TRUTH.count, seed=7, protocol=TrainingProtocol.ACTIVE)
    result = run_experiment(config, TRUTH, run_learner("geometry", config, TRUTH))
    reach = WorldParams().placement_range_deg(TRUTH.whisk_range_deg)
    touches = [(t.whisker, t.place.angle_deg) for t in result.trials]
    firsts = dict(touches[: TRUTH.count])
    assert len(firsts) == TRUTH.count
    seconds = touches[TRUTH.count :]
    assert sorted(w for w, _ in seconds) == sorted(firsts)
    for whisker, angle in seconds:
        assert abs(angle - firsts[whisker]) >= reach - 1e-9
    learner = run_learner("geometry", config, TRUTH)
    run_experiment(config.model_copy(update={"contacts": TRUTH.count}), TRUTH, learner)
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
    angles = np.linspace(-reach, reach, 5)
    moved = [
        np.hypot(*learner.bias(learner.features(
            belief.assumed().assumed_tip(np.full(5, w), angles)[:, :2], np.full(5, w), angles
        )).T).sum()
        for w in range(TRUTH.count)
    ]  # fmt: skip
    assert seconds[0][0] == int(np.argmax(moved)) + 1


def test_every_criterion_is_a_flag_of_the_experiment() -> None:
    for criterion in PlacementCriterion:
        config = ExperimentConfig(
            contacts=25, seed=1, protocol=TrainingProtocol.ACTIVE, criterion=criterion
        )
        result = run_experiment(config, TRUTH, run_learner("geometry", config, TRUTH))
        assert len({t.whisker for t in result.trials}) == TRUTH.count


@pytest.mark.parametrize("name", ["geometry", "paper"])
def test_a_touch_another_whisker_met_first_is_not_asked_for_again(name: str) -> None:
    """On the rig, a ball stood for one whisker may always be met first by another (the study's
    first rig run asked for whisker 2 at +12° 22 times running while whisker 10 met it): the
    touch the rig could not give is not asked for again, and the run goes on to others."""
    belief = Belief.of(TRUTH.spec, None)
    service = LearnerService(KeepingRuntime("active"), LearnerConfig(learner=name), belief)

    def met_by_another(seq: int, touch: PlacementMsg) -> None:
        met = touch.whisker % TRUTH.count + 1
        teach(service, seq, met, -17.0, [4.0, -3.0])

    each_asked_once(service, 7, met_by_another)


def each_asked_once(
    service: LearnerService, times: int, refuse: Callable[[int, PlacementMsg], None]
) -> None:
    """Ask for `times` touches, each refused by `refuse(trial, touch)`: none asked twice."""
    refused: set[tuple[int, float]] = set()
    for trial in range(1, times + 1):
        touch = service.on_placement()
        asked = (touch.whisker, touch.angle_deg)
        assert asked not in refused, f"asked again for {asked} after the rig could not give it"
        refused.add(asked)
        refuse(trial, touch)


def test_a_touch_the_rig_says_it_cannot_give_is_not_asked_for_again() -> None:
    """The operator (or the emulator) says no ball on the asked shaft is met before a
    neighbour's: the orchestrator names that touch on `orchestrator/refused_touch`, and the
    learner refuses it before any contact, so the next query names another. A refusal of a
    touch that is no candidate is counted and changes nothing."""
    belief = Belief.of(TRUTH.spec, None)
    runtime = KeepingRuntime("active")
    service = LearnerService(runtime, LearnerConfig(learner="geometry"), belief)

    def unreachable(trial: int, touch: PlacementMsg) -> None:
        service.on_touch_refused(
            TouchRefusedMsg(t_ns=1, trial=trial, whisker=touch.whisker, angle_deg=touch.angle_deg)
        )

    each_asked_once(service, 5, unreachable)
    before = service.on_placement()
    service.on_touch_refused(TouchRefusedMsg(t_ns=1, trial=9, whisker=3, angle_deg=1.234))
    assert runtime.counters.extra.get("refusals_unknown") == 1
    assert service.on_placement() == before


def no_work() -> tuple[int, float]:
    raise AssertionError("the query worked the touch out itself")


def test_the_next_touch_is_worked_out_after_a_contact_so_the_query_answers_at_once() -> None:
    """The query between trials answered in 23 ms at p50 and 56 ms at p99 on the rig (the
    study's bound: 50 ms): the learner works the first touch out when it starts and each next
    one right after the contact it learns from, and the query only hands it over. A run that
    never asks does no such work after a contact."""
    belief = Belief.of(TRUTH.spec, None)
    asking = LearnerService(KeepingRuntime("active"), LearnerConfig(learner="geometry"), belief)
    silent = LearnerService(KeepingRuntime("random"), LearnerConfig(learner="geometry"), belief)
    assert asking.next_touch is not None, "the first touch is ready before any query"
    first = asking.next_touch[1]
    best = asking.placement.best
    asking.placement.best = no_work  # type: ignore[method-assign]
    touch = asking.on_placement()
    assert touch == first
    asking.placement.best = best  # type: ignore[method-assign]
    for service in (asking, silent):
        teach(service, 1, touch.whisker, touch.angle_deg, [4.0, -3.0])
    assert silent.next_touch is None, "a run that never asked works out no touch"
    assert asking.next_touch is not None
    ready = asking.next_touch[1]
    asking.placement.best = no_work  # type: ignore[method-assign]
    assert asking.on_placement() == ready
