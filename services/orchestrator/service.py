"""The orchestrator: the behaviour cycle Explore → Recoil → Orient → Reset, one trial at a time.

A trial runs as straight-line code on its own thread over the rig client (`rig.RigClient`), which
sends each request and waits for its answer with the phase's timeout, renewing the deap lease
while it waits; each phase hands the next a typed result. Operator commands (start, pause,
resume, stop, ball placed) arrive as queries and are answered at once. Pause is a safe state: HV
off at once, an explore under way stopped, no new motion until resume. A service that falls
silent while a phase waits on it pauses the run in FAULT (HV off, the arm stopped, the trial
recorded as failed), and `ctl resume` goes on once every service answers again. The emergency
stop (`ctl estop`, sent straight to the deap and the neck too) pauses the run, and nothing
resumes it until it is released. A trial that breaks otherwise faults the run (HV off, the arm
stopped, a record saying why); a record that cannot be written pauses the run and is kept until
it can be.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from pydantic import TypeAdapter

from bellabot.common.persist import append_json_line, write_json_atomic
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.orient import (
    forward_axis,
    move_duration_s,
    orient_pose,
    target_in_world,
)
from bellabot.common.wire import topics
from bellabot.common.wire.messages import (
    BiasMsg,
    ContactMsg,
    CtlReplyMsg,
    DeapCmdMsg,
    DeapMode,
    NeckReplyMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
    PlacementMsg,
    RunPhase,
    StateMsg,
    Taps,
    TrainingProtocolName,
    TrialMsg,
    whisker_id,
)
from bellabot.services.orchestrator.config import OrchestratorConfig
from bellabot.services.orchestrator.rig import (
    RIG_SERVICES,
    RigClient,
    RunControl,
    ServiceSilent,
    Stopped,
    TrialFailed,
)

T = TypeVar("T")
# A lost reset command (say, the neck restarting) is sent again this many times in all.
RESET_ATTEMPTS = 3
# What a run file may say of the run's protocol (a file from before says nothing).
RUN_PROTOCOL: TypeAdapter[TrainingProtocolName | None] = TypeAdapter(TrainingProtocolName | None)
RUN_TAPS: TypeAdapter[int | None] = TypeAdapter(Taps | None)
# What the radial calibration routine's last state says once every press is in.
ROUTINE_COMPLETE = "radial calibration complete"
# A run's frozen trials (learning off), before its training and after.
EVAL_PHASES: tuple[RunPhase, RunPhase] = ("eval-before", "eval-after")


class StreamLost:
    """What the explore's wait finds when the whisker stream goes stale before any contact."""


class PausedNow:
    """What the explore's wait finds when the operator pauses before any contact."""


class RecordNotKept(Exception):
    """A trial record (or the run's progress) could not be written: the run pauses."""


@dataclass(frozen=True)
class Explored:
    """The explore's end: the contact, the head's pose at its onset, and the neck's reply once
    it stopped."""

    contact: ContactMsg
    contact_xyz: np.ndarray
    contact_quat: np.ndarray
    stopped: NeckReplyMsg


@dataclass(frozen=True)
class Recoiled:
    """Where the head was at the contact, and where the camera is after backing off."""

    contact_xyz: np.ndarray
    contact_quat: np.ndarray
    camera_xyz: np.ndarray
    camera_quat: np.ndarray


@dataclass(frozen=True)
class Oriented:
    """The learner's bias the orient followed, and when and how far it pointed the camera."""

    bias: BiasMsg
    depth_mm: float
    finished_t_ns: int
    command_t_ns: int


@dataclass(frozen=True)
class Captured:
    """The orient error the camera measured, and the learner's update count after it."""

    error_mm: list[float]
    updates: int


