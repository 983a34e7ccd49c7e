"""`bellabot study run studies/active-placement`: the active-placement study (issue 29), as its
plan.toml states it.

Each cell is one offline experiment (a learner, a seed, a morph, a criterion, and the contacts
of its phase: the 300-contact training run, or the 50-contact run with frozen contacts after
it); cells run on both cores. The rules A1-A4 are applied per posterior learner to ratios paired
by seed and morph; A5 (the rig) is measured by `bellabot demo` runs and is "not measured" when
they are not run. results.md, results.json and curves.png go to the output folder.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.offline.experiment import (
    ExperimentConfig,
    TrainingProtocol,
    run_experiment,
    run_learner,
)
from bellabot.common.science.criteria import PlacementCriterion
from bellabot.common.science.morph import MorphType
from bellabot.services.study.plan import AT_THE_BOUND, PlanRuns, PlanStatement, Spread, Verdict
from bellabot.services.study.reality import StudyProgress, run_cells, run_demo
from bellabot.services.study.runs import default_truth

PLAN_NAME = "active-placement"
# The plan's criterion names: "active" is the shipped one, "random" the paper's protocol.
ACTIVE = "active"
RANDOM = "random"
# The frozen metric's training length (the plan's frozen_orient_50_mm).
FROZEN_AFTER = 50
# The early window of early_mean_mm, and the reach's "never within the run" value is contacts+1.
EARLY_CONTACTS = 50
REACH_FACTOR = 1.1


class ActiveLearners(BaseModel):
    model_config = ConfigDict(extra="forbid")

    posterior: list[str] = Field(min_length=1)
    point: list[str] = []


class ActiveCriteria(BaseModel):
    model_config = ConfigDict(extra="forbid")

    compare: list[str] = Field(min_length=2)


class ActiveRuns(PlanRuns):
    # The head every run is measured on (this plan: the array file's own).
    head: str = "default"


class ActiveHypothesis(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str = Field(pattern=r"^A\d+$")
    statement: str = Field(min_length=1)
    metric: str | list[str]
    rule: str = Field(min_length=1)
    threshold: float | list[float]


class ActivePlan(PlanStatement):
    """studies/active-placement/plan.toml, validated."""

    learners: ActiveLearners
    criteria: ActiveCriteria
    runs: ActiveRuns
    hypotheses: list[ActiveHypothesis] = Field(min_length=1)

    def hypothesis(self, id_: str) -> ActiveHypothesis:
        return next(h for h in self.hypotheses if h.id == id_)


@dataclass(frozen=True)
class ActiveCell:
    learner: str
    seed: int
    morph: int
    criterion: str
    contacts: int
    eval_contacts: int
    beta: float

    @property
    def label(self) -> str:
        return f"{self.learner} {self.criterion} seed {self.seed} morph {self.morph}"


def plan_cells(plan: ActivePlan) -> list[ActiveCell]:
    """Every run the plan needs: each posterior learner under every criterion (a training run
    and a frozen-after-50 run), each point learner under coverage and random."""
    runs = plan.runs
    cells = []
    chosen = [(name, plan.criteria.compare) for name in plan.learners.posterior]
    chosen += [(name, [ACTIVE, RANDOM]) for name in plan.learners.point]
    for learner, criteria in chosen:
        for seed in plan.seeds.offline.seeds:
            for morph in runs.morphs:
                for criterion in criteria:
                    for contacts, frozen in (
                        (runs.contacts, 0),
                        (FROZEN_AFTER, runs.eval_contacts),
                    ):
                        cells.append(
                            ActiveCell(learner, seed, morph, criterion, contacts, frozen, runs.beta)
                        )
    return cells


def experiment_config(cell: ActiveCell) -> ExperimentConfig:
    random = cell.criterion == RANDOM
    criterion = PlacementCriterion.PLAN if cell.criterion in (ACTIVE, RANDOM) else cell.criterion
    return ExperimentConfig(
        morph=MorphType(cell.morph),
        protocol=TrainingProtocol.RANDOM if random else TrainingProtocol.ACTIVE,
        criterion=PlacementCriterion(criterion),
        contacts=cell.contacts,
        seed=cell.seed,
        beta=cell.beta,
        eval_contacts=cell.eval_contacts,
    )


def cell_figures(cell: ActiveCell) -> dict[str, Any]:
    """One run's figures: its error curve (rms_all_mm by contact) or its frozen orient error."""
    config = experiment_config(cell)
    truth = default_truth()
    learner = run_learner(cell.learner, config, truth)
    started = time.perf_counter()
    result = run_experiment(config, truth, learner)
    seconds = time.perf_counter() - started
    curve = [None] * cell.contacts
    for trial in result.trials:
        curve[trial.index] = trial.rms_mm["all"]
    figures: dict[str, Any] = {"curve_mm": curve, "seconds": seconds}
    if result.orient_error is not None:
        figures["frozen_mm"] = float(np.median(result.orient_error.after.errors_mm))
    return figures


