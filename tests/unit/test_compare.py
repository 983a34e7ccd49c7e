"""The comparison: compare.json's rows and fields, the figures and the generated report, the
milestone and recovery definitions on hand-made curves, the CLI's flags, and the target's claims
that the learners do meet, stated as claims."""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
from threadpoolctl import threadpool_info
from typer.testing import CliRunner

from bellabot.common.heads.drawn import HeadKind
from bellabot.common.offline.experiment import WorldParams
from bellabot.common.offline.scenarios import SCENARIO_NAMES, Scenario
from bellabot.common.science.learners import LEARNER_NAMES
from bellabot.services.cli.compare import compare as compare_command
from bellabot.services.study.compare import compare
from bellabot.services.study.figures import FIGURES
from bellabot.services.study.runs import (
    ABLATION,
    PROTOCOL_LEARNERS,
    RADIAL_SCENARIOS,
    _tasks,
    default_truth,
    is_base,
    mean_contact_error_mm,
    mean_field,
    median_milestone,
    milestone_fields,
    recovery_fields,
    run_study,
    share_the_cores,
    target_claims,
)

ROW_FIELDS = {
    "learner",
    "scenario",
    "seed",
    "final_rms_mm",
    "final_inner_mm",
    "final_outer_mm",
    "initial_rms_mm",
    "contacts_to_50pct",
    "contacts_to_90pct",
    "contacts_to_paper_final",
    "shared_initial_rms_mm",
    "level_50pct_mm",
    "level_90pct_mm",
    "mean_contact_error_mm",
    "mean_contact_error_outer_mm",
    # The old names of the two above, kept for readers of earlier compare.json files.
    "spread_floor_mm",
    "spread_floor_outer_mm",
}
RECOVERY_FIELDS = {"recovery_contacts", "recovery_touches", "first_touch_after_change"}


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("compare")
    result = compare(out, seeds=(0, 1), contacts=40, docs=out / "docs" / "calibration.md")
    return result, out


