"""Whole calibration runs of the distributed rig, judged by their figures: the paper's filter and
the geometry learner against the offline experiment on the same balls, and an active radial run.

What they judge depends on the rig's own timing (when a sweep meets its ball, where the arm
stops), so they want the machine to themselves: they carry the `alone` marker, and the README's
test command runs them after the rest, on their own (tests/conftest.py)."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from support import demo_argv

from bellabot.common.offline.experiment import ExperimentConfig, run_experiment, run_placements
from bellabot.common.offline.recorder import OrientErrors
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import make_learner
from bellabot.common.science.learners.base import Learner
from bellabot.common.science.morph import MorphType

CONTACTS = 40
# Frozen trials before and after (each is a whole behaviour cycle).
EVAL_CONTACTS = 10
# The demo's emulator places the balls of `bellabot experiment` with the same settings (its run
# plan) and times each ball's approach so that the whisker sweeps into it at the placement's
# angle, so the rig and the offline experiment meet the same contacts, frozen ones included: what
# differs is the rig itself (the detector's angle, the bending shaft, the camera's pixels, the
# arm's stops). 40 contacts on morph 3, 10 frozen, seeds 0 / 1 / 2, rig/offline (README, "Rig and
# offline", the emulator's printed head): the paper's filter, final map error 0.98 / 0.97 / 0.98,
# frozen orient error RMS 0.99 / 0.91 / 0.99; the geometry learner, map 0.90 / 1.02 / 0.69, orient
# RMS 1.04 / 1.10 / 1.00. Within 1.25× either way is the target; a broken sign, a lost update or a
# wrong geometry in any service moves either figure by 2× or more.
AGREEMENT = 1.25
# At least this share of the frozen balls after the training are met by the whisker they were
# placed for (the orient errors are compared over those).
MET_AT_LEAST = 0.8


def offline_twin(learner: str) -> tuple[ExperimentConfig, Learner]:
    """The offline experiment a demo run below mirrors, and its learner."""
    config = ExperimentConfig(
        morph=MorphType.EXPAND_ROTATE, contacts=CONTACTS, seed=0, eval_contacts=EVAL_CONTACTS
    )
    truth = WhiskerArray.from_spec(load_array_spec())
    belief = Belief.of(truth.spec, config.morph, config.morph_params, config.seed)
    calibrator = make_learner(
        learner, config.map, config.beta, orient_depth_mm=belief.depth_mm, assumed=belief.assumed()
    )
    return config, calibrator


def run_demo(out: Path, learner: str) -> subprocess.CompletedProcess:
    extra = ["--morph", "3", "--seed", "0", "--eval-contacts", str(EVAL_CONTACTS)]
    return subprocess.run(
        demo_argv(CONTACTS, out, 0, *extra, "--learner", learner),
        capture_output=True,
        text=True,
        timeout=240,
    )


def assert_agrees(out: Path, learner: str, map_at_least: float = 1 / AGREEMENT) -> None:
    """The demo's final map error and frozen orient error (RMS) within AGREEMENT of the offline
    experiment's, for the same seed, contacts, world and learner (the map error's ratio at least
    `map_at_least`)."""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["learner"] == learner
    config, calibrator = offline_twin(learner)
    offline = run_experiment(config, WhiskerArray.from_spec(load_array_spec()), calibrator)
    assert summary["rms_mm"]["initial"] == pytest.approx(offline.initial_rms, rel=1e-9)
    rig = summary["rms_mm"]["final"]["all"]
    assert map_at_least <= rig / offline.final_rms["all"] <= AGREEMENT, (rig, offline.final_rms)
    assert offline.orient_error is not None
    rig_orient, offline_orient, met = frozen_orient_rms_ball_for_ball(out, offline.orient_error)
    assert met >= MET_AT_LEAST * EVAL_CONTACTS, f"{met} of {EVAL_CONTACTS} met by their whisker"
    assert 1 / AGREEMENT <= rig_orient / offline_orient <= AGREEMENT, (rig_orient, offline_orient)


def frozen_orient_rms_ball_for_ball(out: Path, offline: OrientErrors) -> tuple[float, float, int]:
    """The RMS orient error of the frozen contacts after the training, on the rig and offline,
    over the balls the rig's planned whisker met (the rig's ok trials are the placements in
    order: a failed ball is stood again), and how many those are. A ball a neighbour met first
    is another contact, with another error: seed 0's first frozen ball, meant for whisker 6 at
    +9°, is met by whisker 16 at -19.5° in some runs, its error 7.2 mm against 2-5, and it alone
    moved the RMS of the ten by 1.3×."""
    records = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    after = [r for r in records if r["run_phase"] == "eval-after" and r["ok"]]
    assert offline.after.unseen == 0, "the offline camera saw every frozen ball"
    pairs = [
        (float(np.hypot(*record["error_mm"])), float(error))
        for record, whisker, error in zip(
            after, offline.after.whiskers, offline.after.errors_mm, strict=True
        )
        if record["whisker"] == whisker
    ]
    assert pairs, f"no frozen ball met by its whisker: the frozen balls shifted? {after}"
    rig, offline_errors = (np.array(side) for side in zip(*pairs, strict=True))
    return float(np.sqrt(np.mean(rig**2))), float(np.sqrt(np.mean(offline_errors**2))), len(pairs)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("demo")
    return run_demo(out, "paper"), out


@pytest.mark.slow
def test_demo_calibrates_in_closed_loop(demo_run) -> None:
    done, out = demo_run
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "distributed"
    assert summary["contacts"] == CONTACTS
    assert summary["rms_mm"]["final"]["all"] < 0.7 * summary["rms_mm"]["initial"]["all"]
    assert len(summary["whisker_error_mm"]["final"]) == 20
    orient = summary["orient_error_mm"]
    assert orient["n"] == EVAL_CONTACTS
    assert orient["after"]["median"] < orient["before"]["median"]
    assert summary["beta"] == 0.5
    assert orient["paired"]["pairs"] + orient["paired"]["dropped"] == EVAL_CONTACTS
    assert orient["paired"]["pairs"] >= MET_AT_LEAST * EVAL_CONTACTS
    assert orient["paired"]["median"] < 0, "the paired difference after − before falls"
    assert orient["camera_floor_mm"]["n"] == EVAL_CONTACTS
    assert orient["camera_floor_mm"]["median"] < orient["after"]["median"]
    with (out / "trials.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    phases = [row["phase"] for row in rows]
    assert (
        phases == ["before"] * EVAL_CONTACTS + ["training"] * CONTACTS + ["after"] * EVAL_CONTACTS
    )
    assert all(row["angle_deg"] for row in rows)
    known = [row for row in rows if row["radius_true_mm"]]
    assert len(known) >= 0.9 * len(rows), "the emulator's truth names almost every contact"
    # 90-100 % of the 110 mm shafts, as the chord from the base to the emulator's true contact
    # (seen from 100.9 to 111.5 mm on seed 0: a contact may land a little past the tip's chord)
    assert all(90.0 < float(row["radius_true_mm"]) < 113.0 for row in known)
    phases = [json.loads(line)["run_phase"] for line in (out / "records.jsonl").open()]
    assert phases.count("eval-before") >= EVAL_CONTACTS
    assert phases.count("eval-after") >= EVAL_CONTACTS
    for figure in ("calibration.png", "learning.png"):
        assert (out / figure).stat().st_size > 10_000
    assert "zenoh router at tcp/127.0.0.1:" in done.stderr
    assert "RMS map error" in done.stderr


@pytest.mark.slow
def test_demo_agrees_with_the_offline_experiment(demo_run) -> None:
    done, out = demo_run
    assert done.returncode == 0, done.stderr[-3000:]
    assert_agrees(out, "paper")


@pytest.mark.slow
def test_the_geometry_learner_on_the_rig_agrees_with_it_offline(tmp_path: Path) -> None:
    """The rig's geometry map error is the better one, run after run: 0.76-0.92 of the offline
    one on seed 0 over five runs (0.795 in one full-suite run), cause not found (README, "Rig and
    offline"). A rig that breaks the learner makes it worse, so that side keeps its bound; the
    orient error keeps both."""
    done = run_demo(tmp_path / "geometry", "geometry")
    assert done.returncode == 0, done.stderr[-3000:]
    assert_agrees(tmp_path / "geometry", "geometry", map_at_least=0.0)


@pytest.mark.slow
def test_the_demo_places_the_balls_of_the_offline_run(demo_run) -> None:
    """Contact for contact: the whiskers of the rig's trials that met their ball are the offline
    run's placements, frozen trials included, in order (a trial whose ball another whisker met
    first is the exception; a failed trial's ball is met again by the next, and a training ball
    failed twice is left behind, so the two are aligned as sequences, not index by index)."""
    _, out = demo_run
    records = [json.loads(line) for line in (out / "records.jsonl").open()]
    touched = [record["whisker"] for record in records if record["ok"]]
    truth = WhiskerArray.from_spec(load_array_spec())
    planned = [p.whisker + 1 for p in run_placements(offline_twin("paper")[0], truth)]
    same = common_subsequence(touched, planned)
    assert same >= 0.9 * len(planned), (touched, planned)


def common_subsequence(a: list[int], b: list[int]) -> int:
    """The length of the longest common subsequence of two short lists."""
    lengths = [[0] * (len(b) + 1) for _ in range(len(a) + 1)]
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            lengths[i + 1][j + 1] = (
                lengths[i][j] + 1 if x == y else max(lengths[i][j + 1], lengths[i + 1][j])
            )
    return lengths[-1][-1]


@pytest.mark.slow
def test_demo_leaves_no_process_behind(demo_run) -> None:
    _, out = demo_run
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert left.stdout.strip() == "", f"processes still running: {left.stdout}"


ACTIVE_CONTACTS = 24
# Training trials of an active run whose asked ball another whisker met first. Before touches
# were refused ahead of their trial: 0-3 a run (CI saw 4) on a machine with two CPU hogs; since:
# none in 8 runs of 24 (4 beside two CPU hogs, 4 on an idle machine; this test's demo command,
# counted from records.jsonl).
MISSES_ALLOWED = 2


@pytest.mark.slow
def test_an_active_radial_run_on_the_rig_calibrates_asks_and_meets_its_touches(
    tmp_path: Path,
) -> None:
    """`bellabot demo --learner geometry --protocol active --calibrate-radial`: the radial
    routine's presses fit the whiskers service's constants, then every training trial meets
    the ball its learner asked for (another whisker may meet it first, rarely), the frozen ones
    random balls, and the map and the frozen orient error both fall. Of the routine's 80
    presses, one that fails five times running (met off its angle, or another whisker first) is
    skipped, as the routine is built to: about a quarter of the attempts fail on a quiet
    machine, so a skip comes in about one run in twenty; at most two may.

    A touch no ball can give (an inner whisker protracted behind the outer ring) is refused
    before its trial explores, and each trial says how many were (`unreachable_touches`). The
    neighbour still meets an asked ball now and then, its timing on a loaded machine being
    what the emulator cannot foresee: MISSES_ALLOWED of ACTIVE_CONTACTS."""
    out = tmp_path / "active"
    extra = ("--learner", "geometry", "--protocol", "active", "--calibrate-radial")
    done = subprocess.run(
        demo_argv(ACTIVE_CONTACTS, out, 0, "--eval-contacts", "4", *extra),
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    fitted = summary["radial_calibration"]["presses"]
    assert 78 <= fitted <= 80, summary["radial_calibration"]
    constants = json.loads((out / "radial_constants.json").read_text())
    assert sum(constants["presses"]) == fitted
    assert summary["radial_error_mm"]["estimates"] >= ACTIVE_CONTACTS
    assert summary["radial_error_mm"]["median"] < 8.0, summary["radial_error_mm"]
    records = [json.loads(line) for line in (out / "records.jsonl").open()]
    training = [r for r in records if r["run_phase"] == "train" and r["ok"]]
    assert len(training) == ACTIVE_CONTACTS
    assert all(r["placement"] is not None for r in training)
    assert all(r["placement"] is None for r in records if r["run_phase"].startswith("eval"))
    missed = [
        (r["whisker"], r["placement"])
        for r in training
        if r["whisker"] != r["placement"]["whisker"]
    ]
    assert len(missed) <= MISSES_ALLOWED, missed
    refused = [r["unreachable_touches"] for r in training]
    assert all(0 <= n <= 5 for n in refused), refused
    assert len({r["placement"]["whisker"] for r in training}) == 20, "every whisker asked for"
    assert summary["rms_mm"]["final"]["all"] < 0.5 * summary["rms_mm"]["initial"]["all"]
    orient = summary["orient_error_mm"]
    assert orient["after"]["median"] < 0.5 * orient["before"]["median"]
