"""`bellabot study run STUDY --out DIR`: a pre-registered study measured and written up."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated

import typer
from pydantic import ValidationError

from bellabot.services.cli.common import console, fail, runs_progress
from bellabot.services.study import active
from bellabot.services.study.plan import PLAN_FILE, Plan, StudyPlan, load_plan
from bellabot.services.study.reality import (
    StudyOutcome,
    default_workers,
    judge_again,
    measurements_json,
    plan_commit,
    run_study,
)
from bellabot.services.study.reality_report import (
    plot_claims,
    plot_factors,
    plot_orient,
    plot_rig,
    write_results,
)

study_app = typer.Typer(no_args_is_help=True, add_completion=False)


def plan_name(study: Path) -> str:
    """The study's name as its plan states it ("" if it states none, or cannot be read)."""
    try:
        return str(tomllib.loads((study / PLAN_FILE).read_text()).get("name", ""))
    except (OSError, tomllib.TOMLDecodeError):
        return ""


def run_active(study: Path, out: Path, workers: int, rig: bool, offline: bool) -> None:
    """The active-placement study: its offline cells measured and judged, then its rig's."""
    plan = checked_plan(study, active.ActivePlan)
    out.mkdir(parents=True, exist_ok=True)
    with runs_progress(f"study {plan.name}", console) as on_progress:
        verdicts, measurements = active.run_active_study(
            plan, out, workers, rig, on_progress, with_offline=offline
        )
    command = f"bellabot study run {study} --out {out} --workers {workers}"
    command += ("" if rig else " --no-rig") + ("" if offline else " --no-offline")
    path = active.write_active_results(
        plan, plan_commit(study), verdicts, measurements, out, command
    )
    for verdict in verdicts:
        console.print(f"{verdict.id}: {verdict.word} — {verdict.measured}", highlight=False)
    console.print(f"results in {path}", highlight=False)


def checked_plan(study: Path, model: type[Plan] = StudyPlan) -> Plan:  # type: ignore[assignment]
    """The study's plan as `model` states one, or one line naming what is wrong with it."""
    if not (study / PLAN_FILE).is_file():
        raise fail(f"STUDY: no {PLAN_FILE} in {study}")
    try:
        return load_plan(study, model)
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(part) for part in error["loc"]) or "plan"
        raise fail(f"{study / PLAN_FILE}: {where}: {error['msg']}") from None
    except ValueError as exc:
        raise fail(f"{study / PLAN_FILE}: {exc}") from None


@study_app.command("run")
def run(
    study: Annotated[Path, typer.Argument(help="The study's folder (it holds plan.toml).")],
    out: Annotated[Path, typer.Option(help="Output folder: results.md, results.json, PNGs.")],
    workers: Annotated[
        int, typer.Option(min=1, max=64, help="Processes for the offline runs.")
    ] = default_workers(),
    rig: Annotated[
        bool, typer.Option(help="Also run the plan's rig runs (bellabot demo, minutes each).")
    ] = True,
    offline: Annotated[
        bool,
        typer.Option(
            help="Run the plan's offline runs (the active-placement study: --no-offline runs "
            "its rig runs alone)."
        ),
    ] = True,
) -> None:
    """Run a study as its plan states it: every hypothesis measured, judged by its rule, and
    written to results.md with its figures."""
    if plan_name(study) == active.PLAN_NAME:
        run_active(study, out, workers, rig, offline)
        return
    if not offline:
        raise fail("--no-offline: only the active-placement study runs its rig runs alone")
    plan = checked_plan(study)
    out.mkdir(parents=True, exist_ok=True)
    with runs_progress(f"study {plan.name}", console) as on_progress:
        outcome = run_study(plan, out, workers, rig, on_progress=on_progress)
    command = f"bellabot study run {study} --out {out}" + ("" if rig else " --no-rig")
    write_outcome(plan, study, out, outcome, command)


@study_app.command("judge")
def judge(
    study: Annotated[Path, typer.Argument(help="The study's folder (it holds plan.toml).")],
    out: Annotated[Path, typer.Option(help="A study run's output folder (its results.json).")],
) -> None:
    """Judge a study run's measurements again by the plan's rules, measuring nothing anew
    (after a fix of a rule's code), and write results.md, results.json and the figures."""
    plan = checked_plan(study)
    try:
        results = json.loads((out / "results.json").read_text())
        outcome = judge_again(plan, results)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise fail(f"--out: no study run's results.json in {out}: {exc}") from None
    command = f"{results['command']}; judged again: bellabot study judge {study} --out {out}"
    write_outcome(plan, study, out, outcome, command)


def write_outcome(
    plan: StudyPlan, study: Path, out: Path, outcome: StudyOutcome, command: str
) -> None:
    fractions = outcome.verdicts[4].figures.get("fractions", {})
    drawn = [
        plot_orient(plan, outcome.figures, out / "orient.png"),
        plot_claims(outcome.claims.get("default", {}), outcome.claims.get("drawn", {}),
                    out / "claims.png") if outcome.claims.get("default") else None,
        plot_factors(outcome.verdicts[4], fractions, out / "factors.png") if fractions else None,
        plot_rig(outcome.rig, out / "rig.png"),
    ]  # fmt: skip
    path = write_results(
        plan,
        plan_commit(study),
        outcome.verdicts,
        out,
        [p for p in drawn if p],
        measurements_json(outcome),
        command,
    )
    for verdict in outcome.verdicts:
        console.print(f"{verdict.id}: {verdict.word} — {verdict.measured}", highlight=False)
    console.print(f"results in {path}", highlight=False)
