"""`bellabot demo`: the whole rig on this machine, a closed-loop calibration, and its results.

Starts a zenoh router, the emulator and all seven services as separate processes (supervised:
a crashed one is restarted), waits until every service holds its liveliness token, asks the map
for its belief, starts the run through the orchestrator's control key, follows the trial records
and the learner's updates, and evaluates the map against the emulator's true geometry with the
offline experiment's recorder, so the two summaries compare one to one: the records are replayed
through the demo's own calibration cycle on the map's belief (the learner is deterministic), and
the replay is checked against the learner's published updates.

One World (`bellabot.common.science.world`) is handed to the emulator (its ball and placement
range), the orchestrator (its recoil) and the evaluator (the map error's target), so the rig is
scored in the world it runs. The run's frozen trials (`eval_contacts` before the training and
after, learning off) give the orient error a lab can measure.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from bellabot.common.devices.camera.intrinsics import (
    WIDE_CAMERA,
    pixel_offset_to_mm,
    save_intrinsics,
)
from bellabot.common.devices.camera.render import make_background, render_ball_frame
from bellabot.common.heads.drawn import HeadKind, head_truth
from bellabot.common.heads.sensing import CameraSensing
from bellabot.common.offline import recorder as run_record
from bellabot.common.offline.experiment import (
    ExperimentConfig,
    TrainingProtocol,
    WorldParams,
    frozen_balls,
)
from bellabot.common.offline.radial import absolute_spread, best_constant_fraction
from bellabot.common.offline.results import write_results
from bellabot.common.runtime.query import ask, fetch_belief
from bellabot.common.runtime.session import (
    Mode,
    ZenohSettings,
    free_port,
    open_when_reachable,
)
from bellabot.common.science.belief import Belief
from bellabot.common.science.cycle import CalibrationCycle
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE, WhiskerArray, load_array_spec
from bellabot.common.science.morph import MorphType
from bellabot.common.science.world import CameraView, World
from bellabot.common.wire import topics
from bellabot.common.wire.codec import DecodeError, encode
from bellabot.common.wire.commands import tool_stamper
from bellabot.common.wire.keys import RigKeys, parse_alive
from bellabot.common.wire.messages import (
    ContactMsg,
    ContactTruthMsg,
    CtlReplyMsg,
    LearnerUpdateMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
    StateMsg,
    TrialMsg,
    whisker_index,
)
from bellabot.common.wire.topics import SERVICES, Topic
from bellabot.services.camera.service import CameraConfig
from bellabot.services.launch.deployment import RigFile, host_specs
from bellabot.services.launch.supervisor import Supervisor
from bellabot.services.learner.service import LearnerConfig, make_learner
from bellabot.services.orchestrator.service import ROUTINE_COMPLETE

log = logging.getLogger("bellabot.demo")
# The run folder's copy of the map's belief (`bellabot report` reads it).
BELIEF_FILE = "belief.json"
# What the run's services keep in the run folder: the orchestrator's records and progress, the
# learner's checkpoint, the camera's frames of the balls it missed.
RECORDS_FILE = "records.jsonl"
RUN_FILE = "run.json"
LEARNER_STATE_FILE = "learner.json"
MISSES_FOLDER = "misses"
# The run folder's copy of the whiskers service's radial constants (`--calibrate-radial`).
RADIAL_CONSTANTS_FILE = "radial_constants.json"
# A contact's true onset and the one the whiskers service reports are this close (s) at most.
TRUTH_PAIRING_S = 0.1
# How long the demo waits for a trial's learner update before calling it unheard (s).
UPDATE_WAIT_S = 10.0


def emulator_ports() -> dict[str, int]:
    """A free loopback port for each of the emulator's device servers."""
    return {name: free_port() for name in ("abb", "abb_logger", "sensor", "deap", "camera")}


def demo_world() -> World:
    """The demo's one world: the default World, seen through the emulated camera it configures."""
    return World(view=CameraView.of(WIDE_CAMERA))


