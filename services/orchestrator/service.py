"""The orchestrator: the behaviour cycle Explore → Recoil → Orient → Reset, one trial at a time.

A trial runs as straight-line code on its own thread; every wait is for a specific message (by
request id or contact sequence) with the phase's timeout, so a lost message ends the trial as
failed instead of hanging the rig. That thread, and only that thread, renews the deap lease while
it waits: a trial that stalls or dies stops renewing, and HV goes off with the lease. Operator
commands (start, pause, resume, stop, ball placed) arrive as queries and are answered at once.
Pause is a safe state: HV off at once, an explore under way stopped, no new motion until resume.
A trial that breaks faults the run (HV off, the arm stopped, a record saying why); a record that
cannot be written pauses the run and is kept until it can be.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.bounded import Recent
from bellabot.common.persist import append_json_line, write_json_atomic
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE, load_array_spec
from bellabot.common.science.orient import forward_axis, orient_pose, target_in_world
from bellabot.common.wire.messages import (
    MAX_LEASE_S,
    BiasMsg,
    CaptureMsg,
    ContactMsg,
    CtlReplyMsg,
    DeapCmdMsg,
    DeapMode,
    LearnerUpdateMsg,
    NeckCmdMsg,
    NeckCommand,
    NeckPoseMsg,
    NeckReplyMsg,
    ObservationMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
    StateMsg,
    TrialMsg,
    WhiskersCmdMsg,
    WhiskersCommand,
    WhiskersStatusMsg,
)

T = TypeVar("T")
# A lost reset command (say, the neck restarting) is sent again this many times in all.
RESET_ATTEMPTS = 3
# Replies, biases, observations and updates kept while waiting for the one a trial needs: far
# more than one trial ever has in flight, and a bound on what a flood of strays can take.
MAILBOX_LIMIT = 256
# Contacts and poses kept (the pose at a contact's onset is looked up among the latest).
RECENT_CONTACTS = 64
RECENT_POSES = 400


class PhaseTimeouts(BaseModel):
    """Longest each phase may take (s) before the trial is abandoned as failed."""

    model_config = ConfigDict(extra="forbid")

    baseline_s: float = Field(default=10.0, gt=0)
    wait_ball_s: float = Field(default=3600.0, gt=0)
    explore_s: float = Field(default=10.0, gt=0)
    recoil_s: float = Field(default=5.0, gt=0)
    orient_s: float = Field(default=10.0, gt=0)
    capture_s: float = Field(default=5.0, gt=0)
    reset_s: float = Field(default=15.0, gt=0)


class OrchestratorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # The fixed perpendicular distance of the map's estimate comes from the array file.
    array: Path = DEFAULT_ARRAY_FILE
    # "auto": the emulator places the ball; "confirm": wait for `bellabot ctl ball-placed`.
    ball: str = Field(default="auto", pattern="^(auto|confirm)$")
    # Explore: how far the head may advance looking for a contact, and how fast.
    explore_mm: float = Field(default=70.0, gt=0, le=300)
    explore_speed_mm_s: float = Field(default=60.0, gt=0, le=250)
    # Recoil: back off along the head's axis after a contact, for safety.
    recoil_mm: float = Field(default=10.0, ge=0, le=100)
    move_speed_mm_s: float = Field(default=200.0, gt=0, le=1000)
    ori_speed_deg_s: float = Field(default=150.0, gt=0, le=500)
    whisk_hz: float = Field(default=2.0, gt=0, le=20)
    whisk_amplitude_deg: float = Field(default=20.0, gt=0, le=45)
    # The whisker noise floor is learned this far behind the start pose (nothing to touch).
    baseline_backoff_mm: float = Field(default=50.0, ge=0, le=300)
    baseline_s: float = Field(default=1.5, gt=0, le=30)
    # Safety: while a trial needs HV its thread renews the deap lease every third of this (s);
    # the deap service drops HV lease_s after the last renewal (a stalled trial).
    lease_s: float = Field(default=1.0, ge=0.1, le=MAX_LEASE_S)
    # Run progress, saved atomically after every trial: a restarted orchestrator resumes from it.
    run_file: Path | None = None
    # Every trial record is appended here (fsync'd) as well as published.
    records_file: Path | None = None
    timeouts: PhaseTimeouts = PhaseTimeouts()


def _recent() -> Recent:
    return Recent(MAILBOX_LIMIT)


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


class TrialFailed(Exception):
    """A trial could not complete (no contact, a refused move, a lost message, no ball seen)."""


class StreamLost:
    """What the explore's wait finds when the whisker stream goes stale before any contact."""


