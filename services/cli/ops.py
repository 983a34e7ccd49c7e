"""Operating the rig: `bellabot router`, `bellabot up`, `bellabot ctl ...` and `bellabot demo`."""

from __future__ import annotations

import logging
import os
import signal
import threading
from pathlib import Path
from typing import Annotated

import typer
import zenoh

from bellabot.common.config import ConfigError
from bellabot.common.offline.experiment import TrainingProtocol
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.runtime.session import (
    DEFAULT_ROUTER_ENDPOINT,
    Mode,
    ZenohSettings,
    free_port,
    session_config,
)
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE
from bellabot.common.science.morph import MorphType
from bellabot.common.wire.codec import DecodeError, decode, encode
from bellabot.common.wire.commands import tool_stamper
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import (
    MAX_WHISKERS,
    Command,
    CtlReplyMsg,
    DeapCtlCommand,
    DeapCtlMsg,
    LearnerCommand,
    LearnerCtlMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
)
from bellabot.services.cli.common import (
    ArrayOption,
    ListenOption,
    RigOption,
    ZenohConfigOption,
    ZenohFlags,
    checked_endpoints,
    checked_learner,
    checked_rig,
    console,
    detail_progress,
    fail,
    made_folder,
    unreachable,
    with_zenoh_flags,
)
from bellabot.services.launch import runner
from bellabot.services.launch.demo import DemoOptions, emulator_ports, run_demo
from bellabot.services.launch.deployment import host_specs, load_rig_file
from bellabot.services.launch.supervisor import Supervisor

ctl_app = typer.Typer(
    help="Operator control of a run (from the rig's operator PC).", no_args_is_help=True
)
learner_ctl_app = typer.Typer(
    help="Learner weights: save, load, reset, status.", no_args_is_help=True
)
ctl_app.add_typer(learner_ctl_app, name="learner")
deap_ctl_app = typer.Typer(
    help="The HV gate of the DEAP board: re-arm after a fault, or ask why it is closed.",
    no_args_is_help=True,
)
ctl_app.add_typer(deap_ctl_app, name="deap")


def router(
    listen: ListenOption = None,
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="Other routers to join (repeatable).")
    ] = None,
    rig: RigOption = "sim",
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Run a zenoh router (a Python session in router mode)."""
    settings = ZenohSettings(
        Mode.ROUTER,
        connect=tuple(connect or ()),
        listen=tuple(listen or (DEFAULT_ROUTER_ENDPOINT,)),
        config_file=zenoh_config,
    )

    def body(runtime: ServiceRuntime) -> None:
        runtime.log.info("router listening on %s", list(settings.listen))
        runtime.run(tick_period_s=1.0)

    raise typer.Exit(runner.serve("router", checked_rig(rig), settings, body))


def up(
    rig_file: Annotated[Path, typer.Option("--rig-file", exists=True, dir_okay=False)],
    host: Annotated[str, typer.Option("--host", help="Which host of the rig file this is.")],
    log_dir: Annotated[Path, typer.Option(help="Where each child's log goes.")] = Path("runs/up"),
) -> None:
    """Start this host's share of the rig (and its router) and supervise it until Ctrl-C."""
    try:
        rig = load_rig_file(rig_file)
        specs = host_specs(rig, host, log_dir / "config")
    except ConfigError as exc:
        raise fail(str(exc)) from None
    except KeyError:
        raise fail(f"--host: no host {host!r} in {rig_file}") from None
    runner.configure_logging("up")
    os.environ[runner.HOST_ENV] = host  # the children's name on the rig network
    supervisor = Supervisor(specs, log_dir)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    supervisor.start()
    console.print(
        f"{host}: {', '.join(s.name for s in specs)} running; logs in {log_dir}/ (Ctrl-C stops)",
        highlight=False,
    )
    stop.wait()
    supervisor.stop()


def _ctl_session(network: ZenohFlags) -> zenoh.Session:
    settings = network.settings()
    try:
        return zenoh.open(session_config(settings))
    except zenoh.ZError as exc:
        raise unreachable(settings, exc) from None


def _ask(key: str, request: Command, network: ZenohFlags, timeout_s: float = 5.0) -> None:
    with _ctl_session(network) as session:
        payload = encode(tool_stamper("ctl").stamp(request))
        for reply in session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                answer = decode(bytes(reply.ok.payload), CtlReplyMsg)
            except DecodeError as exc:
                raise fail(f"bad reply on {key}: {exc}") from None
            typer.echo(answer.message)
            raise typer.Exit(0 if answer.ok else 1)
    raise fail(f"no answer on {key} within {timeout_s:.0f} s (is the service running?)")


