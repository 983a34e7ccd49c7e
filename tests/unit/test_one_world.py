"""One world: the offline experiment, the emulator, the orchestrator and every evaluator share
the ball, the placement range, the recoil, the orient and the camera's view; the map error's
target is the point whose orient centres the ball; a ball the camera cannot see teaches nothing;
a parameter is recorded only for the learners that use it."""

from __future__ import annotations

import numpy as np
import pytest
from support import demo_belief

from bellabot.common.devices.camera.intrinsics import WIDE_CAMERA, load_intrinsics
from bellabot.common.offline.experiment import (
    ExperimentConfig,
    TrainingProtocol,
    WorldParams,
    placements,
    run_experiment,
    run_stream,
)
from bellabot.common.offline.recorder import RunRecorder
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE, WhiskerArray, load_array_spec
from bellabot.common.science.learners import make_learner
from bellabot.common.science.morph import MorphParams, MorphType
from bellabot.common.science.orient import orient_pose, target_in_world
from bellabot.common.science.sensory_map import MapParams
from bellabot.common.science.transforms import quat_to_matrix
from bellabot.common.science.world import World
from bellabot.common.wire.messages import ContactMsg, ContactTruthMsg, TrialMsg
from bellabot.services.launch.demo import (
    DemoEvaluator,
    DemoOptions,
    RunLog,
    radial_error,
    sim_rig_file,
)
from bellabot.services.orchestrator.config import OrchestratorConfig
from bellabot.services.sim.rig import SimConfig

TRUTH = WhiskerArray.from_spec(load_array_spec())
DEPTH = TRUTH.orient_depth_mm
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
PORTS = {name: 1 for name in ("abb", "abb_logger", "sensor", "deap", "camera")}


def rig_orient_error(target_xy: np.ndarray, ball_head: np.ndarray, recoil_mm: float) -> np.ndarray:
    """What the rig measures, written out from its parts: the orchestrator backs the camera off
    along the head's axis, turns it there towards (target, D) of the contact's head frame, and
    the camera reports e = centre − ball at the distance to that point (as the camera service
    turns pixels into mm on the plane at the depth asked for)."""
    camera_xyz = np.array([0.0, 0.0, -recoil_mm])
    aim = target_in_world(np.zeros(3), IDENTITY, target_xy, DEPTH)
    xyz, quat, depth = orient_pose(camera_xyz, IDENTITY, aim)
    seen = quat_to_matrix(quat).T @ (ball_head - xyz)
    return -depth * seen[:2] / seen[2]


def test_the_offline_world_is_the_emulators_and_the_orchestrators() -> None:
    world = ExperimentConfig().world
    sim = SimConfig().world
    assert world.ball_radius_mm == sim.ball_radius_mm == 8.0
    assert world.sweep_margin_deg == sim.sweep_margin_deg
    assert world.recoil_mm == OrchestratorConfig().recoil_mm == 10.0
    reach = TRUTH.whisk_range_deg - sim.sweep_margin_deg
    spots = list(
        placements(TrainingProtocol.RANDOM, 400, TRUTH, world, 15, np.random.default_rng(11))
    )
    angles = np.array([spot.angle_deg for spot in spots])
    assert np.abs(angles).max() <= reach
    assert np.abs(angles).max() > 0.9 * reach, "the whole placement range is used"


def test_the_worlds_view_is_the_emulated_cameras() -> None:
    view = ExperimentConfig().world.view
    for camera in (WIDE_CAMERA, load_intrinsics(DEFAULT_ARRAY_FILE.parent / "sim-camera.json")):
        # The image's outermost pixel edges, as tangents of the optical axis.
        assert view.x_max == pytest.approx((camera.width - 0.5 - camera.cx) / camera.fx)
        assert view.x_min == pytest.approx((-0.5 - camera.cx) / camera.fx)
        assert view.y_max == pytest.approx((camera.height - 0.5 - camera.cy) / camera.fy)
        assert view.y_min == pytest.approx((-0.5 - camera.cy) / camera.fy)


