"""Every learner × every scenario × a few seeds, offline: the numbers, the plots and the document.

`compare(out_dir, ...)` runs the offline experiment for each combination, writes
`out_dir/compare.json` ({"rows": [...], "definitions": {...}, "settings": {...}, "curves": {...}}),
three PNG figures, and (if asked) the Markdown report `docs/calibration.md`, whose every number and
verdict is computed here from the rows: nothing in it is typed by hand.

The paper's filter always runs: it is the yardstick of the convergence figures and of the target.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from statistics import median
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from bellabot.common.offline.experiment import believed_array
from bellabot.common.offline.scenarios import (
    DROOP_END_MM,
    NOISY_CAMERA_MM,
    NOISY_FRACTION,
    REPLACED_WHISKER,
    SCENARIO_NAMES,
    Scenario,
    change_contact,
    get_scenario,
)
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import (
    DEFAULT_LEARNER,
    LEARNER_NAMES,
    BayesianLearner,
    GaussianLayer,
    GeometryLearner,
    NlmsFilter,
    PolarLayer,
    make_learner,
)
from bellabot.common.science.learners.paper import AdaptiveFilter
from bellabot.common.science.morph import MorphParams, MorphType, assumed_array
from bellabot.common.science.pointing import OrientModel, ideal_map_point
from bellabot.common.science.sensory_map import MapParams

log = logging.getLogger("bellabot.compare")

# Learning rate of the LMS learners (the paper's β); the Bayesian ones do not use it.
BETA = 0.5
# Convergence milestones: percent of the way from the initial error to the paper's final error.
MILESTONES = (50, 90)
# Recovered: at most this fraction of the jump in the replaced whisker's error remains.
RECOVERY_REMAINING = 0.25
# Issue 8's target: final RMS at most this fraction of the paper's, recovery within this many.
TARGET_RATIO = 0.5
TARGET_RECOVERY_CONTACTS = 20
# Ablation of the rbf learner on the paper's morphs: each step adds one ingredient back.
ABLATION: tuple[tuple[str, str, tuple[tuple[str, Any], ...]], ...] = (
    (
        "posterior steps on the paper's grid, raw error",
        "rbf",
        (("fine_per_side", 0), ("orient", OrientModel.TRANSLATE)),
    ),
    ("+ the orient's Jacobian (miss −J⁻¹e)", "rbf", (("fine_per_side", 0),)),
    ("+ the fine 24×24 layer (= rbf)", "rbf", ()),
)
ABLATION_SCENARIOS = ("morph1", "morph2", "morph3", "morph4")
# Morph 4 arc crossings: assumed arcs of two whiskers this close while needing corrections that
# differ by more than the second figure cannot both be right in a 2D map.
CROSSING_GAP_MM = 5.0
CROSSING_CONFLICT_MM = 10.0

FIGURES = {
    "curves": "learning_curves.png",
    "finals": "final_rms.png",
    "recovery": "recovery.png",
}

DEFINITIONS = {
    "map_error": (
        "per whisker: RMS over 5 whisk angles spanning the sweep of |calibrated estimate − "
        "D·(x, y)/z of the whisker's true tip at that contact|; all / inner / outer: RMS of the "
        "per-whisker errors (the experiment's definition)"
    ),
    "final_rms_mm": "map error (all whiskers) after the last contact",
    "contacts_to_Npct": (
        "first contact (1 = the first) at which this learner's map error (all) is at most "
        "initial − N% × (initial − the paper filter's final), same scenario and seed: a "
        "millimetre level shared by every learner, so the race is fair; null if never reached"
    ),
    "contacts_to_paper_final": "first contact at which the map error is at most the paper's final",
    "recovery_contacts": (
        f"replaced scenario: contacts from the replacement (its own contact = 1) until the "
        f"replaced whisker's error is back within {RECOVERY_REMAINING:.0%} of its jump above the "
        "error it had just before; null if never within the run"
    ),
    "first_touch_after_change": (
        "replaced scenario: contacts from the replacement to the first touch of the replaced "
        "whisker: no learner can recover sooner"
    ),
    "spread_floor_mm": (
        "map error (all; `spread_floor_outer_mm`: outer circle) of the mean map point of contacts "
        "spread over the scenario's fraction of the shaft, against the tip, for the head at the "
        "end of the run: roughly what a learner that sees only the estimate converges to"
    ),
}

# What each learner is for, beside what its built object says about itself.
LEARNER_ROLES = {
    "paper": "The paper's adaptive filter",
    "nlms": "Normalised LMS on the paper's cells",
    "rbf": "Overlapping Gaussian radial basis functions of the estimate, coarse and fine",
    "polar": (
        "A non-uniform layout: fibres on rings × sectors, long along the radial whisk arcs and "
        "fine near the centre, over the paper's grid as a coarse layer"
    ),
    "affine": "The classical answer: one affine transform of the estimate",
    "geometry": "A model of the head instead of a basis: the map's own geometry, re-identified",
}


def _describe_layer(layer: Any) -> str:
    if isinstance(layer, GaussianLayer):
        side = round(len(layer.centres) ** 0.5)
        return (
            f"{side}×{side} Gaussians (σ {layer.sigma_mm:.0f} mm, prior σ "
            f"{layer.prior_var_mm2**0.5:.0f} mm)"
        )
    if isinstance(layer, PolarLayer):
        return (
            f"{len(layer.ring_radii_mm)} rings × {layer.sectors} sectors (ring σ "
            f"{layer.ring_sigma_mm:.0f} mm, prior σ {layer.prior_var_mm2**0.5:.0f} mm)"
        )
    return f"[x, y, 1] features (prior σ {layer.prior_var_mm2**0.5:.0f} mm)"


def describe_learner(name: str, params: MapParams, depth_mm: float) -> str:
    """One line about a learner, read off the object the registry builds (not typed twice)."""
    learner = make_learner(name, params, BETA, orient_depth_mm=depth_mm, assumed=default_truth())
    role = LEARNER_ROLES[name]
    grid = f"{params.grid}×{params.grid} cells over ±{params.extent_mm:g} mm"
    if isinstance(learner, AdaptiveFilter):
        return (
            f"{role}: {grid}, the Gaussian's (σ {params.sigma_mm:g} mm) exact mass per cell, "
            f"unit-normalised; Δw = −β e p, β = {learner.beta:g}."
        )
    if isinstance(learner, NlmsFilter):
        return (
            f"{role}: {grid}, raw (not unit-normalised) cell masses; step β/(ε + |p|²), "
            f"β = {learner.beta:g}, ε = {learner.epsilon:g}."
        )
    if isinstance(learner, GeometryLearner):
        return (
            f"{role}: per whisker an in-plane offset of its base (prior σ "
            f"{learner.base_prior_mm:g} mm) and the bend of its shaft ⊥ its rest direction (prior "
            f"σ {learner.bend_prior_mm:g} mm), the bases coupled through the head's shared "
            f"mounting errors (shift, rotation, scale, radial offset; prior σ "
            f"{learner.head_prior_mm:g} mm); an extended Kalman filter on the orient's map-space "
            f"miss −J⁻¹e predicting D·(x, y)/z of the corrected tip, measurement noise from "
            f"{learner.noise_mm:g} mm learned online ({learner.noise_memory} contacts' memory), "
            f"bend drift {learner.drift_mm:g} mm per contact; a miss with d² > "
            f"{learner.surprise:g} (χ², 2 dof) makes it forget that whisker's bend."
        )
    if not isinstance(learner, BayesianLearner):
        raise TypeError(f"no description for a {type(learner).__name__}")
    change = (
        f"forgetting λ = {learner.forgetting:g}"
        if learner.forgetting < 1.0
        else f"drift {learner.drift_mm:g} mm per contact"
    )
    return (
        f"{role}: "
        + " + ".join(_describe_layer(layer) for layer in learner.layers)
        + f"; Bayesian recursive least squares on the orient's map-space miss −J⁻¹e, "
        f"measurement noise {learner.noise_mm:g} mm, {change}."
    )


ProgressCallback = Callable[[int, int, str], None]


@dataclass(frozen=True)
class Task:
    learner: str
    scenario: str
    seed: int
    contacts: int
    # Ablation runs: a label and the learner options that take a part of the learner away.
    variant: str | None = None
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def key(self) -> tuple[str, str, str, int]:
        return (self.variant or "", self.learner, self.scenario, self.seed)


def default_truth() -> WhiskerArray:
    return WhiskerArray.from_spec(load_array_spec())


def spread_floor_mm(truth: WhiskerArray, scenario: Scenario, samples: int = 25) -> dict[str, float]:
    """Map error (all / inner / outer) of the mean map point of contacts against the tip's."""
    world = scenario.world
    n_angles = world.eval_angles
    sweep = truth.whisk_range_deg
    angles = np.linspace(-sweep, sweep, n_angles) if n_angles > 1 else np.zeros(1)
    fractions = np.linspace(world.contact_fraction_min, world.contact_fraction_max, samples)
    index = np.repeat(np.arange(truth.count), n_angles * samples)
    angle = np.tile(np.repeat(angles, samples), truth.count)
    fraction = np.tile(fractions, truth.count * n_angles)
    depth = truth.orient_depth_mm
    contacts = ideal_map_point(truth.shaft_point(index, angle, fraction), depth, world.orient)
    mean = contacts.reshape(truth.count, n_angles, samples, 2).mean(axis=2)
    tips_index = np.repeat(np.arange(truth.count), n_angles)
    tips = ideal_map_point(
        truth.true_tip(tips_index, np.tile(angles, truth.count)), depth, world.orient
    ).reshape(truth.count, n_angles, 2)
    squared = np.mean(np.sum((mean - tips) ** 2, axis=2), axis=1)
    return {
        "all": float(np.sqrt(squared.mean())),
        "inner": float(np.sqrt(squared[truth.inner].mean())),
        "outer": float(np.sqrt(squared[~truth.inner].mean())),
    }


