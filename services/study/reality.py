"""`bellabot study run`: a pre-registered study (its plan.toml) measured, judged and written up.

The runs are cells: one offline experiment each (a head, a learner, a seed, a morph, where along
the shaft contacts fall, tip or radial estimate, and for H5 one factor of the drawn head), run on
both cores; the claims table on both heads; and the rig's runs (`bellabot demo`, each a process of
its own) with their offline mirrors. Each hypothesis's rule (services/study/plan.py) is applied to
what was measured; results.md, results.json and the figures go to the output folder.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bellabot.common.heads.drawn import HeadKind, draw_head
from bellabot.common.heads.sensing import SensingDraw, draw_sensing
from bellabot.common.offline.claims import ClaimsSettings, evaluate_claims
from bellabot.common.offline.experiment import (
    ExperimentConfig,
    TrainingProtocol,
    WorldParams,
    run_experiment,
    run_learner,
)
from bellabot.common.offline.sensing import sensed_experiment
from bellabot.common.science.geometry import WhiskerArray
from bellabot.common.science.learners import DEFAULT_LEARNER
from bellabot.common.science.morph import MorphType
from bellabot.services.study.plan import (
    AT_THE_BOUND,
    Spread,
    StudyPlan,
    Verdict,
    every_median_verdict,
    factor_verdict,
    fractions_verdict,
    ratio_verdict,
    within_verdict,
)
from bellabot.services.study.runs import default_truth

log = logging.getLogger("bellabot.study")

# The claim H5 asks about, and its rule (common/offline/claims.py): the outer circle's final /
# initial RMS map error below the inner's, on the random protocol.
OUTER_CLAIM = "outer_falls_less"
TIP_RANGE = (0.9, 1.0)
# Contacts along the shaft, 60-100 % of its length: H5's factor, and H1's span unless it says.
ALONG_SHAFT_RANGE = (0.6, 1.0)
# (cells done, cells in all, what just ran)
StudyProgress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class Cell:
    """One offline run of the study."""

    head: str
    learner: str
    seed: int
    morph: int
    shaft_range: tuple[float, float] = TIP_RANGE
    radial: bool = False
    # H5: one factor of the drawn head added to the default head (None: the head as named).
    factor: str | None = None
    # Frozen contacts before and after training.
    eval_contacts: int = 20
    contacts: int = 300
    beta: float = 0.5

    @property
    def label(self) -> str:
        shaft = f"{self.shaft_range[0]:g}-{self.shaft_range[1]:g}"
        estimate = "radial" if self.radial else "tip"
        extra = f" +{self.factor}" if self.factor else ""
        head = f"{self.head}{extra} {self.learner}"
        return f"{head} seed {self.seed} morph {self.morph} {shaft} {estimate}"


def plan_cells(plan: StudyPlan) -> list[Cell]:
    """Every offline cell the plan's hypotheses H1, H5 and H6 need, without repeats."""
    runs = plan.runs
    seeds = plan.seeds.offline.seeds
    base = {"eval_contacts": runs.eval_contacts, "contacts": runs.contacts, "beta": runs.beta}
    cells: list[Cell] = []
    learners = [*plan.learners.field, *plan.learners.geometry]
    for hypothesis in plan.hypotheses:
        if hypothesis.id in ("H1", "H6"):
            shaft = hypothesis.shaft_range or TIP_RANGE
            head = hypothesis.head or "drawn"
            estimates = (True,) if hypothesis.id == "H1" else (True, False)
            chosen = learners if hypothesis.id == "H1" else plan.learners.field
            cells += [
                Cell(head, learner, seed, morph, shaft, radial, **base)
                for learner in chosen
                for seed in seeds
                for morph in runs.morphs
                for radial in estimates
            ]
        if hypothesis.id == "H5":
            for factor in [None, *(hypothesis.factors or ())]:
                shaft = ALONG_SHAFT_RANGE if factor == "contacts_along_shaft" else TIP_RANGE
                cells += [
                    Cell("default", "paper", seed, morph, shaft, False, factor, **base)
                    for seed in seeds
                    for morph in hypothesis.morphs or (1, 2, 3, 4)
                ]
    return list(dict.fromkeys(cells))