@pytest.mark.parametrize("seed", [5, 17])
def test_offline_orients_from_the_recoiled_pose_and_sees_the_balls_centre(seed: int) -> None:
    """A noiseless, tip-only world: the first trial's error is the rig's for the ball (8 mm off
    the shaft on the sweep side) seen from 10 mm behind the contact."""
    world = WorldParams(camera_noise_mm=0.0, contact_fraction_min=1.0, contact_fraction_max=1.0)
    config = ExperimentConfig(morph=MorphType.EXPAND, contacts=1, seed=seed, world=world)
    result = run_experiment(config, TRUTH)
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, seed)
    spot = next(placements(config.protocol, 1, TRUTH, world, config.taps, run_stream(seed)))
    index = np.array(spot.whisker)
    tip = TRUTH.true_tip(index, np.array(spot.angle_deg))
    sweep = np.cross(TRUTH.axes[spot.whisker], tip - TRUTH.bases[spot.whisker])
    ball = tip + 8.0 * sweep / np.linalg.norm(sweep)
    target = belief.estimate(spot.whisker, spot.angle_deg)
    expected = rig_orient_error(target, ball, 10.0)
    assert np.asarray(result.trials[0].error_mm) == pytest.approx(expected, abs=1e-9)


def test_the_map_error_targets_the_point_that_centres_the_ball_over_the_placement_range() -> None:
    config = ExperimentConfig(morph=None)
    belief = Belief.of(TRUTH.spec, None)
    learner = make_learner("paper", MapParams(), 0.5)
    recorder = RunRecorder(config, TRUTH, belief, learner)
    reach = TRUTH.whisk_range_deg - SimConfig().world.sweep_margin_deg
    angles = np.linspace(-reach, reach, config.world.eval_angles)
    index = np.repeat(np.arange(TRUTH.count), len(angles))
    angle = np.tile(angles, TRUTH.count)
    tips = TRUTH.true_tip(index, angle)
    sweep = np.cross(TRUTH.axes[index], tips - TRUTH.bases[index])
    balls = tips + 8.0 * sweep / np.linalg.norm(sweep, axis=1, keepdims=True)
    # The ray from the recoiled camera (0, 0, -10) through (t, D) meets the ball's centre.
    expected = (DEPTH + 10.0) * balls[:, :2] / (balls[:, 2:3] + 10.0)
    assert recorder.evaluator.truth_xy == pytest.approx(expected, abs=1e-9)
    for target, ball in zip(expected[::7], balls[::7], strict=True):
        assert rig_orient_error(target, ball, 10.0) == pytest.approx([0.0, 0.0], abs=1e-9)


@pytest.mark.parametrize("seed", [3, 4, 8])
def test_a_ball_the_turned_camera_cannot_see_teaches_nothing(seed: int) -> None:
    """Morph 2 turned 180°: early orients look away from the ball. Those trials are unseen and
    skipped, as on the rig, instead of teaching the filter until it diverged (to 26-83 m on
    seeds 3-4). Over seeds 3-19 the map error now ends at 0.37-0.43 of its initial 139 mm,
    with 2-18 of 300 trials unseen; the bar, 0.6, says "falls" with room to spare."""
    config = ExperimentConfig(
        morph=MorphType.ROTATE, morph_params=MorphParams(rotate_deg=180.0), seed=seed
    )
    result = run_experiment(config, TRUTH)
    assert result.unseen > 0
    assert len(result.trials) + result.unseen == config.contacts
    assert result.final_rms["all"] < 0.6 * result.initial_rms["all"]


def test_the_demo_scores_the_rig_in_the_world_it_runs() -> None:
    options = DemoOptions()
    belief = demo_belief(options)
    evaluator = DemoEvaluator(options, belief)
    services = sim_rig_file(options, PORTS).services
    world = evaluator.config.world
    assert world.ball_radius_mm == services["sim"]["world"]["ball_radius_mm"] == 8.0
    assert world.sweep_margin_deg == services["sim"]["world"]["sweep_margin_deg"]
    assert world.recoil_mm == services["orchestrator"]["recoil_mm"]


