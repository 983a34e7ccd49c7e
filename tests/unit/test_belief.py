"""One belief, one calibration cycle, one run recorder: the map's belief is built in one place
(the offline run's map is the map service's, to the bit, for every morph and seed), travels the
wire and a file unchanged, carries nothing of the truth; the learner service and a replay of
trial records learn what the offline cycle learns; a replay that disagrees with the learner's
published updates says so."""

from __future__ import annotations

import numpy as np
import pytest
from fake_rig import KeepingRuntime
from support import contact_on, teach

from bellabot.common.config import ConfigError, validate
from bellabot.common.offline.experiment import ExperimentConfig, run_experiment
from bellabot.common.science.belief import Belief, morph_stream
from bellabot.common.science.cycle import CalibrationCycle
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import make_learner
from bellabot.common.science.morph import MorphParams, MorphType, morphed_bases
from bellabot.common.science.sensory_map import MapParams
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.messages import (
    BeliefMsg,
    BiasMsg,
    ContactMsg,
    EstimateMsg,
    LearnerUpdateMsg,
    TrialMsg,
)
from bellabot.services.launch.demo import DemoEvaluator, DemoOptions
from bellabot.services.learner.service import LearnerConfig, LearnerService
from bellabot.services.map.service import MapConfig, MapService

SPEC = load_array_spec()
TRUTH = WhiskerArray.from_spec(SPEC)
SEEDS = (0, 3, 11)


class Spy:
    """A learner that notes each single contact's estimate (and its whisker and angle) and each
    orient error it is taught, and otherwise is the learner it wraps."""

    def __init__(self, learner) -> None:
        self.inner = learner
        self.contacts: list[tuple[np.ndarray, int, float]] = []
        self.fractions: list[float | None] = []
        self.errors: list[np.ndarray] = []

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def features(self, xy, whisker=None, angle_deg=None, fraction=None):
        if np.ndim(xy) == 1:
            self.contacts.append((np.array(xy), int(whisker), float(angle_deg)))
            self.fractions.append(fraction)
        return self.inner.features(xy, whisker, angle_deg, fraction)

    def learn(self, features, error_mm) -> None:
        self.errors.append(np.array(error_mm))
        self.inner.learn(features, error_mm)


def stub() -> KeepingRuntime:
    """What a service uses of a ServiceRuntime, with what it publishes kept."""
    return KeepingRuntime("belief", "bellabot.test")


def spied_run(
    morph: MorphType, seed: int, contacts: int = 40, learner: str = "paper", radial: bool = False
):
    config = ExperimentConfig(morph=morph, contacts=contacts, seed=seed, radial=radial)
    belief = Belief.of(SPEC, morph, MorphParams(), seed)
    spy = Spy(
        make_learner(
            learner, MapParams(), 0.5, orient_depth_mm=belief.depth_mm, assumed=belief.assumed()
        )
    )
    return run_experiment(config, TRUTH, spy), spy, belief