class PausedNow:
    """What the explore's wait finds when the operator pauses before any contact."""


class RecordNotKept(Exception):
    """A trial record (or the run's progress) could not be written: the run pauses."""


class Stopped(Exception):
    """The operator stopped the run."""


class Orchestrator:
    def __init__(self, runtime: ServiceRuntime, config: OrchestratorConfig) -> None:
        self.runtime = runtime
        self.config = config
        self.depth_mm = load_array_spec(config.array).orient_depth_mm
        keys = runtime.keys
        self.neck = runtime.outlet(keys.neck_cmd)
        self.deap = runtime.outlet(keys.deap_cmd)
        self.whiskers = runtime.outlet(keys.whiskers_cmd)
        self.camera = runtime.outlet(keys.camera_cmd)
        self.state_out = runtime.outlet(keys.orchestrator_state)
        self.trials_out = runtime.outlet(keys.trial)
        self.mail = Mailbox()
        self.control = threading.Condition()
        self.phase = Phase.IDLE
        self.paused = False
        # What a paused run announces: the operator's pause, or a fault that paused it.
        self.pause_phase = Phase.PAUSED
        self.pause_reason = ""
        self.stop_requested = False
        self.ball_placed = False
        self.contacts_target = 0
        self.contacts_done = 0
        self.failed = 0
        self.trial = 0
        self.last_error: float | None = None
        self.request_id = 0
        # What the trial needs of the deap board now, and when its lease was last renewed.
        self.deap_mode = DeapMode.OFF
        self.lease_renewed = 0.0
        self.start_pose: tuple[np.ndarray, np.ndarray] | None = None
        self.worker: threading.Thread | None = None
        self.resumed = False
        # Records published but not yet on disk (the disk was full): written before the next.
        self.unwritten: list[TrialMsg] = []

    # ------------------------------------------------------------ inbound

    def on_reply(self, reply: NeckReplyMsg) -> None:
        self.mail.put(lambda: self.mail.neck_replies.put(reply.request_id, reply))

    def on_contact(self, contact: ContactMsg) -> None:
        self.mail.put(lambda: self.mail.add_contact(contact))

    def on_bias(self, bias: BiasMsg) -> None:
        self.mail.put(lambda: self.mail.biases.put(bias.contact_seq, bias))

    def on_observation(self, observation: ObservationMsg) -> None:
        self.mail.put(lambda: self.mail.observations.put(observation.request_id, observation))

    def on_update(self, update: LearnerUpdateMsg) -> None:
        self.mail.put(lambda: self.mail.updates.put(update.contact_seq, update))

    def on_whiskers_status(self, status: WhiskersStatusMsg) -> None:
        self.mail.put(lambda: setattr(self.mail, "whiskers_status", status))

    def on_pose(self, pose: NeckPoseMsg) -> None:
        self.mail.put(lambda: self.mail.poses.append(pose))

    def wait_for(self, find: Callable[[], T | None], timeout_s: float, what: str) -> T:
        """Wait (on the trial thread) for what `find` finds, renewing the lease meanwhile."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self.mail.condition:
                found = find()
                if found is not None:
                    return found
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TrialFailed(f"timed out waiting for {what}")
                self.mail.condition.wait(min(remaining, self.config.lease_s / 3))
            self.renew_lease()

    def settle(self, seconds: float) -> None:
        """Let the rig settle for a while, the lease renewed (on the trial thread)."""
        deadline = time.monotonic() + seconds
        while (remaining := deadline - time.monotonic()) > 0:
            if self.runtime.stop.wait(min(remaining, self.config.lease_s / 3)):
                return
            self.renew_lease()

    # ------------------------------------------------------------ operator control

    def on_ctl(self, request: OrchestratorCtlMsg) -> CtlReplyMsg:
        command = request.command
        with self.control:
            if command is OrchestratorCommand.START:
                if self.worker is not None and self.worker.is_alive():
                    return CtlReplyMsg(ok=False, message="a run is already going")
                self.contacts_target = request.contacts
                self.contacts_done = self.failed = 0
                self.start_pose = None
                self.stop_requested = self.paused = False
                self.worker = threading.Thread(target=self.run_trials, name="trials", daemon=True)
                self.worker.start()
                return CtlReplyMsg(ok=True, message=f"started: {request.contacts} contacts")
            if command is OrchestratorCommand.PAUSE:
                self.paused = True
                self.pause_phase, self.pause_reason = Phase.PAUSED, "paused by the operator"
                self.send_deap(DeapMode.OFF, arm=False)
            elif command is OrchestratorCommand.RESUME:
                self.paused = False
            elif command is OrchestratorCommand.STOP:
                self.stop_requested = True
                self.send_deap(DeapMode.OFF, arm=False)
            elif command is OrchestratorCommand.BALL_PLACED:
                self.ball_placed = True
            self.control.notify_all()
        with self.mail.condition:
            self.mail.condition.notify_all()  # an explore waiting for its contact sees a pause
        return CtlReplyMsg(ok=True, message=f"{command.value}: phase {self.phase.value}")

    def checkpoint(self) -> None:
        """Between phases: honour pause (wait, HV off, nothing moving) and stop (raise)."""
        with self.control:
            while self.paused and not self.stop_requested:
                self.set_phase(self.pause_phase, announce_only=True, message=self.pause_reason)
                self.control.wait(0.5)
            if self.stop_requested or self.runtime.stop.is_set():
                raise Stopped

    # ------------------------------------------------------------ outbound

    def set_phase(self, phase: Phase, announce_only: bool = False, message: str = "") -> None:
        if not announce_only:
            self.phase = phase
        self.state_out.put(
            StateMsg(
                phase=phase,
                trial=self.trial,
                contacts_target=self.contacts_target,
                contacts_done=self.contacts_done,
                failed_trials=self.failed,
                last_error_mm=self.last_error,
                message=message,
                t_ns=time.time_ns(),
            )
        )

    def set_deap(self, mode: DeapMode, arm: bool = False) -> None:
        """What the trial needs of the board from now on; `arm` at the start of a whisking
        phase (HV comes on only after an arm). Paused or stopping, it is off regardless."""
        with self.control:
            self.deap_mode = mode
            self.send_deap(mode, arm)

    def renew_lease(self) -> None:
        """From the trial thread's waits: renew the lease while the trial needs HV."""
        if time.monotonic() - self.lease_renewed < self.config.lease_s / 3:
            return
        with self.control:
            if self.deap_mode is not DeapMode.OFF:
                self.send_deap(self.deap_mode, arm=False)

    def send_deap(self, mode: DeapMode, arm: bool) -> None:
        """Send (control lock held, so a pause and a trial's arm leave in a definite order)."""
        if self.paused or self.stop_requested:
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

    def next_request(self) -> int:
        self.request_id += 1
        return self.request_id

    def neck_send(self, command: NeckCommand, **fields: object) -> int:
        request_id = self.next_request()
        self.neck.put(NeckCmdMsg(request_id=request_id, command=command, **fields))
        return request_id

    def neck_reply(self, request_id: int, timeout_s: float, what: str) -> NeckReplyMsg:
        reply = self.wait_for(lambda: self.mail.neck_replies.pop(request_id), timeout_s, what)
        if not reply.ok:
            raise TrialFailed(f"{what} refused: {reply.error}")
        return reply

    def move(self, xyz: np.ndarray, quat: np.ndarray, timeout_s: float, what: str) -> NeckReplyMsg:
        request_id = self.neck_send(
            NeckCommand.MOVE,
            xyz_mm=[float(v) for v in xyz],
            quat=[float(v) for v in quat],
            speed_mm_s=self.config.move_speed_mm_s,
            ori_speed_deg_s=self.config.ori_speed_deg_s,
        )
        return self.neck_reply(request_id, timeout_s, what)

    def current_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pose = self.wait_for(
            lambda: self.mail.poses[-1] if self.mail.poses else None, 5.0, "the neck's pose"
        )
        return np.array(pose.xyz_mm), np.array(pose.quat)

    def pose_at(self, t_ns: int, fallback: NeckReplyMsg) -> tuple[np.ndarray, np.ndarray]:
        """The head pose at a past instant (the contact onset), from the pose stream."""
        with self.mail.condition:
            before = [p for p in self.mail.poses if p.t_ns <= t_ns]
        if before:
            return np.array(before[-1].xyz_mm), np.array(before[-1].quat)
        return np.array(fallback.xyz_mm), np.array(fallback.quat)

    # ------------------------------------------------------------ the run

    def save_progress(self, running: bool) -> None:
        if self.config.run_file is None or self.start_pose is None:
            return
        xyz, quat = self.start_pose
        progress = {
            "running": running,
            "contacts_target": self.contacts_target,
            "contacts_done": self.contacts_done,
            "failed": self.failed,
            "trial": self.trial,
            "start_xyz": xyz.tolist(),
            "start_quat": quat.tolist(),
        }
        try:
            write_json_atomic(self.config.run_file, progress)
        except OSError as exc:
            raise RecordNotKept(f"cannot write {self.config.run_file}: {exc.strerror}") from None

    def resume_if_interrupted(self) -> None:
        """A run that was going when this process died goes on from its last trial."""
        path = self.config.run_file
        if path is None or not path.exists():
            return
        try:
            progress = json.loads(path.read_text())
            if not progress["running"]:
                return
            self.contacts_target = int(progress["contacts_target"])
            self.contacts_done = int(progress["contacts_done"])
            self.failed = int(progress["failed"])
            self.trial = int(progress["trial"])
            self.start_pose = (np.array(progress["start_xyz"]), np.array(progress["start_quat"]))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.runtime.log.error("cannot resume from %s: %s", path, exc)
            return
        self.runtime.log.info(
            "resuming the run: %d of %d contacts done", self.contacts_done, self.contacts_target
        )
        self.resumed = True
        self.worker = threading.Thread(target=self.run_trials, name="trials", daemon=True)
        self.worker.start()

    def stream_lost(self) -> bool:
        status = self.mail.whiskers_status
        return status is not None and not status.link_up

    def whiskers_ready(self) -> bool:
        status = self.mail.whiskers_status
        return status is not None and status.baseline_ready

    def wait_for_whiskers(self) -> None:
        """Pause (rather than act on stale data) while the whisker stream is down."""
        while True:
            self.checkpoint()
            status = self.mail.whiskers_status
            if status is not None and status.link_up:
                return
            self.set_phase(Phase.PAUSED, announce_only=True, message="waiting for the whiskers")
            with self.mail.condition:
                self.mail.condition.wait(0.5)

    def run_trials(self) -> None:
        try:
            if self.start_pose is None:
                self.start_pose = self.current_pose()
            if self.resumed:
                self.resumed = False
                self.current_pose()
                self.checkpoint_reset({})
            while self.contacts_done < self.contacts_target:
                self.wait_for_whiskers()
                self.kept_or_paused(self.write_unwritten)
                if not self.whiskers_ready():
                    self.baseline()
                self.checkpoint()
                self.trial += 1
                record = self.run_trial()
                if record.ok:
                    self.contacts_done += 1
                    self.last_error = float(np.hypot(*record.error_mm)) if record.error_mm else None
                else:
                    self.failed += 1
                    self.runtime.log.warning("trial %d failed: %s", self.trial, record.reason)
                self.kept_or_paused(lambda r=record: self.keep(r))
                self.kept_or_paused(lambda: self.save_progress(running=True))
            self.kept_or_paused(lambda: self.save_progress(running=False))
            self.set_phase(Phase.DONE, message="run complete")
        except Stopped:
            self.set_deap(DeapMode.OFF)
            if not self.runtime.stop.is_set():
                self.kept_or_paused(lambda: self.save_progress(running=False), pause=False)
            self.set_phase(Phase.DONE, message="stopped by the operator")
        except TrialFailed as exc:
            self.set_deap(DeapMode.OFF)
            self.set_phase(Phase.FAULT, message=str(exc))
            self.runtime.log.error("run aborted: %s", exc)
        except Exception as exc:
            self.abort(f"internal error: {type(exc).__name__}: {exc}")

    def abort(self, reason: str) -> None:
        """A trial broke where no one expected: HV off, the arm stopped, a record that says
        why, and the run ends in FAULT (never a thread that died without a word)."""
        self.runtime.log.exception("run aborted: %s", reason)
        try:
            self.set_deap(DeapMode.OFF)
            self.neck_send(NeckCommand.STOP)
            self.keep(TrialMsg(trial=self.trial, ok=False, reason=reason[:500]))
        except Exception as exc:
            self.runtime.log.error("while aborting: %s: %s", type(exc).__name__, exc)
        self.set_phase(Phase.FAULT, message=reason[:500])

    def keep(self, record: TrialMsg) -> None:
        """Write the record (after any the disk refused before), then publish it. A write that
        fails still publishes it and keeps it to be written on resume (RecordNotKept)."""
        self.unwritten.append(record)
        try:
            self.write_unwritten()
        finally:
            self.trials_out.put(record)

    def write_unwritten(self) -> None:
        path = self.config.records_file
        while self.unwritten:
            if path is not None:
                try:
                    append_json_line(path, self.unwritten[0].model_dump(mode="json"))
                except OSError as exc:
                    raise RecordNotKept(f"cannot write {path}: {exc.strerror or exc}") from None
            self.unwritten.pop(0)

    def kept_or_paused(self, write: Callable[[], None], pause: bool = True) -> None:
        """Write, or pause the run in FAULT until the operator has fixed the disk and resumes."""
        while True:
            try:
                write()
                return
            except RecordNotKept as exc:
                self.runtime.log.error("%s; the run is paused until `bellabot ctl resume`", exc)
                if not pause:
                    return
                with self.control:
                    self.paused = True
                    self.pause_phase, self.pause_reason = Phase.FAULT, f"{exc}; paused"
                    self.send_deap(DeapMode.OFF, arm=False)
                self.set_phase(Phase.FAULT, message=self.pause_reason)
                self.checkpoint()

    def baseline(self) -> None:
        self.set_phase(Phase.BASELINE)
        assert self.start_pose is not None
        xyz, quat = self.start_pose
        back = xyz - self.config.baseline_backoff_mm * forward_axis(quat)
        timeout = self.config.timeouts.baseline_s
        self.move(back, quat, timeout, "the baseline pose")
        self.set_deap(DeapMode.WHISK, arm=True)
        self.settle(0.5 / self.config.whisk_hz)  # let the actuators reach the pattern
        request_id = self.next_request()
        self.whiskers.put(
            WhiskersCmdMsg(
                command=WhiskersCommand.BASELINE,
                request_id=request_id,
                duration_s=self.config.baseline_s,
            )
        )
        self.wait_for(
            lambda: (
                self.mail.whiskers_status
                if self.mail.whiskers_status is not None
                and self.mail.whiskers_status.request_id == request_id
                and self.mail.whiskers_status.baseline_ready
                else None
            ),
            self.config.baseline_s + timeout,
            "the whisker baseline",
        )
        self.set_deap(DeapMode.OFF)
        self.move(xyz, quat, timeout, "the start pose")

    def run_trial(self) -> TrialMsg:
        started = time.monotonic()
        phase_s: dict[str, float] = {}
        fields: dict[str, object] = {}

        def timed(phase: Phase, step: Callable[[], None]) -> None:
            self.checkpoint()
            self.set_phase(phase)
            t0 = time.monotonic()
            step()
            phase_s[phase.value] = time.monotonic() - t0

        try:
            if self.config.ball == "confirm":
                timed(Phase.WAIT_BALL, self.wait_ball)
            contact, explore_reply = self.explore_until_contact(phase_s)
            fields.update(
                whisker=contact.whisker,
                contact_seq=contact.seq,
                angle_deg=contact.angle_deg,
                onset_t_ns=contact.onset_t_ns,
            )
            outcome: dict[str, object] = {}
            timed(Phase.RECOIL, lambda: outcome.update(self.recoil(contact, explore_reply)))
            timed(Phase.ORIENT, lambda: outcome.update(self.orient(contact, outcome)))
            timed(Phase.CAPTURE, lambda: outcome.update(self.capture(contact, outcome)))
            fields.update(
                estimate_mm=outcome["estimate_mm"],
                bias_mm=outcome["bias_mm"],
                target_mm=outcome["target_mm"],
                error_mm=outcome["error_mm"],
                learner_updates=outcome["updates"],
                orient_cmd_t_ns=outcome["orient_cmd_t_ns"],
            )
            ok, reason = True, ""
        except TrialFailed as exc:
            ok, reason = False, str(exc)
        self.set_deap(DeapMode.OFF)
        self.checkpoint()  # a paused run resets only once resumed: the arm stays still
        self.checkpoint_reset(phase_s)
        return TrialMsg(
            trial=self.trial,
            ok=ok,
            reason=reason,
            cycle_s=time.monotonic() - started,
            phase_s=phase_s,
            **fields,
        )

    def wait_ball(self) -> None:
        with self.control:
            self.ball_placed = False
            deadline = time.monotonic() + self.config.timeouts.wait_ball_s
            while not self.ball_placed:
                if self.stop_requested or time.monotonic() > deadline:
                    raise Stopped
                self.control.wait(0.5)

    def explore_until_contact(self, phase_s: dict[str, float]) -> tuple[ContactMsg, NeckReplyMsg]:
        self.checkpoint()
        self.set_phase(Phase.EXPLORE)
        t0 = time.monotonic()
        with self.mail.condition:
            seen = self.mail.contacts_seen
        arm_id = self.next_request()
        self.whiskers.put(WhiskersCmdMsg(command=WhiskersCommand.ARM, request_id=arm_id))
        self.wait_for(
            lambda: (
                self.mail.whiskers_status
                if self.mail.whiskers_status is not None
                and self.mail.whiskers_status.request_id == arm_id
                and self.mail.whiskers_status.armed
                else None
            ),
            2.0,
            "the contact detector to arm",
        )
        self.set_deap(DeapMode.WHISK, arm=True)
        explore_id = self.neck_send(
            NeckCommand.EXPLORE,
            distance_mm=self.config.explore_mm,
            speed_mm_s=self.config.explore_speed_mm_s,
        )

        def contact_or_end() -> ContactMsg | NeckReplyMsg | StreamLost | PausedNow | None:
            contact = self.mail.contact_after(seen)
            if contact is not None:
                return contact
            if self.stream_lost():
                return StreamLost()
            if self.paused or self.stop_requested:
                return PausedNow()
            return self.mail.neck_replies.get(explore_id)

        found = self.wait_for(contact_or_end, self.config.timeouts.explore_s, "a contact")
        if isinstance(found, StreamLost | PausedNow):
            self.neck_send(NeckCommand.STOP)
            self.whiskers.put(WhiskersCmdMsg(command=WhiskersCommand.DISARM))
            self.neck_reply(explore_id, self.config.timeouts.recoil_s, "the explore to stop")
            raise TrialFailed(
                "the whisker stream went stale during the explore"
                if isinstance(found, StreamLost)
                else "paused during the explore"
            )
        if isinstance(found, NeckReplyMsg):
            self.mail.neck_replies.pop(explore_id)
            self.whiskers.put(WhiskersCmdMsg(command=WhiskersCommand.DISARM))
            raise TrialFailed(
                f"no contact within {self.config.explore_mm:.0f} mm"
                if found.ok
                else f"explore refused: {found.error}"
            )
        self.neck_send(NeckCommand.STOP)
        self.set_deap(DeapMode.HOLD)
        stopped = self.neck_reply(explore_id, self.config.timeouts.recoil_s, "the explore to stop")
        phase_s[Phase.EXPLORE.value] = time.monotonic() - t0
        return found, stopped

    def recoil(self, contact: ContactMsg, stopped: NeckReplyMsg) -> dict[str, object]:
        contact_xyz, contact_quat = self.pose_at(contact.onset_t_ns, stopped)
        here = np.array(stopped.xyz_mm)
        back = here - self.config.recoil_mm * forward_axis(contact_quat)
        reply = self.move(back, contact_quat, self.config.timeouts.recoil_s, "the recoil")
        return {
            "contact_xyz": contact_xyz,
            "contact_quat": contact_quat,
            "camera_xyz": np.array(reply.xyz_mm),
            "camera_quat": np.array(reply.quat),
        }

    def orient(self, contact: ContactMsg, outcome: dict[str, object]) -> dict[str, object]:
        bias = self.wait_for(
            lambda: self.mail.biases.pop(contact.seq),
            self.config.timeouts.orient_s,
            "the learner's bias",
        )
        if self.stream_lost():
            raise TrialFailed("the whisker stream went stale before the orient")
        aim = target_in_world(
            outcome["contact_xyz"], outcome["contact_quat"], np.array(bias.target_mm), self.depth_mm
        )
        xyz, quat, depth = orient_pose(outcome["camera_xyz"], outcome["camera_quat"], aim)
        orient_cmd_t_ns = time.time_ns()
        reply = self.move(xyz, quat, self.config.timeouts.orient_s, "the orient")
        return {
            "estimate_mm": bias.estimate_mm,
            "bias_mm": bias.bias_mm,
            "target_mm": bias.target_mm,
            "depth_mm": depth,
            "orient_finished_t_ns": reply.finished_t_ns,
            "orient_cmd_t_ns": orient_cmd_t_ns,
        }

    def capture(self, contact: ContactMsg, outcome: dict[str, object]) -> dict[str, object]:
        request_id = self.next_request()
        self.camera.put(
            CaptureMsg(
                request_id=request_id,
                trial=self.trial,
                contact_seq=contact.seq,
                after_t_ns=int(outcome["orient_finished_t_ns"]),
                depth_mm=float(outcome["depth_mm"]),
            )
        )
        observation = self.wait_for(
            lambda: self.mail.observations.pop(request_id),
            self.config.timeouts.capture_s,
            "the camera",
        )
        if not observation.detected or observation.error_mm is None:
            raise TrialFailed("the camera did not see the ball after the orient")
        update = self.wait_for(
            lambda: self.mail.updates.pop(contact.seq),
            self.config.timeouts.capture_s,
            "the learner's update",
        )
        return {"error_mm": observation.error_mm, "updates": update.updates}

    def checkpoint_reset(self, phase_s: dict[str, float]) -> None:
        self.set_phase(Phase.RESET)
        t0 = time.monotonic()
        assert self.start_pose is not None
        xyz, quat = self.start_pose
        for attempt in range(1, RESET_ATTEMPTS + 1):
            try:
                # Undo the orient's turn where the head is (the way it came), then go home in a
                # straight line: a combined path may cross a wrist singularity the two avoid.
                here, _ = self.current_pose()
                self.move(here, quat, self.config.timeouts.reset_s, "the reset's turn")
                self.move(xyz, quat, self.config.timeouts.reset_s, "the reset")
                break
            except TrialFailed as exc:
                if attempt == RESET_ATTEMPTS:
                    raise TrialFailed(f"cannot return to the start pose: {exc}") from exc
                self.runtime.log.warning("reset attempt %d failed (%s); trying again", attempt, exc)
        phase_s[Phase.RESET.value] = time.monotonic() - t0

    # ------------------------------------------------------------ periodic

    def tick(self) -> None:
        """Counters for health (the lease is the trial thread's to renew, never this loop's)."""
        self.runtime.counters.extra.update(
            trial=self.trial, contacts_done=self.contacts_done, failed=self.failed
        )

    def shutdown(self) -> None:
        with self.control:
            self.stop_requested = True
            self.control.notify_all()
        with self.mail.condition:
            self.mail.condition.notify_all()
        if self.worker is not None:
            self.worker.join(timeout=30.0)
        self.deap.put(DeapCmdMsg(mode=DeapMode.OFF))


def run(runtime: ServiceRuntime, config: OrchestratorConfig) -> None:
    service = Orchestrator(runtime, config)
    keys = runtime.keys
    runtime.subscribe(keys.neck_reply, NeckReplyMsg, service.on_reply)
    runtime.subscribe(keys.neck_pose, NeckPoseMsg, service.on_pose)
    runtime.subscribe(keys.contact, ContactMsg, service.on_contact)
    runtime.subscribe(keys.bias, BiasMsg, service.on_bias)
    runtime.subscribe(keys.observation, ObservationMsg, service.on_observation)
    runtime.subscribe(keys.learner_update, LearnerUpdateMsg, service.on_update)
    runtime.subscribe(keys.whiskers_status, WhiskersStatusMsg, service.on_whiskers_status)
    runtime.queryable(keys.orchestrator_ctl, OrchestratorCtlMsg, service.on_ctl)
    service.resume_if_interrupted()
    try:
        runtime.run(service.tick, tick_period_s=1.0)
    finally:
        service.shutdown()