CellRunner = Callable[[Cell], dict[str, Any]]


def run_cells(
    cells: Sequence[Cell],
    runner: CellRunner,
    workers: int,
    on_progress: StudyProgress | None = None,
) -> dict[Cell, dict[str, Any]]:
    """Every cell's figures, on `workers` processes (1: in this one)."""
    figures: dict[Cell, dict[str, Any]] = {}
    if workers <= 1:
        for done, cell in enumerate(cells, 1):
            figures[cell] = runner(cell)
            if on_progress:
                on_progress(done, len(cells), cell.label)
        return figures
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(runner, cell): cell for cell in cells}
        for done, future in enumerate(as_completed(futures), 1):
            cell = futures[future]
            figures[cell] = future.result()
            if on_progress:
                on_progress(done, len(cells), cell.label)
    return figures


def _by(
    figures: dict[Cell, dict[str, Any]], metric: str, **match: Any
) -> dict[tuple[int, int], float]:
    """(seed, morph) → the metric, over the cells whose fields match."""
    return {
        (cell.seed, cell.morph): values[metric]
        for cell, values in figures.items()
        if all(getattr(cell, name) == value for name, value in match.items())
        and values.get(metric) is not None
    }


def _paired_ratios(top: dict, bottom: dict) -> list[float]:
    return [top[k] / bottom[k] for k in sorted(set(top) & set(bottom)) if bottom[k] > 0]


def judge_h1(plan: StudyPlan, figures: dict[Cell, dict[str, Any]]) -> Verdict:
    hypothesis = plan.hypothesis("H1")
    shaft = hypothesis.shaft_range or TIP_RANGE
    common = {"head": hypothesis.head or "drawn", "shaft_range": shaft, "radial": True}
    metric = "frozen_orient_mm"
    fields = {
        learner: _by(figures, metric, learner=learner, **common) for learner in plan.learners.field
    }
    medians = {name: Spread.of(list(v.values())) for name, v in fields.items() if v}
    if not medians:
        return Verdict("H1", None, "no field learner measured")
    best = min(medians, key=lambda name: medians[name].median)
    geometry = _by(figures, metric, learner=plan.learners.geometry[0], **common)
    verdict = ratio_verdict(
        "H1",
        _paired_ratios(geometry, fields[best]),
        hypothesis.threshold,
        f"frozen orient error, geometry / {best} (the best field learner)",
    )
    verdict.details = [f"{name}: {spread.text()} mm" for name, spread in medians.items()]
    verdict.details.append(f"geometry: {Spread.of(list(geometry.values())).text()} mm")
    floors = list(_by(figures, "camera_floor_mm", learner=best, **common).values())
    if floors:
        verdict.details.append(f"camera floor (a perfect map): {Spread.of(floors).text()} mm")
    return verdict


def judge_h6(plan: StudyPlan, figures: dict[Cell, dict[str, Any]]) -> Verdict:
    hypothesis = plan.hypothesis("H6")
    shaft = hypothesis.shaft_range or TIP_RANGE
    head = hypothesis.head or "drawn"
    ratios = {}
    for learner in plan.learners.field:
        common = {"head": head, "shaft_range": shaft, "learner": learner}
        radial = _by(figures, "frozen_orient_mm", radial=True, **common)
        tip = _by(figures, "frozen_orient_mm", radial=False, **common)
        ratios[learner] = _paired_ratios(radial, tip)
    bound = hypothesis.threshold
    return every_median_verdict(
        "H6",
        ratios,
        lambda median: median <= bound + AT_THE_BOUND,
        "radial / tip",
        f"every field learner radial / tip ≤ {bound:g}",
    )


