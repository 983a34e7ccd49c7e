"""`bellabot report`: the paper's figures and a per-whisker error table from a recording or a run.

A recording (.mcap) carries the trial records and the learner's updates (its weights), so the map
error is rebuilt exactly as `bellabot demo` evaluates it: `DemoEvaluator` fed record by record. The
map's morph and seed and the learner are not on the wire, so they come from flags (the demo's
defaults). A run folder (summary.json + records.jsonl) carries no weights: the learner's updates
are replayed from each record's estimate and orient error (the learner service learns exactly
that), with morph, seed, learner and β read from summary.json; the rebuilt final map error is
checked against the summary's.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from bellabot.common.offline.experiment import ExperimentResult, Protocol
from bellabot.common.offline.results import write_results
from bellabot.common.science.morph import MorphType
from bellabot.common.wire.messages import LearnerUpdateMsg, ObservationMsg, TrialMsg
from bellabot.services.laptop.bag import BagError, Damage, Recording
from bellabot.services.laptop.catalog import split_key
from bellabot.services.launch.demo import DemoEvaluator, DemoOptions
from bellabot.services.learner.service import LearnerConfig, make_learner

# A rebuilt final map error further than this from the run's own summary is reported as a mismatch.
AGREEMENT_MM = 1e-6


class ReportError(ValueError):
    """A source that cannot be reported on (missing files, no usable trials)."""


@dataclass
class Evidence:
    """What a source tells about a run."""

    source: Path
    kind: str
    records: list[TrialMsg]
    updates: dict[int, LearnerUpdateMsg] | None
    observations: dict[int, ObservationMsg] = field(default_factory=dict)
    summary: dict | None = None
    damage: Damage | None = None


def read_recording(recording: Recording, rig: str | None = None) -> Evidence:
    """Trial records, learner updates and camera observations of one rig in an MCAP file (of
    a damaged one: those before the damage, which `recording.damage` then describes)."""
    path = recording.path
    records: dict[str, list[TrialMsg]] = {}
    updates: dict[str, dict[int, LearnerUpdateMsg]] = {}
    observations: dict[str, dict[int, ObservationMsg]] = {}
    try:
        for entry in recording.entries():
            parts = split_key(entry.key)
            if parts is None or (rig is not None and parts[0] != rig):
                continue
            message = entry.message
            if isinstance(message, TrialMsg):
                records.setdefault(parts[0], []).append(message)
            elif isinstance(message, LearnerUpdateMsg):
                updates.setdefault(parts[0], {})[message.trial] = message
            elif isinstance(message, ObservationMsg) and message.jpeg:
                observations.setdefault(parts[0], {})[message.trial] = message
    except BagError as exc:
        raise ReportError(f"{path}: {exc}") from None
    rigs = sorted(set(records) | set(updates))
    if not rigs:
        where = f" of rig {rig!r}" if rig else ""
        raise ReportError(f"{path}: no trial records or learner updates{where} in the recording")
    if len(rigs) > 1:
        raise ReportError(f"{path}: the recording holds rigs {rigs}; choose one with --rig")
    chosen = rigs[0]
    return Evidence(
        source=path,
        kind="recording",
        records=records.get(chosen, []),
        updates=updates.get(chosen, {}),
        observations=observations.get(chosen, {}),
        damage=recording.damage,
    )


def read_run_folder(path: Path) -> Evidence:
    """summary.json and records.jsonl of a `bellabot demo` (or experiment service) run."""
    summary_file, records_file = path / "summary.json", path / "records.jsonl"
    for needed in (summary_file, records_file):
        if not needed.is_file():
            raise ReportError(f"{path}: no {needed.name} (not a distributed run's folder?)")
    try:
        summary = json.loads(summary_file.read_text())
        records = [
            TrialMsg.model_validate_json(line)
            for line in records_file.read_text().splitlines()
            if line.strip()
        ]
    except (ValueError, ValidationError) as exc:
        raise ReportError(f"{path}: cannot read the run: {str(exc).splitlines()[0]}") from None
    return Evidence(source=path, kind="run folder", records=records, updates=None, summary=summary)


@dataclass(frozen=True)
class MapFlags:
    """What `report` was told about the map and learner (None: not given)."""

    morph: int | None = None
    seed: int | None = None
    learner: str | None = None
    beta: float | None = None
    protocol: Protocol | None = None
    array: Path | None = None


def run_options(evidence: Evidence, flags: MapFlags) -> DemoOptions:
    """The run's parameters: a run folder's summary.json, else the flags, else the demo's
    defaults. A flag that contradicts the summary is an error naming the flag."""
    defaults = DemoOptions()
    given = {
        "morph": flags.morph,
        "seed": flags.seed,
        "learner": flags.learner,
        "beta": flags.beta,
        "protocol": flags.protocol.value if flags.protocol else None,
    }
    recorded = {name: (evidence.summary or {}).get(name) for name in given}
    for name, value in given.items():
        if value is not None and recorded[name] is not None and value != recorded[name]:
            raise ReportError(
                f"--{name}: the run's summary.json says {recorded[name]!r}, not {value!r} "
                "(leave the flag out to use the run's own)"
            )

    def pick(name: str) -> object:
        for value in (recorded[name], given[name]):
            if value is not None:
                return value
        return getattr(defaults, name)

    learner = str(pick("learner"))
    try:
        make_learner(LearnerConfig(learner=learner))
    except ValueError as exc:
        raise ReportError(f"--learner: {exc}") from None
    return DemoOptions(
        morph=MorphType(int(pick("morph"))),
        seed=int(pick("seed")),
        learner=learner,
        beta=float(pick("beta")),
        protocol=Protocol(pick("protocol")),
        array=flags.array or defaults.array,
    )


@dataclass
class Rebuilt:
    result: ExperimentResult
    inner: np.ndarray
    evaluated: list[int]
    notes: list[str]


def _replayed_updates(
    records: Iterable[TrialMsg], options: DemoOptions
) -> dict[int, LearnerUpdateMsg]:
    """The learner's updates, learned again from each record's estimate and orient error."""
    learner = make_learner(options.learner_config())
    updates: dict[int, LearnerUpdateMsg] = {}
    for record in records:
        if record.estimate_mm is None or record.error_mm is None:
            continue
        whisker = None if record.whisker is None else record.whisker - 1
        features = learner.features(np.array(record.estimate_mm), whisker, record.angle_deg)
        learner.learn(features, np.array(record.error_mm))
        updates[record.trial] = LearnerUpdateMsg(
            trial=record.trial,
            contact_seq=record.contact_seq or 0,
            learner=learner.name,
            updates=learner.updates,
            error_mm=record.error_mm,
            weights=learner.weights.tolist(),
        )
    return updates


def rebuild(evidence: Evidence, options: DemoOptions) -> Rebuilt:
    """The run's evaluation as the demo computes it: every successful trial with its update."""
    notes: list[str] = []
    updates = evidence.updates
    if updates is None:
        updates = _replayed_updates(evidence.records, options)
    usable = [r for r in evidence.records if r.ok and r.trial in updates]
    if not usable:
        raise ReportError(
            f"{evidence.source}: no successful trial with its learner update "
            f"({len(evidence.records)} trial records, {len(updates)} updates)"
        )
    lacking = sum(1 for r in evidence.records if r.ok and r.trial not in updates)
    if lacking:
        notes.append(f"{lacking} successful trials have no learner update here and are left out.")
    first = updates[usable[0].trial]
    if evidence.updates is not None and first.updates > 1:
        notes.append(
            f"The recording starts at the learner's update {first.updates}: the run began "
            "before the recording, so the curves jump from the morphed map to that state."
        )
    if first.learner != options.learner:
        notes.append(f"The updates come from learner {first.learner!r}, not {options.learner!r}.")
    evaluator = DemoEvaluator(
        DemoOptions(
            contacts=len(usable),
            morph=options.morph,
            protocol=options.protocol,
            seed=options.seed,
            learner=options.learner,
            beta=options.beta,
            array=options.array,
        )
    )
    for record in usable:
        evaluator.add(record, updates[record.trial])
    result = evaluator.result(sum(r.cycle_s for r in usable))
    if evidence.summary is not None:
        notes.append(_agreement(result, evidence.summary))
    return Rebuilt(result, evaluator.evaluator.inner, [r.trial for r in usable], notes)