def final_head(truth: WhiskerArray, scenario: Scenario, contacts: int, seed: int) -> WhiskerArray:
    """The real head in force at the last contact of a run."""
    schedule = scenario.truth_at(truth, contacts, seed)
    return schedule(contacts - 1) if schedule else truth


def orient_gain(truth: WhiskerArray) -> dict[str, float]:
    """Mean radial gain cos²θ of the pointing orient at the whiskers' rest tips, per circle: how
    much of a map shift the camera sees along the radius."""
    index = np.arange(truth.count)
    tips = ideal_map_point(truth.true_tip(index, np.zeros(truth.count)), truth.orient_depth_mm)
    depth = truth.orient_depth_mm
    gain = depth**2 / (np.sum(tips**2, axis=1) + depth**2)
    return {"inner": float(gain[truth.inner].mean()), "outer": float(gain[~truth.inner].mean())}


def morph4_crossings(truth: WhiskerArray, seed: int, samples: int = 41) -> int:
    """Pairs of whiskers whose assumed arcs (morph 4, this seed) meet while needing corrections
    that differ: there one map point must serve two truths."""
    rng = np.random.default_rng(seed)
    assumed = assumed_array(truth, MorphType.RANDOM_TRANSLATE, MorphParams(), rng)
    sweep = truth.whisk_range_deg
    angles = np.linspace(-sweep, sweep, samples)
    index = np.repeat(np.arange(truth.count), samples)
    angle = np.tile(angles, truth.count)
    estimate = assumed.assumed_tip(index, angle)[:, :2].reshape(truth.count, samples, 2)
    needed = ideal_map_point(truth.true_tip(index, angle), truth.orient_depth_mm)
    needed = needed.reshape(truth.count, samples, 2) - estimate
    pairs = 0
    for first in range(truth.count):
        for second in range(first + 1, truth.count):
            gap = np.linalg.norm(estimate[first][:, None] - estimate[second][None], axis=2)
            conflict = np.linalg.norm(needed[first][:, None] - needed[second][None], axis=2)
            pairs += bool(np.any((gap < CROSSING_GAP_MM) & (conflict > CROSSING_CONFLICT_MM)))
    return pairs


