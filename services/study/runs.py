"""The compare study: every learner × every scenario × a few seeds, offline, and its rows.

`run_study(...)` runs the offline experiment for each combination and returns what compare.json
holds ({"rows": [...], "definitions": {...}, "settings": {...}, "curves": {...}, ...}); the
functions at the end read the rows (means, medians, the target's parts) for the report and the
tests. Nothing here renders: `report` and `figures` do.

The paper's filter always runs: it is the yardstick of the convergence milestones and the target.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from statistics import median
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from bellabot.common.heads.drawn import HeadKind
from bellabot.common.offline.experiment import ExperimentConfig, TrainingProtocol, built_head
from bellabot.common.offline.recorder import OrientErrors, truth_targets
from bellabot.common.offline.scenarios import (
    REPLACED_WHISKER,
    SCENARIO_NAMES,
    Scenario,
    change_contact,
    get_scenario,
)
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import (
    DEFAULT_LEARNER,
    LEARNER_NAMES,
    learner_names,
    make_learner,
    whisker_model_of,
)
from bellabot.common.science.morph import MorphParams, MorphType
from bellabot.common.science.pointing import OrientModel, ideal_map_point
from bellabot.common.science.sensory_map import MapParams

log = logging.getLogger("bellabot.compare")

# Learning rate of the LMS learners (the paper's β); the Bayesian ones do not use it.
BETA = 0.5
# Convergence milestones: percent of the way from the shared initial error (the uncalibrated
# map's) to the paper's final error.
MILESTONES = (50, 90)
# Recovered: at most this fraction of the jump in the replaced whisker's error remains.
RECOVERY_REMAINING = 0.25
# The target a new learner is held to: final RMS at most this fraction of the paper's filter's
# on morph 4 (all whiskers and the outer circle), recovery from a replacement within this many.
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
# Frozen contacts (learning off) after each run: its orient error, the figure a lab measures.
EVAL_CONTACTS = 20
# Beyond the tip: every learner again with the radial estimate in the scenarios whose contacts
# spread along the shaft, and the paper's filter and the geometry learner under the other
# protocols on morph 3 (their map error after each contact: contacts-to-level curves).
RADIAL_SCENARIOS = ("noise", "spread")
PROTOCOL_SCENARIO = "morph3"
PROTOCOL_LEARNERS = ("paper", "geometry")
OTHER_PROTOCOLS = (TrainingProtocol.TAPPING, TrainingProtocol.ACTIVE)

DEFINITIONS = {
    "protocol": (
        "how the balls were placed: random (a different whisker each cycle), tapping, or active "
        "(the learner asks for the touch it expects to teach it most)"
    ),
    "radial": (
        "whether the map wrote its Gaussian at the radial estimate's contact point (after the "
        "calibration routine) instead of the tip"
    ),
    "orient_error_mm": (
        f"median |e| of {EVAL_CONTACTS} frozen contacts (learning off, random placements) after "
        "the run: the orient error a lab can measure; null if the camera saw none"
    ),
    "orient_paired_mm": (
        "median over the frozen placements of |e| after the run − |e| before it, at the same "
        "placements in the same order (pairs unseen in either dropped); null if none"
    ),
    "camera_alone_mm": (
        "median |e| of a perfect map at the same frozen placements (each orient aimed at the "
        "ideal map point of its ball): the camera's own error, which no map removes"
    ),
    "radial_error_mm": (
        "radial runs: the radial estimate's |r̂ − r| over the run's contacts (median, p90), "
        "mm along the shaft"
    ),
    "map_error": (
        "per whisker: RMS over 5 whisk angles spanning the placement range of |calibrated "
        "estimate − the map point whose orient, from the recoiled pose, centres the ball "
        "touching the whisker's true tip at that contact|; all / inner / outer: RMS of the "
        "per-whisker errors (the experiment's definition, `bellabot.common.offline.recorder`)"
    ),
    "final_rms_mm": "map error (all whiskers) after the last contact",
    "shared_initial_rms_mm": (
        "the uncalibrated map's error (all): the belief's own estimates, no correction, which is "
        "where every learner of the estimate starts (the paper filter's initial_rms_mm, same "
        "scenario and seed); the geometry learner's map starts elsewhere (its initial_rms_mm)"
    ),
    "level_Npct_mm": (
        "shared_initial_rms_mm − N% × (shared_initial_rms_mm − the paper filter's final), same "
        "scenario and seed: one millimetre level for every learner, whatever its own start"
    ),
    "contacts_to_Npct": (
        "first contact (1 = the first; 0 = before any) after which this learner's map error "
        "(all) is at most level_Npct_mm; null if never reached. Contacts are those the camera "
        "saw (`unseen`: the run's others, which taught nothing)"
    ),
    "contacts_to_paper_final": (
        "first contact (0 = before any) after which the map error is at most the paper's final"
    ),
    "recovery_contacts": (
        f"replaced scenario: contacts from the replacement (its own contact = 1) until the "
        f"replaced whisker's error is back within {RECOVERY_REMAINING:.0%} of its jump above the "
        "error it had just before; null if never within the run"
    ),
    "first_touch_after_change": (
        "replaced scenario: contacts from the replacement to the first touch of the replaced "
        "whisker: no learner can recover sooner"
    ),
    "mean_contact_error_mm": (
        "the error of the mean-contact predictor (all; `mean_contact_error_outer_mm`: outer "
        "circle), for the head at the end of the run: the map error of a map that assumes a tip "
        "but knows each whisker's mean contact point and aims there (the mean map point of "
        "contacts spread over the scenario's fraction of the shaft, against the map error's "
        "target). A map that never learns where along the shaft the ball was met ends near it; "
        "it is no bound: a learner can end below it"
    ),
}
# Row fields renamed, new name → old name: the old one is kept beside it, same number, for
# readers of earlier compare.json files.
RENAMED = {
    "mean_contact_error_mm": "spread_floor_mm",
    "mean_contact_error_outer_mm": "spread_floor_outer_mm",
}


ProgressCallback = Callable[[int, int, str], None]
# A row's identity: variant, learner, scenario, seed, protocol, radial.
RowKey = tuple[str, str, str, int, str, bool]


@dataclass(frozen=True)
class Task:
    learner: str
    scenario: str
    seed: int
    contacts: int
    # Ablation runs: a label and the learner options that take a part of the learner away.
    variant: str | None = None
    options: tuple[tuple[str, Any], ...] = ()
    protocol: TrainingProtocol = TrainingProtocol.RANDOM
    radial: bool = False
    head: HeadKind = HeadKind.DEFAULT

    @property
    def key(self) -> RowKey:
        return (
            self.variant or "", self.learner, self.scenario, self.seed, self.protocol.value,
            self.radial,
        )  # fmt: skip


def default_truth() -> WhiskerArray:
    return WhiskerArray.from_spec(load_array_spec())


def mean_contact_error_mm(
    truth: WhiskerArray, scenario: Scenario, samples: int = 25
) -> dict[str, float]:
    """Map error (all / inner / outer) of the mean-contact predictor: a map that aims, per
    whisker and whisk angle, at the mean map point of the balls its contacts touch, against the
    map error's own target. It says how far knowing only a mean contact point leaves a map: a
    reference, not a bound (a learner that settles where the camera's error averages out can end
    below it)."""
    world = scenario.world
    n_angles = world.eval_angles
    angles = world.placement_angles(truth.whisk_range_deg, n_angles)
    fractions = np.linspace(world.contact_fraction_min, world.contact_fraction_max, samples)
    index = np.repeat(np.arange(truth.count), n_angles * samples)
    angle = np.tile(np.repeat(angles, samples), truth.count)
    fraction = np.tile(fractions, truth.count * n_angles)
    balls = truth.ball_touching(
        index, truth.shaft_point(index, angle, fraction), world.ball_radius_mm
    )
    contacts = world.ideal_map_point(balls, truth.orient_depth_mm)
    mean = contacts.reshape(truth.count, n_angles, samples, 2).mean(axis=2)
    targets = truth_targets(truth, n_angles, world).reshape(truth.count, n_angles, 2)
    squared = np.mean(np.sum((mean - targets) ** 2, axis=2), axis=1)
    return {
        "all": float(np.sqrt(squared.mean())),
        "inner": float(np.sqrt(squared[truth.inner].mean())),
        "outer": float(np.sqrt(squared[~truth.inner].mean())),
    }


def real_head(nominal: WhiskerArray, head: HeadKind, seed: int) -> WhiskerArray:
    """The real head of a seed's runs: the nominal, or the one drawn about it for that seed."""
    return built_head(ExperimentConfig(seed=seed, head=head), nominal)[0]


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
    assumed = Belief.of(truth.spec, MorphType.RANDOM_TRANSLATE, MorphParams(), seed).assumed()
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
    config = scenario.config(
        task.contacts, task.seed, BETA, protocol=task.protocol, radial=task.radial,
        eval_contacts=EVAL_CONTACTS, head=task.head,
    )  # fmt: skip
    belief = Belief.of(truth.spec, config.morph, config.morph_params, config.seed)
    learner = make_learner(
        task.learner,
        MapParams(),
        BETA,
        orient_depth_mm=belief.depth_mm,
        assumed=belief.assumed(),
        **options,
    )
    started = time.perf_counter()
    result = scenario.run(truth, learner, task.contacts, task.seed, BETA, config=config)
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
        "unseen": result.unseen,
        "seconds": seconds,
        "protocol": task.protocol.value,
        "radial": task.radial,
        "orient_error_mm": result.orient_error.after.stats()["median"]
        if result.orient_error
        else None,
        **orient_fields(result.orient_error),
    }
    if task.radial and result.radial is not None:
        row["radial_error_mm"] = {"median": result.radial["median"], "p90": result.radial["p90"]}
    model = whisker_model_of(learner)
    if model is not None:
        row["forgotten"] = model.forgotten
    record: dict[str, Any] = {"row": row, "curve": curve}
    if scenario.changes_whisker is not None:
        whisker = scenario.changes_whisker - 1
        record["whisker_curve"] = [float(t.whisker_error_mm[whisker]) for t in result.trials]
        record["touched"] = [t.whisker == scenario.changes_whisker for t in result.trials]
        row.update(recovery_fields(record, task.contacts))
    return record