@pytest.fixture(scope="module")
def uniform_morphs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The paper's four morphs at the paper's 300 contacts, three seeds."""
    return compare(
        tmp_path_factory.mktemp("claims"),
        seeds=(0, 1, 2),
        contacts=300,
        learners=("paper", "rbf", "polar", "affine"),
        scenarios=("morph1", "morph2", "morph3", "morph4"),
        ablation=False,
    )


def test_compare_json_has_a_row_for_every_learner_scenario_and_seed(small) -> None:
    result, out = small
    stored = json.loads((out / "compare.json").read_text())
    assert stored["rows"] == json.loads(json.dumps(result["rows"]))
    grid = [r for r in stored["rows"] if is_base(r)]
    keys = [(r["learner"], r["scenario"], r["seed"]) for r in grid]
    expected = {(n, s, seed) for n in LEARNER_NAMES for s in SCENARIO_NAMES for seed in (0, 1)}
    assert sorted(keys) == sorted(expected)
    for row in grid:
        assert set(row) >= ROW_FIELDS
        assert (set(row) >= RECOVERY_FIELDS) == (row["scenario"] == "replaced")
        assert row["final_rms_mm"] > 0 and row["final_outer_mm"] > 0
        paper = next(
            r
            for r in grid
            if (r["learner"], r["scenario"], r["seed"]) == ("paper", row["scenario"], row["seed"])
        )
        assert row["mean_contact_error_mm"] == pytest.approx(paper["mean_contact_error_mm"])
        for new, old in (
            ("mean_contact_error_mm", "spread_floor_mm"),
            ("mean_contact_error_outer_mm", "spread_floor_outer_mm"),
        ):
            assert row[old] == row[new], "the old name carries the same number"
        for field in ("shared_initial_rms_mm", "level_50pct_mm", "level_90pct_mm"):
            assert row[field] == paper[field], "one level per scenario and seed"
        if row["learner"] != "geometry":
            assert row["initial_rms_mm"] == pytest.approx(paper["initial_rms_mm"]), "no bias yet"


def test_beyond_the_tip_the_study_adds_radial_and_protocol_rows(small) -> None:
    """Every learner again with the radial estimate where contacts spread along the shaft, the
    paper's filter and the geometry learner under tapping and active placement on morph 3;
    every row says its protocol, whether radial, and its frozen orient error."""
    result, out = small
    rows = result["rows"]
    for row in rows:
        assert row["protocol"] in ("random", "tapping", "active") and row["radial"] in (True, False)
        assert row["orient_error_mm"] is None or row["orient_error_mm"] > 0
        assert ("radial_error_mm" in row) == row["radial"]
    radial = {(r["learner"], r["scenario"], r["seed"]) for r in rows if r["radial"]}
    assert radial == {
        (n, s, seed) for n in LEARNER_NAMES for s in RADIAL_SCENARIOS for seed in (0, 1)
    }
    for row in (r for r in rows if r["radial"]):
        assert 0 < row["radial_error_mm"]["median"] <= row["radial_error_mm"]["p90"]
    protocols = {(r["learner"], r["protocol"]) for r in rows if r["scenario"] == "morph3"}
    assert protocols >= {(n, p) for n in PROTOCOL_LEARNERS for p in ("tapping", "active")}
    curves = result["protocol_curves"]
    assert set(curves) == set(PROTOCOL_LEARNERS)
    assert all(set(by) == {"random", "tapping", "active"} for by in curves.values())
    report = (out / "docs" / "calibration.md").read_text()
    assert "## Where along the shaft: the radial estimate" in report
    assert "## Where to touch next" in report


def test_compare_writes_the_figures_and_a_generated_report(small) -> None:
    result, out = small
    for name in FIGURES.values():
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "docs" / "calibration.md").read_text()
    assert "Do not edit by hand" in report
    variants = {row["variant"] for row in result["ablation"]}
    assert len(variants) == 2 and {r["scenario"] for r in result["ablation"]} == {
        "morph1",
        "morph2",
        "morph3",
        "morph4",
    }
    assert "+ the orient's Jacobian" in report
    for name in FIGURES.values():
        assert f"](../{name})" in report, "figures linked relative to the report"
    table_line = next(line for line in report.splitlines() if line.startswith("| morph4 |"))
    paper_final = mean_field(result["rows"], "morph4", "paper")
    assert f"{paper_final:.1f}" in table_line


def test_the_paper_filter_always_runs_as_the_yardstick(tmp_path: Path) -> None:
    result = compare(tmp_path, seeds=(0,), contacts=20, learners=("affine",), scenarios=("bent",))
    assert {r["learner"] for r in result["rows"]} == {"paper", "affine"}
    assert (tmp_path / "compare.json").exists()


def test_the_study_runs_the_grid_then_beyond_the_tip_then_the_ablation_in_a_fixed_order() -> None:
    """The rows of compare.json come in the order of the tasks: scenario, seed, learner within
    each part; the other protocols only for the learners that take them."""
    tasks = _tasks(["paper", "rbf"], ["morph3", "noise"], [0, 1], 10, True, True, HeadKind.DRAWN)
    random, tapping, active = "random", "tapping", "active"
    first, second = ABLATION[0][0], ABLATION[1][0]
    assert [
        (t.learner, t.scenario, t.seed, t.protocol.value, t.radial, t.variant) for t in tasks
    ] == [
        ("paper", "morph3", 0, random, False, None),
        ("rbf", "morph3", 0, random, False, None),
        ("paper", "morph3", 1, random, False, None),
        ("rbf", "morph3", 1, random, False, None),
        ("paper", "noise", 0, random, False, None),
        ("rbf", "noise", 0, random, False, None),
        ("paper", "noise", 1, random, False, None),
        ("rbf", "noise", 1, random, False, None),
        ("paper", "noise", 0, random, True, None),
        ("rbf", "noise", 0, random, True, None),
        ("paper", "noise", 1, random, True, None),
        ("rbf", "noise", 1, random, True, None),
        ("paper", "morph3", 0, tapping, False, None),
        ("paper", "morph3", 1, tapping, False, None),
        ("paper", "morph3", 0, active, False, None),
        ("paper", "morph3", 1, active, False, None),
        ("rbf", "morph3", 0, random, False, first),
        ("rbf", "morph3", 1, random, False, first),
        ("rbf", "morph3", 0, random, False, second),
        ("rbf", "morph3", 1, random, False, second),
    ]
    assert {(t.contacts, t.head) for t in tasks} == {(10, HeadKind.DRAWN)}
    assert dict(tasks[-1].options) == dict(ABLATION[1][2])


def test_beside_drawn_runs_the_same_learners_and_seeds_on_drawn_heads_alone(tmp_path: Path) -> None:
    """The drawn heads' runs: the scenarios whose head does not change mid-run, no ablation and
    nothing beyond the tip, kept in compare.json beside the default head's."""
    result = compare(
        tmp_path,
        seeds=(0,),
        contacts=20,
        learners=("affine",),
        scenarios=("replaced", "bent"),
        ablation=False,
        beyond_tip=False,
        beside_drawn=True,
    )
    drawn = result["beside_drawn"]
    assert drawn["settings"]["head"] == "drawn"
    assert drawn["settings"]["scenarios"] == ["bent"]
    assert {(r["learner"], r["scenario"]) for r in drawn["rows"]} == {
        ("paper", "bent"),
        ("affine", "bent"),
    }
    assert drawn["ablation"] == []
    assert json.loads((tmp_path / "compare.json").read_text())["beside_drawn"]["rows"]