def judge_h5(plan: StudyPlan, figures: dict[Cell, dict[str, Any]]) -> Verdict:
    hypothesis = plan.hypothesis("H5")
    fractions: dict[str, dict[int, float]] = {}
    for factor in [None, *(hypothesis.factors or ())]:
        by_type: dict[int, float] = {}
        for morph in hypothesis.morphs or (1, 2, 3, 4):
            effects = [
                v["outer_minus_inner"]
                for c, v in figures.items()
                if c.factor == factor and c.morph == morph and c.learner == DEFAULT_LEARNER
                and c.head == "default" and v.get("outer_minus_inner") is not None
            ]  # fmt: skip
            if effects:
                by_type[morph] = float(np.mean(np.asarray(effects) > 0.0))
        if by_type:
            fractions[factor or "default head alone"] = by_type
    baseline = fractions.pop("default head alone", None)
    verdict = factor_verdict("H5", fractions, hypothesis.threshold)
    verdict.figures = {
        "fractions": {**({"default head": baseline} if baseline else {}), **fractions}
    }
    if baseline:
        shown = ", ".join(f"type {t}: {f:.2f}" for t, f in sorted(baseline.items()))
        verdict.details.insert(0, f"default head alone (the reference): {shown}")
    return verdict


def judge_h2(default: dict[str, float], drawn: dict[str, float], threshold: float) -> Verdict:
    return fractions_verdict("H2", default, drawn, threshold)


def judge_rig(plan: StudyPlan, rig: Sequence[dict[str, Any]]) -> tuple[Verdict, Verdict]:
    """H3 (rig / offline agreement) and H4 (radial against the best constant guess)."""
    h3 = plan.hypothesis("H3")
    h4 = plan.hypothesis("H4")
    ratios: dict[str, list[float]] = {"map_rms_mm": [], "frozen_orient_mm": []}
    radial: list[float] = []
    for run in rig:
        for metric in ratios:
            rig_value, offline = run["rig"].get(metric), run["offline"].get(metric)
            if rig_value is not None and offline:
                ratios[metric].append(rig_value / offline)
        guess = run["rig"].get("constant_guess_mm")
        if run["rig"].get("radial_mm") is not None and guess:
            radial.append(run["rig"]["radial_mm"] / guess)
    agreement = within_verdict("H3", ratios, h3.threshold)
    radial_verdict = ratio_verdict(
        "H4", radial, h4.threshold, "rig radial error / the best constant guess's"
    )
    return agreement, radial_verdict


def spread_json(value: Any) -> Any:
    if isinstance(value, Spread):
        return asdict(value)
    if isinstance(value, dict):
        return {k: spread_json(v) for k, v in value.items()}
    return value


def verdicts_json(verdicts: Iterable[Verdict]) -> list[dict[str, Any]]:
    return [
        {
            "id": v.id,
            "held": v.held,
            "measured": v.measured,
            "details": v.details,
            "figures": spread_json(v.figures),
        }
        for v in verdicts
    ]


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def rig_arguments(plan: StudyPlan, seed: int, folder: Path) -> list[str]:
    """`bellabot demo`'s arguments for one of the plan's rig runs."""
    rig = plan.rig
    return [
        "demo",
        "--head", rig.head, "--seed", str(seed), "--morph", str(rig.morph),
        "--contacts", str(rig.contacts), "--eval-contacts", str(rig.eval_contacts),
        "--shaft-range", f"{rig.shaft_range[0]},{rig.shaft_range[1]}",
        "--learner", rig.learner, "--out", str(folder),
        # The offline experiment's radial estimate includes the calibration routine (a rod at
        # known radii): the rig runs it too, so that the mirror's settings are the rig's.
        *(["--calibrate-radial"] if rig.radial else []),
    ]  # fmt: skip


def run_rig(plan: StudyPlan, seed: int, out: Path, timeout_s: float) -> dict[str, Any]:
    """One rig run: `bellabot demo` with the plan's rig settings in a process of its own, its
    summary.json read back."""
    folder = out / "rig" / f"seed{seed}"
    run_demo(rig_arguments(plan, seed, folder), folder, timeout_s)
    return json.loads((folder / "summary.json").read_text())