def orient_fields(orient: OrientErrors | None) -> dict[str, float | None]:
    """The paired difference and the camera's floor beside a run's frozen orient error."""
    if orient is None:
        return {"orient_paired_mm": None, "camera_alone_mm": None}
    summary = orient.summary()
    return {
        "orient_paired_mm": summary["paired"]["median"],
        "camera_alone_mm": (summary["camera_floor_mm"] or {}).get("median"),
    }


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


def milestone_levels(shared_initial: float, paper_final: float) -> dict[int, float]:
    """The millimetre level of each milestone: one per scenario and seed, for every learner."""
    return {
        pct: shared_initial - pct / 100.0 * (shared_initial - paper_final) for pct in MILESTONES
    }


def milestone_fields(
    curve: Sequence[float], paper_final: float, shared_initial: float
) -> dict[str, Any]:
    """Contacts to the shared levels, from the uncalibrated map's error to the paper's final,
    whatever this learner's own start (`curve[0]`; 0 contacts if it starts there already)."""

    def first_at_most(level: float) -> int | None:
        return next((n for n, error in enumerate(curve) if error <= level), None)

    levels = milestone_levels(shared_initial, paper_final)
    fields: dict[str, Any] = {"shared_initial_rms_mm": shared_initial}
    for pct, level in levels.items():
        fields[f"level_{pct}pct_mm"] = level
        fields[f"contacts_to_{pct}pct"] = first_at_most(level)
    fields["contacts_to_paper_final"] = first_at_most(paper_final)
    fields["paper_final_rms_mm"] = paper_final
    return fields