def test_serial_and_parallel_runs_give_the_same_rows(tmp_path: Path) -> None:
    kwargs = {"seeds": (2,), "contacts": 25, "learners": ("rbf",), "scenarios": ("morph4", "drift")}
    serial = compare(tmp_path / "serial", workers=1, **kwargs)["rows"]
    parallel = compare(tmp_path / "parallel", workers=2, **kwargs)["rows"]
    drop = {"seconds"}
    assert [{k: v for k, v in r.items() if k not in drop} for r in serial] == [
        {k: v for k, v in r.items() if k not in drop} for r in parallel
    ]


def test_unknown_names_are_refused_before_anything_runs(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="learner 'lms'"):
        compare(tmp_path, learners=("lms",))
    with pytest.raises(ValueError, match="scenario 'flood'"):
        compare(tmp_path, scenarios=("flood",))
    assert not (tmp_path / "compare.json").exists()


def test_milestones_are_levels_set_by_the_shared_initial_and_the_papers_final_error() -> None:
    # shared initial 10 mm, paper's final 2 mm: the 50 % level is 6 mm, the 90 % level 2.8 mm.
    fields = milestone_fields([10.0, 8.0, 6.0, 4.0, 3.0, 2.9], paper_final=2.0, shared_initial=10.0)
    assert (fields["level_50pct_mm"], fields["level_90pct_mm"]) == pytest.approx((6.0, 2.8))
    assert fields["contacts_to_50pct"] == 2
    assert fields["contacts_to_90pct"] is None
    assert fields["contacts_to_paper_final"] is None
    fast = milestone_fields([10.0, 2.5, 1.0], paper_final=2.0, shared_initial=10.0)
    assert fast["contacts_to_90pct"] == 1
    # A learner whose own map starts at 5 mm is held to the same levels, not to levels of its
    # own start (3.5 mm and 2.3 mm): it is below the 50 % level before its first contact.
    ahead = milestone_fields([5.0, 5.5, 2.5], paper_final=2.0, shared_initial=10.0)
    assert ahead["contacts_to_50pct"] == 0
    assert ahead["contacts_to_90pct"] == 2
    assert ahead["shared_initial_rms_mm"] == 10.0


@pytest.fixture(scope="module")
def one_seed() -> dict[str, Any]:
    """One seed, so that the study's mean curves are the runs' own (rounded to 0.01 mm)."""
    return run_study(
        seeds=(1,),
        contacts=60,
        learners=("paper", "rbf", "geometry"),
        scenarios=("bent", "morph4"),
        workers=1,
        ablation=False,
    )


