"""The `bellabot` command line: one typer app whose subcommands grow with the project."""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from bellabot.common import keys
from bellabot.common.config import ConfigError, validate
from bellabot.common.experiment import ExperimentConfig, Protocol, run_experiment
from bellabot.common.geometry import DEFAULT_ARRAY_FILE, WhiskerArray, load_array_spec
from bellabot.common.morph import MorphType
from bellabot.common.results import write_results
from bellabot.common.zenoh_session import (
    DEFAULT_ROUTER_ENDPOINT,
    Mode,
    open_session,
    session_config,
)
from bellabot.services.camera.cli import app as camera_app
from bellabot.services.sim.rig import RigSim, load_sim_config

app = typer.Typer(
    help="bellabot: a whiskered robot rig that calibrates its tactile map online.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
console = Console(stderr=True)
app.add_typer(camera_app, name="camera", help="Camera intrinsics: calibration from chessboards.")


def say_error(message: str) -> None:
    console.print(f"[red]error:[/red] {message}", highlight=False, soft_wrap=True, markup=True)


def fail(message: str) -> typer.Exit:
    """One line on stderr naming what is wrong, and exit code 2 (as for a bad flag)."""
    say_error(message)
    return typer.Exit(code=2)


def load_array(path: Path) -> WhiskerArray:
    try:
        return WhiskerArray.from_spec(load_array_spec(path))
    except ConfigError as exc:
        raise fail(str(exc)) from None


ArrayOption = Annotated[
    Path, typer.Option("--array", help="Whisker array geometry file (TOML or JSON).")
]


@app.command()
def experiment(
    morph: Annotated[
        int, typer.Option(min=1, max=4, help="Morph type 1-4 of the assumed map.")
    ] = 3,
    protocol: Annotated[Protocol, typer.Option(help="Ball placement protocol.")] = Protocol.RANDOM,
    contacts: Annotated[int, typer.Option(min=1, max=1_000_000, help="Contacts (trials).")] = 300,
    seed: Annotated[int, typer.Option(help="Seed for the morph, placements and noise.")] = 0,
    beta: Annotated[float, typer.Option(min=0.0, max=1.999, help="Learning rate β.")] = 0.5,
    taps: Annotated[int, typer.Option(min=1, help="Tapping: contacts per ball position.")] = 15,
    expand_mm: Annotated[float, typer.Option(help="Morph 1/3: radial expansion (mm).")] = 30.0,
    rotate_deg: Annotated[float, typer.Option(help="Morph 2/3: rotation (degrees).")] = 45.0,
    jitter_mm: Annotated[float, typer.Option(help="Morph 4: random base shift (mm).")] = 20.0,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/experiment"),
    array: ArrayOption = DEFAULT_ARRAY_FILE,
) -> None:
    """Run the calibration offline (geometric world model) and write results and figures."""
    truth = load_array(array)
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
                "morph_params": {
                    "expand_mm": expand_mm,
                    "rotate_deg": rotate_deg,
                    "jitter_mm": jitter_mm,
                },
            },
            "flags",
        )
    except ConfigError as exc:
        raise fail(str(exc)) from None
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

        result = run_experiment(config, truth, on_progress=on_progress)
    summary = write_results(result, out)
    initial, final = summary["rms_mm"]["initial"], summary["rms_mm"]["final"]
    console.print(
        f"RMS map error (mm): all {initial['all']:.1f} → {final['all']:.1f}, "
        f"inner {initial['inner']:.1f} → {final['inner']:.1f}, "
        f"outer {initial['outer']:.1f} → {final['outer']:.1f}  "
        f"({summary['contacts_per_second']:.0f} contacts/s); results in {out}/",
        highlight=False,
    )


@app.command()
def sweep(
    contacts: Annotated[int, typer.Option(min=1, help="Contacts per run.")] = 300,
    seed: Annotated[int, typer.Option(help="Seed of every run.")] = 0,
    array: ArrayOption = DEFAULT_ARRAY_FILE,
    as_json: Annotated[bool, typer.Option("--json", help="JSON instead of Markdown.")] = False,
) -> None:
    """All 4 morph types × 2 protocols offline; prints the table the README shows."""
    truth = load_array(array)
    rows = []
    for protocol in Protocol:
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


@app.command()
def sim(
    abb_port: Annotated[int, typer.Option(min=0, max=65535, help="ABB RAPID server port.")] = 5000,
    sensor_port: Annotated[
        int, typer.Option(min=0, max=65535, help="Sensor board, raw TCP port.")
    ] = 5100,
    deap_port: Annotated[
        int, typer.Option(min=0, max=65535, help="DEAP board, raw TCP port.")
    ] = 5101,
    camera_port: Annotated[int, typer.Option(min=0, max=65535, help="MJPEG camera port.")] = 8554,
    protocol: Annotated[Protocol, typer.Option(help="Ball placement protocol.")] = Protocol.RANDOM,
    taps: Annotated[int, typer.Option(min=1, help="Tapping: cycles per ball position.")] = 15,
    seed: Annotated[int, typer.Option(help="Seed of the world, placements and noise.")] = 0,
    rig: Annotated[str, typer.Option(help="Rig name (zenoh key namespace).")] = "sim",
    connect: Annotated[
        list[str] | None, typer.Option(help="Zenoh endpoint to connect to (repeatable).")
    ] = None,
    listen: Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to listen on.")] = None,
    mode: Annotated[Mode, typer.Option(help="Zenoh session mode.")] = Mode.PEER,
    config: Annotated[Path | None, typer.Option(help="Sim config file (TOML/JSON).")] = None,
    array: ArrayOption = DEFAULT_ARRAY_FILE,
) -> None:
    """Run the emulated rig: both serial boards, the ABB server and the camera, at 500 Hz."""
    truth = load_array(array)
    try:
        keys.check_rig(rig)
        settings = load_sim_config(
            config,
            {
                "abb_port": abb_port,
                "sensor_port": sensor_port,
                "deap_port": deap_port,
                "camera_port": camera_port,
                "protocol": protocol,
                "taps": taps,
                "seed": seed,
                "rig": rig,
            },
        )
    except (ConfigError, ValueError) as exc:
        raise fail(str(exc)) from None
    zenoh_config = session_config(
        mode, connect if connect is not None else [DEFAULT_ROUTER_ENDPOINT], listen or []
    )
    with open_session(zenoh_config) as session:
        rig_sim = RigSim(settings, truth, session)
        try:
            endpoints = rig_sim.start()
        except OSError as exc:
            rig_sim.close()
            raise fail(f"cannot serve: {exc}") from None
        for line in endpoints.lines():
            typer.echo(line)
        typer.echo(f"truth     zenoh {keys.sim_contact_truth(rig)}", nl=True)
        sys.stdout.flush()
        stop = threading.Event()
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop.set())
        stop.wait()
        rig_sim.close()


def main() -> None:
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        code = app(standalone_mode=False)
    except typer.Abort:
        sys.exit(130)
    except Exception as exc:
        # Usage errors (bad flag, bad value) from typer's click layer: one line, exit 2.
        if not hasattr(exc, "format_message"):
            raise
        command = getattr(getattr(exc, "ctx", None), "command_path", "bellabot")
        say_error(f"{command}: {exc.format_message()}")
        sys.exit(2)
    sys.exit(code if isinstance(code, int) else 0)