def _tasks(
    learners: Sequence[str],
    scenarios: Sequence[str],
    seeds: Sequence[int],
    contacts: int,
    ablation: bool,
    beyond_tip: bool,
    head: HeadKind = HeadKind.DEFAULT,
) -> list[Task]:
    def grid(on: Sequence[str], by: Sequence[str], **fields: Any) -> list[Task]:
        """A task per scenario × seed × learner, in that order (the rows' order)."""
        return [
            Task(n, s, seed, contacts, head=head, **fields)
            for s in on
            for seed in seeds
            for n in by
        ]

    tasks = grid(scenarios, learners)
    if beyond_tip:
        tasks += grid([s for s in scenarios if s in RADIAL_SCENARIOS], learners, radial=True)
        if PROTOCOL_SCENARIO in scenarios:
            takers = [n for n in learners if n in PROTOCOL_LEARNERS]
            for protocol in OTHER_PROTOCOLS:
                tasks += grid([PROTOCOL_SCENARIO], takers, protocol=protocol)
    if ablation and "rbf" in learners:
        ablated = [s for s in scenarios if s in ABLATION_SCENARIOS]
        for label, learner, options in ABLATION[:-1]:
            tasks += grid(ablated, [learner], variant=label, options=options)
    return tasks


def share_the_cores(blas_threads: int) -> None:
    """A worker's BLAS threads, so the workers' together are the cores' count: OpenBLAS starts one
    per core in each process, and two workers' four busy threads on two cores took 1.5× the CPU."""
    threadpool_limits(limits=blas_threads, user_api="blas")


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
        blas_threads = max(1, (os.cpu_count() or 1) // workers)
        with ProcessPoolExecutor(
            max_workers=workers, initializer=share_the_cores, initargs=(blas_threads,)
        ) as pool:
            for future in as_completed([pool.submit(run_one, task, truth) for task in tasks]):
                done(future.result())
    order = {task.key: i for i, task in enumerate(tasks)}
    records.sort(key=lambda record: order[_key(record["row"])])
    return records


def _key(row: dict[str, Any]) -> RowKey:
    return (
        row.get("variant", ""), row["learner"], row["scenario"], row["seed"],
        row.get("protocol", TrainingProtocol.RANDOM.value), row.get("radial", False),
    )  # fmt: skip


def is_base(row: dict[str, Any]) -> bool:
    """A row of the study's grid (random protocol, contacts at the tip's estimate): what every
    table and figure of learner × scenario reads; the others go beyond the tip."""
    return row.get("protocol", "random") == "random" and not row.get("radial", False)


def base_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    return [row for row in result["rows"] if is_base(row)]


def _check_names(names: Iterable[str], known: Sequence[str], what: str) -> list[str]:
    chosen = list(dict.fromkeys(names))
    unknown = [n for n in chosen if n not in known]
    if unknown:
        raise ValueError(f"unknown {what} {unknown[0]!r}; expected one of {', '.join(known)}")
    if not chosen:
        raise ValueError(f"no {what} to compare")
    return chosen


def run_study(
    seeds: Sequence[int] = (0, 1, 2),
    contacts: int = 300,
    learners: Sequence[str] = LEARNER_NAMES,
    scenarios: Sequence[str] = SCENARIO_NAMES,
    truth: WhiskerArray | None = None,
    workers: int | None = None,
    on_progress: ProgressCallback | None = None,
    ablation: bool = True,
    beyond_tip: bool = True,
    head: HeadKind = HeadKind.DEFAULT,
) -> dict[str, Any]:
    """Run every learner × scenario × seed; return what compare.json holds.

    `ablation` also runs rbf taken apart on the paper's morphs (when rbf is compared);
    `beyond_tip` the radial estimate and the other protocols (RADIAL_SCENARIOS,
    PROTOCOL_SCENARIO); `workers` processes run the experiments (default: up to 2); `head`
    is every run's real head (drawn: one per seed about `truth`, the nominal).
    """
    learners = _check_names(learners, learner_names(), "learner")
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
        _tasks(learners, scenarios, list(seeds), contacts, ablation, beyond_tip, head),
        truth,
        workers,
        on_progress,
    )
    records = [r for r in everything if "variant" not in r["row"]]
    ablation_rows = [r["row"] for r in everything if "variant" in r["row"]]
    paper = {
        (r["row"]["scenario"], r["row"]["seed"]): r["row"]
        for r in records
        if r["row"]["learner"] == DEFAULT_LEARNER and is_base(r["row"])
    }
    for record in records:
        row = record["row"]
        yardstick = paper[(row["scenario"], row["seed"])]
        row.update(
            milestone_fields(
                record["curve"], yardstick["final_rms_mm"], yardstick["initial_rms_mm"]
            )
        )
    predictor = {
        (name, seed): mean_contact_error_mm(
            final_head(real_head(truth, head, seed), get_scenario(name), contacts, seed),
            get_scenario(name),
        )
        for name in scenarios
        for seed in seeds
    }
    for record in records:
        errors = predictor[(record["row"]["scenario"], record["row"]["seed"])]
        record["row"]["mean_contact_error_mm"] = errors["all"]
        record["row"]["mean_contact_error_outer_mm"] = errors["outer"]
        for new, old in RENAMED.items():
            record["row"][old] = record["row"][new]
    result: dict[str, Any] = {
        "rows": [r["row"] for r in records],
        "definitions": DEFINITIONS,
        "renamed": RENAMED,
        "settings": {
            "learners": learners,
            "scenarios": scenarios,
            "seeds": list(seeds),
            "contacts": contacts,
            "beta": BETA,
            "array": truth.spec.name,
            "head": head.value,
            "orient_depth_mm": truth.orient_depth_mm,
            "seconds": time.perf_counter() - started,
        },
        "curves": _mean_curves([r for r in records if is_base(r["row"])]),
        "protocol_curves": _protocol_curves(records),
        "ablation": [
            {
                key: row[key]
                for key in ("variant", "scenario", "seed", "final_rms_mm", "final_outer_mm")
            }
            for row in ablation_rows
        ],
        "orient_gain": orient_gain(truth),
        "whiskers": truth.count,
        "outer_whiskers": [int(i) + 1 for i in np.flatnonzero(~truth.inner)],
    }
    if "morph4" in scenarios:
        result["morph4_crossings"] = {str(s): morph4_crossings(truth, s) for s in seeds}
    return result


