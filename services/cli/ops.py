"""Operating the rig: `bellabot router`, `bellabot up`, `bellabot ctl ...` and `bellabot demo`."""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
import zenoh
from rich.console import Console

from bellabot.common.config import ConfigError
from bellabot.common.heads.drawn import HeadKind
from bellabot.common.offline.experiment import TrainingProtocol
from bellabot.common.runtime.service import ServiceRuntime, declare_publisher
from bellabot.common.runtime.session import (
    DEFAULT_ROUTER_ENDPOINT,
    Mode,
    ZenohSettings,
    free_port,
    session_config,
)
from bellabot.common.runtime.signals import set_on_signals
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE
from bellabot.common.science.morph import MorphType
from bellabot.common.wire import topics
from bellabot.common.wire.codec import DecodeError, encode
from bellabot.common.wire.commands import tool_stamper
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import (
    MAX_WHISKERS,
    Command,
    DeapCtlCommand,
    DeapStateMsg,
    EstopMsg,
    LearnerCommand,
    LearnerCtlMsg,
    NeckCtlCommand,
    NeckPoseMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
)
from bellabot.common.wire.topics import Topic
from bellabot.services.cli.common import (
    ArrayOption,
    HeadOption,
    ListenOption,
    RigOption,
    ZenohConfigOption,
    ZenohFlags,
    checked_endpoints,
    checked_learner,
    checked_rig,
    checked_zenoh,
    console,
    detail_progress,
    fail,
    made_folder,
    rig_keys,
    shaft_world,
    unreachable,
    with_zenoh_flags,
)
from bellabot.services.launch import runner
from bellabot.services.launch.demo import DemoOptions, demo_world, emulator_ports, run_demo
from bellabot.services.launch.deployment import (
    host_specs,
    load_rig_file,
    services_without_identity,
)
from bellabot.services.launch.supervisor import Supervisor

# A run's ball placement protocol (`ctl start`, `demo`).
ProtocolOption = Annotated[
    TrainingProtocol,
    typer.Option(
        help="Ball placement protocol; active: each training trial waits for the ball at "
        "the touch its learner asks for."
    ),
]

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
neck_ctl_app = typer.Typer(
    help="The neck: acknowledge a fault latched after a lost controller link, or ask its state.",
    no_args_is_help=True,
)
ctl_app.add_typer(neck_ctl_app, name="neck")
# How long `ctl estop` waits for the deap and the neck to say they latched (s), and how often
# it sends an engage again meanwhile (an engage is acted on however often it comes).
ESTOP_CONFIRM_S = 3.0
ESTOP_RESEND_S = 0.2