def _orchestrator(
    command: OrchestratorCommand, rig: str, network: ZenohFlags, **fields: object
) -> None:
    message = OrchestratorCtlMsg(command=command, **fields)
    key = RigKeys(checked_rig(rig)).orchestrator_ctl
    _ask(key, message, network)


@ctl_app.command()
@with_zenoh_flags
def start(
    contacts: Annotated[int, typer.Option(min=1, help="Contacts to make.")] = 100,
    protocol: Annotated[
        TrainingProtocol,
        typer.Option(
            help="Ball placement protocol; active: each training trial waits for the ball at "
            "the touch its learner asks for."
        ),
    ] = TrainingProtocol.RANDOM,
    taps: Annotated[
        int, typer.Option(min=1, max=10_000, help="Tapping: contacts per ball position.")
    ] = 15,
    eval_contacts: Annotated[
        int,
        typer.Option(
            min=0,
            max=100_000,
            help="Frozen trials (learning off) before the training and as many after (0: none).",
        ),
    ] = 0,
    rig: RigOption = "sim",
    *,
    network: ZenohFlags,
) -> None:
    """Start a run of N contacts, its balls placed per its protocol (`ctl status` says where)."""
    _orchestrator(
        OrchestratorCommand.START,
        rig,
        network,
        contacts=contacts,
        protocol=protocol.value,
        taps=taps,
        eval_contacts=eval_contacts,
    )


def _simple(command: OrchestratorCommand, doc: str) -> None:
    def action(rig: RigOption = "sim", *, network: ZenohFlags) -> None:
        _orchestrator(command, rig, network)

    action.__doc__ = doc
    ctl_app.command(command.value.replace("_", "-"))(with_zenoh_flags(action))


_simple(OrchestratorCommand.PAUSE, "Pause between phases.")
_simple(OrchestratorCommand.RESUME, "Resume a paused run.")
_simple(OrchestratorCommand.STOP, "Stop the run (the arm stays still, HV goes off).")
_simple(OrchestratorCommand.BALL_PLACED, "Confirm the ball is placed for the next cycle.")
_simple(
    OrchestratorCommand.CALIBRATE_RADIAL,
    "Run the radial calibration routine: the rod at known radii of every whisker (`ctl status` "
    "says where; `ctl ball-placed` when it stands); the whiskers service fits its constants.",
)
_simple(OrchestratorCommand.STATUS, "Show the orchestrator's phase.")


def _deap(command: DeapCtlCommand, doc: str) -> None:
    def action(rig: RigOption = "sim", *, network: ZenohFlags) -> None:
        key = RigKeys(checked_rig(rig)).deap_ctl
        _ask(key, DeapCtlMsg(command=command), network)

    action.__doc__ = doc
    deap_ctl_app.command(command.value)(with_zenoh_flags(action))


_deap(
    DeapCtlCommand.ARM,
    "Re-arm HV after a fault (only while the controller's lease is fresh, the whisker stream "
    "live and the board link healthy; HV then follows the running trial).",
)
_deap(DeapCtlCommand.STATUS, "Say whether HV is on, and if not, why the gate is closed.")


@learner_ctl_app.command("do")
@with_zenoh_flags
def learner_do(
    command: Annotated[
        LearnerCommand, typer.Argument(help="save, load, reset, status or replaced.")
    ],
    path: Annotated[
        str,
        typer.Option(
            "--path",
            "--name",
            help="save/load: the name of a saved state in the learner's state folder, not a "
            "path (default: its checkpoint's name).",
        ),
    ] = "",
    whisker: Annotated[
        int | None,
        typer.Option(min=1, max=MAX_WHISKERS, help="replaced: the whisker (1-based) swapped."),
    ] = None,
    rig: RigOption = "sim",
    *,
    network: ZenohFlags,
) -> None:
    """Ask the learner to save or load its weights by name (files of its state folder only),
    reset or report them, or tell it a whisker was replaced."""
    if command is LearnerCommand.REPLACED and whisker is None:
        raise fail("--whisker: say which whisker was replaced")
    key = RigKeys(checked_rig(rig)).learner_ctl
    request = LearnerCtlMsg(command=command, path=path, whisker=whisker)
    _ask(key, request, network)