@dataclass(frozen=True)
class DemoOptions:
    contacts: int = 100
    morph: MorphType = MorphType.EXPAND_ROTATE
    protocol: TrainingProtocol = TrainingProtocol.RANDOM
    seed: int = 0
    learner: str = "paper"
    beta: float = 0.5
    # Frozen trials (learning off) before the training and as many after: the orient error.
    eval_contacts: int = 20
    # The map writes its Gaussian at each contact's estimated radius (the whiskers service's
    # radial estimate) instead of the tip.
    radial: bool = False
    # Before the training, the radial calibration routine fits the whiskers service's
    # constants (its file in the run folder), as a lab does on a new head.
    calibrate_radial: bool = False
    # The world the sim, the orchestrator and the evaluator share.
    world: World = field(default_factory=demo_world)
    out: Path = Path("runs/demo")
    router_port: int = 7447
    # Extra endpoints the router listens on (e.g. a LAN address for a laptop); always 127.0.0.1.
    router_listen: tuple[str, ...] = ()
    # A router already running to join instead of starting one (several emulated rigs on one
    # router, each under its own `rig`); None: the demo starts its own on router_port.
    join: str | None = None
    rig: str = "sim"
    array: Path = DEFAULT_ARRAY_FILE
    # The real head the sim runs (drawn: about the array from the seed); the map's is the array.
    head: HeadKind = HeadKind.DEFAULT
    startup_timeout_s: float = 60.0
    run_timeout_s: float = 1800.0

    @property
    def router_endpoint(self) -> str:
        """Where the demo's router listens for the rig's processes (and a laptop tool): the
        joined one's, or its own on router_port."""
        return self.join or f"tcp/127.0.0.1:{self.router_port}"

    def learner_config(self) -> LearnerConfig:
        """The demo's learner (it takes the map's belief from the map, the seed from the run)."""
        return LearnerConfig(learner=self.learner, beta=self.beta, seed=self.seed)


# Where the deap and the neck keep the estop's latch in a demo's run folder.
ESTOP_FILES = {"deap": "estop-deap.json", "neck": "estop-neck.json"}


def sim_rig_file(options: DemoOptions, ports: dict[str, int]) -> RigFile:
    """The demo's layout: everything on localhost, on the given ports."""
    router = options.router_endpoint
    return RigFile(
        rig=options.rig,
        # the head every service takes its facts from (and the emulator stands for)
        array=options.array,
        # an emulated rig: `--listen` may open it to a laptop over plain tcp, `--join` join a
        # router over it (the user's choice)
        insecure_tcp=bool(options.router_listen) or options.join is not None,
        router_endpoints=[router],
        hosts=[
            {
                "name": "localhost",
                "router": options.join is None,
                "router_listen": [] if options.join else [router, *options.router_listen],
                "services": ["sim", *SERVICES],
            }
        ],
        services={
            "sim": {
                "abb_port": ports["abb"],
                "abb_logger_port": ports["abb_logger"],
                "sensor_port": ports["sensor"],
                "deap_port": ports["deap"],
                "camera_port": ports["camera"],
                "protocol": options.protocol.value,
                "seed": options.seed,
                "head": options.head.value,
                "intrinsics": str(options.out / "camera.json"),
                "world": {
                    "ball_radius_mm": options.world.ball_radius_mm,
                    "sweep_margin_deg": options.world.sweep_margin_deg,
                    "contact_fraction_min": options.world.contact_fraction_min,
                    "contact_fraction_max": options.world.contact_fraction_max,
                },
                # The balls of `bellabot experiment` with the same settings, frozen ones too.
                "plan": {
                    "contacts": options.contacts,
                    "eval_contacts": options.eval_contacts,
                },
            },
            "whiskers": {
                "board": {"type": "emulated", "port": ports["sensor"]},
                "radial": {"constants_file": str(options.out / RADIAL_CONSTANTS_FILE)},
            },
            # The estop's latch survives a restarted service within the run (a new demo starts
            # released: run_demo clears the files).
            "deap": {
                "board": {"type": "emulated", "port": ports["deap"]},
                "estop_file": str(options.out / ESTOP_FILES["deap"]),
            },
            "neck": {
                "arm": {
                    "type": "emulated",
                    "port": ports["abb"],
                    "logger_port": ports["abb_logger"],
                },
                "estop_file": str(options.out / ESTOP_FILES["neck"]),
            },
            "camera": {
                "camera": {"type": "emulated", "port": ports["camera"]},
                "intrinsics": str(options.out / "camera.json"),
                "misses_dir": str(options.out / MISSES_FOLDER),
            },
            "map": {
                "morph": int(options.morph),
                "seed": options.seed,
                "radial": options.radial,
            },
            "learner": {
                "learner": options.learner,
                "beta": options.beta,
                "seed": options.seed,
                "state_file": str(options.out / LEARNER_STATE_FILE),
                "sweep_margin_deg": options.world.sweep_margin_deg,
            },
            "orchestrator": {
                "ball": "auto",
                "recoil_mm": options.world.recoil_mm,
                "run_file": str(options.out / RUN_FILE),
                "records_file": str(options.out / RECORDS_FILE),
            },
        },
    )