def router(
    listen: ListenOption = None,
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="Other routers to join (repeatable).")
    ] = None,
    rig: RigOption = "sim",
    zenoh_config: ZenohConfigOption = None,
) -> None:
    """Run a zenoh router (a Python session in router mode)."""
    settings = checked_zenoh(
        ZenohSettings(
            Mode.ROUTER,
            connect=tuple(connect or ()),
            listen=tuple(listen or (DEFAULT_ROUTER_ENDPOINT,)),
            config_file=zenoh_config,
        )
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
    without_identity = services_without_identity(rig, host)
    if without_identity:
        logging.getLogger("bellabot.up").warning(
            "up: %s use the host's zenoh config %s: no <service>@<host> config beside it "
            "(certificates from before identities per service; re-run `bellabot certs`)",
            ", ".join(without_identity),
            rig.host(host).zenoh_config,
        )
    os.environ[runner.HOST_ENV] = host  # the children's name on the rig network
    supervisor = Supervisor(specs, log_dir)
    stop = threading.Event()
    set_on_signals(stop)
    supervisor.start()
    console.print(
        f"{host}: {', '.join(s.name for s in specs)} running; logs in {log_dir}/ (Ctrl-C stops)",
        highlight=False,
    )
    spec = rig.host(host)
    watcher = None
    if "orchestrator" in spec.services:
        settings = ZenohSettings(
            Mode.CLIENT,
            connect=tuple(spec.connect or rig.router_endpoints),
            config_file=spec.zenoh_config,
        )
        watcher = watch_run(settings, rig.rig, stop)
    stop.wait()
    if watcher is not None:
        watcher.join(timeout=5.0)
    supervisor.stop()


def _ctl_session(network: ZenohFlags) -> zenoh.Session:
    settings = network.settings()
    try:
        return zenoh.open(session_config(settings))
    except zenoh.ZError as exc:
        raise unreachable(settings, exc) from None


def _ask(
    topic: Topic, rig: str, request: Command, network: ZenohFlags, timeout_s: float = 5.0
) -> None:
    key = topic.key(checked_rig(rig))
    with _ctl_session(network) as session:
        payload = encode(tool_stamper("ctl").stamp(request))
        for reply in session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                answer = topic.decode_reply(bytes(reply.ok.payload))
            except DecodeError as exc:
                raise fail(f"bad reply on {key}: {exc}") from None
            typer.echo(answer.message)
            raise typer.Exit(0 if answer.ok else 1)
    raise fail(f"no answer on {key} within {timeout_s:.0f} s (is the service running?)")


def _orchestrator(
    command: OrchestratorCommand, rig: str, network: ZenohFlags, **fields: object
) -> None:
    _ask(topics.ORCHESTRATOR_CTL, rig, OrchestratorCtlMsg(command=command, **fields), network)


@ctl_app.command()
@with_zenoh_flags
def start(
    contacts: Annotated[int, typer.Option(min=1, help="Contacts to make.")] = 100,
    protocol: ProtocolOption = TrainingProtocol.RANDOM,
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
    OrchestratorCommand.BALL_UNREACHABLE,
    "Say the asked ball cannot stand where its whisker meets it before a neighbour: the learner "
    "names another touch (`ctl status` says which).",
)
_simple(
    OrchestratorCommand.CALIBRATE_RADIAL,
    "Run the radial calibration routine: the rod at known radii of every whisker (`ctl status` "
    "says where; `ctl ball-placed` when it stands); the whiskers service fits its constants.",
)
_simple(OrchestratorCommand.STATUS, "Show the orchestrator's phase.")


def _device_ctl(app: typer.Typer, topic: Topic, command: StrEnum, doc: str) -> None:
    """`bellabot ctl <device> <command>`: one query to the device service's control queryable
    (the request is the topic's model)."""

    def action(rig: RigOption = "sim", *, network: ZenohFlags) -> None:
        _ask(topic, rig, topic.message_model(command=command), network)

    action.__doc__ = doc
    app.command(command.value)(with_zenoh_flags(action))


_device_ctl(
    deap_ctl_app,
    topics.DEAP_CTL,
    DeapCtlCommand.ARM,
    "Re-arm HV after a fault (only while the controller's lease is fresh, the whisker stream "
    "live and the board link healthy; HV then follows the running trial).",
)
_device_ctl(
    deap_ctl_app,
    topics.DEAP_CTL,
    DeapCtlCommand.STATUS,
    "Say whether HV is on, and if not, why the gate is closed.",
)
_device_ctl(
    neck_ctl_app,
    topics.NECK_CTL,
    NeckCtlCommand.ACK,
    "Acknowledge the neck's fault after a lost controller link (taken only while the "
    "controller answers); a run's start does it too.",
)
_device_ctl(
    neck_ctl_app,
    topics.NECK_CTL,
    NeckCtlCommand.STATUS,
    "Say whether the neck would move, and if not, why.",
)


def _latched(message: DeapStateMsg | NeckPoseMsg, engage: bool) -> bool:
    """The service's state says the latch is as asked (and, engaged, the deap's HV is off)."""
    if isinstance(message, DeapStateMsg):
        return message.estop == engage and (not engage or not message.hv_enabled)
    return message.estop == engage


@ctl_app.command()
@with_zenoh_flags
def estop(
    release: Annotated[
        bool, typer.Option("--release", help="Release the latch (HV then needs an arm).")
    ] = False,
    rig: RigOption = "sim",
    *,
    network: ZenohFlags,
) -> None:
    """Emergency stop: HV off and the arm stopped, latched until --release.

    Straight to the deap and the neck services, not through the orchestrator; the run pauses.
    A second layer behind the rig's hardware E-stop chain, never instead of it."""
    keys = rig_keys(rig)
    stamper = tool_stamper("ctl")
    confirmed: dict[str, float] = {}
    started = time.monotonic()
    watched = {"deap": topics.DEAP_STATE, "neck": topics.NECK_POSE}

    def watcher(service: str, topic: Topic) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                message = topic.decode(bytes(sample.payload))
            except DecodeError:
                return
            if service not in confirmed and _latched(message, not release):
                confirmed[service] = time.monotonic() - started

        return on_sample

    with _ctl_session(network) as session:
        subscribers = [
            session.declare_subscriber(topic.key(keys.rig), watcher(service, topic))
            for service, topic in watched.items()
        ]
        publisher = declare_publisher(session, topics.ESTOP, keys.estop)
        publisher.put(encode(stamper.stamp(EstopMsg(engage=not release))))
        sent_at = time.monotonic()
        deadline = started + ESTOP_CONFIRM_S
        while len(confirmed) < len(watched) and time.monotonic() < deadline:
            if not release and time.monotonic() - sent_at >= ESTOP_RESEND_S:
                publisher.put(encode(stamper.stamp(EstopMsg(engage=True))))
                sent_at = time.monotonic()
            time.sleep(0.01)
        for subscriber in subscribers:
            subscriber.undeclare()
        publisher.undeclare()
    what = "released" if release else "latched (HV off, the arm stopped)"
    for service in watched:
        if service in confirmed:
            typer.echo(f"{service}: estop {what}, confirmed in {confirmed[service]:.2f} s")
        else:
            typer.echo(f"{service}: did not confirm within {ESTOP_CONFIRM_S:g} s")
    if len(confirmed) < len(watched):
        advice = (
            "check the services with `bellabot list`"
            if release
            else "use the hardware E-stop; the latch holds in whoever received it"
        )
        typer.echo(f"estop not confirmed by every service: {advice}")
        raise typer.Exit(1)
    if release:
        typer.echo("HV needs an arm (the next whisking phase); `bellabot ctl resume` goes on")
    else:
        typer.echo("the run is paused; `bellabot ctl estop --release` to release the latch")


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
            "path (default: its checkpoint).",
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
    request = LearnerCtlMsg(command=command, path=path, whisker=whisker)
    _ask(topics.LEARNER_CTL, rig, request, network)


def say_fault(out: Console, reason: str, join: str, ends: str) -> None:
    """What a run's fault is and how to go on (reason ""): the run goes on again."""
    if not reason:
        out.print("the run goes on", highlight=False)
        return
    out.print(
        f"[bold red]the run faulted:[/] {reason}\n  the rig stays up: fix what it says, then "
        f"`bellabot ctl resume {join}` (Ctrl-C ends {ends})",
        highlight=False,
    )


def watch_run(settings: ZenohSettings, rig: str, stop: threading.Event) -> threading.Thread:
    """`up` on the orchestrator's host: say each fault of a run and how to go on, while the
    supervisor keeps the rig up."""

    def watch() -> None:
        config = session_config(settings)
        session = None
        while session is None:
            try:
                session = zenoh.open(config)
            except zenoh.ZError:
                if stop.wait(1.0):  # the router is not up yet
                    return
        said = [""]

        def on_state(sample: zenoh.Sample) -> None:
            try:
                state = topics.ORCHESTRATOR_STATE.decode(bytes(sample.payload))
            except DecodeError:
                return
            reason = state.message if state.phase is Phase.FAULT else ""
            if reason != said[0] and (reason or state.phase is not Phase.PAUSED):
                said[0] = reason
                say_fault(console, reason, "", "up")

        with session:
            subscriber = session.declare_subscriber(RigKeys(rig).orchestrator_state, on_state)
            stop.wait()
            subscriber.undeclare()

    thread = threading.Thread(target=watch, name="run-watch", daemon=True)
    thread.start()
    return thread


def measured(errors: dict | None) -> bool:
    """A summary's error statistics that have a median (something was measured)."""
    return bool(errors) and errors["median"] is not None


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
        f"{after:.1f}, RMS {orient['before']['rms']:.1f} → {orient['after']['rms']:.1f}"
        f"{paired_phrase(orient.get('paired'))}{floor_phrase(orient.get('camera_floor_mm'))}",
        highlight=False,
    )


