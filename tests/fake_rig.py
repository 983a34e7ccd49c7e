"""An in-process rig for the orchestrator: a runtime whose outlets deliver to fake devices, and
devices that answer as the real services do (on the runtime's loop thread, a little later).

The orchestrator's phases then run in milliseconds with no sockets, and a test can stall or
break any outlet to see what the trial does on that path.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from support import heartbeat

from bellabot.common.runtime.service import Counters, RateLimitedLog
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import load_array_spec
from bellabot.common.wire.codec import Message
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import (
    BallReadyMsg,
    BiasMsg,
    CaptureMsg,
    ContactMsg,
    DeapCmdMsg,
    DeapMode,
    DeapStateMsg,
    LearnerUpdateMsg,
    NeckCmdMsg,
    NeckCommand,
    NeckPoseMsg,
    NeckReplyMsg,
    ObservationMsg,
    Phase,
    PlacementMsg,
    StateMsg,
    TouchRefusedMsg,
    TrialMsg,
    WhiskersCmdMsg,
    WhiskersCommand,
    WhiskersStatusMsg,
)
from bellabot.common.wire.topics import Topic
from bellabot.services.orchestrator.config import OrchestratorConfig
from bellabot.services.orchestrator.rig import RIG_SERVICES
from bellabot.services.orchestrator.service import Orchestrator

START_XYZ = (330.0, 0.0, 280.0)
START_QUAT = (0.0, 0.0, 1.0, 0.0)
# How long the fake devices take to answer (s): short, but long enough for a test to act
# while a phase is under way.
MOTION_S = 0.02
FRAME_WAIT_S = 0.01
CONTACT_AFTER_S = 0.05
# How often each fake service's heartbeat (its health) arrives (s).
HEARTBEAT_S = 0.05
# An explore advances the head this far this often, its pose published each time.
EXPLORE_STEP_S = 0.02
EXPLORE_STEP_MM = 0.5
# The deap board's state follows each command this late (s), as its service's next update does.
DEAP_STATE_AFTER_S = 0.005
WHISKERS = 20


@dataclass
class Sent:
    t: float
    key: str
    message: Message
    thread: str


Deliver = Callable[[str, Message], None]


class FakeOutlet:
    def __init__(self, deliver: Deliver, key: str) -> None:
        self.deliver = deliver
        self.key = key

    def put(self, message: Message) -> Message:
        self.deliver(self.key, message)
        return message

    def put_payload(self, payload: bytes) -> None:
        """An encoded message (the 500 Hz stream), delivered as its bytes."""
        self.deliver(self.key, payload)  # type: ignore[arg-type]


@dataclass
class FakeRuntime:
    """What a service uses of a ServiceRuntime; posted handlers run on one loop thread, and
    what the service publishes goes to `deliver`.

    The loop is `run` on a thread of its own, or the test itself: `run_pending` and `run_until`
    run posted handlers on the calling thread, so a test steps a service's loop by hand."""

    deliver: Deliver
    keys: RigKeys = field(default_factory=lambda: RigKeys("fake"))
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("bellabot.fake"))
    counters: Counters = field(default_factory=Counters)
    stop: threading.Event = field(default_factory=threading.Event)
    inbox: queue.Queue = field(default_factory=queue.Queue)
    # The informing queryables the test serves, by topic name (None: nobody answered).
    answers: dict[str, Callable[[], Message | None]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.limited = RateLimitedLog(self.log)

    def publisher(self, topic: Topic, **fields: str | int) -> FakeOutlet:
        return FakeOutlet(self.deliver, topic.key(self.keys.rig, **fields))

    def post(self, handler: Callable[..., Any], *args: Any) -> None:
        self.inbox.put((handler, args))

    def belief(self, on_waiting: Callable[[int], None], deadline_s: float | None = None) -> Belief:
        """The map's belief, answered at once: the default head, unmorphed."""
        return Belief.of(load_array_spec(), None)

    def ask(self, topic: Topic, timeout_s: float) -> Message | None:
        answer = self.answers.get(topic.name)
        return answer() if answer is not None else None

    def run(self, tick: Callable[[], None], tick_period_s: float) -> None:
        next_tick = time.monotonic()
        while not self.stop.is_set():
            try:
                handler, args = self.inbox.get(timeout=max(0.0, next_tick - time.monotonic()))
            except queue.Empty:
                pass
            else:
                handler(*args)
            if time.monotonic() >= next_tick:
                next_tick = time.monotonic() + tick_period_s
                tick()

    def run_pending(self) -> int:
        """Run the handlers posted so far, on this thread; how many ran."""
        ran = 0
        while True:
            try:
                handler, args = self.inbox.get_nowait()
            except queue.Empty:
                return ran
            handler(*args)
            ran += 1

    def run_until(self, condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
        """Run posted handlers on this thread as they arrive until condition() holds; False if
        it still does not after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            try:
                handler, args = self.inbox.get(timeout=min(remaining, 0.01))
            except queue.Empty:
                continue
            handler(*args)
        return True


class KeepingRuntime(FakeRuntime):
    """A FakeRuntime that keeps what the service publishes, in order, in `sent`."""

    def __init__(self, rig: str = "fake", log: str = "bellabot.fake") -> None:
        self.sent: list[object] = []
        super().__init__(self._keep, RigKeys(rig), logging.getLogger(log))

    def _keep(self, key: str, message: Message) -> None:
        self.sent.append(message)


def recording_runtime(sent: list[tuple[str, Any]]) -> FakeRuntime:
    """A FakeRuntime whose outlets append (the publishing thread's name, message) to `sent`."""
    return FakeRuntime(lambda key, message: sent.append((threading.current_thread().name, message)))


@contextmanager
def shut_down_after(service: Any, device: Any) -> Iterator[None]:
    """The service shut down when the block ends, the fake device's `hold` released first (a
    worker waiting on it would otherwise wait out the hold's limit)."""
    try:
        yield
    finally:
        if device.hold is not None:
            device.hold.set()
        service.shutdown()


class FakeRig:
    """The devices and services around the orchestrator, answering what it sends."""

    def __init__(self, **config: Any) -> None:
        self.runtime = FakeRuntime(self.deliver)
        self.sent: list[Sent] = []
        self.lock = threading.Lock()
        self.timers: list[threading.Timer] = []
        self.pose = (np.array(START_XYZ), np.array(START_QUAT))
        self.pose_seq = 0
        self.contact_seq = 0
        self.exploring: int | None = None
        # Puts on these keys wait for the event (a stuck publisher), or raise.
        self.stall: dict[str, threading.Event] = {}
        self.stalled = threading.Event()
        self.breaks: dict[str, Exception] = {}
        # The neck answers no command while this is set (its heartbeat goes on).
        self.neck_deaf = False
        # Services whose heartbeat stops (frozen, as SIGSTOPped ones are), and whose commands
        # go unanswered.
        self.frozen: set[str] = set()
        # How long the fake devices take (s): a test of many trials may make them quicker.
        self.motion_s = MOTION_S
        self.contact_after_s = CONTACT_AFTER_S
        self.explore_step_mm = EXPLORE_STEP_MM
        # The camera's frame comes this long after the capture request (its settle and clock),
        # at most when it answers.
        self.frame_wait_s = FRAME_WAIT_S
        # The neck's poses say its estop latch holds; the neck refuses moves for its latch.
        self.pose_estop = False
        self.neck_refuses = ""
        # Active placement: the learner's touches, asked for in turn; whether an emulator
        # stands each asked-for ball (as the sim does) or a test plays the operator.
        self.touches: list[PlacementMsg] = []
        self.touches_asked = 0
        self.emulated_balls = True
        self.standing: PlacementMsg | None = None
        # Touches (whisker, angle) whose emulated ball no spot suits, and the touches the
        # orchestrator refused to the learner, in order (the fake learner asks for them no more).
        self.unreachable: set[tuple[int, float]] = set()
        self.refused: list[tuple[int, float]] = []
        # Contacts (by seq) met by another whisker than the ball's; refusals the whiskers
        # service gives the next radial calibration presses (then it takes them).
        self.elsewhere: set[int] = set()
        # Contacts (by seq) met this many degrees off the angle the ball was placed for.
        self.off_angle: dict[int, float] = {}
        self.press_refusals: list[str] = []
        # The deap board: how long after a command its state says so, whether HV comes on in a
        # powered mode (off: the gate stays closed), and since when its state said it whisks.
        self.deap_state_after_s = DEAP_STATE_AFTER_S
        self.board_powers = True
        self.whisking_since: float | None = None
        self.runtime.answers["learner_placement"] = self.next_touch
        self.orchestrator = Orchestrator(self.runtime, OrchestratorConfig(**config))

    # ------------------------------------------------------------ what the orchestrator sends

    def deliver(self, key: str, message: Message) -> None:
        if key in self.breaks:
            raise self.breaks[key]
        if key in self.stall:
            self.stalled.set()
            self.stall[key].wait()
        with self.lock:
            self.sent.append(Sent(time.monotonic(), key, message, threading.current_thread().name))
        keys = self.runtime.keys
        if isinstance(message, NeckCmdMsg):
            self.on_neck(message)
        elif isinstance(message, WhiskersCmdMsg):
            self.on_whiskers(message)
        elif isinstance(message, DeapCmdMsg):
            if "deap" not in self.frozen:
                self.later(self.deap_state_after_s, self.deap_state, message.mode)
        elif isinstance(message, CaptureMsg):
            frame_t_ns = time.time_ns() + round(min(self.frame_wait_s, self.motion_s) * 1e9)
            self.later(self.motion_s, self.observe, message, frame_t_ns)
        elif isinstance(message, StateMsg) and message.phase is Phase.WAIT_BALL:
            self.standing = message.placement
            named = message.protocol == "active" or message.placement is not None
            if self.emulated_balls and named:
                self.later(self.motion_s, self.place_ball, message.trial, message.placement)
        elif isinstance(message, TouchRefusedMsg):
            self.refused.append((message.whisker, message.angle_deg))
        assert key in (
            keys.neck_cmd,
            keys.deap_cmd,
            keys.whiskers_cmd,
            keys.camera_cmd,
            keys.orchestrator_state,
            keys.trial,
            keys.refused_touch,
        ), key

    def later(self, delay_s: float, action: Callable[..., None], *args: Any) -> None:
        timer = threading.Timer(delay_s, action, args)
        timer.daemon = True
        self.timers.append(timer)
        timer.start()

    def next_touch(self) -> PlacementMsg | None:
        """The touches in turn, those refused left out (all refused: in turn again)."""
        if not self.touches:
            return None
        turn = [
            self.touches[(self.touches_asked + i) % len(self.touches)]
            for i in range(len(self.touches))
        ]
        open_ = [t for t in turn if (t.whisker, t.angle_deg) not in self.refused]
        touch = (open_ or turn)[0]
        self.touches_asked += 1
        return touch

    def place_ball(self, trial: int, placement: PlacementMsg | None = None) -> None:
        touch = None if placement is None else (placement.whisker, placement.angle_deg)
        ball = BallReadyMsg(
            t_ns=time.time_ns(),
            trial=trial,
            placement=placement,
            unreachable=touch in self.unreachable,
        )
        self.orchestrator.rig.on_ball(ball)

    def answer(self, handler: Callable[..., None], message: Message) -> None:
        self.runtime.post(handler, message)

    def publish_pose(self) -> None:
        self.pose_seq += 1
        xyz, quat = self.pose
        pose = NeckPoseMsg(
            seq=self.pose_seq,
            t_ns=time.time_ns(),
            xyz_mm=xyz.tolist(),
            quat=quat.tolist(),
            moving=False,
            estop=self.pose_estop,
        )
        self.answer(self.orchestrator.rig.on_pose, pose)

    def reply(self, command: NeckCmdMsg, ok: bool = True, error: str = "") -> None:
        xyz, quat = self.pose
        reply = NeckReplyMsg(
            request_id=command.request_id,
            command=command.command,
            ok=ok,
            error=error,
            xyz_mm=xyz.tolist(),
            quat=quat.tolist(),
            finished_t_ns=time.time_ns(),
        )
        self.answer(self.orchestrator.rig.on_reply, reply)

    def beat(self) -> None:
        """Every service's heartbeat but the frozen ones', as their health brings it."""
        for service in RIG_SERVICES:
            if service not in self.frozen:
                self.orchestrator.rig.on_health(heartbeat(service, "fake"))

    def on_neck(self, command: NeckCmdMsg) -> None:
        if self.neck_deaf or "neck" in self.frozen:
            return
        if command.command is NeckCommand.ACK:
            self.later(self.motion_s, self.reply, command)
        elif command.command is NeckCommand.MOVE:
            self.later(self.motion_s, self.moved, command)
        elif command.command is NeckCommand.EXPLORE:
            self.exploring = command.request_id
            self.later(self.contact_after_s, self.touch, command)
            self.later(EXPLORE_STEP_S, self.advance, command.request_id)
        elif self.exploring is not None:
            explore, self.exploring = self.exploring, None
            self.later(self.motion_s, self.reply, NeckCmdMsg(request_id=explore, command="explore"))

    def advance(self, explore: int) -> None:
        """An explore's step: the head a little further on, its pose published (as the logger
        streams it), until the explore ends or the neck stops answering."""
        if self.exploring != explore or self.neck_deaf or "neck" in self.frozen:
            return
        xyz, quat = self.pose
        self.pose = (xyz + np.array([0.0, 0.0, -self.explore_step_mm]), quat)
        self.publish_pose()
        self.later(EXPLORE_STEP_S, self.advance, explore)

    def moved(self, command: NeckCmdMsg) -> None:
        if self.neck_refuses:
            self.reply(command, ok=False, error=self.neck_refuses)
            return
        self.pose = (np.array(command.xyz_mm), np.array(command.quat))
        self.publish_pose()
        self.reply(command)

    def deap_state(self, mode: DeapMode) -> None:
        """The board's state after a command, as the deap service publishes it."""
        powered = self.board_powers and mode is not DeapMode.OFF
        if powered and mode is DeapMode.WHISK and self.whisking_since is None:
            self.whisking_since = time.monotonic()
        volts = [0.0] * WHISKERS
        state = DeapStateMsg(
            mode=mode,
            hv_enabled=powered,
            setpoints_v=volts,
            measured_v=volts,
            watchdog_tripped=False,
            lease_expired=False,
            armed=powered,
            closed_because="" if powered else "not armed",
            status_t_ns=time.time_ns(),
        )
        self.answer(self.orchestrator.rig.on_deap_state, state)

    def touch(self, explore: NeckCmdMsg) -> None:
        if self.exploring != explore.request_id:
            return
        self.contact_seq += 1
        now = time.time_ns()
        contact = ContactMsg(
            seq=self.contact_seq,
            whisker=self.touched_whisker(),
            angle_deg=(self.standing.angle_deg if self.standing else 5.0)
            + self.off_angle.get(self.contact_seq, 0.0),
            onset_frame_seq=self.contact_seq,
            onset_t_ns=now,
            detected_t_ns=now,
            magnitude=900.0,
            samples_above=5,
        )
        self.answer(self.orchestrator.rig.on_contact, contact)
        if "learner" in self.frozen:
            return
        bias = BiasMsg(
            contact_seq=contact.seq,
            estimate_mm=[10.0, 5.0],
            bias_mm=[0.0, 0.0],
            target_mm=[10.0, 5.0],
            learner="paper",
            updates=contact.seq - 1,
            onset_t_ns=now,
        )
        self.answer(self.orchestrator.rig.on_bias, bias)

    def touched_whisker(self) -> int:
        whisker = self.standing.whisker if self.standing else 1 + self.contact_seq % 20
        return whisker % 20 + 1 if self.contact_seq in self.elsewhere else whisker

    def on_whiskers(self, command: WhiskersCmdMsg) -> None:
        if "whiskers" in self.frozen:
            return
        pressed = command.command is WhiskersCommand.CALIBRATE_RADIUS
        status = WhiskersStatusMsg(
            request_id=command.request_id,
            armed=command.command is WhiskersCommand.ARM,
            baseline_ready=True,
            thresholds=[1.0] * 20,
            link_up=True,
            refusal=self.press_refusals.pop(0) if pressed and self.press_refusals else "",
        )
        self.later(self.motion_s, self.answer, self.orchestrator.rig.on_whiskers_status, status)

    def observe(self, request: CaptureMsg, frame_t_ns: int) -> None:
        if "camera" in self.frozen:
            return
        observation = ObservationMsg(
            request_id=request.request_id,
            trial=request.trial,
            contact_seq=request.contact_seq,
            detected=True,
            error_mm=[1.0, -1.0],
            frame_t_ns=frame_t_ns,
            learning=request.learning,
        )
        self.answer(self.orchestrator.rig.on_observation, observation)
        if request.learning == "frozen":
            return  # the learner learns nothing from it and publishes no update
        update = LearnerUpdateMsg(
            trial=request.trial,
            contact_seq=request.contact_seq,
            learner="paper",
            updates=request.contact_seq,
            error_mm=[1.0, -1.0],
            weights=[[0.0, 0.0]],
        )
        self.answer(self.orchestrator.rig.on_update, update)

    # ------------------------------------------------------------ what a test looks at

    def of(self, kind: type[Message], since: float = 0.0) -> list[Sent]:
        with self.lock:
            return [s for s in self.sent if isinstance(s.message, kind) and s.t >= since]

    def deap(self, since: float = 0.0) -> list[Sent]:
        return self.of(DeapCmdMsg, since)

    def states(self, since: float = 0.0) -> list[StateMsg]:
        return [s.message for s in self.of(StateMsg, since)]

    def trials(self) -> list[TrialMsg]:
        return [s.message for s in self.of(TrialMsg)]

    def phase(self) -> str:
        states = self.states()
        return states[-1].phase.value if states else ""


@contextmanager
def running(rig: FakeRig) -> Iterator[FakeRig]:
    """The orchestrator's loop (handlers and tick) on a thread, the whiskers up and a pose known,
    as `run()` would have it; stopped and joined after."""
    orchestrator = rig.orchestrator
    loop = threading.Thread(
        target=rig.runtime.run,
        args=(orchestrator.tick, orchestrator.config.lease_s / 3),
        daemon=True,
    )
    loop.start()
    beating = threading.Event()

    def heartbeats() -> None:
        while not beating.wait(HEARTBEAT_S):
            rig.beat()

    heart = threading.Thread(target=heartbeats, name="heartbeats", daemon=True)
    rig.beat()
    heart.start()
    rig.on_whiskers(WhiskersCmdMsg(command=WhiskersCommand.DISARM))
    rig.publish_pose()
    try:
        yield rig
    finally:
        for event in rig.stall.values():
            event.set()
        rig.breaks.clear()
        orchestrator.shutdown()
        rig.runtime.stop.set()
        beating.set()
        heart.join(timeout=5.0)
        loop.join(timeout=5.0)
        for timer in rig.timers:
            timer.cancel()