@dataclass
class RunLog:
    """What the demo hears on the network while the run goes on."""

    condition: threading.Condition = field(default_factory=threading.Condition)
    trials: list[TrialMsg] = field(default_factory=list)
    updates: dict[int, LearnerUpdateMsg] = field(default_factory=dict)
    state: StateMsg | None = None
    alive: set[str] = field(default_factory=set)
    rejected: int = 0
    # The whiskers service's contacts, and the emulator's true contacts (radial error).
    contacts: list[ContactMsg] = field(default_factory=list)
    truths: list[ContactTruthMsg] = field(default_factory=list)


class DemoEvaluator:
    """Map error against the true geometry after every learning step (as offline), in the
    demo's world; and the orient error of the run's frozen trials, before and after.

    The trial records are replayed through the demo's own calibration cycle on the map's belief:
    the learner is deterministic, so it learns what the learner service learned, and each step
    is checked against the update the learner published for that trial (its count and weights).
    A source that joined the run late (`adopt_updates`) cannot be replayed from the start; its
    map is then evaluated with the weights the learner published. The run's morph and seed
    are the demo's own options: the belief carries neither."""

    def __init__(self, options: DemoOptions, belief: Belief, adopt_updates: bool = False) -> None:
        nominal = load_array_spec(options.array)
        spec, self.head_draw = head_truth(options.head, nominal, options.seed)
        self.truth = WhiskerArray.from_spec(spec)
        self.belief = belief
        self.config = ExperimentConfig(
            morph=options.morph,
            protocol=options.protocol,
            contacts=options.contacts,
            seed=options.seed,
            beta=options.beta,
            eval_contacts=options.eval_contacts,
            world=WorldParams(**options.world.model_dump()),
            head=options.head,
        )
        self.learner = make_learner(options.learner_config(), belief)
        self.cycle = CalibrationCycle(belief, self.learner)
        self.recorder = run_record.RunRecorder(self.config, self.truth, belief, self.learner)
        self.adopt_updates = adopt_updates
        self.taught = 0
        self.weighed = 0
        self.agreed = 0
        self.unheard: list[int] = []
        self.disagreed: list[int] = []
        # Per frozen phase: its successful trials in order (a failed frozen ball stands again
        # until a trial succeeds on it, so the k-th of each phase is the k-th planned placement,
        # unless one failed FROZEN_ATTEMPTS times), and how many failed.
        self.frozen: dict[str, tuple[list[run_record.FrozenContact], list[int]]] = {
            "eval-before": ([], []),
            "eval-after": ([], []),
        }
        # |e| of a perfect map at the frozen balls (`rig_camera_floor`; None: not measured).
        self.camera_floor_mm: np.ndarray | None = None

    @staticmethod
    def teaches(record: TrialMsg) -> bool:
        """The learner learned from this record's contact (a training trial with an estimate and
        an error; a frozen trial teaches nothing)."""
        fields = (record.whisker, record.angle_deg, record.estimate_mm, record.error_mm)
        return record.run_phase == "train" and None not in fields

    def add(
        self,
        record: TrialMsg,
        update: LearnerUpdateMsg | None,
        place: run_record.ContactPlace | None = None,
    ) -> dict[str, float] | None:
        """Learn from one trial record as the learner did; the map error after it (None for a
        trial that is not evaluated: failed, frozen, or without its update in a late-joined
        source). `place`: where its contact was (the record's angle alone if not given)."""
        if record.run_phase == "radial-calibration":
            return None
        place = place or run_record.ContactPlace(record.angle_deg)
        if record.run_phase != "train":
            contacts, failed = self.frozen[record.run_phase]
            if record.ok and record.error_mm is not None:
                error = (record.error_mm[0], record.error_mm[1])
                contacts.append(run_record.FrozenContact(int(record.whisker or 0), error, place))
            else:
                failed.append(record.trial)
            return None
        if self.adopt_updates:
            if update is None or not record.ok:
                return None
            self.learner.weights = np.array(update.weights)
        else:
            if not self.teaches(record):
                return None
            assert record.whisker is not None and record.angle_deg is not None
            proposal = self.cycle.propose(
                whisker_index(record.whisker),
                record.angle_deg,
                record.estimate_mm,
                record.estimate_fraction,
            )
            self.cycle.learn(proposal, record.error_mm or [0.0, 0.0])
            self._check(record, update)
            if not record.ok:
                return None
        error = record.error_mm or [0.0, 0.0]
        trials = self.recorder.trials
        moved = not trials or trials[-1].whisker != record.whisker
        return self.recorder.record(int(record.whisker or 0), moved, error, place).rms_mm

    def _check(self, record: TrialMsg, update: LearnerUpdateMsg | None) -> None:
        """Did the learner learn what the replay learned? Its update's count and weights, or
        (a run folder, which keeps no updates) the count the trial record carries."""
        self.taught += 1
        if update is not None:
            self.weighed += 1
            same = update.updates == self.learner.updates and np.array_equal(
                np.array(update.weights), self.learner.weights
            )
        elif record.learner_updates:
            same = record.learner_updates == self.learner.updates
        else:
            self.unheard.append(record.trial)
            return
        if same:
            self.agreed += 1
        else:
            self.disagreed.append(record.trial)

    def notes(self) -> list[str]:
        """Whether the replay is the learner's: said, never silently different."""
        if self.adopt_updates:
            return []
        notes = []
        if self.disagreed:
            notes.append(
                f"The replay DISAGREES with the learner after {len(self.disagreed)} of "
                f"{self.taught} trials (first: trial {self.disagreed[0]}): an update was lost, "
                "or the learner resumed from other weights."
            )
        if self.unheard:
            notes.append(
                f"{len(self.unheard)} of {self.taught} trials taught the learner but their "
                f"update was not heard (first: trial {self.unheard[0]}); the replay covers them."
            )
        if self.taught and self.agreed == self.taught:
            checked = (
                "update counts and weights" if self.weighed == self.taught else "update counts"
            )
            notes.append(
                f"The replay of {self.taught} trial records agrees with the learner's own "
                f"{checked}."
            )
        return notes

    def orient_errors(self) -> run_record.OrientErrors | None:
        """The frozen trials' orient error (n: the successful ones per phase; `unseen`: those
        that failed, the ball not seen or no contact made); None for a run without any."""
        phases = [
            run_record.FrozenPhase(tuple(contacts), len(failed))
            for contacts, failed in self.frozen.values()
        ]
        n = max(len(phase.errors_mm) for phase in phases)
        return run_record.OrientErrors(n, *phases, self.camera_floor_mm) if n else None

    def result(self, seconds: float) -> run_record.ExperimentResult:
        return self.recorder.result(
            seconds, orient_error=self.orient_errors(), head_draw=self.head_draw
        )


