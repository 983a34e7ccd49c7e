"""The orchestrator's side of the rig: what it asks of each service, and the answers it waits for.

`RigClient` is the one place the orchestrator talks to the rig. Its inbound handlers run on
zenoh's threads and only store what arrives (bounded), note when each service was last heard
(its messages, and its health: every service's heartbeat) and wake the waiters; every request
method runs on the trial thread, sends, and waits for the answer by request id or contact
sequence with a timeout (a lost message fails the trial instead of hanging it). A wait renews the
deap lease only while the services it waits on (and the deap itself, while the trial needs HV)
are heard: one silent for `silence_s` ends the wait at once with HV off and the arm stopped
(`ServiceSilent`), so waiting never keeps HV on, and a trial that stalls stops renewing. The
operator's say over the run (`RunControl`: pause, stop) is consulted on every deap command, so a
pause and a trial's arm leave in a definite order.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from bellabot.common.bounded import Recent
from bellabot.common.estop import ESTOP_LATCHED
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.belief import Belief
from bellabot.common.science.orient import move_duration_s, pose_between
from bellabot.common.science.transforms import quat_angle_deg
from bellabot.common.wire import topics
from bellabot.common.wire.codec import DecodeError
from bellabot.common.wire.messages import (
    BallReadyMsg,
    BiasMsg,
    CaptureMsg,
    ContactMsg,
    DeapCmdMsg,
    DeapMode,
    DeapStateMsg,
    EstopMsg,
    HealthMsg,
    LearnerUpdateMsg,
    NeckCmdMsg,
    NeckCommand,
    NeckPoseMsg,
    NeckReplyMsg,
    ObservationMsg,
    Phase,
    PlacementMsg,
    TouchRefusedMsg,
    WhiskersCmdMsg,
    WhiskersCommand,
    WhiskersStatusMsg,
)
from bellabot.services.orchestrator.config import OrchestratorConfig

T = TypeVar("T")
# Replies, biases, observations and updates kept while waiting for the one a trial needs: far
# more than one trial ever has in flight, and a bound on what a flood of strays can take.
MAILBOX_LIMIT = 256
# Contacts and poses kept (the pose at a contact's onset is looked up among the latest).
RECENT_CONTACTS = 64
RECENT_POSES = 400
# Two poses of the stream further apart than this (ns) are not joined into the pose between them:
# the logger sends one every 10 ms, a longer silence may hide a stop and a start.
POSE_JOIN_GAP_NS = 50_000_000
# How long the contact detector may take to confirm it is armed (s).
ARM_TIMEOUT_S = 2.0
# How long a trial waits for the neck's pose before it gives up on knowing where the head is.
POSE_TIMEOUT_S = 5.0
# How long an active run's trial waits for the learner to say where its ball goes (s).
PLACEMENT_TIMEOUT_S = 5.0
# How long a run's start waits for the map to say what it believes (the orient's depth).
BELIEF_TIMEOUT_S = 30.0
# A wait looks at least this often (s) whether what it waits on still progresses.
SILENCE_POLL_S = 0.05
# The head moved (mm, or degrees of turn) between two poses: the arm's motion progresses.
POSE_ADVANCE_MM = 0.01
POSE_ADVANCE_DEG = 0.01
# The services a trial needs; a run goes on only while each is heard.
RIG_SERVICES = ("whiskers", "deap", "neck", "camera", "map", "learner")


class TrialFailed(Exception):
    """A trial could not complete (no contact, a refused move, a lost message, no ball seen)."""


class ServiceSilent(TrialFailed):
    """A service the trial was waiting on showed no progress for the silence limit: HV went off
    and the arm was told to stop before this was raised; the run pauses in FAULT."""

    def __init__(self, service: str, what: str, silence_s: float) -> None:
        sign = (
            "no reply and its pose did not advance"
            if service == "neck"
            else "nothing heard from it"
        )
        super().__init__(
            f"the {service} service fell silent ({sign} for more than {silence_s:g} s) while "
            f"waiting for {what}"
        )
        self.service = service


class Stopped(Exception):
    """The operator stopped the run."""


@dataclass
class RunControl:
    """The operator's say over a run, under one condition: the control queries set it (on the
    loop), the trial thread waits on it."""

    condition: threading.Condition = field(default_factory=threading.Condition)
    paused: bool = False
    stop_requested: bool = False
    # The operator said `ctl ball-placed` since the trial asked for its ball.
    ball_placed: bool = False
    # The latest ball the emulator stood for a trial (BallReadyMsg: its trial, the touch it was
    # asked for, whether that whisker meets it first).
    emulator_ball: BallReadyMsg | None = None
    # The operator said `ctl ball-unreachable` since the trial asked for its ball.
    ball_unreachable: bool = False
    # What a paused run announces: the operator's pause, or a fault that paused it.
    pause_phase: Phase = Phase.PAUSED
    pause_reason: str = ""
    # Why the emergency stop holds ("" while released): it pauses the run, and nothing resumes
    # it until it is released.
    estop: str = ""

    @property
    def holding(self) -> bool:
        """Paused or stopping: nothing may need HV or move."""
        return self.paused or self.stop_requested


def _recent() -> Recent:
    return Recent(MAILBOX_LIMIT)


def moved(before: NeckPoseMsg, after: NeckPoseMsg) -> bool:
    """The head moved between two poses (by position or by turn)."""
    shift = float(np.linalg.norm(np.subtract(after.xyz_mm, before.xyz_mm)))
    return shift > POSE_ADVANCE_MM or quat_angle_deg(before.quat, after.quat) > POSE_ADVANCE_DEG


@dataclass
class Mailbox:
    """The latest messages of each kind (bounded), with a condition to wait on."""

    condition: threading.Condition = field(default_factory=threading.Condition)
    neck_replies: Recent[int, NeckReplyMsg] = field(default_factory=_recent)
    contacts: deque[ContactMsg] = field(default_factory=lambda: deque(maxlen=RECENT_CONTACTS))
    # Every contact ever received: an explore waits for this to pass what it had seen.
    contacts_seen: int = 0
    biases: Recent[int, BiasMsg] = field(default_factory=_recent)
    observations: Recent[int, ObservationMsg] = field(default_factory=_recent)
    updates: Recent[int, LearnerUpdateMsg] = field(default_factory=_recent)
    whiskers_status: WhiskersStatusMsg | None = None
    # The deap board's latest state, and how many were ever heard: a wait for the board to whisk
    # takes only a state heard after its command.
    deap_state: DeapStateMsg | None = None
    deap_states_seen: int = 0
    poses: deque[NeckPoseMsg] = field(default_factory=lambda: deque(maxlen=RECENT_POSES))

    def add_contact(self, contact: ContactMsg) -> None:
        """Keep a contact (call under the condition, e.g. through put)."""
        self.contacts.append(contact)
        self.contacts_seen += 1

    def contact_after(self, seen: int) -> ContactMsg | None:
        """The first contact after the first `seen` ones, if it arrived (and is still kept)."""
        newer = self.contacts_seen - seen
        if newer <= 0 or newer > len(self.contacts):
            return None
        return self.contacts[-newer]

    def put(self, store: Callable[[], None]) -> None:
        with self.condition:
            store()
            self.condition.notify_all()


class RigClient:
    """Requests to the rig's services and the answers to them, for one orchestrator."""

    def __init__(
        self, runtime: ServiceRuntime, config: OrchestratorConfig, control: RunControl
    ) -> None:
        self.runtime = runtime
        self.config = config
        self.control = control
        self.mail = Mailbox()
        self.neck = runtime.publisher(topics.NECK_CMD)
        self.deap = runtime.publisher(topics.DEAP_CMD)
        self.whiskers = runtime.publisher(topics.WHISKERS_CMD)
        self.camera = runtime.publisher(topics.CAMERA_CMD)
        self.refused_touches = runtime.publisher(topics.REFUSED_TOUCH)
        self.request_id = 0
        # Where the arm's last reply left the head, and what the moves since the orchestrator
        # last zeroed this physically needed (s): a trial's record splits each phase by it.
        self.arm_pose: tuple[np.ndarray, np.ndarray] | None = None
        self.motion_s = 0.0
        # What the trial needs of the deap board now, and when its lease was last renewed.
        self.deap_mode = DeapMode.OFF
        self.lease_renewed = 0.0
        # When each service was last heard (monotonic s), counted from when we began listening,
        # and when the arm last progressed (a reply, or a pose that moved).
        self.listening_since = time.monotonic()
        self.heard: dict[str, float] = {}
        self.arm_progressed = -float("inf")
        self.last_pose: NeckPoseMsg | None = None
        # The emergency stop as the deap and the neck report it (service → latched).
        self.estop_reported: dict[str, bool] = {}

    def listen(self) -> None:
        """Subscribe the inbound handlers. Each only files what arrived in the mailbox and wakes
        the trial thread, so they run inline on zenoh's thread: the trial hears a contact, a
        bias or the arm's reply without waiting for the loop to wake first."""
        for topic, handler in (
            (topics.NECK_REPLY, self.on_reply),
            (topics.NECK_POSE, self.on_pose),
            (topics.CONTACT, self.on_contact),
            (topics.BIAS, self.on_bias),
            (topics.OBSERVATION, self.on_observation),
            (topics.LEARNER_UPDATE, self.on_update),
            (topics.WHISKERS_STATUS, self.on_whiskers_status),
            (topics.SIM_BALL_READY, self.on_ball),
            (topics.DEAP_STATE, self.on_deap_state),
        ):
            self.runtime.subscribe(topic, handler, inline=True)
        self.runtime.subscribe(topics.ESTOP, self.on_estop)  # on the loop: it sends
        self.runtime.subscribe(topics.HEALTH, self.on_health, inline=True, service="*")
        self.listening_since = time.monotonic()

    # ------------------------------------------------------------ inbound (zenoh's thread)

    def on_reply(self, reply: NeckReplyMsg) -> None:
        self.note_heard("neck")
        self.arm_progressed = time.monotonic()
        self.mail.put(lambda: self.mail.neck_replies.put(reply.request_id, reply))

    def on_contact(self, contact: ContactMsg) -> None:
        self.note_heard("whiskers")
        self.mail.put(lambda: self.mail.add_contact(contact))

    def on_bias(self, bias: BiasMsg) -> None:
        self.note_heard("learner")
        self.mail.put(lambda: self.mail.biases.put(bias.contact_seq, bias))

    def on_observation(self, observation: ObservationMsg) -> None:
        self.note_heard("camera")
        self.mail.put(lambda: self.mail.observations.put(observation.request_id, observation))

    def on_update(self, update: LearnerUpdateMsg) -> None:
        self.note_heard("learner")
        self.mail.put(lambda: self.mail.updates.put(update.contact_seq, update))

    def on_whiskers_status(self, status: WhiskersStatusMsg) -> None:
        self.note_heard("whiskers")
        self.mail.put(lambda: setattr(self.mail, "whiskers_status", status))

    def on_pose(self, pose: NeckPoseMsg) -> None:
        self.note_heard("neck")
        self.note_estop("neck", pose.estop)
        last, self.last_pose = self.last_pose, pose
        if last is None or moved(last, pose):
            self.arm_progressed = time.monotonic()
        self.mail.put(lambda: self.mail.poses.append(pose))

    def on_deap_state(self, state: DeapStateMsg) -> None:
        self.note_heard("deap")
        self.note_estop("deap", state.estop)
        self.mail.put(lambda: self._file_deap_state(state))

    def _file_deap_state(self, state: DeapStateMsg) -> None:
        self.mail.deap_state = state
        self.mail.deap_states_seen += 1

    def on_health(self, health: HealthMsg) -> None:
        """Every service's heartbeat (its health, a few times a second)."""
        self.note_heard(health.service)

    def on_estop(self, command: EstopMsg) -> None:
        """The operator's emergency stop (also sent straight to the deap and the neck): an
        engage pauses the run at once; only a release lets it be resumed."""
        if command.engage:
            self.hold_for_estop(f"estop latched by {command.sender or 'an unstamped sender'}")
        else:
            with self.control.condition:
                self.control.estop = ""

    def hold_for_estop(self, why: str) -> None:
        """Pause the run for the emergency stop, HV off at once."""
        with self.control.condition:
            self.control.estop = why
            self.control.paused = True
            self.control.pause_phase = Phase.PAUSED
            self.control.pause_reason = (
                f"{why}: `bellabot ctl estop --release`, then `bellabot ctl resume`"
            )
            self.send_deap(DeapMode.OFF, arm=False)
            self.control.condition.notify_all()
        self.wake()

    def note_heard(self, service: str) -> None:
        self.heard[service] = time.monotonic()

    def note_estop(self, service: str, latched: bool) -> None:
        """What the deap and the neck say of their latches: an orchestrator that missed the
        estop (it restarted) pauses for it all the same, and one that missed its release
        learns it once neither latch holds any more."""
        before = self.estop_reported.get(service)
        if before == latched:
            return
        self.estop_reported[service] = latched
        if latched and not self.control.estop:
            self.runtime.post(self.hold_for_estop, f"estop latched (the {service} says so)")
        elif before and not any(self.estop_reported.values()):
            with self.control.condition:
                self.control.estop = ""

    def estop_latched(self) -> str:
        """Why the emergency stop holds ("" if neither the operator's command nor the deap's
        and the neck's latches say it does)."""
        latched = [name for name, on in self.estop_reported.items() if on]
        if self.control.estop:
            return self.control.estop
        return f"estop latched (the {' and the '.join(latched)} say so)" if latched else ""

    def silent(self, services: tuple[str, ...], progress: bool = False) -> str | None:
        """The first of these services not heard for the silence limit, or None. With
        `progress`, the neck counts only by its arm's progress: a reply, or a pose that moved
        (a neck that answers but whose arm stands still is no progress)."""
        now = time.monotonic()
        for service in services:
            last = self.heard.get(service, -float("inf"))
            if progress and service == "neck":
                last = self.arm_progressed
            if now - max(last, self.listening_since) > self.config.silence_s:
                return service
        return None

    def on_ball(self, ball: BallReadyMsg) -> None:
        """The emulator stood the ball a trial asked for (an active run waits for it); where, it
        does not say."""
        if ball.trial is None:
            return
        with self.control.condition:
            self.control.emulator_ball = ball
            self.control.condition.notify_all()

    def wake(self) -> None:
        """Let every waiter look again (the operator paused or stopped the run)."""
        with self.mail.condition:
            self.mail.condition.notify_all()

    # ------------------------------------------------------------ waiting (the trial thread)

    def wait_for(
        self, find: Callable[[], T | None], timeout_s: float, what: str, waits_on: tuple[str, ...]
    ) -> T:
        """Wait for what `find` finds, renewing the lease meanwhile only while what it `waits_on`
        progresses (the arm's replies or its pose advancing, the other services heard; the deap
        too, while the trial needs HV); ServiceSilent, with HV already off and the arm told to
        stop, once one does not; Stopped once the process is told to stop (the service waited
        for may be stopping too)."""
        deadline = time.monotonic() + timeout_s
        self.arm_progressed = max(self.arm_progressed, time.monotonic())  # the wait starts now
        while True:
            if self.runtime.stop.is_set():
                raise Stopped
            with self.mail.condition:
                found = find()
                if found is not None:
                    return found
                silent = self.silent(waits_on + self.hv_needs(), progress=True)
                if silent is None:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise TrialFailed(f"timed out waiting for {what}")
                    self.mail.condition.wait(min(remaining, SILENCE_POLL_S))
            if silent is not None:
                self.halt()
                raise ServiceSilent(silent, what, self.config.silence_s)
            self.renew_lease()

    def hv_needs(self) -> tuple[str, ...]:
        """The services the trial's HV needs heard besides what it waits on: the deap's own."""
        return () if self.deap_mode is DeapMode.OFF else ("deap",)

    def halt(self) -> None:
        """HV off at once and the arm told to stop (a wait found a service silent)."""
        self.set_deap(DeapMode.OFF)
        self.stop_neck()

    def settle(self, seconds: float) -> None:
        """Let the rig settle for a while, the lease renewed while the deap is heard."""
        until = time.monotonic() + seconds
        self.wait_for(
            lambda: True if time.monotonic() >= until else None,
            seconds + 1.0,
            "the actuators to settle",
            (),
        )

    # ------------------------------------------------------------ the HV lease

    def start_whisking(self) -> None:
        """Arm and whisk, and wait for the board to say so (HV on, WHISK) in a state heard after
        the command: the head must not set off, nor the baseline be taken, with the whiskers at
        rest (on a loaded machine the board's first update came up to 0.15 s late)."""
        self.until_whisking(self.ask_to_whisk())

    def arm_and_whisk(self) -> None:
        """Arm the contact detector and start whisking together, and wait for both: an
        explore sets off once the detector watches and the board whisks, not one after the
        other."""
        armed = self.whiskers_ask(WhiskersCommand.ARM, lambda s: s.armed)
        whisking = self.ask_to_whisk()
        self.wait_for(armed, ARM_TIMEOUT_S, "the contact detector to arm", ("whiskers",))
        self.until_whisking(whisking)

    def ask_to_whisk(self) -> Callable[[], DeapStateMsg | bool | None]:
        """Arm and whisk; a finder for a state heard after the command that says the board
        whisks (False once the run pauses or stops: HV stays off)."""
        with self.mail.condition:
            seen = self.mail.deap_states_seen

        def whisking() -> DeapStateMsg | bool | None:
            if self.control.holding:
                return False  # paused or stopping: HV is off, the board will not whisk
            state = self.mail.deap_state
            if self.mail.deap_states_seen <= seen or state is None:
                return None
            return state if state.mode is DeapMode.WHISK and state.hv_enabled else None

        self.set_deap(DeapMode.WHISK, arm=True)
        return whisking

    def until_whisking(self, whisking: Callable[[], DeapStateMsg | bool | None]) -> None:
        found = self.wait_for(
            whisking, self.config.timeouts.whisk_s, "the board to whisk", ("deap",)
        )
        if found is False:
            raise TrialFailed("paused before the board whisked")

    def set_deap(self, mode: DeapMode, arm: bool = False) -> None:
        """What the trial needs of the board from now on; `arm` at the start of a whisking
        phase (HV comes on only after an arm). Paused or stopping, it is off regardless."""
        with self.control.condition:
            self.deap_mode = mode
            self.send_deap(mode, arm)

    def renew_lease(self) -> None:
        """From the trial thread's waits: renew the lease while the trial needs HV."""
        if time.monotonic() - self.lease_renewed < self.config.lease_s / 3:
            return
        with self.control.condition:
            if self.deap_mode is not DeapMode.OFF:
                self.send_deap(self.deap_mode, arm=False)

    def send_deap(self, mode: DeapMode, arm: bool) -> None:
        """Send (the control's lock held, so a pause and a trial's arm leave in a definite
        order)."""
        if self.control.holding:
            mode = DeapMode.OFF
        self.deap.put(
            DeapCmdMsg(
                mode=mode,
                frequency_hz=self.config.whisk_hz,
                amplitude_deg=self.config.whisk_amplitude_deg,
                lease_s=self.config.lease_s,
                arm=arm and mode is not DeapMode.OFF,
            )
        )
        self.lease_renewed = time.monotonic()

    # ------------------------------------------------------------ the neck

    def next_request(self) -> int:
        self.request_id += 1
        return self.request_id

    def neck_send(self, command: NeckCommand, **fields: object) -> int:
        request_id = self.next_request()
        self.neck.put(NeckCmdMsg(request_id=request_id, command=command, **fields))
        return request_id

    def neck_reply(self, request_id: int, timeout_s: float, what: str) -> NeckReplyMsg:
        reply = self.wait_for(
            lambda: self.mail.neck_replies.pop(request_id), timeout_s, what, ("neck",)
        )
        if not reply.ok:
            if reply.error.startswith(ESTOP_LATCHED):
                # The neck heard the estop first: the run holds for it as if we had heard it.
                self.hold_for_estop(reply.error)
            raise TrialFailed(f"{what} refused: {reply.error}")
        self.arm_pose = (np.array(reply.xyz_mm), np.array(reply.quat))
        return reply

    def move(self, xyz: np.ndarray, quat: np.ndarray, timeout_s: float, what: str) -> NeckReplyMsg:
        """Move the head there; what the move physically needs is added to `motion_s`."""
        start = self.arm_pose or self.current_pose()
        request_id = self.neck_send(
            NeckCommand.MOVE,
            xyz_mm=[float(v) for v in xyz],
            quat=[float(v) for v in quat],
            speed_mm_s=self.config.move_speed_mm_s,
            ori_speed_deg_s=self.config.ori_speed_deg_s,
        )
        reply = self.neck_reply(request_id, timeout_s, what)
        self.motion_s += move_duration_s(
            start, self.arm_pose, self.config.move_speed_mm_s, self.config.ori_speed_deg_s
        )
        return reply

    def explore(self) -> int:
        """Start advancing the head (whisking already asked for); the explore's request id."""
        return self.neck_send(
            NeckCommand.EXPLORE,
            distance_mm=self.config.explore_mm,
            speed_mm_s=self.config.explore_speed_mm_s,
        )

    def stop_neck(self) -> None:
        self.neck_send(NeckCommand.STOP)

    def ack_neck(self) -> None:
        """A run starts: the neck may leave a fault latched by a lost controller link, if the
        controller answers now (else TrialFailed says why not)."""
        request_id = self.neck_send(NeckCommand.ACK)
        self.neck_reply(request_id, POSE_TIMEOUT_S, "the neck's acknowledgement")

    def current_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pose = self.wait_for(
            lambda: self.mail.poses[-1] if self.mail.poses else None,
            POSE_TIMEOUT_S,
            "the neck's pose",
            ("neck",),
        )
        return np.array(pose.xyz_mm), np.array(pose.quat)

    def pose_at(self, t_ns: int, fallback: NeckReplyMsg) -> tuple[np.ndarray, np.ndarray]:
        """The head pose at a past instant (the contact onset), from the pose stream: between
        the poses on either side of it, or the last before it when none came close after."""
        with self.mail.condition:
            poses = list(self.mail.poses)
        before = [p for p in poses if p.t_ns <= t_ns]
        if not before:
            return np.array(fallback.xyz_mm), np.array(fallback.quat)
        last = before[-1]
        following = next((p for p in poses if p.t_ns > t_ns), None)
        if following is not None and following.t_ns - last.t_ns <= POSE_JOIN_GAP_NS:
            return pose_between(
                (last.t_ns, last.xyz_mm, last.quat),
                (following.t_ns, following.xyz_mm, following.quat),
                t_ns,
            )
        return np.array(last.xyz_mm), np.array(last.quat)

    # ------------------------------------------------------------ the map

    def map_belief(self) -> Belief:
        """The map's belief: the orient's fixed depth, and the assumed shafts' lengths the
        radial routine holds its rod at fractions of."""

        def waiting(attempts: int) -> None:
            self.runtime.limited.warning(
                "belief", f"orchestrator: waiting for the map's belief (attempt {attempts})"
            )

        try:
            belief = self.runtime.belief(waiting, BELIEF_TIMEOUT_S)
        except DecodeError as exc:
            raise TrialFailed(f"the map's answer is no belief: {exc}") from None
        if belief is None:
            raise TrialFailed(f"the map told no belief within {BELIEF_TIMEOUT_S:.0f} s")
        return belief

    # ------------------------------------------------------------ the whiskers

    def stream_lost(self) -> bool:
        status = self.mail.whiskers_status
        return status is not None and not status.link_up

    def stream_flowing(self) -> bool:
        status = self.mail.whiskers_status
        return status is not None and status.link_up

    def whiskers_ready(self) -> bool:
        status = self.mail.whiskers_status
        return status is not None and status.baseline_ready

    def whiskers_ask(
        self, command: WhiskersCommand, done: Callable[[WhiskersStatusMsg], bool], **fields
    ) -> Callable[[], WhiskersStatusMsg | None]:
        """Send a whiskers command; a finder for the status that answers it."""
        request_id = self.next_request()
        self.whiskers.put(WhiskersCmdMsg(command=command, request_id=request_id, **fields))

        def answer() -> WhiskersStatusMsg | None:
            status = self.mail.whiskers_status
            if status is not None and status.request_id == request_id and done(status):
                return status
            return None

        return answer

    def baseline(self, duration_s: float, timeout_s: float) -> None:
        answer = self.whiskers_ask(
            WhiskersCommand.BASELINE, lambda s: s.baseline_ready, duration_s=duration_s
        )
        self.wait_for(answer, duration_s + timeout_s, "the whisker baseline", ("whiskers",))

    def calibrate_radius(self, contact: ContactMsg, radius_mm: float) -> str:
        """A radial calibration press: the whiskers service fits the contact's whisker to the
        rod's radius; its refusal in words ("" if it took it)."""
        answer = self.whiskers_ask(
            WhiskersCommand.CALIBRATE_RADIUS,
            lambda status: True,
            contact_seq=contact.seq,
            radius_mm=radius_mm,
        )
        calibrated = self.wait_for(
            answer, ARM_TIMEOUT_S, "the whiskers' calibration", ("whiskers",)
        )
        return calibrated.refusal

    def disarm_detector(self) -> None:
        self.whiskers.put(WhiskersCmdMsg(command=WhiskersCommand.DISARM))

    def contacts_seen(self) -> int:
        with self.mail.condition:
            return self.mail.contacts_seen

    # ------------------------------------------------------------ the learner and the camera

    def placement(self) -> PlacementMsg:
        """The touch the learner asks for next (an active run's training trial)."""
        try:
            answer = self.runtime.ask(topics.LEARNER_PLACEMENT, PLACEMENT_TIMEOUT_S)
        except DecodeError as exc:
            raise TrialFailed(f"the learner's answer is no placement: {exc}") from None
        if not isinstance(answer, PlacementMsg):
            raise TrialFailed(f"the learner proposed no placement within {PLACEMENT_TIMEOUT_S} s")
        return answer

    def another_placement(self, trial: int, refused: PlacementMsg) -> PlacementMsg:
        """Tell the learner the rig cannot give `refused`, and the touch it asks for instead:
        asked until its answer is another (the refusal and the query travel apart), within
        PLACEMENT_TIMEOUT_S."""
        self.refused_touches.put(
            TouchRefusedMsg(
                t_ns=time.time_ns(),
                trial=trial,
                whisker=refused.whisker,
                angle_deg=refused.angle_deg,
            )
        )
        deadline = time.monotonic() + PLACEMENT_TIMEOUT_S
        while True:
            answer = self.placement()
            same = (answer.whisker, answer.angle_deg) == (refused.whisker, refused.angle_deg)
            if not same or time.monotonic() > deadline or self.runtime.stop.wait(0.02):
                return answer

    def bias(self, contact: ContactMsg) -> BiasMsg:
        return self.learner_answer(
            self.mail.biases, contact, self.config.timeouts.orient_s, "the learner's bias"
        )

    def learner_answer(
        self, answers: Recent[int, T], contact: ContactMsg, timeout_s: float, what: str
    ) -> T:
        """The learner's answer to a contact (its bias, its update): only the learner is waited
        on (the map is off this path)."""
        return self.wait_for(lambda: answers.pop(contact.seq), timeout_s, what, ("learner",))

    def capture(
        self, trial: int, contact: ContactMsg, after_t_ns: int, depth_mm: float, frozen: bool
    ) -> ObservationMsg:
        """The camera's observation after the orient; `frozen` marks it not to be learned from.
        The time from the request to the frame the camera answered with (its settle, then its
        next frame on its own clock) is added to `motion_s`: the hardware's, not software's."""
        request_id = self.next_request()
        requested_t_ns = time.time_ns()
        self.camera.put(
            CaptureMsg(
                request_id=request_id,
                trial=trial,
                contact_seq=contact.seq,
                after_t_ns=after_t_ns,
                depth_mm=depth_mm,
                learning="frozen" if frozen else "learn",
            )
        )
        observation = self.wait_for(
            lambda: self.mail.observations.pop(request_id),
            self.config.timeouts.capture_s,
            "the camera",
            ("camera",),
        )
        if observation.detected:
            self.motion_s += max(observation.frame_t_ns - requested_t_ns, 0) / 1e9
        return observation

    def update(self, contact: ContactMsg) -> LearnerUpdateMsg:
        return self.learner_answer(
            self.mail.updates, contact, self.config.timeouts.capture_s, "the learner's update"
        )
