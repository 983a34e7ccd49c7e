"""`bellabot demo`: the whole rig on this machine, a closed-loop calibration, and its results.

Starts a zenoh router, the emulator and all seven services as separate processes (supervised:
a crashed one is restarted), waits until every service holds its liveliness token, starts the run
through the orchestrator's control key, follows the trial records and the learner's updates, and
evaluates the map against the emulator's true geometry exactly as `bellabot experiment` does, so
the two summaries compare one to one.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from bellabot.common.devices.camera.intrinsics import save_intrinsics
from bellabot.common.offline.experiment import (
    Evaluator,
    ExperimentConfig,
    ExperimentResult,
    Protocol,
    Trial,
)
from bellabot.common.offline.results import write_results
from bellabot.common.runtime.session import Mode, ZenohSettings, open_when_reachable
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE, WhiskerArray, load_array_spec
from bellabot.common.science.learners.base import Learner
from bellabot.common.science.morph import MorphParams, MorphType, assumed_array
from bellabot.common.wire.codec import DecodeError, Message, decode, encode
from bellabot.common.wire.commands import tool_stamper
from bellabot.common.wire.keys import SERVICES, RigKeys, parse_alive
from bellabot.common.wire.messages import (
    CtlReplyMsg,
    LearnerUpdateMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
    StateMsg,
    TrialMsg,
)
from bellabot.services.launch.deployment import RigFile, host_specs
from bellabot.services.launch.supervisor import Supervisor
from bellabot.services.learner.service import LearnerConfig, make_learner
from bellabot.services.sim.rig import WIDE_CAMERA

log = logging.getLogger("bellabot.demo")


@dataclass(frozen=True)
class DemoOptions:
    contacts: int = 100
    morph: MorphType = MorphType.EXPAND_ROTATE
    protocol: Protocol = Protocol.RANDOM
    seed: int = 0
    learner: str = "paper"
    beta: float = 0.5
    out: Path = Path("runs/demo")
    router_port: int = 7447
    # Extra endpoints the router listens on (e.g. a LAN address for a laptop); always 127.0.0.1.
    router_listen: tuple[str, ...] = ()
    rig: str = "sim"
    array: Path = DEFAULT_ARRAY_FILE
    startup_timeout_s: float = 60.0
    run_timeout_s: float = 1800.0

    def learner_config(self) -> LearnerConfig:
        """The demo's learner, believing what the demo's map believes."""
        return LearnerConfig(
            learner=self.learner,
            beta=self.beta,
            array=self.array,
            morph=self.morph,
            seed=self.seed,
        )


def sim_rig_file(options: DemoOptions, ports: dict[str, int]) -> RigFile:
    """The demo's layout: everything on localhost, on the given ports."""
    router = f"tcp/127.0.0.1:{options.router_port}"
    return RigFile(
        rig=options.rig,
        # an emulated rig: `--listen` may open it to a laptop over plain tcp (the user's choice)
        insecure_tcp=bool(options.router_listen),
        router_endpoints=[router],
        hosts=[
            {
                "name": "localhost",
                "router": True,
                "router_listen": [router, *options.router_listen],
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
                "intrinsics": str(options.out / "camera.json"),
            },
            "whiskers": {"url": f"socket://127.0.0.1:{ports['sensor']}"},
            "deap": {"url": f"socket://127.0.0.1:{ports['deap']}"},
            "neck": {
                "host": "127.0.0.1",
                "port": ports["abb"],
                "logger_port": ports["abb_logger"],
            },
            "camera": {
                "source": f"http://127.0.0.1:{ports['camera']}/stream.mjpg",
                "intrinsics": str(options.out / "camera.json"),
                "misses_dir": str(options.out / "misses"),
            },
            "map": {"morph": int(options.morph), "seed": options.seed, "array": str(options.array)},
            "learner": {
                "learner": options.learner,
                "beta": options.beta,
                "state_file": str(options.out / "learner.json"),
            },
            "orchestrator": {
                "ball": "auto",
                "array": str(options.array),
                "run_file": str(options.out / "run.json"),
                "records_file": str(options.out / "records.jsonl"),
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


class DemoEvaluator:
    """Map error against the true geometry after every learner update (as offline)."""

    def __init__(self, options: DemoOptions) -> None:
        self.truth = WhiskerArray.from_spec(load_array_spec(options.array))
        rng = np.random.default_rng(options.seed)
        assumed = assumed_array(self.truth, options.morph, MorphParams(), rng)
        self.config = ExperimentConfig(
            morph=options.morph,
            protocol=options.protocol,
            contacts=options.contacts,
            seed=options.seed,
            beta=options.beta,
        )
        self.learner: Learner = make_learner(options.learner_config())
        self.evaluator = Evaluator.build(self.truth, assumed, self.learner, self.config.world)
        self.rest = self.config.world.eval_angles // 2
        estimates = self.evaluator.estimates(self.learner)
        self.initial = self.evaluator.whisker_errors(estimates)
        self.rest_estimates = [estimates[:, self.rest, :]]
        self.weights_history = [self.learner.weights.copy()]
        self.trials: list[Trial] = []

    def add(self, record: TrialMsg, update: LearnerUpdateMsg) -> dict[str, float]:
        self.learner.weights = np.array(update.weights)
        estimates = self.evaluator.estimates(self.learner)
        errors = self.evaluator.whisker_errors(estimates)
        rms = self.evaluator.rms(errors)
        error = record.error_mm or [0.0, 0.0]
        moved = not self.trials or self.trials[-1].whisker != record.whisker
        self.trials.append(
            Trial(len(self.trials), int(record.whisker or 0), moved, (error[0], error[1]), rms)
        )
        self.rest_estimates.append(estimates[:, self.rest, :])
        self.weights_history.append(self.learner.weights.copy())
        return rms

    def result(self, seconds: float) -> ExperimentResult:
        final = self.evaluator.whisker_errors(self.evaluator.estimates(self.learner))
        return ExperimentResult(
            config=self.config,
            learner_name=self.learner.name,
            fibre_centres=self.learner.fibre_centres(),
            trials=self.trials,
            initial_whisker_error=self.initial,
            final_whisker_error=final,
            initial_rms=self.evaluator.rms(self.initial),
            final_rms=self.evaluator.rms(final),
            rest_estimates=np.array(self.rest_estimates),
            truth_rest_xy=self.evaluator.truth_xy.reshape(-1, self.evaluator.n_angles, 2)[
                :, self.rest, :
            ],
            weights_history=np.array(self.weights_history),
            final_weights=self.learner.weights.copy(),
            seconds=seconds,
        )


def listen(session: zenoh.Session, keys: RigKeys, run: RunLog) -> list[object]:
    """Subscriptions feeding the run log (validated; bad payloads counted and dropped)."""

    def handler(model: type[Message], store: Callable[[Message], None]) -> Callable:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                message = decode(bytes(sample.payload), model)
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

    return [
        session.declare_subscriber(keys.trial, handler(TrialMsg, run.trials.append)),
        session.declare_subscriber(
            keys.learner_update,
            handler(LearnerUpdateMsg, lambda u: run.updates.__setitem__(u.trial, u)),
        ),
        session.declare_subscriber(
            keys.orchestrator_state, handler(StateMsg, lambda s: setattr(run, "state", s))
        ),
        session.liveliness().declare_subscriber(keys.all_alive(), on_alive, history=True),
    ]


def control(session: zenoh.Session, keys: RigKeys, request: OrchestratorCtlMsg) -> CtlReplyMsg:
    payload = encode(tool_stamper("demo").stamp(request))
    replies = session.get(keys.orchestrator_ctl, payload=payload, timeout=5.0)
    for reply in replies:
        if reply.ok is not None:
            return decode(bytes(reply.ok.payload), CtlReplyMsg)
    return CtlReplyMsg(ok=False, message="no orchestrator answered")


ProgressFn = Callable[[int, int, float, float], None]


def run_demo(
    options: DemoOptions,
    ports: dict[str, int],
    on_progress: ProgressFn,
    on_ready: Callable[[str], None],
) -> dict:
    """Everything `bellabot demo` does; returns the summary written to options.out."""
    options.out.mkdir(parents=True, exist_ok=True)
    for stale in ("learner.json", "run.json", "records.jsonl"):
        (options.out / stale).unlink(missing_ok=True)
    save_intrinsics(options.out / "camera.json", WIDE_CAMERA)
    rig_file = sim_rig_file(options, ports)
    specs = host_specs(rig_file, "localhost", options.out / "config")
    supervisor = Supervisor(specs, options.out / "logs")
    keys = RigKeys(options.rig)
    router = f"tcp/127.0.0.1:{options.router_port}"
    evaluator = DemoEvaluator(options)
    run = RunLog()
    supervisor.start()
    try:
        client = ZenohSettings(Mode.CLIENT, connect=(router,))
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
            on_ready(router)
            reply = control(
                session,
                keys,
                OrchestratorCtlMsg(
                    command=OrchestratorCommand.START,
                    contacts=options.contacts,
                    protocol=options.protocol.value,
                ),
            )
            if not reply.ok:
                raise RuntimeError(f"the orchestrator refused to start: {reply.message}")
            started = time.monotonic()
            follow(run, evaluator, options, on_progress, started)
            seconds = time.monotonic() - started
            for subscription in subscriptions:
                subscription.undeclare()
    finally:
        supervisor.stop()
    result = evaluator.result(seconds)
    summary = write_results(result, options.out, mode="distributed")
    ok_trials = [t for t in run.trials if t.ok]
    summary["seconds_per_cycle"] = (
        float(np.mean([t.cycle_s for t in ok_trials])) if ok_trials else None
    )
    summary["failed_trials"] = len(run.trials) - len(ok_trials)
    summary["learner"] = options.learner
    summary["run_seconds"] = seconds
    (options.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def follow(
    run: RunLog,
    evaluator: DemoEvaluator,
    options: DemoOptions,
    on_progress: ProgressFn,
    started: float,
) -> None:
    """Evaluate each successful trial once its learner update is in; stop at DONE or FAULT."""
    evaluated = 0
    deadline = started + options.run_timeout_s
    while True:
        with run.condition:
            run.condition.wait(timeout=0.5)
            pending = run.trials[evaluated:]
            state = run.state
        for record in pending:
            if record.ok:
                with run.condition:
                    found = run.condition.wait_for(
                        lambda r=record: r.trial in run.updates, timeout=10.0
                    )
                    update = run.updates.get(record.trial)
                if found and update is not None:
                    rms = evaluator.add(record, update)
                    error = float(np.hypot(*record.error_mm)) if record.error_mm else 0.0
                    on_progress(len(evaluator.trials), options.contacts, error, rms["all"])
            evaluated += 1
        if state is not None and state.phase is Phase.FAULT:
            raise RuntimeError(f"the run stopped with a fault: {state.message}")
        if state is not None and state.phase is Phase.DONE and evaluated >= state.trial:
            return
        if time.monotonic() > deadline:
            raise RuntimeError(f"the run did not finish within {options.run_timeout_s:.0f} s")