def test_every_learner_races_to_one_level_per_scenario_from_the_shared_initial_error(
    one_seed,
) -> None:
    """The levels come from the uncalibrated map's error (the paper filter's initial error, which
    every learner of the estimate shares) and the paper's final, whatever the learner's own
    start: the geometry learner's map starts elsewhere, and is held to the same levels."""
    rows = one_seed["rows"]
    for row in rows:
        paper = next(r for r in rows if (r["learner"], r["scenario"]) == ("paper", row["scenario"]))
        shared, final = paper["initial_rms_mm"], paper["final_rms_mm"]
        assert row["shared_initial_rms_mm"] == shared
        curve = one_seed["curves"][row["scenario"]][row["learner"]]["rms_all_mm"]
        for pct in (50, 90):
            level = shared - pct / 100 * (shared - final)
            assert row[f"level_{pct}pct_mm"] == pytest.approx(level)
            reached = row[f"contacts_to_{pct}pct"]
            before = curve if reached is None else curve[:reached]
            assert all(error > level - 0.005 for error in before), (row["learner"], pct)
            if reached is not None:
                assert curve[reached] <= level + 0.005, (row["learner"], pct)


def test_the_mean_contact_predictor_has_no_error_when_every_contact_is_at_the_tip() -> None:
    """Contacts always at the tip: the mean contact is the tip, and a map aiming there is right;
    a spread along the shaft costs it, most on the steeply splayed outer circle."""
    truth = default_truth()
    at_tip = Scenario(
        "tip",
        "contacts at the tip",
        world=WorldParams(contact_fraction_min=1.0, contact_fraction_max=1.0),
    )
    assert mean_contact_error_mm(truth, at_tip) == pytest.approx(
        {"all": 0.0, "inner": 0.0, "outer": 0.0}, abs=1e-9
    )
    spread = Scenario(
        "spread",
        "contacts over 60-100 %",
        world=WorldParams(contact_fraction_min=0.6, contact_fraction_max=1.0),
    )
    errors = mean_contact_error_mm(truth, spread)
    assert 0.0 < errors["inner"] < errors["outer"]


def test_recovery_counts_contacts_and_touches_from_the_replacement() -> None:
    # 10 contacts, replacement at contact index 5: error 4 before, 12 after, recovered at ≤ 6.
    errors = [4.0] * 5 + [12.0, 12.0, 9.0, 5.5, 5.0]
    touched = [False] * 6 + [True, True, True, False]
    fields = recovery_fields({"whisker_curve": errors, "touched": touched}, contacts=10)
    assert fields["recovery_contacts"] == 4
    assert fields["recovery_touches"] == 3
    assert fields["first_touch_after_change"] == 2
    never = recovery_fields({"whisker_curve": [*errors[:8], 8.0, 8.0], "touched": touched}, 10)
    assert never["recovery_contacts"] is None


def test_the_cli_runs_and_names_a_bad_flag(tmp_path: Path) -> None:
    app = typer.Typer()
    app.command()(compare_command)
    runner = CliRunner()
    bad = runner.invoke(app, ["--learner", "paper", "--learner", "kalman", "--out", str(tmp_path)])
    assert bad.exit_code == 2
    assert "--learner" in bad.output and "kalman" in bad.output
    bad = runner.invoke(app, ["--scenario", "flood", "--out", str(tmp_path)])
    assert bad.exit_code == 2 and "--scenario" in bad.output
    report = tmp_path / "report.md"
    done = runner.invoke(
        app,
        [
            *("--out", str(tmp_path), "--seeds", "1", "--contacts", "12"),
            *("--learner", "nlms", "--scenario", "morph2", "--docs", str(report)),
        ],
    )
    assert done.exit_code == 0, done.output
    rows = json.loads((tmp_path / "compare.json").read_text())["rows"]
    assert {(r["learner"], r["scenario"]) for r in rows} == {
        ("paper", "morph2"),
        ("nlms", "morph2"),
    }
    assert report.read_text().startswith("# ")


@pytest.mark.parametrize("learner", ["rbf", "polar"])
def test_the_bayesian_learners_end_below_the_paper_on_every_morph_and_seed(
    uniform_morphs, learner: str
) -> None:
    rows = uniform_morphs["rows"]
    for row in rows:
        if row["learner"] != learner:
            continue
        paper = next(
            r
            for r in rows
            if (r["learner"], r["scenario"], r["seed"]) == ("paper", row["scenario"], row["seed"])
        )
        assert row["final_rms_mm"] < paper["final_rms_mm"]
        assert row["final_outer_mm"] < paper["final_outer_mm"]