def rig_camera_floor(evaluator: DemoEvaluator, options: DemoOptions) -> np.ndarray:
    """The camera's floor on the rig, from the emulated camera itself: each frozen ball of the
    run's plan (where the emulator stands it, on the true head) rendered as the camera sees it
    after a perfect orient (aimed at the ball's ideal map point: on the optical axis), in the
    emulated scene (its seeded background and sensor noise), found by the camera service's
    detector and turned into mm at the orient's distance, as the camera service does: |e| of
    each ball found. Only the detector's error on the camera's frames is left (a drawn head's
    camera renders with its drawn noise and blur; its misses are not the floor's)."""
    world, depth_mm = options.world, evaluator.belief.depth_mm
    camera = evaluator.head_draw.sensing.camera if evaluator.head_draw else CameraSensing()
    balls = frozen_balls(evaluator.config, evaluator.truth)
    targets = world.ideal_map_point(balls, depth_mm)
    background = make_background(WIDE_CAMERA, options.seed)
    rng = np.random.default_rng(options.seed)
    detector = CameraConfig().detector
    errors = []
    for target, ball in zip(targets, balls, strict=True):
        in_camera, depth = world.aimed(target, depth_mm, ball)
        image = render_ball_frame(
            WIDE_CAMERA,
            np.array(in_camera),
            world.ball_radius_mm,
            rng,
            background,
            noise_sigma=camera.noise_grey,
            blur_sigma_px=camera.blur_sigma_px,
        )
        found = detector.detect(image, WIDE_CAMERA)
        if found is not None:
            errors.append(
                float(np.hypot(*pixel_offset_to_mm(found.u, found.v, depth, WIDE_CAMERA)))
            )
    return np.array(errors)