def run_one(task: Task, truth: WhiskerArray) -> dict[str, Any]:
    """One offline run: the row's own fields and the curves the plots and milestones need."""
    scenario = get_scenario(task.scenario)
    options = dict(task.options)
    assumed = believed_array(scenario.config(task.contacts, task.seed, BETA), truth)
    learner = make_learner(
        task.learner,
        MapParams(),
        BETA,
        orient_depth_mm=truth.orient_depth_mm,
        assumed=assumed,
        **options,
    )
    started = time.perf_counter()
    result = scenario.run(truth, learner, task.contacts, task.seed, BETA)
    seconds = time.perf_counter() - started
    curve = [result.initial_rms["all"]] + [t.rms_mm["all"] for t in result.trials]
    row: dict[str, Any] = {
        **({"variant": task.variant} if task.variant else {}),
        "learner": task.learner,
        "scenario": task.scenario,
        "seed": task.seed,
        "contacts": task.contacts,
        "initial_rms_mm": result.initial_rms["all"],
        "final_rms_mm": result.final_rms["all"],
        "initial_inner_mm": result.initial_rms["inner"],
        "initial_outer_mm": result.initial_rms["outer"],
        "final_inner_mm": result.final_rms["inner"],
        "final_outer_mm": result.final_rms["outer"],
        "final_to_initial": result.final_rms["all"] / result.initial_rms["all"],
        "seconds": seconds,
    }
    if isinstance(learner, GeometryLearner):
        row["forgotten"] = learner.forgotten
    record: dict[str, Any] = {"row": row, "curve": curve}
    if scenario.changes_whisker is not None:
        whisker = scenario.changes_whisker - 1
        record["whisker_curve"] = [float(t.whisker_error_mm[whisker]) for t in result.trials]
        record["touched"] = [t.whisker == scenario.changes_whisker for t in result.trials]
        row.update(recovery_fields(record, task.contacts))
    return record


def recovery_fields(record: dict[str, Any], contacts: int) -> dict[str, Any]:
    """Replacement figures from the replaced whisker's error after each contact."""
    at = change_contact(contacts)
    errors, touched = record["whisker_curve"], record["touched"]
    before, after = errors[at - 1], errors[at]
    threshold = before + RECOVERY_REMAINING * max(after - before, 0.0)
    recovered = next((n for n in range(at, contacts) if errors[n] <= threshold), None)
    first_touch = next((n for n in range(at, contacts) if touched[n]), None)
    return {
        "replaced_whisker": REPLACED_WHISKER,
        "change_contact": at + 1,
        "whisker_error_before_mm": before,
        "whisker_error_after_mm": after,
        "whisker_error_final_mm": errors[-1],
        "recovery_contacts": None if recovered is None else recovered - at + 1,
        "recovery_touches": None if recovered is None else int(sum(touched[at : recovered + 1])),
        "first_touch_after_change": None if first_touch is None else first_touch - at + 1,
    }


def milestone_fields(curve: Sequence[float], paper_final: float) -> dict[str, Any]:
    """Contacts to the shared millimetre levels set by the paper's final error."""
    initial = curve[0]

    def first_at_most(level: float) -> int | None:
        return next((n for n in range(1, len(curve)) if curve[n] <= level), None)

    fields: dict[str, Any] = {
        f"contacts_to_{pct}pct": first_at_most(initial - pct / 100.0 * (initial - paper_final))
        for pct in MILESTONES
    }
    fields["contacts_to_paper_final"] = first_at_most(paper_final)
    fields["paper_final_rms_mm"] = paper_final
    return fields


def _tasks(
    learners: Sequence[str],
    scenarios: Sequence[str],
    seeds: Sequence[int],
    contacts: int,
    ablation: bool,
) -> list[Task]:
    tasks = [Task(n, s, seed, contacts) for s in scenarios for seed in seeds for n in learners]
    if ablation and "rbf" in learners:
        tasks += [
            Task(learner, s, seed, contacts, label, options)
            for label, learner, options in ABLATION[:-1]
            for s in scenarios
            if s in ABLATION_SCENARIOS
            for seed in seeds
        ]
    return tasks


def _run_all(
    tasks: list[Task],
    truth: WhiskerArray,
    workers: int,
    on_progress: ProgressCallback | None,
) -> list[dict[str, Any]]:
    records: list[dict[str, Any]] = []

    def done(record: dict[str, Any]) -> None:
        records.append(record)
        row = record["row"]
        log.info(
            "run done learner=%s scenario=%s seed=%d final_rms_mm=%.2f seconds=%.2f",
            row["learner"],
            row["scenario"],
            row["seed"],
            row["final_rms_mm"],
            row["seconds"],
        )
        if on_progress:
            on_progress(len(records), len(tasks), f"{row['learner']} / {row['scenario']}")

    if workers <= 1:
        for task in tasks:
            done(run_one(task, truth))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for future in as_completed([pool.submit(run_one, task, truth) for task in tasks]):
                done(future.result())
    order = {task.key: i for i, task in enumerate(tasks)}
    records.sort(key=lambda record: order[_key(record["row"])])
    return records


def _key(row: dict[str, Any]) -> tuple[str, str, str, int]:
    return (row.get("variant", ""), row["learner"], row["scenario"], row["seed"])


def _check_names(names: Iterable[str], known: Sequence[str], what: str) -> list[str]:
    chosen = list(dict.fromkeys(names))
    unknown = [n for n in chosen if n not in known]
    if unknown:
        raise ValueError(f"unknown {what} {unknown[0]!r}; expected one of {', '.join(known)}")
    if not chosen:
        raise ValueError(f"no {what} to compare")
    return chosen