def _agreement(result: ExperimentResult, summary: dict) -> str:
    recorded = np.array(summary.get("whisker_error_mm", {}).get("final", []), dtype=float)
    if recorded.shape != result.final_whisker_error.shape:
        return "The run's summary.json has no per-whisker final error to check against."
    worst = float(np.abs(recorded - result.final_whisker_error).max())
    if worst <= AGREEMENT_MM:
        return (
            "The rebuilt final map error agrees with the run's summary.json "
            f"(within {worst:.1e} mm)."
        )
    return (
        f"The rebuilt final map error DIFFERS from the run's summary.json by up to {worst:.3f} mm "
        "(did the learner resume from a checkpoint, or were updates lost?)."
    )


def whisker_table(result: ExperimentResult, inner: np.ndarray) -> str:
    """Markdown: initial and final map error per whisker, then the group RMS."""
    lines = [
        "| whisker | circle | initial (mm) | final (mm) | final/initial |",
        "|---|---|---|---|---|",
    ]
    pairs = zip(result.initial_whisker_error, result.final_whisker_error, strict=True)
    for index, (initial, final) in enumerate(pairs):
        circle = "inner" if inner[index] else "outer"
        ratio = final / initial if initial > 0 else float("nan")
        lines.append(f"| {index + 1} | {circle} | {initial:.1f} | {final:.1f} | {ratio:.2f} |")
    for group in ("all", "inner", "outer"):
        initial, final = result.initial_rms[group], result.final_rms[group]
        ratio = final / initial if initial > 0 else float("nan")
        lines.append(f"| **{group}** (RMS) | | {initial:.1f} | {final:.1f} | {ratio:.2f} |")
    return "\n".join(lines) + "\n"