def run_demo(arguments: Sequence[str], folder: Path, timeout_s: float) -> None:
    """`bellabot ARGUMENTS` (a demo writing to `folder`) in a process of its own, its output
    in `folder`.log; raises if it fails or writes no summary."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "bellabot.services", *arguments]
    started = time.monotonic()
    with folder.with_suffix(".log").open("w") as logfile:
        done = subprocess.run(
            command, stdout=logfile, stderr=subprocess.STDOUT, timeout=timeout_s, check=False
        )
    if done.returncode != 0 or not (folder / "summary.json").exists():
        raise RuntimeError(f"{folder.name}: demo exited {done.returncode} (see its log)")
    log.info("study: %s in %.0f s", folder.name, time.monotonic() - started)


def experiment_config(cell: Cell) -> ExperimentConfig:
    """The offline experiment a cell runs (a factor's camera is applied here)."""
    low, high = cell.shaft_range
    config = ExperimentConfig(
        morph=MorphType(cell.morph),
        protocol=TrainingProtocol.RANDOM,
        contacts=cell.contacts,
        seed=cell.seed,
        beta=cell.beta,
        eval_contacts=cell.eval_contacts,
        world=WorldParams(contact_fraction_min=low, contact_fraction_max=high),
        radial=cell.radial,
        head=HeadKind(cell.head),
    )
    if cell.factor == "camera_noise":
        nominal = default_truth()
        camera = draw_sensing(nominal.count, cell.seed).camera
        config = sensed_experiment(config, SensingDraw(seed=cell.seed, whiskers=(), camera=camera))
    return config


def curved_only(nominal: WhiskerArray, seed: int) -> WhiskerArray:
    """H5's curved shafts: the seed's drawn shafts on the default head, every other part of the
    draw (length, taper, base, axes, sensing) at its nominal."""
    draw = draw_head(nominal.spec, seed)
    shapes_only = [
        w.model_copy(
            update={
                "length_scale": 1.0,
                "base_diameter_scale": 1.0,
                "tip_diameter_scale": 1.0,
                "base_offset_mm": [0.0, 0.0, 0.0],
                "tilt_deg": 0.0,
            }
        )
        for w in draw.whiskers
    ]
    return WhiskerArray.from_spec(draw.model_copy(update={"whiskers": shapes_only}).truth())


def cell_figures(cell: Cell) -> dict[str, Any]:
    """One cell's offline run and the plan's metrics from its summary."""
    nominal = default_truth()
    config = experiment_config(cell)
    learner = run_learner(cell.learner, config, nominal)
    truth_at = None
    if cell.factor == "curved_shafts":
        curved = curved_only(nominal, cell.seed)

        def truth_at(_: int) -> WhiskerArray:
            return curved

    result = run_experiment(config, nominal, learner, truth_at=truth_at)
    return figures_of(result.summary())


def figures_of(summary: dict[str, Any]) -> dict[str, Any]:
    """The plan's metrics from a run's summary (summary.json's, offline or on the rig)."""
    orient = summary.get("orient_error_mm") or {}
    rms = summary["rms_mm"]
    radial = summary.get("radial_error_mm") or {}
    initial, final = rms["initial"], rms["final"]
    return {
        "frozen_orient_mm": (orient.get("after") or {}).get("median"),
        "frozen_orient_before_mm": (orient.get("before") or {}).get("median"),
        "camera_floor_mm": (orient.get("camera_floor_mm") or {}).get("median"),
        "map_rms_mm": final["all"],
        "radial_mm": radial.get("median"),
        "constant_guess_mm": (radial.get("constant_guess") or {}).get("median"),
        "outer_minus_inner": final["outer"] / initial["outer"] - final["inner"] / initial["inner"],
    }


def rig_mirror(plan: StudyPlan, seed: int) -> Cell:
    """The offline run a rig run is compared with: its settings, seed and placements."""
    rig = plan.rig
    return Cell(
        rig.head,
        rig.learner,
        seed,
        rig.morph,
        tuple(rig.shaft_range),
        rig.radial,
        eval_contacts=rig.eval_contacts,
        contacts=rig.contacts,
        beta=plan.runs.beta,
    )


def claim_fractions(plan: StudyPlan, head: str) -> dict[str, float]:
    """Each paper claim's fraction of seeds on this head, the plan's claims seeds."""
    settings = ClaimsSettings(contacts=plan.claims.contacts, head=HeadKind(head))
    report = evaluate_claims(plan.claims.seeds.seeds, default_truth(), settings)
    return {claim.name: claim.holds_fraction for claim in report.claims}


@dataclass
class StudyOutcome:
    verdicts: list[Verdict]
    figures: dict[Cell, dict[str, Any]]
    claims: dict[str, dict[str, float]]
    rig: list[dict[str, Any]]
    failed_rig: list[dict[str, Any]]


def run_study(
    plan: StudyPlan,
    out: Path,
    workers: int,
    with_rig: bool,
    rig_timeout_s: float = 1800.0,
    on_progress: StudyProgress | None = None,
) -> StudyOutcome:
    """Every measurement the plan asks for, then each hypothesis's verdict."""
    figures = run_cells(plan_cells(plan), cell_figures, workers, on_progress)
    claims = {head: claim_fractions(plan, head) for head in plan.claims.heads}
    rig: list[dict[str, Any]] = []
    failed_rig: list[dict[str, Any]] = []
    if with_rig:
        (out / "rig").mkdir(parents=True, exist_ok=True)
        for seed in plan.seeds.rig.seeds:
            try:
                summary = run_rig(plan, seed, out, rig_timeout_s)
            except (RuntimeError, subprocess.TimeoutExpired) as exc:
                log.warning("study: %s", exc)
                failed_rig.append({"seed": seed, "error": str(exc)})
                continue
            mirror = cell_figures(rig_mirror(plan, seed))
            rig.append({"seed": seed, "rig": figures_of(summary), "offline": mirror})
    return judge(plan, figures, claims, rig, failed_rig)


def judge(
    plan: StudyPlan,
    figures: dict[Cell, dict[str, Any]],
    claims: dict[str, dict[str, float]],
    rig: list[dict[str, Any]],
    failed_rig: list[dict[str, Any]],
) -> StudyOutcome:
    """Each hypothesis's verdict by its rule, from the measurements."""
    h3, h4 = judge_rig(plan, rig)
    for verdict in (h3, h4):
        verdict.details += [f"rig seed {f['seed']} not measured: {f['error']}" for f in failed_rig]
    h2 = judge_h2(
        claims.get("default", {}), claims.get("drawn", {}), plan.hypothesis("H2").threshold
    )
    verdicts = [
        judge_h1(plan, figures),
        h2,
        h3,
        h4,
        judge_h5(plan, figures),
        judge_h6(plan, figures),
    ]
    return StudyOutcome(verdicts, figures, claims, rig, failed_rig)


def measurements_json(outcome: StudyOutcome) -> dict[str, Any]:
    """What results.json keeps of the measurements (`judge_again` reads it back)."""
    return {
        "claims": outcome.claims,
        "rig": outcome.rig,
        "failed_rig": outcome.failed_rig,
        "cells": [
            {"cell": asdict(cell), "figures": values} for cell, values in outcome.figures.items()
        ],
    }


def judge_again(plan: StudyPlan, results: dict[str, Any]) -> StudyOutcome:
    """The verdicts again from a results.json's measurements (after a fix of a rule's code:
    nothing is measured anew)."""
    figures = {
        Cell(**{**c["cell"], "shaft_range": tuple(c["cell"]["shaft_range"])}): c["figures"]
        for c in results["cells"]
    }
    return judge(plan, figures, results["claims"], results["rig"], results.get("failed_rig", []))


def plan_commit(study: Path) -> str:
    """The commit that last changed the study's plan (the results commit names it)."""
    done = subprocess.run(
        ["git", "log", "-1", "--format=%h", "--", "plan.toml"],
        cwd=study,
        capture_output=True,
        text=True,
        check=False,
    )
    return done.stdout.strip() or "not in a git repository"
