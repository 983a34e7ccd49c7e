"""`bellabot run SERVICE` (one service process) and `bellabot sim` (the emulated rig)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import BaseModel

from bellabot.common.config import ConfigError
from bellabot.common.offline.experiment import TrainingProtocol
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.runtime.session import Mode
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE
from bellabot.services.camera import service as camera_service
from bellabot.services.cli.common import (
    ArrayOption,
    ConnectOption,
    ListenOption,
    ModeOption,
    RigOption,
    ZenohConfigOption,
    checked_rig,
    fail,
    load_array,
    zenoh_settings,
)
from bellabot.services.deap import service as deap_service
from bellabot.services.launch import runner
from bellabot.services.learner import service as learner_service
from bellabot.services.map import service as map_service
from bellabot.services.neck import service as neck_service
from bellabot.services.orchestrator import service as orchestrator_service
from bellabot.services.sim.rig import RigSim, SimConfig
from bellabot.services.whiskers import service as whiskers_service

run_app = typer.Typer(help="Run one service of the rig as its own process.", no_args_is_help=True)

ConfigOption = Annotated[
    Path | None,
    typer.Option("--config", exists=True, dir_okay=False, help="Service config file (TOML/JSON)."),
]


def start(
    name: str,
    model: type[BaseModel],
    config: Path | None,
    overrides: dict[str, Any],
    zenoh: tuple[Mode, list[str] | None, list[str] | None, Path | None],
    body: Callable[[ServiceRuntime, Any], None],
) -> None:
    """Validate the config (one-line error naming the field), then serve until SIGINT/SIGTERM."""
    try:
        settings = runner.load_service_config(model, config, overrides)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    rig = checked_rig(settings.rig)
    code = runner.serve(name, rig, zenoh_settings(*zenoh), lambda runtime: body(runtime, settings))
    raise typer.Exit(code)


@run_app.command()
def whiskers(
    config: ConfigOption = None,
    url: Annotated[str | None, typer.Option(help="Sensor board pyserial URL.")] = None,
    rig: RigOption | None = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    mode: ModeOption = Mode.CLIENT,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Sensor-board stream and contact detection."""
    start(
        "whiskers",
        whiskers_service.WhiskersConfig,
        config,
        {"url": url, "rig": rig},
        (mode, connect, listen, zenoh_config),
        whiskers_service.run,
    )