@pytest.mark.parametrize("learner", ["rbf", "polar"])
def test_they_reach_the_papers_final_error_before_the_paper_does_on_morphs_2_and_3(
    uniform_morphs, learner
) -> None:
    """Sooner to the paper's own final error, the median over seeds, on the morphs whose bias
    includes a rotation. Not claimed: morph 1 (the radial expansion alone; polar there takes
    185 contacts against the paper's 166, seeds 0-2), nor reaching the shared 50 % / 90 %
    levels sooner (in the one world they are slower to 50 % on morph 3 and to 90 % on morphs
    1 and 3). They do end lower on every morph and seed (the test above)."""
    rows = uniform_morphs["rows"]
    for scenario in ("morph2", "morph3"):
        ours = median_milestone(rows, scenario, learner, "contacts_to_paper_final")
        paper = median_milestone(rows, scenario, "paper", "contacts_to_paper_final")
        assert ours is not None and paper is not None and ours < paper


def test_on_morph_4_the_best_learner_closes_most_of_the_papers_gap_to_the_mean_contact_error(
    uniform_morphs,
) -> None:
    """The target asks for half the paper's final error; a learner of the estimate, which never
    learns where along the shaft the ball was met, ends near the mean-contact predictor's error
    at best. The best learner closes more than half of the paper's gap to that error, on the
    outer circle too."""
    rows = uniform_morphs["rows"]
    for final, predictor in (
        ("final_rms_mm", "mean_contact_error_mm"),
        ("final_outer_mm", "mean_contact_error_outer_mm"),
    ):
        paper = mean_field(rows, "morph4", "paper", final)
        mean_contact = mean_field(rows, "morph4", "paper", predictor)
        best = min(mean_field(rows, "morph4", name, final) for name in ("rbf", "polar"))
        assert paper - best > 0.5 * (paper - mean_contact)


def test_the_geometry_learner_meets_the_whole_target(tmp_path: Path) -> None:
    """Half the paper's final error on morph 4 (all and outer), no slower on morphs 1-3, and back
    within 20 contacts of a whisker replacement (median of seeds), from the rows themselves."""
    result = compare(
        tmp_path,
        seeds=(0, 1, 2),
        contacts=300,
        learners=("paper", "geometry"),
        scenarios=("morph1", "morph2", "morph3", "morph4", "replaced"),
        ablation=False,
    )
    rows = result["rows"]
    for field in ("final_rms_mm", "final_outer_mm"):
        assert mean_field(rows, "morph4", "geometry", field) <= 0.5 * mean_field(
            rows, "morph4", "paper", field
        )
    for scenario in ("morph1", "morph2", "morph3"):
        for field in ("contacts_to_50pct", "contacts_to_90pct"):
            ours = median_milestone(rows, scenario, "geometry", field)
            paper = median_milestone(rows, scenario, "paper", field)
            assert ours is not None and paper is not None and ours <= paper
    recovery = median_milestone(rows, "replaced", "geometry", "recovery_contacts")
    assert recovery is not None and recovery <= 20
    assert target_claims(result)["geometry"]["met"]


def test_the_affine_fit_wins_the_start_of_a_uniform_rotation_and_loses_the_end(
    uniform_morphs,
) -> None:
    rows = uniform_morphs["rows"]
    for scenario in ("morph2", "morph3"):
        affine = median_milestone(rows, scenario, "affine", "contacts_to_50pct")
        others = [
            median_milestone(rows, scenario, name, "contacts_to_50pct")
            for name in ("paper", "rbf", "polar")
        ]
        assert affine is not None and all(other is not None and affine < other for other in others)
        assert mean_field(rows, scenario, "affine") > mean_field(rows, scenario, "paper")
    assert np.isfinite([r["final_rms_mm"] for r in rows]).all()


def blas_threads() -> int:
    return max(pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas")


def test_a_study_worker_runs_blas_on_its_share_of_the_cores() -> None:
    """Two workers each with a BLAS thread per core ran 1.5× the CPU of one thread each."""
    with ProcessPoolExecutor(1, initializer=share_the_cores, initargs=(1,)) as pool:
        assert pool.submit(blas_threads).result() == 1
    told = {"OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "GOTO_NUM_THREADS"} & os.environ.keys()
    if len(os.sched_getaffinity(0)) > 1 and not told:
        with ProcessPoolExecutor(1) as pool:
            assert pool.submit(blas_threads).result() > 1, "left alone, a thread per core"