def paired_phrase(paired: dict | None) -> str:
    """The paired difference after − before, as a phrase of the orient error's line."""
    if not measured(paired):
        return ""
    low, high = paired["ci95"]
    return (
        f"; paired after − before: median {paired['median']:+.1f} (95 % {low:+.1f} to "
        f"{high:+.1f}) over {paired['pairs']} placements, {paired['dropped']} dropped"
    )


def floor_phrase(floor: dict | None) -> str:
    """The camera's floor (a perfect map's orient error), as a phrase of a line."""
    if not measured(floor):
        return ""
    return f"; the camera's floor: median {floor['median']:.2f}, p90 {floor['p90']:.2f}"


def say_radial_against_constant(summary: dict) -> None:
    """The rig's radial estimate beside the best constant guess of its shaft range, one line
    (nothing when the estimate was off)."""
    radial = summary.get("radial_error_mm")
    if not measured(radial):
        return
    low, high = radial["shaft_range"]
    guess = radial["constant_guess"]
    console.print(
        f"radial estimate error (mm, {radial['estimates']} contacts at {low:.0%}-{high:.0%} of "
        f"the shaft): median {radial['median']:.1f}, p90 {radial['p90']:.1f}; the best "
        f"constant guess ({guess['fraction']:.0%}): median {guess['median']:.1f}, p90 "
        f"{guess['p90']:.1f}",
        highlight=False,
    )