class Orchestrator:
    def __init__(
        self, runtime: ServiceRuntime, config: OrchestratorConfig, rig: RigClient | None = None
    ) -> None:
        self.runtime = runtime
        self.config = config
        # The orient's fixed depth and the assumed shafts' lengths: the map's, asked for when a
        # run starts.
        self.depth_mm: float | None = None
        self.lengths_mm: np.ndarray | None = None
        self.control = RunControl()
        self.rig = rig or RigClient(runtime, config, self.control)
        self.state_out = runtime.publisher(topics.ORCHESTRATOR_STATE)
        self.trials_out = runtime.publisher(topics.TRIAL)
        self.phase = Phase.IDLE
        self.contacts_target = 0
        self.contacts_done = 0
        # The run's training protocol (and tapping's taps), announced on every state for the
        # emulator's ball placement; None until a run has one.
        self.protocol: TrainingProtocolName | None = None
        self.taps: int | None = None
        # An active run's training trial, while it waits for its ball: the touch the learner
        # asked for, announced on the state (for the emulator) and in `ctl status`.
        self.placement: PlacementMsg | None = None
        # How long the learner took to answer this trial's placement query (s).
        self.placement_query_s: float | None = None
        # Touches refused this trial before its ball stood (no ball met first by their whisker).
        self.unreachable_touches = 0
        # This run is the radial calibration routine (`ctl calibrate-radial`), and its presses
        # in order once the map's lengths are known.
        self.calibrating = False
        self.presses: list[PlacementMsg] = []
        # Frozen trials before and after the training (each), and how many of each are done.
        self.eval_contacts = 0
        self.eval_done: dict[RunPhase, int] = dict.fromkeys(EVAL_PHASES, 0)
        self.failed = 0
        # The radial routine: failures of the press now asked for, and presses skipped.
        self.press_failures = 0
        self.presses_skipped: list[int] = []
        self.trial = 0
        self.last_error: float | None = None
        self.start_pose: tuple[np.ndarray, np.ndarray] | None = None
        self.worker: threading.Thread | None = None
        self.resumed = False
        # Records published but not yet on disk (the disk was full): written before the next.
        self.unwritten: list[TrialMsg] = []

    # ------------------------------------------------------------ operator control

    def on_ctl(self, request: OrchestratorCtlMsg) -> CtlReplyMsg:
        command, control = request.command, self.control
        estop = self.rig.estop_latched()
        if estop and command in (
            OrchestratorCommand.START,
            OrchestratorCommand.CALIBRATE_RADIAL,
            OrchestratorCommand.RESUME,
        ):
            return CtlReplyMsg(
                ok=False,
                message=f"refused: {estop}; release it first with `bellabot ctl estop --release`",
            )
        with control.condition:
            if command in (OrchestratorCommand.START, OrchestratorCommand.CALIBRATE_RADIAL):
                if self.running():
                    return CtlReplyMsg(ok=False, message="a run is already going")
                self.calibrating = command is OrchestratorCommand.CALIBRATE_RADIAL
                self.presses = []
                if self.calibrating:
                    # Its presses are counted once the map's lengths are known; between them
                    # the emulator keeps its own placement (the routine names every ball).
                    self.contacts_target, self.protocol, self.taps = 0, None, None
                    self.eval_contacts = 0
                else:
                    self.contacts_target = request.contacts
                    self.protocol, self.taps = request.protocol, request.taps
                    self.eval_contacts = request.eval_contacts
                self.eval_done = dict.fromkeys(EVAL_PHASES, 0)
                self.contacts_done = self.failed = self.press_failures = 0
                self.presses_skipped = []
                self.start_pose = None
                control.stop_requested = control.paused = False
                self.worker = threading.Thread(target=self.run_trials, name="trials", daemon=True)
                self.worker.start()
                if self.calibrating:
                    return CtlReplyMsg(ok=True, message=f"started: {self.routine_in_words()}")
                frozen = (
                    f" (and {request.eval_contacts} frozen before and after)"
                    if request.eval_contacts
                    else ""
                )
                return CtlReplyMsg(
                    ok=True,
                    message=f"started: {request.contacts} contacts{frozen}; {self.run_protocol()}",
                )
            if command is OrchestratorCommand.PAUSE:
                control.paused = True
                control.pause_phase, control.pause_reason = Phase.PAUSED, "paused by the operator"
                self.rig.send_deap(DeapMode.OFF, arm=False)
            elif command is OrchestratorCommand.RESUME:
                if not control.paused and self.phase is Phase.FAULT and not self.running():
                    return self.resume_faulted_run()
                control.paused = False
            elif command is OrchestratorCommand.STOP:
                control.stop_requested = True
                self.rig.send_deap(DeapMode.OFF, arm=False)
            elif command is OrchestratorCommand.BALL_PLACED:
                control.ball_placed = True
            elif command is OrchestratorCommand.BALL_UNREACHABLE:
                refusal = self.refusal()
                if refusal:
                    return CtlReplyMsg(ok=False, message=refusal)
                control.ball_unreachable = True
            control.condition.notify_all()
        self.rig.wake()  # an explore waiting for its contact sees a pause
        status = f"{command.value}: phase {self.phase.value}"
        if estop:
            status += f"; {estop}"
        if command is OrchestratorCommand.STATUS and control.paused and control.pause_reason:
            status += f"; paused: {control.pause_reason}"
        if command is OrchestratorCommand.STATUS and (self.protocol or self.calibrating):
            status += f"; {self.run_protocol()}"
            if self.phase is Phase.WAIT_BALL:
                status += f"; {self.ball_request()}"
        return CtlReplyMsg(ok=True, message=status)

    def refusal(self) -> str:
        """Why the waiting trial's touch may not be refused now ("" if it may)."""
        placement = self.placement
        if (
            self.phase is not Phase.WAIT_BALL
            or placement is None
            or placement.radius_mm is not None
        ):
            return "no asked touch waits for its ball (only an active run's training trial asks)"
        if self.unreachable_touches >= self.config.unreachable_asks:
            return (
                f"the learner was asked for another touch {self.unreachable_touches} times this "
                "trial: stand this ball as near as you can, then `bellabot ctl ball-placed`"
            )
        return ""

    def running(self) -> bool:
        return self.worker is not None and self.worker.is_alive()

    def resume_faulted_run(self) -> CtlReplyMsg:
        """`ctl resume` after a run ended in FAULT: it goes on from where it stopped (the head
        taken back to the start pose first), as a restarted orchestrator resumes its run
        file's run. Called under the control's lock."""
        self.resumed = True
        self.control.stop_requested = False
        self.worker = threading.Thread(target=self.run_trials, name="trials", daemon=True)
        self.worker.start()
        return CtlReplyMsg(
            ok=True,
            message=f"resumed the faulted run: {self.contacts_done} of {self.contacts_target} "
            "contacts done",
        )

    def routine_in_words(self) -> str:
        routine = self.config.radial_routine
        fractions = ", ".join(f"{fraction:.0%}" for fraction in routine.fractions)
        return (
            f"the radial calibration routine: a rod at {fractions} of each whisker's length, "
            f"{routine.taps} presses at each"
        )

    def run_protocol(self) -> str:
        """The run's protocol in words: what the person placing the ball at a real rig follows."""
        if self.calibrating:
            done = f"press {self.contacts_done + 1} of {self.contacts_target}"
            if self.presses_skipped:
                done += f"; skipped: {', '.join(map(str, self.presses_skipped))}"
            return f"{self.routine_in_words()} ({done})"
        if self.protocol == "tapping":
            return f"protocol tapping ({self.taps} contacts per ball position)"
        return f"protocol {self.protocol}"

    def ball_request(self) -> str:
        """Where the waiting trial's ball goes, in words for the person placing it."""
        placement = self.placement
        if placement is None:
            where = "ball anywhere a whisker meets it"
        elif placement.radius_mm is not None:
            where = (
                f"rod {placement.radius_mm:.1f} mm from whisker {placement.whisker}'s base, met "
                f"at whisk angle {placement.angle_deg:+.1f}°"
            )
        else:
            angle = placement.angle_deg
            where = f"ball for whisker {placement.whisker} at whisk angle {angle:+.1f}°"
        return f"{where}, then `bellabot ctl ball-placed`"

    def checkpoint(self) -> None:
        """Between phases: honour pause (wait, HV off, nothing moving) and stop (raise)."""
        control = self.control
        with control.condition:
            while control.paused and not control.stop_requested:
                self.set_phase(
                    control.pause_phase, announce_only=True, message=control.pause_reason
                )
                control.condition.wait(0.5)
            if control.stop_requested or self.runtime.stop.is_set():
                raise Stopped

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
                protocol=self.protocol,
                taps=self.taps,
                placement=self.placement,
            )
        )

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
            "protocol": self.protocol,
            "taps": self.taps,
            "eval_contacts": self.eval_contacts,
            "eval_done": self.eval_done,
            "calibrating": self.calibrating,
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
            # A run file from before the protocol was kept has none: the emulator keeps its own.
            self.protocol = RUN_PROTOCOL.validate_python(progress.get("protocol"))
            self.taps = RUN_TAPS.validate_python(progress.get("taps"))
            # A run file from before the frozen trials has none.
            self.eval_contacts = int(progress.get("eval_contacts", 0))
            done = progress.get("eval_done", {})
            self.eval_done = {phase: int(done.get(phase, 0)) for phase in EVAL_PHASES}
            self.calibrating = bool(progress.get("calibrating", False))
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

    def wait_for_rig(self, stream: bool = True) -> None:
        """Pause (rather than act on stale data or a service that does not answer) while any
        service of the rig is silent, or (`stream`) the whisker stream is down."""
        while True:
            self.checkpoint()
            silent = self.rig.silent(RIG_SERVICES)
            if silent is None and (not stream or self.rig.stream_flowing()):
                return
            waiting = f"the {silent} service" if silent else "the whiskers"
            self.set_phase(Phase.PAUSED, announce_only=True, message=f"waiting for {waiting}")
            with self.rig.mail.condition:
                self.rig.mail.condition.wait(0.5)

    def pause_in_fault(self, reason: str) -> None:
        """A service fell silent: HV off (already, from the wait that found it), the run paused
        in FAULT with the reason, until the operator resumes and the service answers."""
        control = self.control
        message = f"{reason}; paused: `bellabot ctl resume` goes on once it answers"
        self.runtime.log.error("%s", message)
        with control.condition:
            control.paused = True
            control.pause_phase, control.pause_reason = Phase.FAULT, message
            self.rig.send_deap(DeapMode.OFF, arm=False)
        self.set_phase(Phase.FAULT, message=message)

    def until_answered(self, step: Callable[[], T]) -> T:
        """Run a step that waits on the rig once every service answers; if one falls silent,
        pause in FAULT, and once resumed and answered again, run it again."""
        while True:
            self.wait_for_rig(stream=False)
            try:
                return step()
            except ServiceSilent as exc:
                self.pause_in_fault(str(exc))

    def run_trials(self) -> None:
        try:
            if self.depth_mm is None or self.lengths_mm is None:
                belief = self.rig.map_belief()
                self.depth_mm, self.lengths_mm = belief.depth_mm, belief.assumed().lengths
            if self.calibrating and not self.presses:
                self.presses = self.routine_presses(self.lengths_mm)
                self.contacts_target = len(self.presses)
            self.until_answered(self.rig.ack_neck)
            if self.start_pose is None:
                self.start_pose = self.until_answered(self.rig.current_pose)
            if self.resumed:
                self.resumed = False
                self.until_answered(lambda: self.checkpoint_reset({}, {}))
            for run_phase, target in self.plan():
                while self.done_in(run_phase) < target:
                    self.wait_for_rig()
                    self.kept_or_paused(self.write_unwritten)
                    if not self.rig.whiskers_ready():
                        self.until_answered(self.baseline)
                    self.checkpoint()
                    self.trial += 1
                    record = self.run_trial(run_phase)
                    if record.ok:
                        self.count_done(run_phase)
                        self.press_failures = 0
                        error = record.error_mm
                        self.last_error = float(np.hypot(*error)) if error else None
                    else:
                        self.failed += 1
                        self.runtime.log.warning("trial %d failed: %s", self.trial, record.reason)
                        if self.calibrating:
                            self.after_failed_press(run_phase)
                    self.kept_or_paused(lambda r=record: self.keep(r), self.write_unwritten)
                    self.kept_or_paused(lambda: self.save_progress(running=True))
            self.kept_or_paused(lambda: self.save_progress(running=False))
            self.set_phase(
                Phase.DONE,
                message=ROUTINE_COMPLETE if self.calibrating else "run complete",
            )
        except Stopped:
            self.rig.set_deap(DeapMode.OFF)
            if not self.runtime.stop.is_set():
                self.kept_or_paused(lambda: self.save_progress(running=False), pause=False)
            self.set_phase(Phase.DONE, message="stopped by the operator")
        except TrialFailed as exc:
            self.rig.set_deap(DeapMode.OFF)
            self.set_phase(Phase.FAULT, message=str(exc))
            self.runtime.log.error("run aborted: %s", exc)
        except Exception as exc:
            self.abort(f"internal error: {type(exc).__name__}: {exc}")

    def after_failed_press(self, run_phase: RunPhase) -> None:
        """A press failed: asked again, or after `press_attempts` in a row, skipped."""
        self.press_failures += 1
        if self.press_failures < self.config.press_attempts:
            return
        press = self.contacts_done + 1
        self.runtime.log.warning(
            "press %d (whisker %d) skipped after %d attempts",
            press, self.presses[self.contacts_done].whisker, self.press_failures,
        )  # fmt: skip
        self.presses_skipped.append(press)
        self.press_failures = 0
        self.count_done(run_phase)

    def routine_presses(self, lengths_mm: np.ndarray) -> list[PlacementMsg]:
        """The radial routine's presses, each a rod at a known radius met mid-sweep."""
        return [
            PlacementMsg(
                whisker=whisker_id(whisker),
                angle_deg=0.0,
                chosen_by="routine",
                gain=0.0,
                radius_mm=r,
            )
            for whisker, _, r in self.config.radial_routine.presses(lengths_mm)
        ]

    def plan(self) -> list[tuple[RunPhase, int]]:
        """The run's parts in order, each with its count of successful trials."""
        if self.calibrating:
            return [("radial-calibration", self.contacts_target)]
        before, after = EVAL_PHASES
        return [
            (before, self.eval_contacts),
            ("train", self.contacts_target),
            (after, self.eval_contacts),
        ]

    def done_in(self, run_phase: RunPhase) -> int:
        if run_phase in EVAL_PHASES:
            return self.eval_done[run_phase]
        return self.contacts_done

    def count_done(self, run_phase: RunPhase) -> None:
        if run_phase not in EVAL_PHASES:
            self.contacts_done += 1
        else:
            self.eval_done[run_phase] += 1

    def abort(self, reason: str) -> None:
        """A trial broke where no one expected: HV off, the arm stopped, a record that says
        why, and the run ends in FAULT (never a thread that died without a word)."""
        self.runtime.log.exception("run aborted: %s", reason)
        try:
            self.rig.set_deap(DeapMode.OFF)
            self.rig.stop_neck()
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

    def kept_or_paused(
        self,
        write: Callable[[], None],
        retry: Callable[[], None] | None = None,
        pause: bool = True,
    ) -> None:
        """Write, or pause the run in FAULT until the operator has fixed the disk and resumes;
        then `retry` (the write again, unless given: a record already kept in memory and
        published is only written, never kept twice)."""
        control = self.control
        while True:
            try:
                write()
                return
            except RecordNotKept as exc:
                self.runtime.log.error("%s; the run is paused until `bellabot ctl resume`", exc)
                if not pause:
                    return
                with control.condition:
                    control.paused = True
                    control.pause_phase, control.pause_reason = Phase.FAULT, f"{exc}; paused"
                    self.rig.send_deap(DeapMode.OFF, arm=False)
                self.set_phase(Phase.FAULT, message=control.pause_reason)
                self.checkpoint()
                write = retry or write

    # ------------------------------------------------------------ the phases

    def baseline(self) -> None:
        self.set_phase(Phase.BASELINE)
        assert self.start_pose is not None
        xyz, quat = self.start_pose
        back = xyz - self.config.baseline_backoff_mm * forward_axis(quat)
        timeout = self.config.timeouts.baseline_s
        self.rig.move(back, quat, timeout, "the baseline pose")
        self.rig.start_whisking()
        self.rig.settle(0.5 / self.config.whisk_hz)  # let the actuators reach the pattern
        self.rig.baseline(self.config.baseline_s, timeout)
        self.rig.set_deap(DeapMode.OFF)
        self.rig.move(xyz, quat, timeout, "the start pose")

    def run_trial(self, run_phase: RunPhase = "train") -> TrialMsg:
        """One behaviour cycle; a frozen one (an evaluation phase) teaches the learner nothing."""
        frozen = run_phase != "train"
        started = time.monotonic()
        phase_s: dict[str, float] = {}
        motion_s: dict[str, float] = {}
        record: dict[str, object] = {}

        def timed(phase: Phase, step: Callable[[], T], message: str = "") -> T:
            self.checkpoint()
            self.set_phase(phase, message=message)
            self.rig.motion_s = 0.0
            t0 = time.monotonic()
            result = step()
            phase_s[phase.value] = time.monotonic() - t0
            motion_s[phase.value] = self.rig.motion_s
            return result

        try:
            if self.protocol == "active" or self.config.ball == "confirm" or self.calibrating:
                self.placement_query_s = None
                self.ask_for_ball(run_phase)
                record.update(placement=self.placement, placement_query_s=self.placement_query_s)
                try:
                    timed(Phase.WAIT_BALL, self.wait_ball, self.ball_request())
                    record.update(
                        placement=self.placement, unreachable_touches=self.unreachable_touches
                    )
                finally:
                    self.placement = None
            explored = timed(Phase.EXPLORE, self.explore_until_contact)
            contact = explored.contact
            record.update(
                whisker=contact.whisker,
                contact_seq=contact.seq,
                angle_deg=contact.angle_deg,
                onset_t_ns=contact.onset_t_ns,
            )
            recoiled = timed(Phase.RECOIL, lambda: self.recoil(explored))
            if run_phase == "radial-calibration":
                self.press(contact)  # a press ends at the recoil: no orient, no capture
            else:
                oriented = timed(Phase.ORIENT, lambda: self.orient(contact, recoiled))
                captured = timed(Phase.CAPTURE, lambda: self.capture(contact, oriented, frozen))
                record.update(
                    estimate_mm=oriented.bias.estimate_mm,
                    estimate_fraction=oriented.bias.fraction,
                    bias_mm=oriented.bias.bias_mm,
                    target_mm=oriented.bias.target_mm,
                    error_mm=captured.error_mm,
                    learner_updates=captured.updates,
                    orient_cmd_t_ns=oriented.command_t_ns,
                )
            ok, reason = True, ""
        except ServiceSilent as exc:
            ok, reason = False, str(exc)
            self.pause_in_fault(reason)
        except TrialFailed as exc:
            ok, reason = False, str(exc)
        self.rig.set_deap(DeapMode.OFF)
        self.checkpoint()  # a paused run resets only once resumed: the arm stays still
        self.until_answered(lambda: self.checkpoint_reset(phase_s, motion_s))
        return TrialMsg(
            trial=self.trial,
            ok=ok,
            reason=reason,
            cycle_s=time.monotonic() - started,
            phase_s=phase_s,
            motion_s=motion_s,
            run_phase=run_phase,
            **record,
        )

    def ask_for_ball(self, run_phase: RunPhase) -> None:
        """Before the trial says it waits for its ball: an active run's training trial asks the
        learner where (its frozen trials, like every other protocol's, take the ball anywhere),
        a press of the radial routine takes its own, and only a confirmation that comes after
        this counts."""
        placement = None
        if run_phase == "radial-calibration":
            placement = self.presses[self.contacts_done]
        elif self.protocol == "active" and run_phase == "train":
            asked = time.monotonic()
            placement = self.rig.placement()
            self.placement_query_s = time.monotonic() - asked
            self.runtime.log.info(
                "trial %d: the learner asks for whisker %d at %+.1f° (%s, gain %.3g, "
                "answered in %.1f ms)",
                self.trial,
                placement.whisker,
                placement.angle_deg,
                placement.chosen_by,
                placement.gain,
                1000.0 * self.placement_query_s,
            )
        with self.control.condition:
            self.control.ball_placed = self.control.ball_unreachable = False
            self.unreachable_touches = 0
            self.placement = placement

    def wait_ball(self) -> None:
        """Until the operator says `ctl ball-placed`, or, with `ball = "auto"`, the emulator
        says it stood this trial's ball; where it goes is said again every `wait_ball_s`
        (nothing needs HV or moves meanwhile, so a person may take their time). An asked touch
        said to be unreachable (`ctl ball-unreachable`, or the emulator's word) is refused to
        the learner, which names another, up to `unreachable_asks` times."""
        while (refused := self.ball_stood()) is not None:
            self.unreachable_touches += 1
            placement = self.rig.another_placement(self.trial, refused)
            self.runtime.log.info(
                "trial %d: no ball for whisker %d at %+.1f° that it meets first: the learner "
                "asks for whisker %d at %+.1f° instead",
                self.trial,
                refused.whisker,
                refused.angle_deg,
                placement.whisker,
                placement.angle_deg,
            )
            with self.control.condition:
                self.control.ball_placed = self.control.ball_unreachable = False
                self.placement = placement
            self.set_phase(Phase.WAIT_BALL, message=self.ball_request())

    def ball_stood(self) -> PlacementMsg | None:
        """Wait until the trial's ball stands (None), or until the touch it was asked for is
        said to be unreachable while another may still be asked for (that touch)."""
        control = self.control
        auto = self.config.ball == "auto"
        with control.condition:
            announce = time.monotonic() + self.config.timeouts.wait_ball_s
            while True:
                if control.stop_requested or self.runtime.stop.is_set():
                    raise Stopped
                ball = control.emulator_ball
                stood = (
                    auto
                    and ball is not None
                    and ball.trial == self.trial
                    and ball.placement in (None, self.placement)
                )
                unreachable = control.ball_unreachable or (stood and ball.unreachable)
                control.ball_unreachable = False
                if unreachable and self.placement is not None and not self.refusal():
                    return self.placement
                if control.ball_placed or stood:
                    return None
                if time.monotonic() > announce:
                    announce = time.monotonic() + self.config.timeouts.wait_ball_s
                    self.set_phase(Phase.WAIT_BALL, message=self.ball_request())
                control.condition.wait(0.5)

    def explore_until_contact(self) -> Explored:
        rig = self.rig
        start = rig.arm_pose or rig.current_pose()
        seen = rig.contacts_seen()
        rig.arm_and_whisk()
        explore_id = rig.explore()

        def contact_or_end() -> ContactMsg | NeckReplyMsg | StreamLost | PausedNow | None:
            contact = rig.mail.contact_after(seen)
            if contact is not None:
                return contact
            if rig.stream_lost():
                return StreamLost()
            if self.control.holding:
                return PausedNow()
            return rig.mail.neck_replies.get(explore_id)

        found = rig.wait_for(
            contact_or_end, self.config.timeouts.explore_s, "a contact", ("neck", "whiskers")
        )
        if isinstance(found, StreamLost | PausedNow):
            rig.stop_neck()
            rig.disarm_detector()
            rig.neck_reply(explore_id, self.config.timeouts.recoil_s, "the explore to stop")
            raise TrialFailed(
                "the whisker stream went stale during the explore"
                if isinstance(found, StreamLost)
                else "paused during the explore"
            )
        if isinstance(found, NeckReplyMsg):
            rig.mail.neck_replies.pop(explore_id)
            rig.disarm_detector()
            raise TrialFailed(
                f"no contact within {self.config.explore_mm:.0f} mm"
                if found.ok
                else f"explore refused: {found.error}"
            )
        rig.stop_neck()
        rig.set_deap(DeapMode.HOLD)
        stopped = rig.neck_reply(explore_id, self.config.timeouts.recoil_s, "the explore to stop")
        contact_xyz, contact_quat = rig.pose_at(found.onset_t_ns, stopped)
        # What the advance physically needed: its way to the contact at the explore's speed (the
        # pauses between its steps and its start are the software's).
        rig.motion_s = move_duration_s(
            start,
            (contact_xyz, contact_quat),
            self.config.explore_speed_mm_s,
            self.config.ori_speed_deg_s,
        )
        return Explored(found, contact_xyz, contact_quat, stopped)

    def press(self, contact: ContactMsg) -> None:
        """A press of the radial routine, once the head is off the rod: the whiskers service
        fits the whisker to the rod's radius. TrialFailed says why it could not (another
        whisker met the rod first, the contact gave no slope)."""
        asked = self.presses[self.contacts_done]
        if contact.whisker != asked.whisker:
            raise TrialFailed(
                f"whisker {contact.whisker} met the rod first, not whisker {asked.whisker}"
            )
        if abs(contact.angle_deg - asked.angle_deg) > self.config.press_angle_tolerance_deg:
            raise TrialFailed(
                f"whisker {contact.whisker} met the rod at {contact.angle_deg:+.1f}°, not at "
                f"{asked.angle_deg:+.1f}°: not where the press says it stands"
            )
        assert asked.radius_mm is not None
        refusal = self.rig.calibrate_radius(contact, asked.radius_mm)
        if refusal:
            raise TrialFailed(f"the whiskers service refused the press: {refusal}")
        self.runtime.log.info(
            "press %d: whisker %d at %.1f mm", self.contacts_done + 1, asked.whisker,
            asked.radius_mm,
        )  # fmt: skip

    def recoil(self, explored: Explored) -> Recoiled:
        """Back off along the head's axis to the recoil behind the contact pose (the head ran on
        past it while the contact was detected and the stop reached the arm): the pose the one
        world orients from."""
        contact_xyz, contact_quat = explored.contact_xyz, explored.contact_quat
        back = contact_xyz - self.config.recoil_mm * forward_axis(contact_quat)
        reply = self.rig.move(back, contact_quat, self.config.timeouts.recoil_s, "the recoil")
        return Recoiled(contact_xyz, contact_quat, np.array(reply.xyz_mm), np.array(reply.quat))

    def orient(self, contact: ContactMsg, recoiled: Recoiled) -> Oriented:
        bias = self.rig.bias(contact)
        if self.rig.stream_lost():
            raise TrialFailed("the whisker stream went stale before the orient")
        assert self.depth_mm is not None
        aim = target_in_world(
            recoiled.contact_xyz, recoiled.contact_quat, np.array(bias.target_mm), self.depth_mm
        )
        xyz, quat, depth = orient_pose(recoiled.camera_xyz, recoiled.camera_quat, aim)
        command_t_ns = time.time_ns()
        reply = self.rig.move(xyz, quat, self.config.timeouts.orient_s, "the orient")
        return Oriented(bias, depth, reply.finished_t_ns, command_t_ns)

    def capture(self, contact: ContactMsg, oriented: Oriented, frozen: bool = False) -> Captured:
        """The camera's orient error; then, unless frozen, the learner's update from it (a frozen
        trial's learner publishes none: its count stays the bias's)."""
        observation = self.rig.capture(
            self.trial, contact, oriented.finished_t_ns, oriented.depth_mm, frozen
        )
        if not observation.detected or observation.error_mm is None:
            raise TrialFailed("the camera did not see the ball after the orient")
        if frozen:
            return Captured(list(observation.error_mm), oriented.bias.updates)
        update = self.rig.update(contact)
        return Captured(list(observation.error_mm), update.updates)

    def checkpoint_reset(self, phase_s: dict[str, float], motion_s: dict[str, float]) -> None:
        self.set_phase(Phase.RESET)
        self.rig.motion_s = 0.0
        t0 = time.monotonic()
        assert self.start_pose is not None
        xyz, quat = self.start_pose
        for attempt in range(1, RESET_ATTEMPTS + 1):
            self.checkpoint()  # an estop the neck refused the last attempt for holds the run
            try:
                # Undo the orient's turn where the head is (the way it came), then go home in a
                # straight line: a combined path may cross a wrist singularity the two avoid.
                here, _ = self.rig.current_pose()
                self.rig.move(here, quat, self.config.timeouts.reset_s, "the reset's turn")
                self.rig.move(xyz, quat, self.config.timeouts.reset_s, "the reset")
                break
            except ServiceSilent:
                raise  # the run pauses for it (until_answered), not one more attempt
            except TrialFailed as exc:
                if attempt == RESET_ATTEMPTS:
                    raise TrialFailed(f"cannot return to the start pose: {exc}") from exc
                self.runtime.log.warning("reset attempt %d failed (%s); trying again", attempt, exc)
        phase_s[Phase.RESET.value] = time.monotonic() - t0
        motion_s[Phase.RESET.value] = self.rig.motion_s

    # ------------------------------------------------------------ periodic

    def tick(self) -> None:
        """Counters for health (the lease is the trial thread's to renew, never this loop's)."""
        self.runtime.counters.extra.update(
            trial=self.trial, contacts_done=self.contacts_done, failed=self.failed
        )

    def shutdown(self) -> None:
        with self.control.condition:
            self.control.stop_requested = True
            self.control.condition.notify_all()
        self.rig.wake()
        if self.worker is not None:
            self.worker.join(timeout=30.0)
        self.rig.deap.put(DeapCmdMsg(mode=DeapMode.OFF))


def run(runtime: ServiceRuntime, config: OrchestratorConfig) -> None:
    service = Orchestrator(runtime, config)
    service.rig.listen()
    runtime.queryable(topics.ORCHESTRATOR_CTL, service.on_ctl)
    service.resume_if_interrupted()
    try:
        runtime.run(service.tick, tick_period_s=1.0)
    finally:
        service.shutdown()
