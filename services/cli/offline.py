"""`bellabot experiment` and `sweep`: the calibration offline, on the geometric world model."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from bellabot.common.config import ConfigError, validate
from bellabot.common.heads.drawn import HeadKind
from bellabot.common.offline.experiment import (
    PAPER_PROTOCOLS,
    ExperimentConfig,
    TrainingProtocol,
    run_experiment,
    run_learner,
)
from bellabot.common.offline.results import write_results
from bellabot.common.science.criteria import PlacementCriterion
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE
from bellabot.common.science.learners import DEFAULT_LEARNER, LEARNER_NAMES
from bellabot.common.science.morph import MorphType
from bellabot.services.cli.common import (
    ArrayOption,
    HeadOption,
    console,
    fail,
    load_array,
    shaft_fractions,
)
from bellabot.services.cli.ops import measured, say_orient_error


def say_radial_error(summary: dict) -> None:
    """The radial estimate's error against the real radius, one line (nothing when off)."""
    radial = summary.get("radial_error_mm")
    if not measured(radial):
        return
    console.print(
        f"radial estimate error (mm, {radial['estimates']} contacts): median "
        f"{radial['median']:.1f}, 90th percentile {radial['p90']:.1f}; the calibration routine "
        f"took {radial['routine_contacts']} presses",
        highlight=False,
    )


def experiment(
    morph: Annotated[
        int, typer.Option(min=1, max=4, help="Morph type 1-4 of the assumed map.")
    ] = 3,
    protocol: Annotated[
        TrainingProtocol, typer.Option(help="Ball placement protocol.")
    ] = TrainingProtocol.RANDOM,
    contacts: Annotated[int, typer.Option(min=1, max=1_000_000, help="Contacts (trials).")] = 300,
    seed: Annotated[int, typer.Option(help="Seed for the morph, placements and noise.")] = 0,
    beta: Annotated[float, typer.Option(min=0.0, max=1.999, help="Learning rate β.")] = 0.5,
    taps: Annotated[int, typer.Option(min=1, help="Tapping: contacts per ball position.")] = 15,
    eval_contacts: Annotated[
        int,
        typer.Option(
            min=0,
            max=100_000,
            help="Frozen contacts (learning off) before training and after: the orient error "
            "a lab can measure (0: none).",
        ),
    ] = 20,
    expand_mm: Annotated[float, typer.Option(help="Morph 1/3: radial expansion (mm).")] = 30.0,
    rotate_deg: Annotated[float, typer.Option(help="Morph 2/3: rotation (degrees).")] = 45.0,
    jitter_mm: Annotated[float, typer.Option(help="Morph 4: random base shift (mm).")] = 20.0,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/experiment"),
    learner: Annotated[
        str, typer.Option(help=f"Calibrator: {', '.join(LEARNER_NAMES)}.")
    ] = DEFAULT_LEARNER,
    array: ArrayOption = DEFAULT_ARRAY_FILE,
    radial: Annotated[
        bool,
        typer.Option(
            help="Estimate where along the shaft each contact is (after a calibration routine "
            "of presses at known radii) and write the map's Gaussian there, not at the tip."
        ),
    ] = False,
    shaft_range: Annotated[
        str,
        typer.Option(
            metavar="LOW,HIGH",
            help="Where along the real shaft contacts fall, as fractions of its length.",
        ),
    ] = "0.9,1.0",
    head: HeadOption = HeadKind.DEFAULT,
    criterion: Annotated[
        PlacementCriterion,
        typer.Option(help="Active protocol: how the touches are chosen (plan is shipped)."),
    ] = PlacementCriterion.PLAN,
) -> None:
    """Run the calibration offline (geometric world model) and write results and figures."""
    nominal = load_array(array)
    low, high = shaft_fractions(shaft_range)
    try:
        config = validate(
            ExperimentConfig,
            {
                "morph": morph,
                "protocol": protocol,
                "contacts": contacts,
                "seed": seed,
                "beta": beta,
                "taps": taps,
                "eval_contacts": eval_contacts,
                "morph_params": {
                    "expand_mm": expand_mm,
                    "rotate_deg": rotate_deg,
                    "jitter_mm": jitter_mm,
                },
                "world": {"contact_fraction_min": low, "contact_fraction_max": high},
                "radial": radial,
                "head": head,
                "criterion": criterion,
            },
            "flags",
        )
    except ConfigError as exc:
        raise fail(str(exc)) from None
    try:
        calibrator = run_learner(learner, config, nominal)
    except ValueError as exc:
        raise fail(f"--learner: {exc}") from None
    with Progress(
        TextColumn("[bold]calibrating"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("RMS {task.fields[rms]:.1f} mm"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as progress:
        task = progress.add_task("contacts", total=contacts, rms=0.0)

        def on_progress(done: int, total: int, rms: float) -> None:
            progress.update(task, completed=done, rms=rms)

        result = run_experiment(config, nominal, calibrator, on_progress=on_progress)
    summary = write_results(result, out)
    initial, final = summary["rms_mm"]["initial"], summary["rms_mm"]["final"]
    console.print(
        f"RMS map error (mm): all {initial['all']:.1f} → {final['all']:.1f}, "
        f"inner {initial['inner']:.1f} → {final['inner']:.1f}, "
        f"outer {initial['outer']:.1f} → {final['outer']:.1f}  "
        f"({summary['contacts_per_second']:.0f} contacts/s); results in {out}/",
        highlight=False,
    )
    say_orient_error(summary)
    say_radial_error(summary)


def sweep(
    contacts: Annotated[int, typer.Option(min=1, help="Contacts per run.")] = 300,
    seed: Annotated[int, typer.Option(help="Seed of every run.")] = 0,
    array: ArrayOption = DEFAULT_ARRAY_FILE,
    as_json: Annotated[bool, typer.Option("--json", help="JSON instead of Markdown.")] = False,
) -> None:
    """All 4 morph types × 2 protocols offline; prints the table the README shows."""
    truth = load_array(array)
    rows = []
    for protocol in PAPER_PROTOCOLS:
        for morph in MorphType:
            config = ExperimentConfig(morph=morph, protocol=protocol, contacts=contacts, seed=seed)
            result = run_experiment(config, truth)
            rows.append(
                {
                    "morph": int(morph),
                    "protocol": protocol.value,
                    "initial": result.initial_rms,
                    "final": result.final_rms,
                }
            )
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    typer.echo(
        "| morph | protocol | RMS all (mm) initial → final | final/initial | "
        "inner final/initial | outer final/initial |\n|---|---|---|---|---|---|"
    )
    for row in rows:
        i, f = row["initial"], row["final"]
        typer.echo(
            f"| {row['morph']} | {row['protocol']} | {i['all']:.1f} → {f['all']:.1f} | "
            f"{f['all'] / i['all']:.2f} | {f['inner'] / i['inner']:.2f} | "
            f"{f['outer'] / i['outer']:.2f} |"
        )
    typer.echo(f"\n{contacts} contacts per run, seed {seed}, β = 0.5, 8×8 fibres.")