def demo(
    contacts: Annotated[int, typer.Option(min=1, max=100_000, help="Contacts to make.")] = 100,
    morph: Annotated[int, typer.Option(min=1, max=4, help="Morph type of the assumed map.")] = 3,
    protocol: ProtocolOption = TrainingProtocol.RANDOM,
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
    head: HeadOption = HeadKind.DEFAULT,
    shaft_range: Annotated[
        str,
        typer.Option(
            metavar="LOW,HIGH",
            help="Where along the real shaft the emulator stands the balls, as fractions of "
            "its length.",
        ),
    ] = "0.9,1.0",
    rig: RigOption = "sim",
    join: Annotated[
        str | None,
        typer.Option(
            "--join",
            help="Join the router already running at this endpoint (e.g. tcp/127.0.0.1:7447) "
            "instead of starting one: several emulated rigs on one router, each under its own "
            "--rig.",
        ),
    ] = None,
) -> None:
    """The whole rig emulated on this machine: router, sim and seven services, closed loop."""
    checked_endpoints("--listen", listen)
    if join is not None:
        checked_endpoints("--join", [join])
        if listen:
            raise fail("--listen: a joined router listens where it was started")
    checked_learner(learner)
    world = shaft_world(demo_world(), shaft_range)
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
        head=head,
        world=world,
        rig=checked_rig(rig),
        join=join,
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

        endpoint = options.router_endpoint

        def on_ready(endpoint: str) -> None:
            progress.console.print(
                f"rig up; zenoh router at {endpoint} (join with --connect {endpoint}); "
                f"logs in {out}/logs/",
                highlight=False,
            )

        def on_fault(reason: str) -> None:
            say_fault(progress.console, reason, f"--connect {endpoint}", "the demo")

        try:
            summary = run_demo(options, ports, on_progress, on_ready, on_press, on_fault)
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
    say_radial_against_constant(summary)