def listen(session: zenoh.Session, keys: RigKeys, run: RunLog) -> list[object]:
    """Subscriptions feeding the run log (validated; bad payloads counted and dropped)."""

    def handler(topic: Topic, store: Callable[[Any], None]) -> Callable:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                message = topic.decode(bytes(sample.payload))
            except DecodeError:
                with run.condition:
                    run.rejected += 1
                return
            with run.condition:
                store(message)
                run.condition.notify_all()

        return on_sample

    def on_alive(sample: zenoh.Sample) -> None:
        parsed = parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        with run.condition:
            if sample.kind == zenoh.SampleKind.PUT:
                run.alive.add(parsed[1])
            else:
                run.alive.discard(parsed[1])
            run.condition.notify_all()

    feeds: tuple[tuple[Topic, Callable[[Any], None]], ...] = (
        (topics.TRIAL, run.trials.append),
        (topics.LEARNER_UPDATE, lambda u: run.updates.__setitem__(u.trial, u)),
        (topics.ORCHESTRATOR_STATE, lambda s: setattr(run, "state", s)),
        (topics.CONTACT, run.contacts.append),
        (topics.SIM_CONTACT_TRUTH, run.truths.append),
    )
    return [
        *(
            session.declare_subscriber(keys.of(topic), handler(topic, store))
            for topic, store in feeds
        ),
        session.liveliness().declare_subscriber(keys.all_alive(), on_alive, history=True),
    ]


def control(session: zenoh.Session, keys: RigKeys, request: OrchestratorCtlMsg) -> CtlReplyMsg:
    payload = encode(tool_stamper("demo").stamp(request))
    answer = ask(session, keys.orchestrator_ctl, topics.ORCHESTRATOR_CTL.reply_model, payload)
    return answer or CtlReplyMsg(ok=False, message="no orchestrator answered")