def compare(
    out_dir: Path,
    seeds: Sequence[int] = (0, 1, 2),
    contacts: int = 300,
    learners: Sequence[str] = LEARNER_NAMES,
    scenarios: Sequence[str] = SCENARIO_NAMES,
    docs: Path | None = None,
    truth: WhiskerArray | None = None,
    workers: int | None = None,
    on_progress: ProgressCallback | None = None,
    ablation: bool = True,
) -> dict[str, Any]:
    """Run every learner × scenario × seed, write compare.json and the figures into out_dir
    and, if `docs` is given, the generated Markdown report there. Returns what compare.json holds.

    `ablation` also runs rbf taken apart on the paper's morphs (when rbf is compared); `workers`
    processes run the experiments (default: up to 2).
    """
    learners = _check_names(learners, LEARNER_NAMES, "learner")
    scenarios = _check_names(scenarios, SCENARIO_NAMES, "scenario")
    if DEFAULT_LEARNER not in learners:
        learners = [DEFAULT_LEARNER, *learners]
    if contacts < 2:
        raise ValueError("contacts must be at least 2")
    if not seeds:
        raise ValueError("no seeds to compare")
    truth = truth or default_truth()
    workers = workers if workers is not None else min(2, os.cpu_count() or 1)
    started = time.perf_counter()
    everything = _run_all(
        _tasks(learners, scenarios, list(seeds), contacts, ablation), truth, workers, on_progress
    )
    records = [r for r in everything if "variant" not in r["row"]]
    ablation_rows = [r["row"] for r in everything if "variant" in r["row"]]
    paper_final = {
        (r["row"]["scenario"], r["row"]["seed"]): r["row"]["final_rms_mm"]
        for r in records
        if r["row"]["learner"] == DEFAULT_LEARNER
    }
    for record in records:
        row = record["row"]
        row.update(milestone_fields(record["curve"], paper_final[(row["scenario"], row["seed"])]))
    floors = {
        (name, seed): spread_floor_mm(
            final_head(truth, get_scenario(name), contacts, seed), get_scenario(name)
        )
        for name in scenarios
        for seed in seeds
    }
    for record in records:
        floor = floors[(record["row"]["scenario"], record["row"]["seed"])]
        record["row"]["spread_floor_mm"] = floor["all"]
        record["row"]["spread_floor_outer_mm"] = floor["outer"]
    result: dict[str, Any] = {
        "rows": [r["row"] for r in records],
        "definitions": DEFINITIONS,
        "settings": {
            "learners": learners,
            "scenarios": scenarios,
            "seeds": list(seeds),
            "contacts": contacts,
            "beta": BETA,
            "array": truth.spec.name,
            "orient_depth_mm": truth.orient_depth_mm,
            "seconds": time.perf_counter() - started,
        },
        "curves": _mean_curves(records),
        "ablation": [
            {
                key: row[key]
                for key in ("variant", "scenario", "seed", "final_rms_mm", "final_outer_mm")
            }
            for row in ablation_rows
        ],
        "orient_gain": orient_gain(truth),
        "whiskers": truth.count,
    }
    if "morph4" in scenarios:
        result["morph4_crossings"] = {str(s): morph4_crossings(truth, s) for s in seeds}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "compare.json").write_text(json.dumps(result, indent=1) + "\n")
    figures = write_figures(result, out_dir)
    if docs is not None:
        docs.parent.mkdir(parents=True, exist_ok=True)
        links = {key: os.path.relpath(path, docs.parent) for key, path in figures.items()}
        docs.write_text(render_markdown(result, links))
    log.info(
        "compare done runs=%d seconds=%.1f out=%s",
        len(everything),
        result["settings"]["seconds"],
        out_dir,
    )
    return result