def filled(curve: Sequence[float | None]) -> np.ndarray:
    """The curve with each contact that taught nothing (the camera missed) at the error before."""
    values = np.array([np.nan if v is None else v for v in curve], dtype=float)
    for index in range(1, len(values)):
        if np.isnan(values[index]):
            values[index] = values[index - 1]
    return values


def early_mean(curve: np.ndarray) -> float:
    return float(np.nanmean(curve[:EARLY_CONTACTS]))


def contacts_to_reach(curve: np.ndarray, target_mm: float) -> int:
    """The first contact (1-based) at or below the target; len + 1 if never."""
    within = np.flatnonzero(curve <= target_mm)
    return int(within[0]) + 1 if within.size else len(curve) + 1


@dataclass
class RunMetrics:
    early_mean_mm: float
    contacts_to_reach: int
    final_mm: float
    frozen_orient_50_mm: float | None


def metrics(
    plan: ActivePlan, figures: dict[ActiveCell, dict[str, Any]]
) -> dict[tuple[str, str, int, int], RunMetrics]:
    """(learner, criterion, seed, morph) → the plan's metrics of that run."""
    curves = {
        (c.learner, c.criterion, c.seed, c.morph): filled(f["curve_mm"])
        for c, f in figures.items()
        if c.eval_contacts == 0
    }
    frozen = {
        (c.learner, c.criterion, c.seed, c.morph): f.get("frozen_mm")
        for c, f in figures.items()
        if c.eval_contacts > 0
    }
    out = {}
    for key, curve in curves.items():
        learner, _, seed, morph = key
        random = curves.get((learner, RANDOM, seed, morph))
        target = REACH_FACTOR * random[-1] if random is not None else float("nan")
        out[key] = RunMetrics(
            early_mean(curve), contacts_to_reach(curve, target), float(curve[-1]), frozen.get(key)
        )
    return out


def paired_ratios(
    table: dict[tuple[str, str, int, int], RunMetrics],
    learner: str,
    top: str,
    bottom: str,
    metric: str,
) -> list[float]:
    ratios = []
    for (name, criterion, seed, morph), run in sorted(table.items()):
        if name != learner or criterion != top:
            continue
        other = table.get((learner, bottom, seed, morph))
        a, b = getattr(run, metric), getattr(other, metric) if other else None
        if a is not None and b:
            ratios.append(a / b)
    return ratios


# Each rule A1-A4: (metric, the criterion it is compared with).
RATIO_RULES = {
    "A1": ("early_mean_mm", RANDOM),
    "A2": ("contacts_to_reach", RANDOM),
    "A3": ("frozen_orient_50_mm", RANDOM),
    "A4": ("early_mean_mm", "grid_random"),
}


def judge_ratios(
    plan: ActivePlan, table: dict[tuple[str, str, int, int], RunMetrics]
) -> list[Verdict]:
    """A1-A4: per posterior learner, the median of the paired ratios against the bound; the
    hypothesis holds where it holds for every learner, and each learner is said."""
    verdicts = []
    for id_, (metric, bottom) in RATIO_RULES.items():
        hypothesis = plan.hypothesis(id_)
        bound = float(hypothesis.threshold)  # type: ignore[arg-type]
        details, held_for, spreads = [], [], {}
        for learner in plan.learners.posterior:
            spread = Spread.of(paired_ratios(table, learner, ACTIVE, bottom, metric))
            spreads[learner] = spread
            kept = bool(spread.n) and spread.median <= bound + AT_THE_BOUND
            held_for.append(kept)
            word = "held" if kept else "did not hold"
            details.append(f"{learner}: {metric} {ACTIVE}/{bottom} = {spread.text()}: {word}")
        held = all(held_for)
        measured = (
            f"held for {sum(held_for)} of {len(held_for)} posterior learners "
            f"(rule: median ratio ≤ {bound:g} for each)"
        )
        verdicts.append(Verdict(id_, held, measured, details, {"ratios": spreads}))
    return verdicts