@run_app.command()
def deap(
    config: ConfigOption = None,
    url: Annotated[str | None, typer.Option(help="DEAP board pyserial URL.")] = None,
    vmax_v: Annotated[
        float | None, typer.Option(min=0, max=4000, help="Safety: highest voltage (V).")
    ] = None,
    rig: RigOption | None = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    mode: ModeOption = Mode.CLIENT,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Whisking pattern → DEAP voltage setpoints, within limits."""
    start(
        "deap",
        deap_service.DeapConfig,
        config,
        {"url": url, "vmax_v": vmax_v, "rig": rig},
        (mode, connect, listen, zenoh_config),
        deap_service.run,
    )


@run_app.command()
def neck(
    config: ConfigOption = None,
    host: Annotated[str | None, typer.Option(help="ABB controller address.")] = None,
    port: Annotated[int | None, typer.Option(min=1, max=65535, help="RAPID server port.")] = None,
    logger_port: Annotated[
        int | None, typer.Option(min=1, max=65535, help="RAPID logger port.")
    ] = None,
    rig: RigOption | None = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    mode: ModeOption = Mode.CLIENT,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """ABB IRB120 moves, pose state, workspace limits."""
    start(
        "neck",
        neck_service.NeckConfig,
        config,
        {"host": host, "port": port, "logger_port": logger_port, "rig": rig},
        (mode, connect, listen, zenoh_config),
        neck_service.run,
    )


@run_app.command()
def camera(
    config: ConfigOption = None,
    source: Annotated[str | None, typer.Option(help="VideoCapture index or URL.")] = None,
    intrinsics: Annotated[Path | None, typer.Option(help="Intrinsics file.")] = None,
    rig: RigOption | None = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    mode: ModeOption = Mode.CLIENT,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Capture after the orient, ball detection, orient error in mm."""
    start(
        "camera",
        camera_service.CameraConfig,
        config,
        {"source": source, "intrinsics": intrinsics, "rig": rig},
        (mode, connect, listen, zenoh_config),
        camera_service.run,
    )


@run_app.command("map")
def map_(
    config: ConfigOption = None,
    morph: Annotated[int | None, typer.Option(min=1, max=4, help="Morph the assumed map.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of a random morph.")] = None,
    array: Annotated[Path | None, typer.Option(help="Whisker array file.")] = None,
    rig: RigOption | None = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    mode: ModeOption = Mode.CLIENT,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Contact → map estimate; serves the map's belief (map/belief)."""
    start(
        "map",
        map_service.MapConfig,
        config,
        {"morph": morph, "seed": seed, "array": array, "rig": rig},
        (mode, connect, listen, zenoh_config),
        map_service.run,
    )


@run_app.command()
def learner(
    config: ConfigOption = None,
    learner_name: Annotated[str | None, typer.Option("--learner", help="Learner to run.")] = None,
    beta: Annotated[float | None, typer.Option(min=0, max=1.999, help="Learning rate β.")] = None,
    state_file: Annotated[Path | None, typer.Option(help="Checkpoint file of the weights.")] = None,
    rig: RigOption | None = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    mode: ModeOption = Mode.CLIENT,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Adaptive filter: bias per estimate, learning per orient error, persistence."""
    start(
        "learner",
        learner_service.LearnerConfig,
        config,
        {"learner": learner_name, "beta": beta, "state_file": state_file, "rig": rig},
        (mode, connect, listen, zenoh_config),
        learner_service.run,
    )


@run_app.command()
def orchestrator(
    config: ConfigOption = None,
    ball: Annotated[
        str | None, typer.Option(help="auto (the sim places the ball) or confirm (a person does).")
    ] = None,
    rig: RigOption | None = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    mode: ModeOption = Mode.CLIENT,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Explore → Recoil → Orient → Reset, trials and their records."""
    start(
        "orchestrator",
        orchestrator_service.OrchestratorConfig,
        config,
        {"ball": ball, "rig": rig},
        (mode, connect, listen, zenoh_config),
        orchestrator_service.run,
    )


def sim(
    abb_port: Annotated[int | None, typer.Option(min=0, max=65535, help="ABB RAPID port.")] = None,
    abb_logger_port: Annotated[
        int | None, typer.Option(min=0, max=65535, help="ABB logger port.")
    ] = None,
    sensor_port: Annotated[
        int | None, typer.Option(min=0, max=65535, help="Sensor board, raw TCP port.")
    ] = None,
    deap_port: Annotated[
        int | None, typer.Option(min=0, max=65535, help="DEAP board, raw TCP port.")
    ] = None,
    camera_port: Annotated[
        int | None, typer.Option(min=0, max=65535, help="MJPEG camera port.")
    ] = None,
    protocol: Annotated[
        TrainingProtocol | None,
        typer.Option(help="Ball placement protocol until the orchestrator announces its run's."),
    ] = None,
    taps: Annotated[int | None, typer.Option(min=1, help="Tapping: cycles per position.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the world and placements.")] = None,
    config: ConfigOption = None,
    array: ArrayOption = DEFAULT_ARRAY_FILE,
    rig: RigOption | None = None,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    mode: ModeOption = Mode.CLIENT,
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Run the emulated rig: both serial boards, the ABB server and the camera, at 500 Hz."""
    truth = load_array(array)
    overrides = {
        "abb_port": abb_port,
        "abb_logger_port": abb_logger_port,
        "sensor_port": sensor_port,
        "deap_port": deap_port,
        "camera_port": camera_port,
        "protocol": protocol,
        "taps": taps,
        "seed": seed,
        "rig": rig,
    }
    try:
        settings = runner.load_service_config(SimConfig, config, overrides)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    checked_rig(settings.rig)
    zenoh = zenoh_settings(mode, connect, listen, zenoh_config)
    runner.configure_logging("sim")
    rig_sim = RigSim(settings, truth)
    try:
        endpoints = rig_sim.start()
    except OSError as exc:
        rig_sim.close()
        raise fail(f"cannot serve: {exc}") from None
    for line in endpoints.lines():
        typer.echo(line)
    sys.stdout.flush()

    def body(runtime: ServiceRuntime) -> None:
        rig_sim.attach(runtime)
        typer.echo(f"truth     zenoh {runtime.keys.sim_contact_truth}")
        sys.stdout.flush()
        runtime.run(tick_period_s=1.0)

    try:
        code = runner.serve("sim", settings.rig, zenoh, body)
    finally:
        rig_sim.close()
    raise typer.Exit(code)