def _orient_images(evidence: Evidence, out: Path) -> list[str]:
    if evidence.kind == "run folder":
        return [
            "No orient images: a run folder holds no camera observations "
            "(record the run with `bellabot record` to keep them)."
        ]
    if not evidence.observations:
        return ["No orient images: the recording holds no camera observation with a JPEG."]
    trials = sorted(evidence.observations)
    lines = []
    for label, trial in (("first", trials[0]), ("last", trials[-1])):
        observation = evidence.observations[trial]
        name = f"orient_{label}.jpg"
        (out / name).write_bytes(observation.jpeg)
        seen = (
            f"orient error ({observation.error_mm[0]:.1f}, {observation.error_mm[1]:.1f}) mm"
            if observation.error_mm
            else "ball not seen"
        )
        lines.append(f"![{label} trial]({name})  \n{label} trial recorded: {trial}, {seen}")
    return lines


def _damage_note(evidence: Evidence) -> list[str]:
    if evidence.damage is None:
        return []
    return [f"Read up to its damage: {evidence.damage.describe(evidence.source)}."]


def write_report(rebuilt: Rebuilt, evidence: Evidence, options: DemoOptions, out: Path) -> Path:
    """Figures, trials.csv, summary.json (as every run writes them), images and report.md."""
    out.mkdir(parents=True, exist_ok=True)
    result = rebuilt.result
    write_results(result, out, mode=f"report of a {evidence.kind}")
    initial, final = result.initial_rms["all"], result.final_rms["all"]
    first, last = rebuilt.evaluated[0], rebuilt.evaluated[-1]
    parts = [
        f"# bellabot report: {evidence.source.name}\n",
        f"Source: {evidence.kind} `{evidence.source}`; {len(evidence.records)} trial records, "
        f"{len(rebuilt.evaluated)} evaluated (trials {first}..{last}).",
        *_damage_note(evidence),
        f"Map: morph type {int(options.morph)}, seed {options.seed}; learner {options.learner}, "
        f"β = {options.beta}; protocol {options.protocol.value}.",
        f"RMS map error, all whiskers: {initial:.1f} → {final:.1f} mm.\n",
        *[f"- {note}" for note in rebuilt.notes],
        "\n## Figures\n",
        "![Fig 6: estimates vs truth, final weights](calibration.png)\n",
        "![Figs 7-8: RMS over contacts, weight evolution](learning.png)\n",
        "## Map error per whisker\n",
        whisker_table(result, rebuilt.inner),
        "## Orient images\n",
        *_orient_images(evidence, out),
    ]
    path = out / "report.md"
    path.write_text("\n".join(parts) + "\n")
    return path