def ask_belief(session: zenoh.Session, keys: RigKeys, timeout_s: float) -> Belief:
    """The map's belief, asked for until the map answers (RuntimeError after timeout_s)."""
    try:
        belief = fetch_belief(session, keys.rig, threading.Event(), deadline_s=timeout_s)
    except DecodeError as exc:
        raise RuntimeError(f"the map's answer on {keys.belief} is no belief: {exc}") from None
    if belief is None:
        raise RuntimeError(f"the map did not answer on {keys.belief} within {timeout_s:.0f} s")
    return belief


ProgressFn = Callable[[int, int, float, float], None]
# What the demo says when the run faults (the orchestrator's reason; "" once it goes on again).
FaultFn = Callable[[str], None]


@dataclass
class FaultWatch:
    """A run's FAULT as the demo follows it: said once (`on_fault`; without one, a fault ends
    the demo), and the time spent in it kept off the run's timeout, until the operator's
    `ctl resume` lets the run go on."""

    on_fault: FaultFn | None
    fault: str = ""
    last: float = field(default_factory=time.monotonic)

    def look(self, state: StateMsg | None, what: str) -> float:
        """One look at the run's state: the seconds spent in FAULT since the last look (the
        deadline moves on by them); RuntimeError for a fault nobody can be told of."""
        now = time.monotonic()
        paused = now - self.last if self.fault else 0.0
        self.last = now
        if state is not None and state.phase is Phase.FAULT and state.message != self.fault:
            if self.on_fault is None:
                raise RuntimeError(f"{what} stopped with a fault: {state.message}")
            self.fault = state.message
            self.on_fault(self.fault)
        elif self.fault and state is not None and state.phase not in (Phase.FAULT, Phase.PAUSED):
            self.fault = ""
            if self.on_fault is not None:
                self.on_fault("")
        return paused


@contextlib.contextmanager
def emulated_rig(
    options: DemoOptions, ports: dict[str, int], run: RunLog
) -> Iterator[tuple[zenoh.Session, Supervisor]]:
    """The demo's rig on this machine (a router, the emulator and the seven services, each its
    own supervised process, logs in options.out/logs): yields a client session whose
    subscriptions feed `run` and the supervisor, once every service holds its liveliness token;
    stops them all at the end. `bellabot soak` runs the same rig."""
    options.out.mkdir(parents=True, exist_ok=True)
    for stale in (LEARNER_STATE_FILE, RUN_FILE, RECORDS_FILE, BELIEF_FILE, *ESTOP_FILES.values()):
        (options.out / stale).unlink(missing_ok=True)
    save_intrinsics(options.out / "camera.json", WIDE_CAMERA)
    rig_file = sim_rig_file(options, ports)
    specs = host_specs(rig_file, "localhost", options.out / "config")
    supervisor = Supervisor(specs, options.out / "logs")
    keys = RigKeys(options.rig)
    supervisor.start()
    try:
        client = ZenohSettings(Mode.CLIENT, connect=(options.router_endpoint,))
        session = open_when_reachable(client, options.startup_timeout_s)
        with session:
            subscriptions = listen(session, keys, run)
            wanted = {*SERVICES, "sim"}
            with run.condition:
                ready = run.condition.wait_for(
                    lambda: wanted <= run.alive, timeout=options.startup_timeout_s
                )
                missing = sorted(wanted - run.alive)
            if not ready:
                raise RuntimeError(
                    f"services not up after {options.startup_timeout_s:.0f} s: {missing}"
                )
            yield session, supervisor
            for subscription in subscriptions:
                subscription.undeclare()
    finally:
        supervisor.stop()


