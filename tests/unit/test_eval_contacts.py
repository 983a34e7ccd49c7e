"""The orient error a lab can measure: frozen contacts (fresh placements of the run's protocol,
learning off) before training and after, offline and on the rig. On the rig the orchestrator
marks them, the camera carries the mark to its observation, the learner learns nothing from
them (and publishes no update, so the orchestrator waits for none), and the records say which
phase each trial was."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from fake_rig import FakeRig, KeepingRuntime, running
from support import camera_saw, contact_on, demo_belief, wait_until

from bellabot.common.devices.camera.fake import FakeCamera
from bellabot.common.devices.camera.render import make_background, render_ball_frame
from bellabot.common.offline.experiment import (
    ExperimentConfig,
    TrainingProtocol,
    run_experiment,
    run_placements,
)
from bellabot.common.offline.recorder import (
    ContactPlace,
    ExperimentResult,
    FrozenContact,
    FrozenPhase,
    OrientErrors,
    aligned,
)
from bellabot.common.offline.results import TRIALS_HEADER, trial_rows
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.morph import MorphType
from bellabot.common.wire.messages import (
    CaptureMsg,
    LearnerUpdateMsg,
    ObservationMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    TrialMsg,
)
from bellabot.services.camera.service import CameraConfig, CameraService
from bellabot.services.launch.demo import DemoEvaluator, DemoOptions, rig_camera_floor
from bellabot.services.learner.service import LearnerConfig, LearnerService

TRUTH = WhiskerArray.from_spec(load_array_spec())


# ---------------------------------------------------------------- offline


@pytest.mark.parametrize("seed", [4, 9, 13])
def test_the_frozen_orient_error_falls_with_training_and_leaves_training_alone(seed: int) -> None:
    """Morph 3, 300 contacts: over seeds 3-14 the median |e| of 20 frozen contacts goes from
    68-84 mm before to 4.5-6.5 mm after (ratio 0.05-0.08); the bar, a third, is far from both."""
    plain = ExperimentConfig(morph=MorphType.EXPAND_ROTATE, seed=seed)
    evaluated = plain.model_copy(update={"eval_contacts": 20})
    trained, measured = run_experiment(plain, TRUTH), run_experiment(evaluated, TRUTH)
    assert np.array_equal(trained.final_weights, measured.final_weights), "frozen: no learning"
    assert trained.summary()["orient_error_mm"] is None
    orient = measured.summary()["orient_error_mm"]
    assert orient["n"] == 20
    assert set(orient["before"]) == set(orient["after"]) == {"median", "rms"}
    assert orient["after"]["median"] < orient["before"]["median"] / 3
    assert orient["after"]["rms"] >= orient["after"]["median"] * 0.5
    assert measured.summary()["rms_mm"] == trained.summary()["rms_mm"], "the map error beside it"


def test_frozen_contacts_follow_the_runs_protocol() -> None:
    config = ExperimentConfig(
        morph=MorphType.EXPAND,
        protocol=TrainingProtocol.TAPPING,
        taps=5,
        contacts=10,
        seed=21,
        eval_contacts=10,
    )
    result = run_experiment(config, TRUTH)
    assert result.orient_error is not None
    assert [len(set(phase)) for phase in result.orient_error.whiskers] == [2, 2], (
        "tapping: 10 frozen contacts on 2 ball positions, before and after"
    )


# ---------------------------------------------------------------- the rig's services


def test_the_learner_learns_nothing_from_a_frozen_trial_and_publishes_no_update() -> None:
    runtime = KeepingRuntime("frozen", "bellabot.learner")
    service = LearnerService(runtime, LearnerConfig(), Belief.of(TRUTH.spec, None))
    service.on_contact(contact_on(1, 3, 4.0))
    service.on_observation(camera_saw(1, [6.0, -4.0], "frozen"))
    assert service.learner.updates == 0 and not service.learner.weights.any()
    assert not [m for m in runtime.sent if isinstance(m, LearnerUpdateMsg)]
    assert 1 not in service.pending, "the frozen contact is done with"
    service.on_contact(contact_on(2, 3, 4.0))
    service.on_observation(camera_saw(2, [6.0, -4.0]))
    assert service.learner.updates == 1
    assert [m.contact_seq for m in runtime.sent if isinstance(m, LearnerUpdateMsg)] == [2]


def test_the_camera_carries_the_mark_to_its_observation() -> None:
    sent: list[ObservationMsg] = []
    runtime = KeepingRuntime("frozen", "bellabot.camera")
    camera = FakeCamera()
    service = CameraService(runtime, CameraConfig(settle_s=0.0), camera)
    try:
        intrinsics = camera.intrinsics
        image = render_ball_frame(
            intrinsics,
            np.array([10.0, 5.0, 200.0]),
            8.0,
            np.random.default_rng(1),
            make_background(intrinsics, 2),
        )
        camera.show(image)
        for request_id, learning in ((1, "frozen"), (2, "learn")):
            service.on_capture(
                CaptureMsg(
                    request_id=request_id,
                    trial=request_id,
                    contact_seq=request_id,
                    after_t_ns=1,
                    depth_mm=200.0,
                    learning=learning,
                )
            )
        assert runtime.run_until(lambda: len(runtime.sent) >= 2)
        sent = [m for m in runtime.sent if isinstance(m, ObservationMsg)]
    finally:
        service.shutdown()
    assert {m.request_id: m.learning for m in sent} == {1: "frozen", 2: "learn"}
    assert CaptureMsg.model_fields["learning"].default == "learn"
    assert ObservationMsg.model_fields["learning"].default == "learn"


def test_the_orchestrator_runs_frozen_trials_before_and_after_and_records_their_phase() -> None:
    rig = FakeRig()
    with running(rig):
        reply = rig.orchestrator.on_ctl(
            OrchestratorCtlMsg(command=OrchestratorCommand.START, contacts=3, eval_contacts=2)
        )
        assert reply.ok, reply.message
        assert wait_until(lambda: rig.phase() == "done", 30.0), rig.phase()
    records = rig.trials()
    assert [r.run_phase for r in records] == ["eval-before"] * 2 + ["train"] * 3 + [
        "eval-after"
    ] * 2
    assert all(r.ok for r in records), [r.reason for r in records]
    captures = [s.message for s in rig.of(CaptureMsg)]
    assert [c.learning for c in captures] == ["frozen"] * 2 + ["learn"] * 3 + ["frozen"] * 2
    assert OrchestratorCtlMsg.model_fields["eval_contacts"].default == 0
    assert TrialMsg.model_fields["run_phase"].default == "train"
    assert rig.states()[-1].contacts_done == 3


def record(trial: int, run_phase: str, error: list[float], updates: int) -> TrialMsg:
    return TrialMsg(
        trial=trial,
        ok=True,
        whisker=2,
        angle_deg=3.0,
        estimate_mm=[40.0, 20.0],
        bias_mm=[0.0, 0.0],
        target_mm=[40.0, 20.0],
        error_mm=error,
        learner_updates=updates,
        run_phase=run_phase,
    )


def test_the_demo_reports_the_frozen_trials_and_teaches_only_the_training_ones() -> None:
    options = DemoOptions(contacts=2, eval_contacts=2)
    evaluator = DemoEvaluator(options, demo_belief(options))
    records = [
        record(1, "eval-before", [3.0, 4.0], 0),
        record(2, "eval-before", [6.0, 8.0], 0),
        record(3, "train", [1.0, 1.0], 1),
        record(4, "train", [1.0, 1.0], 2),
        record(5, "eval-after", [0.0, 1.0], 0),
        record(6, "eval-after", [0.0, 3.0], 0),
    ]
    for r in records:
        assert evaluator.teaches(r) == (r.run_phase == "train")
        evaluator.add(r, None)
    result = evaluator.result(1.0)
    assert len(result.trials) == 2 and evaluator.learner.updates == 2
    orient = result.summary("distributed")["orient_error_mm"]
    assert orient["n"] == 2
    assert orient["before"] == pytest.approx({"median": 7.5, "rms": (62.5) ** 0.5})
    assert orient["after"] == pytest.approx({"median": 2.0, "rms": 5.0**0.5})
    assert evaluator.notes() and "agrees" in evaluator.notes()[-1]


# ---------------------------------------------------------------- paired, and the camera's floor


def test_the_frozen_contacts_after_training_stand_where_those_before_stood() -> None:
    """Paired: the one error a lab measures without truth is compared placement for placement
    (they were two random streams, so the difference carried two draws of placements)."""
    config = ExperimentConfig(contacts=12, seed=5, eval_contacts=7)
    planned = run_placements(config, TRUTH)
    assert planned[:7] == planned[-7:]
    result = run_experiment(config, TRUTH)
    assert result.orient_error is not None
    before, after = result.orient_error.before.contacts, result.orient_error.after.contacts
    assert [(c.whisker, c.place.angle_deg) for c in before] == [
        (c.whisker, c.place.angle_deg) for c in after
    ]
    assert [(c.whisker, c.place.angle_deg) for c in before] == [
        (p.whisker + 1, p.angle_deg) for p in planned[:7]
    ]
    assert [c.error_mm for c in before] != [c.error_mm for c in after], "noise drawn anew"


def frozen(*errors: tuple[float, float] | None, whisker: int = 2) -> FrozenPhase:
    return FrozenPhase(
        tuple(FrozenContact(whisker, e, ContactPlace(angle_deg=1.0)) for e in errors)
    )


def test_the_paired_difference_is_after_minus_before_and_an_unseen_contact_drops_its_pair() -> None:
    before = frozen((3.0, 4.0), (6.0, 8.0), (0.0, 9.0), None, (0.0, 7.0))
    after = frozen((0.0, 1.0), (0.0, 3.0), None, (1.0, 0.0), (0.0, 1.0))
    paired = OrientErrors(5, before, after).summary()["paired"]
    # |e| after − before: 1 − 5, 3 − 10, (unseen after), (unseen before), 1 − 7
    assert (paired["pairs"], paired["dropped"]) == (3, 2)
    assert paired["median"] == pytest.approx(-6.0)
    low, high = paired["ci95"]
    assert -7.0 <= low <= -6.0 <= high <= -4.0


def test_the_camera_floor_is_the_camera_noise_alone() -> None:
    """A perfect map (the ideal map point as the estimate) leaves only the camera's noise: |e|
    of a 2-D normal of σ per axis is Rayleigh, median σ√(2 ln 2), p90 σ√(2 ln 10)."""
    sigma = 0.5
    config = ExperimentConfig(contacts=5, seed=2, eval_contacts=400)
    config.world.camera_noise_mm = sigma
    orient = run_experiment(config, TRUTH).summary()["orient_error_mm"]
    floor = orient["camera_floor_mm"]
    assert floor["n"] == 400
    assert floor["median"] == pytest.approx(sigma * np.sqrt(2 * np.log(2)), rel=0.12)
    assert floor["p90"] == pytest.approx(sigma * np.sqrt(2 * np.log(10)), rel=0.12)
    assert orient["after"]["median"] > floor["median"], "5 contacts teach a map far from perfect"
    silent = config.model_copy(
        update={"world": config.world.model_copy(update={"camera_noise_mm": 0.0})}
    )
    assert run_experiment(silent, TRUTH).summary()["orient_error_mm"]["camera_floor_mm"][
        "p90"
    ] == pytest.approx(0.0, abs=1e-6)


# ---------------------------------------------------------------- trials.csv


def rows_of(result: ExperimentResult) -> list[dict[str, str]]:
    lines = [",".join(TRIALS_HEADER)] + [",".join(row) for row in trial_rows(result)]
    return list(csv.DictReader(lines))


def test_trials_csv_keeps_its_columns_and_adds_phase_angle_and_radii_frozen_rows_too() -> None:
    config = ExperimentConfig(contacts=6, seed=8, eval_contacts=3)
    rows = rows_of(run_experiment(config, TRUTH))
    kept = "index,whisker,error_x_mm,error_y_mm,rms_all_mm,rms_inner_mm,rms_outer_mm"
    assert ",".join(TRIALS_HEADER[:7]) == kept, "the columns of old, in their order"
    assert TRIALS_HEADER[7:] == ("phase", "angle_deg", "radius_true_mm", "radius_est_mm")
    assert [r["phase"] for r in rows] == ["before"] * 3 + ["training"] * 6 + ["after"] * 3
    planned = run_placements(config, TRUTH)
    assert [int(r["whisker"]) for r in rows] == [p.whisker + 1 for p in planned]
    assert [float(r["angle_deg"]) for r in rows] == pytest.approx(
        [p.angle_deg for p in planned], abs=1e-4
    )
    real = [p.fraction * TRUTH.lengths[p.whisker] for p in planned]
    assert [float(r["radius_true_mm"]) for r in rows] == pytest.approx(real, abs=1e-3)
    assert {r["radius_est_mm"] for r in rows} == {""}, "no radial estimate: empty"
    radial = rows_of(run_experiment(config.model_copy(update={"radial": True}), TRUTH))
    estimates = [float(r["radius_est_mm"]) for r in radial]
    assert all(abs(e - t) < 25.0 for e, t in zip(estimates, real, strict=True))
    assert estimates != pytest.approx(real, abs=1e-3)


def test_the_rigs_camera_floor_is_the_detectors_error_on_the_frozen_balls_pointed_at() -> None:
    """On the rig the floor is measured from the emulated camera itself: each frozen ball
    rendered where a perfect orient leaves it (on the optical axis) and found by the camera
    service's detector; what is left is the detector's error, a fraction of a pixel (at ~280 mm
    one pixel of the wide camera is ~1.3 mm)."""
    options = DemoOptions(contacts=2, eval_contacts=6)
    evaluator = DemoEvaluator(options, demo_belief(options))
    floor = rig_camera_floor(evaluator, options)
    assert len(floor) == 6
    assert 0.0 < np.median(floor) < 0.3, "a quarter of a pixel"
    for r in [record(1, "eval-before", [3.0, 4.0], 0), record(2, "eval-after", [0.0, 1.0], 0)]:
        evaluator.add(r, None)
    evaluator.camera_floor_mm = floor
    orient = evaluator.result(1.0).summary("distributed")["orient_error_mm"]
    assert orient["camera_floor_mm"]["n"] == 6
    assert orient["paired"]["median"] == pytest.approx(-4.0)


def test_on_the_rig_a_ball_left_behind_does_not_shift_the_pairs() -> None:
    """A training ball failed twice is left behind, so the after-phase may start one placement
    late (seen: `demo --shaft-range 0.6,1.0`, whiskers 19 15 2 10 … before, 15 2 10 … after):
    the pairs follow the placements, not the index."""

    def phase(whiskers: list[int], errors: list[float]) -> FrozenPhase:
        return FrozenPhase(
            tuple(FrozenContact(w, (0.0, e)) for w, e in zip(whiskers, errors, strict=True))
        )

    before = phase([19, 15, 2, 10, 1], [9.0, 8.0, 7.0, 6.0, 5.0])
    after = phase([15, 2, 10, 1, 4], [1.0, 1.0, 1.0, 1.0, 3.0])
    paired = OrientErrors(5, before, after).summary()["paired"]
    assert (paired["pairs"], paired["dropped"]) == (4, 1)
    assert paired["median"] == pytest.approx(-5.5)


def test_on_the_rig_two_balls_left_behind_still_pair_the_placements() -> None:
    """Seen on a drawn head (`bellabot study run`'s rig seed 9000: the camera misses more, so
    more balls are left behind): the after-phase started two placements late and the walk
    that skips one paired 1 of 10 (a whisker met twice paired across placements)."""

    def phase(whiskers: list[int]) -> FrozenPhase:
        return FrozenPhase(tuple(FrozenContact(w, (0.0, 1.0)) for w in whiskers))

    before = phase([18, 6, 10, 18, 19, 4, 9, 16, 20, 11])
    after = phase([10, 18, 19, 4, 9, 16, 20, 11, 5, 13])
    assert aligned(before, after) == [(i + 2, i) for i in range(8)]
    assert aligned(before, before) == [(i, i) for i in range(10)]
