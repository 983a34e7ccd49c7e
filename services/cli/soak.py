"""`bellabot soak`: the emulated rig for N trials, measured per process (services/launch/soak)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer
import zenoh

from bellabot.common.offline.experiment import TrainingProtocol
from bellabot.common.runtime.session import free_port
from bellabot.common.soak import MB, Sample
from bellabot.services.cli.common import (
    checked_learner,
    console,
    detail_progress,
    fail,
    made_folder,
)
from bellabot.services.launch.demo import DemoOptions, emulator_ports
from bellabot.services.launch.soak import FIGURE_FILE, REPORT_FILE, SoakOptions, run_soak


def soak(
    trials: Annotated[int, typer.Option(min=1, max=1_000_000, help="Trials to run.")] = 2000,
    out: Annotated[Path, typer.Option(help="Output folder (the run's files and the report).")] = (
        Path("runs/soak")
    ),
    every: Annotated[
        int, typer.Option(min=1, max=1_000_000, help="Sample every this many trials.")
    ] = 100,
    warmup: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="Trials of each process's life left out of the growth fit (default: a tenth of "
            "--trials, at least --every).",
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the morph, world and placements.")] = 0,
    learner: Annotated[str, typer.Option(help="Learner the learner service runs.")] = "paper",
    protocol: Annotated[
        TrainingProtocol, typer.Option(help="Ball placement protocol.")
    ] = TrainingProtocol.RANDOM,
    port: Annotated[int, typer.Option(min=0, max=65535, help="Router port (0 = any free).")] = 0,
) -> None:
    """Run the emulated rig (the demo's) for N trials and report, per process, RSS, open files,
    threads and log bytes every K trials, the run's files and the trial rate (soak.json,
    soak.png); exit 1 if a target did not hold."""
    checked_learner(learner)
    made_folder("--out", out)
    logging.getLogger("bellabot.supervisor").setLevel(logging.WARNING)
    ports = emulator_ports()
    rig = DemoOptions(
        contacts=trials,
        protocol=protocol,
        seed=seed,
        learner=learner,
        eval_contacts=0,
        out=out,
        router_port=port or free_port(),
    )
    options = SoakOptions(rig=rig, trials=trials, every=every, warmup_trials=warmup)
    with detail_progress() as progress:
        task = progress.add_task("soak", total=trials, detail="")

        def on_progress(done: int, total: int, sample: Sample) -> None:
            largest = max((p.rss_bytes or 0, name) for name, p in sample.processes.items())
            down = [name for name, p in sample.processes.items() if p.pid is None]
            detail = f"largest RSS {largest[1]} {largest[0] / MB:.0f} MB"
            if down:
                detail += f"; down: {', '.join(down)}"
            progress.update(task, completed=done, detail=detail)

        try:
            report = run_soak(options, ports, on_progress)
        except (RuntimeError, zenoh.ZError) as exc:
            reason = str(exc).split(" at ")[0]
            raise fail(f"soak: {reason} (logs in {out}/logs/)") from None
    unjudged = [v for v in report["verdicts"] if v["held"] is None]
    if unjudged:
        targets = ", ".join(sorted({v["target"] for v in unjudged}))
        console.print(
            f"{targets} ({len(unjudged)} of {len(report['verdicts'])} verdicts) "
            f"{unjudged[0]['detail']}",
            highlight=False,
        )
    for name, restarted in report["restarts"].items():
        console.print(
            f"{name} exited {restarted['exits']} times; new lives from trials "
            f"{restarted['new_life_at_trials']}",
            highlight=False,
        )
    rate = report["trial_rate_per_min"]["overall"] or 0.0
    console.print(
        f"{report['trials']} trials, {len(report['samples'])} samples, {rate:.1f} trials/min; "
        f"report in {out / REPORT_FILE} and {out / FIGURE_FILE}",
        highlight=False,
    )
    if not report["held"]:
        for failure in report["failed"]:
            console.print(f"[red]not held:[/red] {failure}", highlight=False)
        raise typer.Exit(1)
    console.print("every target held", highlight=False)