def criteria_table(
    plan: ActivePlan, table: dict[tuple[str, str, int, int], RunMetrics]
) -> list[str]:
    """Per learner and criterion, each metric's median over seeds and morphs with its spread."""
    lines = [
        "| learner | criterion | early mean (mm) | contacts to reach | final (mm) "
        "| frozen after 50 (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for learner in plan.learners.posterior + plan.learners.point:
        for criterion in plan.criteria.compare:
            runs = [m for (n, c, _, _), m in table.items() if n == learner and c == criterion]
            if not runs:
                continue
            cells = [
                Spread.of([getattr(r, name) for r in runs if getattr(r, name) is not None]).text(1)
                for name in (
                    "early_mean_mm",
                    "contacts_to_reach",
                    "final_mm",
                    "frozen_orient_50_mm",
                )
            ]
            lines.append(f"| {learner} | {criterion} | " + " | ".join(cells) + " |")
    return lines


def median_curves(
    plan: ActivePlan, figures: dict[ActiveCell, dict[str, Any]]
) -> dict[str, dict[str, dict[str, list[float]]]]:
    """learner → criterion → the median, 25th and 75th percentile error by contact."""
    out: dict[str, dict[str, dict[str, list[float]]]] = {}
    for cell, values in figures.items():
        if cell.eval_contacts:
            continue
        out.setdefault(cell.learner, {}).setdefault(cell.criterion, {}).setdefault("runs", [])
        out[cell.learner][cell.criterion]["runs"].append(filled(values["curve_mm"]).tolist())
    for criteria in out.values():
        for entry in criteria.values():
            runs = np.asarray(entry.pop("runs"))
            for name, q in (("median", 50), ("low", 25), ("high", 75)):
                entry[name] = np.nanpercentile(runs, q, axis=0).tolist()
    return out


def plot_curves(curves: dict[str, dict[str, dict[str, list[float]]]], path: Path) -> Path:
    """Per learner, each criterion's median error by contact with its interquartile band (a
    point learner's `active` is coverage)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learners = list(curves)
    criteria = sorted({c for by in curves.values() for c in by})
    colours = {c: plt.get_cmap("tab10")(i) for i, c in enumerate(criteria)}
    columns = min(3, len(learners))
    lines = -(-len(learners) // columns)
    fig, axes = plt.subplots(lines, columns, figsize=(4.6 * columns, 3.6 * lines), squeeze=False)
    for axis in axes.ravel()[len(learners) :]:
        axis.set_visible(False)
    for axis, learner in zip(axes.ravel(), learners, strict=False):
        for criterion, entry in sorted(curves[learner].items()):
            x = np.arange(1, len(entry["median"]) + 1)
            colour = colours[criterion]
            axis.plot(x, entry["median"], label=criterion, lw=1.4, color=colour)
            axis.fill_between(x, entry["low"], entry["high"], color=colour, alpha=0.12)
        axis.set_title(learner)
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel("contact")
        axis.grid(alpha=0.3, which="both")
        axis.legend(fontsize=7)
    for row in axes:
        row[0].set_ylabel("RMS map error (mm): median, IQR")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def rig_arguments(seed: int, folder: Path) -> list[str]:
    """A5's rig run, as its rule states it: `bellabot demo --learner geometry --protocol
    active`, 40 contacts, morph 3."""
    return [
        "demo", "--learner", "geometry", "--protocol", "active", "--contacts", "40",
        "--morph", "3", "--seed", str(seed), "--out", str(folder),
    ]  # fmt: skip


def rig_figures(folder: Path) -> dict[str, Any]:
    """A rig run's training trials, how many met the whisker asked for, and every placement
    query's answer time (ms), from its records.jsonl."""
    records = [json.loads(line) for line in (folder / "records.jsonl").open()]
    training = [r for r in records if r["run_phase"] == "train" and r["ok"] and r["placement"]]
    return {
        "training": len(training),
        "met": sum(r["whisker"] == r["placement"]["whisker"] for r in training),
        "query_ms": [
            1000.0 * r["placement_query_s"]
            for r in records
            if r.get("placement_query_s") is not None
        ],
    }


def judge_rig(plan: ActivePlan, rig: Sequence[dict[str, Any]], failed: Sequence[str]) -> Verdict:
    """A5: every rig run meets its asked whisker in at least the bound's fraction of its
    training trials, and the p99 of every query's answer time is within the bound."""
    met_bound, query_bound = plan.hypothesis("A5").threshold  # type: ignore[misc]
    details = [f"seed {r['seed']}: met {r['met']} of {r['training']}" for r in rig]
    details += [f"not measured: {reason}" for reason in failed]
    queries = [q for r in rig for q in r["query_ms"]]
    if not rig or not queries:
        return Verdict("A5", None, "not measured (no rig run finished)", details)
    fractions = [r["met"] / r["training"] if r["training"] else 0.0 for r in rig]
    p99 = float(np.percentile(queries, 99))
    held = min(fractions) >= met_bound - AT_THE_BOUND and p99 <= query_bound + AT_THE_BOUND
    held = held and not failed
    measured = (
        f"met fraction per run {', '.join(f'{f:.2f}' for f in fractions)} (rule: each ≥ "
        f"{met_bound:g}); query p50 {np.median(queries):.1f} ms, p99 {p99:.1f} ms over "
        f"{len(queries)} queries (rule: p99 ≤ {query_bound:g} ms)"
    )
    return Verdict("A5", held, measured, details, {"fractions": fractions, "query_p99_ms": p99})


def run_rig(plan: ActivePlan, out: Path, timeout_s: float) -> Verdict:
    rig, failed = [], []
    for seed in plan.seeds.rig.seeds:
        folder = out / "rig" / f"seed{seed}"
        try:
            run_demo(rig_arguments(seed, folder), folder, timeout_s)
        except (RuntimeError, subprocess.TimeoutExpired) as exc:
            failed.append(f"seed {seed}: {exc}")
            continue
        rig.append({"seed": seed, **rig_figures(folder)})
    return judge_rig(plan, rig, failed)


def run_active_study(
    plan: ActivePlan,
    out: Path,
    workers: int,
    with_rig: bool,
    on_progress: StudyProgress | None = None,
    rig_timeout_s: float = 900.0,
    with_offline: bool = True,
) -> tuple[list[Verdict], dict[str, Any]]:
    """Measure every offline cell and judge A1-A4, run the rig's A5 (each unless told not to),
    and write results.json and curves.png; the verdicts and the measurements for
    results.md."""
    cells = plan_cells(plan) if with_offline else []
    figures = run_cells(cells, cell_figures, workers, on_progress)
    table = metrics(plan, figures)
    if with_offline:
        verdicts = judge_ratios(plan, table)
    else:
        verdicts = [
            Verdict(id_, None, "not measured: run without the offline runs (--no-offline)")
            for id_ in RATIO_RULES
        ]
    if with_rig:
        verdicts.append(run_rig(plan, out, rig_timeout_s))
    else:
        verdicts.append(Verdict("A5", None, "not measured: run without the rig (--no-rig)"))
    curves = median_curves(plan, figures)
    if curves:
        plot_curves(curves, out / "curves.png")
    seconds = {}
    for cell, values in figures.items():
        if not cell.eval_contacts:
            seconds.setdefault(f"{cell.learner} {cell.criterion}", []).append(values["seconds"])
    measurements = {
        "runs": [
            {"learner": k[0], "criterion": k[1], "seed": k[2], "morph": k[3], **asdict(m)}
            for k, m in sorted(table.items())
        ],
        "curves": curves,
        "seconds_per_run": {k: float(np.median(v)) for k, v in seconds.items()},
        "table": criteria_table(plan, table),
    }
    (out / "results.json").write_text(json.dumps(measurements, indent=1))
    return verdicts, measurements


def write_active_results(
    plan: ActivePlan,
    commit: str,
    verdicts: Sequence[Verdict],
    measurements: dict[str, Any],
    out: Path,
    command: str,
) -> Path:
    """results.md: each hypothesis's verdict with its spread per learner, then every
    criterion's figures, the run times and the curves."""
    lines = [
        f"# {plan.name}: results",
        "",
        f"Plan: `plan.toml` version {plan.plan_version}, last changed in commit {commit}.",
        f"Measured with `{command}`.",
        "Offline, on the geometric world model (our model of a head, not a lab's); seeds "
        f"{plan.seeds.offline.first}-{plan.seeds.offline.first + plan.seeds.offline.count - 1}, "
        f"morphs {', '.join(map(str, plan.runs.morphs))}; every median over seeds and morphs "
        "with its bootstrap 95 % interval and its range.",
        "",
        "## Hypotheses",
        "",
    ]
    for verdict in verdicts:
        hypothesis = plan.hypothesis(verdict.id)
        lines += [
            f"### {verdict.id}: {verdict.word}",
            "",
            hypothesis.statement,
            "",
            verdict.measured,
        ]
        lines += [""] + [f"- {detail}" for detail in verdict.details] + [""]
    lines += [
        "## Every criterion",
        "",
        *measurements["table"],
        "",
        "## Seconds per run (median)",
        "",
    ]
    lines += [
        f"- {name}: {seconds:.2f} s" for name, seconds in measurements["seconds_per_run"].items()
    ]
    if measurements["curves"]:
        lines += ["", "![error curves](curves.png)", ""]
    path = out / "results.md"
    path.write_text("\n".join(lines))
    return path