def test_beta_is_recorded_only_for_the_learners_that_use_it() -> None:
    config = ExperimentConfig(morph=MorphType.EXPAND, contacts=5, seed=6, beta=0.3)
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
    for name, recorded in (("paper", 0.3), ("nlms", 0.3), ("geometry", None), ("rbf", None)):
        learner = make_learner(
            name, MapParams(), 0.3, orient_depth_mm=DEPTH, assumed=belief.assumed()
        )
        summary = run_experiment(config, TRUTH, learner).summary()
        assert "beta" in summary
        assert summary["beta"] == recorded, name


def test_the_demos_shaft_range_stands_the_emulators_balls_along_that_part_of_the_shaft() -> None:
    """`demo --shaft-range 0.6,1.0`: the sim's world, its planned balls and the evaluator's
    world are the range's (the demo had none: every ball stood at 90-100 %)."""
    world = DemoOptions().world.model_copy(
        update={"contact_fraction_min": 0.6, "contact_fraction_max": 1.0}
    )
    options = DemoOptions(world=world, contacts=60, eval_contacts=5)
    sim = SimConfig.model_validate(
        {**sim_rig_file(options, PORTS).services["sim"], "intrinsics": None}
    )
    placing = sim.world.placing()
    assert (placing.contact_fraction_min, placing.contact_fraction_max) == (0.6, 1.0)
    assert sim.plan is not None
    fractions = [p.fraction for p in sim.plan.phases(sim, TRUTH).in_order()]
    assert min(fractions) >= 0.6 and max(fractions) <= 1.0
    assert min(fractions) < 0.7, "the lower part of the range is used"
    evaluated = DemoEvaluator(options, demo_belief(options)).config.world
    assert (evaluated.contact_fraction_min, evaluated.contact_fraction_max) == (0.6, 1.0)


def test_the_rigs_radial_error_stands_beside_the_best_constant_guess_of_its_shaft_range() -> None:
    """At 60-100 % the best constant guess (absolute error) is the range's middle, 80 % of the
    assumed length, whatever the run's truth; each estimate and the guess are scored against
    the emulator's true radius of the same contact."""
    world = World(contact_fraction_min=0.6, contact_fraction_max=1.0)
    run = RunLog()
    length = float(TRUTH.lengths[2])
    for seq, (real, estimate) in enumerate([(0.62, 0.65), (0.98, 0.90), (0.80, 0.81)], 1):
        base = TRUTH.bases[2]
        run.trials.append(TrialMsg(trial=seq, ok=True, whisker=3, contact_seq=seq))
        run.contacts.append(
            ContactMsg(
                seq=seq,
                whisker=3,
                angle_deg=0.0,
                onset_frame_seq=seq,
                onset_t_ns=seq * 10**9,
                detected_t_ns=seq * 10**9,
                magnitude=1.0,
                samples_above=5,
                radius_mm=estimate * length,
            )
        )
        run.truths.append(
            ContactTruthMsg(
                t_ns=seq * 10**9,
                whisker=3,
                whisk_angle_deg=0.0,
                contact_head_mm=list(base + np.array([0.0, 0.0, real * length])),
                contact_world_mm=[0.0, 0.0, 0.0],
                true_tip_head_mm=[0.0, 0.0, 0.0],
            )
        )
    radial = radial_error(run, TRUTH, TRUTH.lengths, world)
    assert radial["estimates"] == 3
    assert radial["median"] == pytest.approx(0.03 * length)
    guess = radial["constant_guess"]
    assert guess["fraction"] == pytest.approx(0.8)
    assert guess["median"] == pytest.approx(0.18 * length)
    assert radial["shaft_range"] == [0.6, 1.0]