def run_demo(
    options: DemoOptions,
    ports: dict[str, int],
    on_progress: ProgressFn,
    on_ready: Callable[[str], None],
    on_press: Callable[[int, int], None] | None = None,
    on_fault: FaultFn | None = None,
) -> dict:
    """Everything `bellabot demo` does; returns the summary written to options.out. A run that
    faults keeps the rig up: `on_fault(reason)` is told, and the demo waits (its run timeout
    stopped meanwhile) until the operator resumes the run (`bellabot ctl resume`)."""
    keys = RigKeys(options.rig)
    run = RunLog()
    with emulated_rig(options, ports, run) as (session, _):
        belief = ask_belief(session, keys, options.startup_timeout_s)
        (options.out / BELIEF_FILE).write_text(belief.model_dump_json(indent=2) + "\n")
        evaluator = DemoEvaluator(options, belief)
        on_ready(options.router_endpoint)
        if options.calibrate_radial:
            calibrate_radial(session, keys, run, options, on_press, on_fault)
        reply = control(
            session,
            keys,
            OrchestratorCtlMsg(
                command=OrchestratorCommand.START,
                contacts=options.contacts,
                protocol=options.protocol.value,
                eval_contacts=options.eval_contacts,
            ),
        )
        if not reply.ok:
            raise RuntimeError(f"the orchestrator refused to start: {reply.message}")
        with run.condition:
            run.state = None  # the routine's end is not the run's
        started = time.monotonic()
        follow(run, evaluator, options, on_progress, started, on_fault)
        seconds = time.monotonic() - started
    if options.eval_contacts:
        evaluator.camera_floor_mm = rig_camera_floor(evaluator, options)
    result = evaluator.result(seconds)
    summary = write_results(result, options.out, mode="distributed")
    ok_trials = [t for t in run.trials if t.ok and t.run_phase != "radial-calibration"]
    summary["seconds_per_cycle"] = (
        float(np.mean([t.cycle_s for t in ok_trials])) if ok_trials else None
    )
    trials = [t for t in run.trials if t.run_phase != "radial-calibration"]
    summary["failed_trials"] = len(trials) - len(ok_trials)
    summary["learner"] = options.learner
    summary["run_seconds"] = seconds
    summary["notes"] = evaluator.notes()
    if options.radial:
        summary["radial_error_mm"] = radial_error(
            run, evaluator.truth, belief.assumed().lengths, options.world
        )
    if options.calibrate_radial:
        presses = [t for t in run.trials if t.run_phase == "radial-calibration"]
        summary["radial_calibration"] = {
            "presses": sum(t.ok for t in presses),
            "failed": sum(not t.ok for t in presses),
        }
    (options.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def calibrate_radial(
    session: zenoh.Session,
    keys: RigKeys,
    run: RunLog,
    options: DemoOptions,
    on_press: Callable[[int, int], None] | None,
    on_fault: FaultFn | None = None,
) -> None:
    """The radial calibration routine, to its end, before the training; `on_press(done,
    total)` as its presses come in; a fault as the run's (`FaultWatch`)."""
    with run.condition:
        run.state = None
    reply = control(session, keys, OrchestratorCtlMsg(command=OrchestratorCommand.CALIBRATE_RADIAL))
    if not reply.ok:
        raise RuntimeError(f"the orchestrator refused the radial routine: {reply.message}")
    deadline = time.monotonic() + options.run_timeout_s
    faults = FaultWatch(on_fault)
    while True:
        with run.condition:
            run.condition.wait(timeout=0.5)
            state = run.state
        if state is not None and on_press is not None:
            on_press(state.contacts_done, state.contacts_target)
        deadline += faults.look(state, "the radial routine")
        if state is not None and state.phase is Phase.DONE:
            break
        if time.monotonic() > deadline:
            raise RuntimeError(f"the radial routine did not finish in {options.run_timeout_s} s")
    if state.message != ROUTINE_COMPLETE:
        why = state.message if state is not None else "no state"
        raise RuntimeError(f"the radial routine did not complete: {why}")


def true_radius(run: RunLog, contact: ContactMsg, truth: WhiskerArray) -> float | None:
    """The emulator's true radius of a contact the whiskers service called: the distance from
    the real base to the true contact on that whisker nearest in onset time (the chord: within a
    fraction of a mm of the bent shaft's arc); None if no true contact is near enough."""
    same = [t for t in run.truths if t.whisker == contact.whisker]
    if not same:
        return None
    nearest = min(same, key=lambda t: abs(t.t_ns - contact.onset_t_ns))
    if abs(nearest.t_ns - contact.onset_t_ns) > TRUTH_PAIRING_S * 1e9:
        return None
    base = truth.bases[whisker_index(contact.whisker)]
    return float(np.linalg.norm(np.array(nearest.contact_head_mm) - base))


def contact_place(run: RunLog, record: TrialMsg, truth: WhiskerArray) -> run_record.ContactPlace:
    """Where a trial's contact was: the record's angle, the true radius and the whiskers
    service's radial estimate of the contact it names (None where not known)."""
    contact = next((c for c in run.contacts if c.seq == record.contact_seq), None)
    if record.contact_seq is None or contact is None:
        return run_record.ContactPlace(record.angle_deg)
    return run_record.ContactPlace(
        record.angle_deg, true_radius(run, contact, truth), contact.radius_mm
    )


def radial_error(
    run: RunLog, truth: WhiskerArray, assumed_lengths: np.ndarray, world: World
) -> dict[str, Any]:
    """Each radial estimate of the run's trials (the routine's presses are what it was fitted
    to: left out) against the emulator's truth (`true_radius`; |error| median and p90, and the
    mean signed error: negative reads short), beside the best constant guess's over the same
    contacts: the middle of the world's shaft range times the assumed length (the constant
    that minimises the absolute error over contacts spread over that range, taken from the
    range, never from the run's truth)."""
    trials = {t.contact_seq for t in run.trials if t.run_phase != "radial-calibration"}
    low, high = world.contact_fraction_min, world.contact_fraction_max
    fraction = best_constant_fraction(low, high)
    errors, guessed = [], []
    for contact in run.contacts:
        if contact.radius_mm is None or contact.seq not in trials:
            continue
        real = true_radius(run, contact, truth)
        if real is not None:
            errors.append(contact.radius_mm - real)
            guessed.append(fraction * float(assumed_lengths[whisker_index(contact.whisker)]) - real)
    figures = absolute_spread(np.array(errors))
    return {
        **figures,
        "mean_signed": float(np.mean(errors)) if errors else None,
        "estimates": len(errors),
        "shaft_range": [low, high],
        "constant_guess": {"fraction": fraction, **absolute_spread(np.array(guessed))},
    }


def follow(
    run: RunLog,
    evaluator: DemoEvaluator,
    options: DemoOptions,
    on_progress: ProgressFn,
    started: float,
    on_fault: FaultFn | None = None,
) -> None:
    """Replay each trial record once its learner update is in (or overdue); stop at DONE. In
    FAULT, say so once (`on_fault`; without one, a fault ends the demo) and wait for the run
    to go on, the run timeout stopped while it waits."""
    evaluated = 0
    deadline = started + options.run_timeout_s
    faults = FaultWatch(on_fault)
    while True:
        with run.condition:
            run.condition.wait(timeout=0.5)
            pending = run.trials[evaluated:]
            state = run.state
        for record in pending:
            with run.condition:
                if evaluator.teaches(record):
                    run.condition.wait_for(
                        lambda r=record: r.trial in run.updates, timeout=UPDATE_WAIT_S
                    )
                update = run.updates.get(record.trial)
                place = contact_place(run, record, evaluator.truth)
            rms = evaluator.add(record, update, place)
            if rms is not None:
                error = float(np.hypot(*record.error_mm)) if record.error_mm else 0.0
                done = len(evaluator.recorder.trials)
                on_progress(done, options.contacts, error, rms["all"])
            evaluated += 1
        deadline += faults.look(state, "the run")
        if state is not None and state.phase is Phase.DONE and evaluated >= state.trial:
            return
        if time.monotonic() > deadline:
            raise RuntimeError(f"the run did not finish within {options.run_timeout_s:.0f} s")