def _mean_curves(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean over seeds, per scenario and learner, of the RMS curve (and the replaced whisker's)."""
    grouped: dict[str, dict[str, dict[str, list[list[float]]]]] = {}
    for record in records:
        row = record["row"]
        slot = grouped.setdefault(row["scenario"], {}).setdefault(row["learner"], {})
        slot.setdefault("rms_all_mm", []).append(record["curve"])
        if "whisker_curve" in record:
            slot.setdefault("replaced_whisker_mm", []).append(record["whisker_curve"])
    return {
        scenario: {
            learner: {
                key: np.mean(values, axis=0).round(2).tolist() for key, values in kinds.items()
            }
            for learner, kinds in by_learner.items()
        }
        for scenario, by_learner in grouped.items()
    }


def _mean(rows: list[dict[str, Any]], field: str) -> float:
    return float(np.mean([r[field] for r in rows]))


def _median_or_none(values: list[int | None]) -> float | None:
    """Median counting 'never' (None) as later than everything; None if the median is 'never'."""
    middle = median(sorted(float("inf") if v is None else float(v) for v in values))
    return None if middle == float("inf") else middle


def group_rows(rows: list[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    grouped: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        grouped.setdefault((row["scenario"], row["learner"]), []).append(row)
    return grouped


def mean_field(
    rows: list[dict[str, Any]], scenario: str, learner: str, field: str = "final_rms_mm"
) -> float:
    return _mean(group_rows(rows)[(scenario, learner)], field)


def median_milestone(
    rows: list[dict[str, Any]], scenario: str, learner: str, field: str
) -> float | None:
    return _median_or_none([r[field] for r in group_rows(rows)[(scenario, learner)]])


def target_claims(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Issue 8's target, per new learner, each part with its measured numbers."""
    rows = result["rows"]
    learners = result["settings"]["learners"]
    scenarios = set(result["settings"]["scenarios"])
    claims: dict[str, dict[str, Any]] = {}
    for learner in learners:
        if learner == DEFAULT_LEARNER:
            continue
        parts: dict[str, Any] = {}
        if "morph4" in scenarios:
            for group, field in (("all", "final_rms_mm"), ("outer", "final_outer_mm")):
                ours = mean_field(rows, "morph4", learner, field)
                paper = mean_field(rows, "morph4", DEFAULT_LEARNER, field)
                parts[f"morph4_{group}"] = {
                    "learner_mm": ours,
                    "paper_mm": paper,
                    "ratio": ours / paper,
                    "met": ours <= TARGET_RATIO * paper,
                }
        slower = []
        for scenario in ("morph1", "morph2", "morph3"):
            if scenario not in scenarios:
                continue
            for pct in MILESTONES:
                field = f"contacts_to_{pct}pct"
                ours = median_milestone(rows, scenario, learner, field)
                paper = median_milestone(rows, scenario, DEFAULT_LEARNER, field)
                if paper is not None and (ours is None or ours > paper):
                    slower.append(f"{scenario} {pct}%: {_fmt_contacts(ours)} vs {paper:.0f}")
        parts["convergence_morph1_3"] = {"slower": slower, "met": not slower}
        if "replaced" in scenarios:
            recovery = median_milestone(rows, "replaced", learner, "recovery_contacts")
            parts["recovery"] = {
                "median_contacts": recovery,
                "met": recovery is not None and recovery <= TARGET_RECOVERY_CONTACTS,
            }
        parts["met"] = all(part["met"] for part in parts.values() if isinstance(part, dict))
        claims[learner] = parts
    return claims


def write_figures(result: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """The learning curves, the final errors and the recovery after the replacement (PNG)."""
    curves = result["curves"]
    learners = result["settings"]["learners"]
    scenarios = result["settings"]["scenarios"]
    colours = {name: plt.get_cmap("tab10")(i) for i, name in enumerate(LEARNER_NAMES)}
    # nlms and polar nearly coincide with paper and rbf: dashed, so both stay visible.
    styles = {"nlms": "--", "polar": "--"}
    paths = {key: out_dir / name for key, name in FIGURES.items()}

    columns = min(4, len(scenarios))
    lines = -(-len(scenarios) // columns)
    fig, axes = plt.subplots(lines, columns, figsize=(4.2 * columns, 3.4 * lines), squeeze=False)
    for axis, scenario in zip(axes.ravel(), scenarios, strict=False):
        for learner in learners:
            series = curves[scenario][learner]["rms_all_mm"]
            axis.plot(
                series, styles.get(learner, "-"), color=colours[learner], lw=1.2, label=learner
            )
        axis.set_yscale("log")
        axis.set_title(scenario)
        axis.set_xlabel("contact")
        axis.set_ylabel("RMS map error (mm)")
        axis.grid(True, which="both", alpha=0.3)
    for axis in axes.ravel()[len(scenarios) :]:
        axis.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle("Map error (all whiskers) over contacts, mean of seeds")
    fig.tight_layout()
    fig.savefig(paths["curves"], dpi=100)
    plt.close(fig)

    rows = result["rows"]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    width = 0.8 / len(learners)
    positions = np.arange(len(scenarios))
    for i, learner in enumerate(learners):
        for axis, field in ((top, "final_rms_mm"), (bottom, "final_outer_mm")):
            values = [mean_field(rows, s, learner, field) for s in scenarios]
            axis.bar(positions + i * width, values, width, color=colours[learner], label=learner)
    for axis, field in ((top, "spread_floor_mm"), (bottom, "spread_floor_outer_mm")):
        floors = [mean_field(rows, s, DEFAULT_LEARNER, field) for s in scenarios]
        axis.plot(positions + 0.4 - width / 2, floors, "k_", markersize=30, label="spread floor")
    top.set_ylabel("final RMS, all (mm)")
    bottom.set_ylabel("final RMS, outer circle (mm)")
    bottom.set_xticks(positions + 0.4 - width / 2, scenarios)
    top.legend(fontsize=8, ncol=len(learners) + 1)
    top.set_title("Final map error after the run, mean of seeds")
    fig.tight_layout()
    fig.savefig(paths["finals"], dpi=100)
    plt.close(fig)

    fig, axis = plt.subplots(figsize=(9, 4.5))
    if "replaced" in scenarios:
        at = change_contact(result["settings"]["contacts"])
        for learner in learners:
            series = curves["replaced"][learner]["replaced_whisker_mm"]
            axis.plot(
                np.arange(1, len(series) + 1),
                series,
                styles.get(learner, "-"),
                color=colours[learner],
                label=learner,
            )
        axis.axvline(at + 1, color="0.5", ls="--", lw=1)
        axis.set_xlabel("contact")
        axis.set_ylabel(f"whisker {REPLACED_WHISKER} map error (mm)")
        axis.set_title(f"Whisker {REPLACED_WHISKER} replaced at contact {at + 1} (mean of seeds)")
        axis.legend(fontsize=8)
    else:
        axis.axis("off")
    fig.tight_layout()
    fig.savefig(paths["recovery"], dpi=100)
    plt.close(fig)
    return paths


def _fmt_mm(value: float) -> str:
    return f"{value:.1f}"


def _fmt_contacts(value: float | None) -> str:
    return "never" if value is None else f"{value:.0f}"


def _md_table(header: list[str], lines: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(line) + " |" for line in lines]
    return "\n".join(out)


def _best(values: dict[str, float]) -> str:
    return min(values, key=lambda k: values[k])


def render_markdown(result: dict[str, Any], figures: dict[str, str]) -> str:
    """The report, generated from compare.json: tables, figures, verdicts and discussion."""
    rows = result["rows"]
    settings = result["settings"]
    learners, scenarios = settings["learners"], settings["scenarios"]
    seeds = settings["seeds"]
    new = [name for name in learners if name != DEFAULT_LEARNER]
    finals = {s: {name: mean_field(rows, s, name) for name in learners} for s in scenarios}
    outers = {
        s: {name: mean_field(rows, s, name, "final_outer_mm") for name in learners}
        for s in scenarios
    }
    floors = {s: mean_field(rows, s, DEFAULT_LEARNER, "spread_floor_mm") for s in scenarios}
    initial = {s: mean_field(rows, s, DEFAULT_LEARNER, "initial_rms_mm") for s in scenarios}

    def bold_best(values: dict[str, float]) -> list[str]:
        best = _best(values)
        return [
            f"**{_fmt_mm(values[name])}**" if name == best else _fmt_mm(values[name])
            for name in learners
        ]

    text = [
        "# Calibrating the map: the paper's filter and the alternatives",
        "",
        "*Generated by `bellabot compare` (`bellabot.services.study.compare`) from "
        f"`compare.json`: {len(learners)} learners × {len(scenarios)} scenarios × "
        f"{len(seeds)} seeds (seeds {', '.join(map(str, seeds))}), {settings['contacts']} "
        f"contacts per run, random protocol, head `{settings['array']}`, "
        f"{settings['seconds']:.0f} s. Do not edit by hand: rerun the command.*",
        "",
        "## What is compared",
        "",
    ]
    params, depth = MapParams(), settings["orient_depth_mm"]
    text += [f"- **{name}** — {describe_learner(name, params, depth)}" for name in learners]
    text += ["", "Scenarios (the map's assumptions never change; the truth may):", ""]
    text += [f"- **{name}** — {get_scenario(name).summary}." for name in scenarios]
    text += [
        "",
        "## Definitions",
        "",
        *[f"- `{key}`: {value}." for key, value in DEFINITIONS.items()],
        "",
        "## Final map error",
        "",
        "Mean over seeds of the map error after the last contact, all whiskers (mm); best in bold. "
        "`initial` is the error before learning, `floor` the spread floor.",
        "",
        _md_table(
            ["scenario", "initial", *learners, "floor"],
            [
                [s, _fmt_mm(initial[s]), *bold_best(finals[s]), _fmt_mm(floors[s])]
                for s in scenarios
            ],
        ),
        "",
        "Outer circle (whiskers 9-20) only:",
        "",
        _md_table(["scenario", *learners], [[s, *bold_best(outers[s])] for s in scenarios]),
        "",
        f"![final errors]({figures['finals']})",
        "",
        "## Convergence",
        "",
        "Median over seeds of `contacts_to_50pct` / `contacts_to_90pct` (the paper filter's own "
        "50 % and 90 % levels; 'never' when most seeds did not get there within the run).",
        "",
        _md_table(
            ["scenario", *learners],
            [
                [
                    s,
                    *[
                        " / ".join(
                            _fmt_contacts(median_milestone(rows, s, name, f"contacts_to_{pct}pct"))
                            for pct in MILESTONES
                        )
                        for name in learners
                    ],
                ]
                for s in scenarios
            ],
        ),
        "",
        f"![learning curves]({figures['curves']})",
        "",
    ]
    if "replaced" in scenarios:
        text += _replacement_section(rows, learners, figures)
    text += _target_section(result, new)
    text += _discussion(result, finals, outers, floors, new)
    return "\n".join(text) + "\n"


def _replacement_section(
    rows: list[dict[str, Any]], learners: list[str], figures: dict[str, str]
) -> list[str]:
    grouped = group_rows(rows)
    lines = []
    for learner in learners:
        runs = grouped[("replaced", learner)]
        lines.append(
            [
                learner,
                ", ".join(_fmt_contacts(r["recovery_contacts"]) for r in runs),
                ", ".join(_fmt_contacts(r["recovery_touches"]) for r in runs),
                ", ".join(_fmt_contacts(r["first_touch_after_change"]) for r in runs),
                ", ".join(
                    f"{r['whisker_error_before_mm']:.1f}→{r['whisker_error_after_mm']:.1f}"
                    f"→{r['whisker_error_final_mm']:.1f}"
                    for r in runs
                ),
            ]
        )
    return [
        f"## Whisker {REPLACED_WHISKER} replaced mid-run",
        "",
        "Per seed: contacts and touches of the replaced whisker until recovered, the first touch "
        "after the replacement (the earliest any learner could react), and the whisker's error "
        "before → just after → at the end (mm).",
        "",
        _md_table(
            ["learner", "recovery contacts", "recovery touches", "first touch", "error (mm)"],
            lines,
        ),
        "",
        f"![recovery]({figures['recovery']})",
        "",
    ]


def _target_section(result: dict[str, Any], new: list[str]) -> list[str]:
    claims = target_claims(result)
    text = [
        "## Issue 8's target",
        "",
        f"Some learner reaches ≤ {TARGET_RATIO:g}× the paper filter's final RMS on morph 4 and on "
        "the outer circle (here: morph 4's outer circle), at no worse convergence on morphs 1-3 "
        f"(median `contacts_to_50pct` and `_90pct` no later than the paper's), and recovers from "
        f"the replacement within {TARGET_RECOVERY_CONTACTS} contacts (median over seeds).",
        "",
    ]
    header = ["learner", "morph 4 all", "morph 4 outer", "convergence 1-3", "recovery", "all met"]
    lines = []
    for learner in new:
        parts = claims[learner]
        cells = [learner]
        for key in ("morph4_all", "morph4_outer"):
            part = parts.get(key)
            cells.append(
                "—"
                if part is None
                else f"{'✓' if part['met'] else '✗'} {part['learner_mm']:.1f} vs "
                f"{part['paper_mm']:.1f} mm (×{part['ratio']:.2f})"
            )
        convergence = parts["convergence_morph1_3"]
        cells.append("✓" if convergence["met"] else "✗ slower: " + "; ".join(convergence["slower"]))
        recovery = parts.get("recovery")
        cells.append(
            "—"
            if recovery is None
            else f"{'✓' if recovery['met'] else '✗'} {_fmt_contacts(recovery['median_contacts'])}"
        )
        cells.append("**yes**" if parts["met"] else "no")
        lines.append(cells)
    text += [_md_table(header, lines), ""]
    return text


def _discussion(
    result: dict[str, Any],
    finals: dict[str, dict[str, float]],
    outers: dict[str, dict[str, float]],
    floors: dict[str, float],
    new: list[str],
) -> list[str]:
    rows = result["rows"]
    scenarios = result["settings"]["scenarios"]
    learners = result["settings"]["learners"]
    text = ["## Discussion", ""]
    if not new:
        return text
    overall = {
        name: float(np.mean([finals[s][name] / finals[s][DEFAULT_LEARNER] for s in scenarios]))
        for name in new
    }
    champion = _best(overall)
    text.append(
        f"**Overall.** Averaged over the scenarios, {champion} ends at "
        f"{overall[champion]:.2f}× the paper filter's final error "
        + "("
        + ", ".join(f"{name} {overall[name]:.2f}×" for name in new if name != champion)
        + "). Best per scenario: "
        + ", ".join(
            f"{s} {_best(finals[s])} ({finals[s][_best(finals[s])]:.1f} mm)" for s in scenarios
        )
        + "."
    )
    text.append("")
    bayes = [name for name in ("rbf", "polar") if name in learners]
    gain = result["orient_gain"]
    steps = _ablation_steps(result, finals)
    if steps:
        morphs = list(steps[0][1])
        text += [
            "**Ablation** (rbf taken apart on the paper's morphs; final map error, all whiskers, "
            "mean of seeds, mm):",
            "",
            _md_table(
                ["learner", *morphs, "mean"],
                [
                    [
                        label,
                        *(_fmt_mm(v) for v in values.values()),
                        _fmt_mm(np.mean(list(values.values()))),
                    ]
                    for label, values in steps
                ],
            ),
            "",
        ]
    if bayes:
        text.append(
            "**Where the gain comes from.** The paper's rule steps by β·e, the camera's error. Off "
            "the optical axis the orient's gain falls (a map shift of 1 mm moves the ball by "
            f"about cos²θ mm in the image along the radius: {gain['outer']:.2f} for the outer "
            f"circle, {gain['inner']:.2f} for the inner), so the raw error understates the miss "
            "there; and a fixed β weights the last contact as much as the first, so the scatter "
            "of where along the shaft the ball was met is never averaged away. The Bayesian "
            "learners take steps from their posterior (large where the map has seen little, "
            "shrinking as contacts at a spot accumulate), undo the orient's gain (−J⁻¹e), and "
            "their finer layer resolves what the 8×8 code smears across neighbouring whiskers."
            + (
                (
                    " In the ablation each ingredient pays (mean over the morphs): "
                    if _decreasing([np.mean(list(v.values())) for _, v in steps])
                    else " In the ablation not every ingredient pays (mean over the morphs): "
                )
                + " → ".join(
                    f"{np.mean(list(values.values())):.1f} mm ({label})" for label, values in steps
                )
                + "."
                if steps
                else ""
            )
        )
        text.append("")
    if "nlms" in learners:
        gap = max(abs(finals[s]["nlms"] - finals[s][DEFAULT_LEARNER]) for s in scenarios)
        text.append(
            f"**NLMS changes nothing that matters** (largest difference from the paper's final "
            f"error over the scenarios: {gap:.1f} mm): the paper's fibres are already "
            "unit-normalised, so β is already the fraction of the error corrected at the "
            "contact's own spot; normalising the step by |p|² only matters where the Gaussian "
            "spills off the map."
        )
        text.append("")
    if "geometry" in learners:
        text += _geometry_paragraph(rows, finals, floors, scenarios)
    if "affine" in learners:
        text += _affine_paragraph(rows, finals, scenarios)
    text += _bounds_paragraph(result, finals, outers, floors, new)
    return text


def _geometry_recovery(rows: list[dict[str, Any]], scenarios: list[str]) -> str:
    """How the geometry learner gets round that, with its false alarms on unchanged heads."""
    grouped = group_rows(rows)
    runs = grouped.get(("replaced", "geometry"))
    if not runs:
        return ""
    first = sum(
        r["recovery_contacts"] is not None
        and r["recovery_contacts"] == r["first_touch_after_change"]
        for r in runs
    )
    static = [s for s in scenarios if s not in ("replaced", "drift")]
    alarms = {s: np.mean([r["forgotten"] for r in grouped[(s, "geometry")]]) for s in static}
    late = [r for r in runs if r["recovery_contacts"] != r["first_touch_after_change"]]
    return (
        " The geometry learner can trust one touch because it knows what a new whisker changes: "
        "its shaft's bend, two numbers, and one touch measures two (the miss). It forgets a "
        "whisker's bend only when a miss is improbable under its posterior, and re-fits it from "
        f"that touch: here it recovered at the first touch in {first} of {len(runs)} seeds."
        + (
            " Where it did not, the first touch's miss was within what scatter explains, so it "
            "went on averaging (touches to recover there: "
            + ", ".join(_fmt_contacts(r["recovery_touches"]) for r in late)
            + ")."
            if late
            else ""
        )
        + " The price would be false alarms, each costing a whisker's bend re-learnt from its "
        "next touches; on heads that never change it forgot a bend, on average per run, "
        + ", ".join(f"{s} {n:.1f}" for s, n in alarms.items())
        + " times (its measurement noise is learned from the misses themselves, the model's "
        "own uncertainty included, so the test stays conservative where the scatter is wide)."
    )


def _geometry_paragraph(
    rows: list[dict[str, Any]],
    finals: dict[str, dict[str, float]],
    floors: dict[str, float],
    scenarios: list[str],
) -> list[str]:
    static = [s for s in scenarios if s not in ("replaced", "drift", "noise")]
    starts = {s: mean_field(rows, s, "geometry", "initial_rms_mm") for s in scenarios}
    others = {s: mean_field(rows, s, DEFAULT_LEARNER, "initial_rms_mm") for s in scenarios}
    return [
        "**Why the geometry learner wins.** What changed in each scenario is a few numbers per "
        "whisker (where its base is, how its shaft bends), and the map's own model says how "
        "those numbers move every estimate along the whole arc. Fitting them instead of a "
        "correction field, it ends near the spread floor wherever the head holds still ("
        + ", ".join(f"{s} {finals[s]['geometry']:.1f} vs {floors[s]:.1f} mm" for s in static)
        + "): what remains is the contact spread, which no learner that is told only the tip "
        "can remove. It knows more than the others: which whisker touched and at what whisk "
        "angle (both in every estimate message), and the geometry the map believes in. Before "
        "any contact it already aims at D·(x, y)/z of the assumed tip rather than its (x, y), "
        "so its error starts elsewhere: "
        + ", ".join(f"{s} {starts[s]:.1f} (others {others[s]:.1f})" for s in scenarios)
        + " mm. Its limits are those of its model: a whisker that breaks off shorter, or a "
        "head whose depth is wrong, is outside it, and a learner of the estimate would still "
        "adapt there.",
        "",
    ]


def _decreasing(values: list[float]) -> bool:
    return all(later < earlier for earlier, later in pairwise(values))


def _ablation_steps(
    result: dict[str, Any], finals: dict[str, dict[str, float]]
) -> list[tuple[str, dict[str, float]]]:
    """The paper, each ablation variant, then rbf: mean finals per morph, in ingredient order."""
    morphs = [s for s in ABLATION_SCENARIOS if s in result["settings"]["scenarios"]]
    if not result["ablation"] or not morphs:
        return []
    steps = [("paper (LMS, step β·e)", {s: finals[s][DEFAULT_LEARNER] for s in morphs})]
    for label, _, options in ABLATION:
        if not options:
            steps.append((label, {s: finals[s]["rbf"] for s in morphs}))
            continue
        runs = [r for r in result["ablation"] if r["variant"] == label]
        steps.append(
            (
                label,
                {
                    s: float(np.mean([r["final_rms_mm"] for r in runs if r["scenario"] == s]))
                    for s in morphs
                },
            )
        )
    return steps


def _affine_paragraph(
    rows: list[dict[str, Any]], finals: dict[str, dict[str, float]], scenarios: list[str]
) -> list[str]:
    learners = sorted({r["learner"] for r in rows})
    wins = []
    for scenario in scenarios:
        for pct in MILESTONES:
            field = f"contacts_to_{pct}pct"
            times = {name: median_milestone(rows, scenario, name, field) for name in learners}
            reached = {name: t for name, t in times.items() if t is not None}
            if "affine" in reached and reached["affine"] < min(
                (t for name, t in reached.items() if name != "affine"), default=float("inf")
            ):
                wins.append(f"{scenario} {pct} % in {reached['affine']:.0f} contacts")
        if _best(finals[scenario]) == "affine":
            wins.append(f"{scenario} final error {finals[scenario]['affine']:.1f} mm")
    worst = max(scenarios, key=lambda s: finals[s]["affine"] / finals[s][DEFAULT_LEARNER])
    if wins:
        head = (
            "**The affine baseline wins somewhere: " + "; ".join(wins) + ".** Six parameters, each "
            "informed by every contact, learn a transform from a handful of contacts, and a "
            "rotation (morph 2) or rotation and expansion (morph 3) of the bases moves the "
            "estimates by nearly a linear map. "
        )
    else:
        head = "**The affine baseline wins nowhere.** "
    return [
        head + "What remains is not affine — a constant radial shift (morph 1), the pointing "
        "non-linearity that grows with whisk angle, each whisker's own error (morph 4, the bend) — "
        f"so it stalls: worst on {worst}, {finals[worst]['affine']:.1f} mm against the paper's "
        f"{finals[worst][DEFAULT_LEARNER]:.1f} mm.",
        "",
    ]


def _bounds_paragraph(
    result: dict[str, Any],
    finals: dict[str, dict[str, float]],
    outers: dict[str, dict[str, float]],
    floors: dict[str, float],
    new: list[str],
) -> list[str]:
    scenarios = result["settings"]["scenarios"]
    text = []
    static = [s for s in scenarios if s not in ("replaced", "drift")]
    if static:
        rows = result["rows"]
        outer_floor = {
            s: mean_field(rows, s, DEFAULT_LEARNER, "spread_floor_outer_mm") for s in static
        }
        best_outer = {s: min(outers[s][name] for name in new) for s in static}
        text.append(
            "**What bounds them.** The map never learns where along the shaft the ball was met, so "
            "a learner converges to the mean contact, not the tip: the spread floor (all "
            "whiskers) is "
            + ", ".join(f"{s} {floors[s]:.1f} mm" for s in static)
            + ", most of it the outer circle's, whose steeply splayed whiskers change depth "
            "fastest along the shaft. Outer circle — floor / best new learner / half the paper's: "
            + "; ".join(
                f"{s} {outer_floor[s]:.1f} / {best_outer[s]:.1f} / "
                f"{TARGET_RATIO * outers[s][DEFAULT_LEARNER]:.1f} mm"
                for s in static
            )
            + ". Where half the paper's outer error is well below the floor, no learner that "
            "sees only the estimate can meet the target there."
            + (
                " The floor is approximate: it averages contacts in the map, while these "
                "learners settle where the camera's error averages to zero, which can lie a "
                "little nearer the tip when the spread is wide ("
                + ", ".join(s for s in static if best_outer[s] < outer_floor[s])
                + ")."
                if any(best_outer[s] < outer_floor[s] for s in static)
                else ""
            )
        )
        text.append("")
    crossings = result.get("morph4_crossings")
    if crossings:
        text.append(
            "Under morph 4 the assumed arcs of different whiskers cross: "
            + ", ".join(f"seed {s}: {n} pairs" for s, n in crossings.items())
            + f" of whiskers whose assumed arcs come within {CROSSING_GAP_MM:g} mm while needing "
            f"corrections more than {CROSSING_CONFLICT_MM:g} mm apart. A map of the 2D estimate "
            "alone cannot serve both there; resolving the neighbourhood of each crossing takes "
            "fine fibres and many contacts (there are about "
            f"{result['settings']['contacts'] / result['whiskers']:.0f} per whisker in this run), "
            "a likely reason why morph 4 stays well above its floor for the learners of the "
            "estimate."
            + (
                " The geometry learner knows which whisker touched, so crossings cost it nothing: "
                f"morph 4 ends at {finals['morph4']['geometry']:.1f} mm against a floor of "
                f"{floors['morph4']:.1f} mm."
                if "geometry" in finals.get("morph4", {})
                else ""
            )
        )
        text.append("")
    if "replaced" in scenarios:
        rows = result["rows"]
        field = "recovery_touches"
        touches = [
            r["first_touch_after_change"] for r in group_rows(rows)[("replaced", DEFAULT_LEARNER)]
        ]
        text.append(
            "**Replacement.** With the random protocol the replaced whisker is touched about once "
            f"in {result['whiskers'] - 1} contacts (first touch after the change here: "
            + ", ".join(_fmt_contacts(t) for t in touches)
            + " contacts), each touch at one whisk angle and with the contact-spread noise of an "
            f"outer whisker: recovering within {TARGET_RECOVERY_CONTACTS} contacts asks one or "
            "two touches to re-learn the whole arc. Median touches to recover here: "
            + ", ".join(
                f"{name} {_fmt_contacts(median_milestone(rows, 'replaced', name, field))}"
                for name in result["settings"]["learners"]
            )
            + ". The learners of the estimate have shrunk their uncertainty at a spot they know "
            "(that is how they average the scatter away) and the LMS filters correct a fraction "
            "β·cos²θ of the error per touch over part of the arc; trusting one contact enough to "
            "re-learn from it would give up the averaging that sets the static floor."
            + _geometry_recovery(rows, scenarios)
        )
        text.append("")
    if "noise" in scenarios:
        text.append(
            f"**Noise.** With {NOISY_CAMERA_MM:g} mm camera noise and contacts from "
            f"{NOISY_FRACTION[0]:.0%} of the shaft, the floor "
            f"rises to {floors['noise']:.1f} mm; finals: "
            + ", ".join(
                f"{name} {finals['noise'][name]:.1f}" for name in result["settings"]["learners"]
            )
            + " mm."
        )
        text.append("")
    if "drift" in scenarios:
        text.append(
            f"**Drift.** A droop growing to {DROOP_END_MM:g} mm: finals "
            + ", ".join(
                f"{name} {finals['drift'][name]:.1f}" for name in result["settings"]["learners"]
            )
            + f" mm, against a spread floor of {floors['drift']:.1f} mm for the drooped head: "
            "every learner lags the moving truth; the Bayesian learners keep some gain through "
            "their process noise, the affine fit through forgetting."
        )
        text.append("")
    return text