def say_orient_error(summary: dict) -> None:
    """The frozen contacts' orient error, one line (nothing when there were none)."""
    orient = summary.get("orient_error_mm")
    if not orient:
        return
    before, after = orient["before"]["median"], orient["after"]["median"]
    if before is None or after is None:
        console.print("orient error: the camera saw none of the frozen contacts", highlight=False)
        return
    console.print(
        f"orient error |e| (mm, {orient['n']} frozen contacts): median {before:.1f} → "
        f"{after:.1f}, RMS {orient['before']['rms']:.1f} → {orient['after']['rms']:.1f}",
        highlight=False,
    )


def demo(
    contacts: Annotated[int, typer.Option(min=1, max=100_000, help="Contacts to make.")] = 100,
    morph: Annotated[int, typer.Option(min=1, max=4, help="Morph type of the assumed map.")] = 3,
    protocol: Annotated[
        TrainingProtocol,
        typer.Option(
            help="Ball placement protocol; active: each training trial waits for the ball at "
            "the touch its learner asks for."
        ),
    ] = TrainingProtocol.RANDOM,
    seed: Annotated[int, typer.Option(help="Seed of the morph, world and placements.")] = 0,
    learner: Annotated[str, typer.Option(help="Learner the learner service runs.")] = "paper",
    beta: Annotated[float, typer.Option(min=0, max=1.999, help="Learning rate β.")] = 0.5,
    eval_contacts: Annotated[
        int,
        typer.Option(
            min=0,
            max=10_000,
            help="Frozen trials (learning off) before the training and as many after: the "
            "orient error a lab can measure (0: none).",
        ),
    ] = 20,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/demo"),
    port: Annotated[int, typer.Option(min=0, max=65535, help="Router port (0 = any free).")] = 7447,
    listen: Annotated[
        list[str] | None,
        typer.Option(
            "--listen", help="Another endpoint for the router (repeatable), e.g. tcp/10.0.0.5:7447."
        ),
    ] = None,
    array: ArrayOption = DEFAULT_ARRAY_FILE,
    radial: Annotated[
        bool,
        typer.Option(
            help="The map writes its Gaussian at each contact's estimated radius along the "
            "shaft (the whiskers service's radial estimate) instead of the tip."
        ),
    ] = False,
    calibrate_radial: Annotated[
        bool,
        typer.Option(
            help="Before the training, run the radial calibration routine (`ctl "
            "calibrate-radial`: a rod at known radii of every whisker), which fits the whiskers "
            "service's constants; implies --radial."
        ),
    ] = False,
) -> None:
    """The whole rig emulated on this machine: router, sim and seven services, closed loop."""
    checked_endpoints("--listen", listen)
    checked_learner(learner)
    made_folder("--out", out)
    logging.getLogger("bellabot.supervisor").setLevel(logging.WARNING)
    ports = emulator_ports()
    options = DemoOptions(
        contacts=contacts,
        morph=MorphType(morph),
        protocol=protocol,
        seed=seed,
        learner=learner,
        beta=beta,
        eval_contacts=eval_contacts,
        out=out,
        router_port=port or free_port(),
        router_listen=tuple(listen or ()),
        array=array,
        radial=radial or calibrate_radial,
        calibrate_radial=calibrate_radial,
    )
    with detail_progress() as progress:
        task = progress.add_task("closed loop", total=contacts, detail="")
        routine = None

        def on_progress(done: int, total: int, error: float, rms: float) -> None:
            detail = f"orient error {error:5.1f} mm  map RMS {rms:5.1f} mm"
            progress.update(task, completed=done, detail=detail)

        def on_press(done: int, total: int) -> None:
            nonlocal routine
            if routine is None:
                routine = progress.add_task("radial routine", total=total, detail="presses")
            progress.update(routine, completed=done, total=total)

        def on_ready(endpoint: str) -> None:
            progress.console.print(
                f"rig up; zenoh router at {endpoint} (join with --connect {endpoint}); "
                f"logs in {out}/logs/",
                highlight=False,
            )

        try:
            summary = run_demo(options, ports, on_progress, on_ready, on_press)
        except (RuntimeError, zenoh.ZError) as exc:
            reason = str(exc).split(" at ")[0]
            raise fail(f"demo: {reason} (logs in {out}/logs/)") from None
    initial, final = summary["rms_mm"]["initial"], summary["rms_mm"]["final"]
    console.print(
        f"RMS map error (mm): all {initial['all']:.1f} → {final['all']:.1f}, "
        f"inner {initial['inner']:.1f} → {final['inner']:.1f}, "
        f"outer {initial['outer']:.1f} → {final['outer']:.1f}; "
        f"{summary['seconds_per_cycle'] or 0:.2f} s per cycle; results in {out}/",
        highlight=False,
    )
    say_orient_error(summary)