def _padded(curves: list[list[float]]) -> list[list[float]]:
    """Curves of seen contacts made one length: a contact the camera did not see taught nothing,
    so a run that had some ends on its last error for as many contacts."""
    longest = max(len(curve) for curve in curves)
    return [curve + curve[-1:] * (longest - len(curve)) for curve in curves]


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
                key: np.mean(_padded(values), axis=0).round(2).tolist()
                for key, values in kinds.items()
            }
            for learner, kinds in by_learner.items()
        }
        for scenario, by_learner in grouped.items()
    }


def _protocol_curves(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean over seeds of the map error after each contact on PROTOCOL_SCENARIO, per learner
    and protocol (at the tip): the contacts-to-level curves of random, tapping and active."""
    grouped: dict[str, dict[str, list[list[float]]]] = {}
    for record in records:
        row = record["row"]
        if row["scenario"] != PROTOCOL_SCENARIO or row["learner"] not in PROTOCOL_LEARNERS:
            continue
        if row.get("radial"):
            continue
        grouped.setdefault(row["learner"], {}).setdefault(row["protocol"], []).append(
            record["curve"]
        )
    return {
        learner: {
            protocol: np.mean(_padded(curves), axis=0).round(2).tolist()
            for protocol, curves in by_protocol.items()
        }
        for learner, by_protocol in grouped.items()
    }


def _mean(rows: list[dict[str, Any]], field: str) -> float:
    return float(np.mean([r[field] for r in rows]))


def _median_or_none(values: list[int | None]) -> float | None:
    """Median counting 'never' (None) as later than everything; None if the median is 'never'."""
    middle = median(sorted(float("inf") if v is None else float(v) for v in values))
    return None if middle == float("inf") else middle


def group_rows(rows: list[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """The grid's rows (`is_base`) by scenario and learner."""
    grouped: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in filter(is_base, rows):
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
    """The target, per new learner, each part with its measured numbers and whether it is met."""
    rows = base_rows(result)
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
                    slower.append(
                        {"scenario": scenario, "pct": pct, "learner": ours, "paper": paper}
                    )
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