@pytest.mark.parametrize("morph", list(MorphType), ids=[m.name for m in MorphType])
@pytest.mark.parametrize("seed", SEEDS)
def test_the_map_of_an_offline_run_is_the_belief_of_its_morph_and_seed(
    morph: MorphType, seed: int
) -> None:
    """The estimates a run's map made are the ones Belief.of(...) makes (as the map service
    does): the morph is the first thing the run draws from its seed."""
    result, spy, belief = spied_run(morph, seed)
    assert result.belief == belief
    assert len(spy.contacts) == 40
    for estimate, whisker, angle in spy.contacts:
        np.testing.assert_allclose(estimate, belief.estimate(whisker, angle), rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_random_morph_draws_from_a_stream_of_its_own(seed: int) -> None:
    """A type 4 morph draws one direction per whisker from the morph's stream, never the run's:
    the run's plan and noise (the seed's plain stream) are the same whatever the map."""
    fresh = morph_stream(seed)
    moved = Belief.of(SPEC, MorphType.RANDOM_TRANSLATE, MorphParams(), seed).assumed()
    again = Belief.of(SPEC, MorphType.RANDOM_TRANSLATE, MorphParams(), seed).assumed()
    np.testing.assert_array_equal(moved.bases, again.bases)
    expected = morphed_bases(TRUTH, MorphType.RANDOM_TRANSLATE, MorphParams(), fresh)
    np.testing.assert_allclose(moved.bases, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("morph", [None, *MorphType], ids=["none", *(m.name for m in MorphType)])
def test_the_belief_crosses_the_wire_and_a_file_to_the_bit(morph: MorphType | None) -> None:
    """The learner's copy of the map's belief is the map's: re-normalising its unit vectors on
    receipt would move some by an ulp, and the learner's map would then not be the map's."""
    belief = Belief.of(SPEC, morph, MorphParams(), 5)
    received = decode(encode(BeliefMsg(belief=belief)), BeliefMsg).belief
    from_file = Belief.model_validate_json(belief.model_dump_json())
    for copy in (received, from_file):
        assert copy == belief
        for name in ("bases", "rests", "axes", "lengths"):
            assert np.array_equal(getattr(copy.assumed(), name), getattr(belief.assumed(), name))


def test_the_belief_carries_nothing_of_the_truth() -> None:
    """Whisker 8 of the head is bent 18 mm: the belief's head is straight everywhere, keeps the
    true bases without a morph, and a belief that claims a bend or a non-unit direction is
    refused."""
    assert TRUTH.bends[7].any()
    belief = Belief.of(SPEC, None)
    assert not belief.assumed().bends.any()
    assert np.array_equal(belief.assumed().bases, TRUTH.bases)
    assert belief.depth_mm == TRUTH.orient_depth_mm
    bent = belief.model_dump(mode="json")
    bent["head"]["whiskers"][7].update(bend_mm=18.0, bend_direction=SPEC.whiskers[7].bend_direction)
    with pytest.raises(ValueError, match="bend_mm must be 0"):
        Belief.model_validate(bent)
    skewed = belief.model_dump(mode="json")
    skewed["head"]["whiskers"][2]["rest_direction"] = [0.0, 0.0, 1.01]
    with pytest.raises(ValueError, match="whisker 3: rest_direction is not a unit vector"):
        Belief.model_validate(skewed)


def test_the_map_serves_the_belief_of_its_config_and_estimates_without_fibres() -> None:
    runtime = stub()
    config = MapConfig(morph=MorphType.RANDOM_TRANSLATE, seed=9, morph_params={"jitter_mm": 12})
    service = MapService(runtime, config)
    served = service.on_belief().belief
    expected = Belief.of(SPEC, MorphType.RANDOM_TRANSLATE, MorphParams(jitter_mm=12), 9)
    assert served == expected
    service.on_contact(
        ContactMsg(
            seq=4,
            whisker=6,
            angle_deg=-7.5,
            onset_frame_seq=1,
            onset_t_ns=2,
            detected_t_ns=3,
            magnitude=1.0,
            samples_above=3,
        )
    )
    (estimate,) = runtime.sent
    assert isinstance(estimate, EstimateMsg) and "fibres" not in EstimateMsg.model_fields
    assert estimate.estimate_mm == served.estimate(5, -7.5).tolist()
    assert estimate.fraction is None, "a map that is not radial writes at the tip"


@pytest.mark.parametrize("radius_mm", [None, 66.0, 500.0])
def test_a_radial_map_writes_at_the_contacts_radius_when_it_has_one(
    radius_mm: float | None,
) -> None:
    runtime = stub()
    service = MapService(runtime, MapConfig(morph=MorphType.EXPAND_ROTATE, radial=True))
    service.on_contact(
        ContactMsg(
            seq=4, whisker=6, angle_deg=-7.5, onset_frame_seq=1, onset_t_ns=2, detected_t_ns=3,
            magnitude=1.0, samples_above=3, slope_counts_per_rad=9e5 if radius_mm else None,
            radius_mm=radius_mm, radius_sd_mm=4.0 if radius_mm else None,
        )
    )  # fmt: skip
    (estimate,) = runtime.sent
    belief = service.belief
    if radius_mm is None:
        assert estimate.fraction is None
        assert estimate.estimate_mm == belief.estimate(5, -7.5).tolist()
        return
    length = float(belief.assumed().lengths[5])
    expected = min(radius_mm / length, 1.0)
    assert estimate.fraction == pytest.approx(expected)
    along = belief.assumed().shaft_point(np.array(5), np.array(-7.5), expected)[:2]
    assert estimate.estimate_mm == pytest.approx(along.tolist())


@pytest.mark.parametrize("radial", [False, True])
def test_the_learner_works_out_the_maps_estimate_from_the_contact_alone(radial: bool) -> None:
    """The map is off the orient's path: fed the whiskers service's contacts and nothing from
    the map but its belief, the learner's bias carries the estimate and fraction the map
    publishes for the same contact (a radial map's belief says it is radial); a contact on a
    whisker the head lacks is refused and counted by both."""
    mapping, learning = stub(), stub()
    service_map = MapService(mapping, MapConfig(morph=MorphType.EXPAND_ROTATE, radial=radial))
    served = service_map.on_belief().belief
    assert served.radial is radial
    learner = LearnerService(learning, LearnerConfig(learner="geometry"), served)
    for seq, (whisker, angle, radius) in enumerate(
        [(6, -7.5, 66.0), (1, 12.0, None), (20, 3.0, 500.0), (21, 0.0, None)], start=1
    ):
        contact = contact_on(seq, whisker, angle, radius)
        service_map.on_contact(contact)
        learner.on_contact(contact)
    estimates = [m for m in mapping.sent if isinstance(m, EstimateMsg)]
    biases = [m for m in learning.sent if isinstance(m, BiasMsg)]
    assert [b.contact_seq for b in biases] == [e.contact_seq for e in estimates] == [1, 2, 3]
    for bias, estimate in zip(biases, estimates, strict=True):
        assert bias.estimate_mm == estimate.estimate_mm and bias.fraction == estimate.fraction
    tip = served.assumed().assumed_tip(np.array(5), np.array(-7.5))[:2]
    assert (biases[0].fraction is not None) is radial
    assert (biases[0].estimate_mm == tip.tolist()) is not radial
    assert mapping.counters.rejected == learning.counters.rejected == 1


@pytest.mark.parametrize(
    ("learner", "radial"),
    [("paper", False), ("geometry", False), ("rbf", False), ("geometry", True), ("paper", True)],
)
def test_the_learner_service_learns_what_the_offline_cycle_learns(
    learner: str, radial: bool
) -> None:
    """Fed an offline run's estimates (with the radial estimate's fraction along the shaft,
    when on) and orient errors, the learner service (its one cycle on the map's belief) ends
    with the offline learner's weights, bit for bit."""
    result, spy, belief = spied_run(
        MorphType.RANDOM_TRANSLATE, 3, contacts=30, learner=learner, radial=radial
    )
    assert all((fraction is not None) == radial for fraction in spy.fractions)
    runtime = stub()
    mapped = belief.model_copy(update={"radial": radial})
    service = LearnerService(runtime, LearnerConfig(learner=learner), mapped)
    lengths = belief.assumed().lengths
    for seq, ((_, whisker, angle), fraction, error) in enumerate(
        zip(spy.contacts, spy.fractions, spy.errors, strict=True), start=1
    ):
        radius = None if fraction is None else float(fraction * lengths[whisker])
        teach(service, seq, whisker + 1, angle, error.tolist(), radius)
    assert service.learner.updates == 30
    biases = [m for m in runtime.sent if isinstance(m, BiasMsg)]
    assert len(biases) == 30
    if radial:
        # The contact carries a radius, the run's fraction times the length: the service's
        # fraction of it may differ from the run's in the last bit.
        np.testing.assert_allclose(service.learner.weights, result.final_weights, atol=1e-9)
        for bias, (estimate, _, _) in zip(biases, spy.contacts, strict=True):
            np.testing.assert_allclose(bias.estimate_mm, estimate, rtol=0, atol=1e-9)
    else:
        assert np.array_equal(service.learner.weights, result.final_weights)
        assert [b.estimate_mm for b in biases] == [e.tolist() for e, _, _ in spy.contacts]


def trial_records(
    belief: Belief, learner: str, trials: int, radial: bool = False
) -> tuple[list[TrialMsg], dict[int, LearnerUpdateMsg]]:
    """A run as the orchestrator records it and the learner publishes it (one cycle each);
    radial: each estimate at a fraction along the shaft, as a radial map writes it."""
    options = DemoOptions(learner=learner)
    cycle = CalibrationCycle(
        belief,
        make_learner(
            learner, MapParams(), 0.5, orient_depth_mm=belief.depth_mm, assumed=belief.assumed()
        ),
    )
    rng = np.random.default_rng(4)
    records, updates = [], {}
    for trial in range(1, trials + 1):
        whisker, angle = int(rng.integers(TRUTH.count)), float(rng.uniform(-20, 20))
        fraction = float(rng.uniform(0.6, 1.0)) if radial else None
        estimate = None if fraction is None else belief.estimate_along(whisker, angle, fraction)
        proposal = cycle.propose(whisker, angle, estimate, fraction)
        error = TRUTH.true_tip(np.array(whisker), np.array(angle))[:2] - proposal.target
        cycle.learn(proposal, error)
        records.append(
            TrialMsg(
                trial=trial,
                ok=True,
                whisker=whisker + 1,
                contact_seq=trial,
                angle_deg=angle,
                estimate_mm=proposal.estimate.tolist(),
                estimate_fraction=fraction,
                error_mm=error.tolist(),
                learner_updates=cycle.learner.updates,
            )
        )
        updates[trial] = LearnerUpdateMsg(
            trial=trial,
            contact_seq=trial,
            learner=options.learner,
            updates=cycle.learner.updates,
            error_mm=error.tolist(),
            weights=cycle.learner.weights.tolist(),
        )
    return records, updates


@pytest.mark.parametrize(
    ("learner", "radial"), [("paper", False), ("geometry", False), ("geometry", True)]
)
def test_the_demo_replays_its_records_and_gets_the_learners_own_figures(
    learner: str, radial: bool
) -> None:
    """The demo's evaluation from replaying the trial records equals the one from the weights
    the learner published (what it used to read off the wire), and says that they agree; the
    records of a radial map carry each estimate's fraction, which the replay needs."""
    belief = Belief.of(SPEC, MorphType.EXPAND_ROTATE, seed=0)
    records, updates = trial_records(belief, learner, 12, radial)
    options = DemoOptions(learner=learner, contacts=12)
    replayed = DemoEvaluator(options, belief)
    published = DemoEvaluator(options, belief, adopt_updates=True)
    for record in records:
        replayed.add(record, updates[record.trial])
        published.add(record, updates[record.trial])
    ours, theirs = replayed.result(1.0), published.result(1.0)
    assert np.array_equal(ours.final_whisker_error, theirs.final_whisker_error)
    assert [t.rms_mm for t in ours.trials] == [t.rms_mm for t in theirs.trials]
    assert replayed.notes() == [
        "The replay of 12 trial records agrees with the learner's own update counts and weights."
    ]


def test_a_replay_that_differs_from_the_learner_says_so() -> None:
    """An update with other weights, one never heard (and no count in its record), a record
    whose count is not the replay's: each is said in the notes, never silently different."""
    belief = Belief.of(SPEC, MorphType.EXPAND_ROTATE, seed=0)
    records, updates = trial_records(belief, "paper", 6)
    updates[4] = updates[4].model_copy(
        update={"weights": (np.array(updates[4].weights) + 1).tolist()}
    )
    del updates[2]
    records[1] = records[1].model_copy(update={"learner_updates": 0})
    evaluator = DemoEvaluator(DemoOptions(contacts=6), belief)
    for record in records:
        evaluator.add(record, updates.get(record.trial))
    disagree, unheard = evaluator.notes()
    assert "DISAGREES with the learner after 1 of 6 trials (first: trial 4)" in disagree
    assert "1 of 6 trials taught the learner but their update was not heard" in unheard
    counted = DemoEvaluator(DemoOptions(contacts=6), belief)
    records, _ = trial_records(belief, "paper", 6)
    for record in records:
        skipped = record.model_copy(update={"learner_updates": record.learner_updates + 1})
        counted.add(skipped if record.trial == 5 else record, None)
    assert "DISAGREES with the learner after 1 of 6 trials (first: trial 5)" in counted.notes()[0]


@pytest.mark.parametrize("field", ["array", "morph", "morph_params"])
def test_a_learner_config_with_a_belief_of_its_own_is_one_line_naming_the_field(
    field: str,
) -> None:
    with pytest.raises(ConfigError) as refused:
        validate(LearnerConfig, {"learner": "geometry", field: 1}, "learner.json")
    message = str(refused.value)
    assert message.startswith(f"learner.json: {field}: the learner now takes the map's belief")
    assert "\n" not in message
