"""Wire message schemas (pydantic v2), one per payload kind; docs/keys.md says which key carries
which. Units: mm, degrees, volts, seconds; `t_ns` fields are wall-clock `time.time_ns()` so that
latencies across processes on one host (and NTP-synced hosts) can be measured. Ranges are checked
on receive: a message outside them is rejected and counted, never acted on."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, model_validator

from bellabot.common.science.actuator import BOARD_MAX_V
from bellabot.common.science.belief import Belief
from bellabot.common.wire.codec import Message

Vec2 = Annotated[list[Annotated[float, Field(ge=-1e4, le=1e4)]], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[Annotated[float, Field(ge=-1e4, le=1e4)]], Field(min_length=3, max_length=3)]
# A unit quaternion may be off by this much in norm (RAPID's own tolerance is 1e-3 too).
QUAT_NORM_TOLERANCE = 1e-3


def _unit_norm(quat: list[float]) -> list[float]:
    """A rotation, not four numbers: finite (the element bounds refuse NaN and inf), non-zero and
    normalised. A zero quaternion reaching the arm would have no orientation at all."""
    norm = sum(q * q for q in quat) ** 0.5
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise ValueError(f"quaternion norm {norm:.4g} is not 1 (±{QUAT_NORM_TOLERANCE})")
    return quat


Quat = Annotated[
    list[Annotated[float, Field(ge=-1.0, le=1.0)]],
    Field(min_length=4, max_length=4),
    AfterValidator(_unit_norm),
]
# A whisker on the wire: its id in the array file, 1..N (as a person at the rig counts them).
WhiskerId = Annotated[int, Field(ge=1, le=1024)]


def whisker_id(index: int) -> int:
    """The wire's id of the whisker at a 0-based index into the head's arrays (the science's)."""
    return index + 1


def whisker_index(whisker: int) -> int:
    """The 0-based index into the head's arrays of a whisker the wire names by id: with
    `whisker_id`, the one place the two numberings meet."""
    return whisker - 1


Seq = Annotated[int, Field(ge=0, lt=2**63)]
TimeNs = Annotated[int, Field(ge=0, lt=2**63)]
MAX_WHISKERS = 1024
# Who sent a command: `service@host#nonce`, unique per process start (common.commands).
Sender = Annotated[str, Field(max_length=160, pattern=r"^[A-Za-z0-9_.@#:-]*$")]
# Safety: the longest lease a deap command may carry (s); HV outlives a silent controller by
# at most this.
MAX_LEASE_S = 2.0


class Command(Message):
    """A message that makes something happen. Its sender stamps it (who, the how-many-th, when:
    common.commands.CommandStamper) and the receiver refuses it when it is unstamped, stale or
    replayed (common.commands.CommandGate). Unstamped, the defaults are refused."""

    sender: Sender = ""
    sender_seq: Seq = 0
    sent_t_ns: TimeNs = 0

    @property
    def safe_unstamped(self) -> bool:
        """True for a command that only ever makes the rig safer (an emergency stop): acted on
        however old, replayed or unstamped it is, since refusing it is the hazard."""
        return False


# ---------------------------------------------------------------- whiskers


class WhiskerFrameMsg(Message):
    """One sensor-board frame: Hall counts (2 axes) and shaft angle per whisker."""

    seq: Seq
    t_device_us: Annotated[int, Field(ge=0, lt=2**64)]
    t_ns: TimeNs
    hall: Annotated[
        list[
            Annotated[
                list[Annotated[int, Field(ge=-32768, le=32767)]], Field(min_length=2, max_length=2)
            ]
        ],
        Field(min_length=1, max_length=MAX_WHISKERS),
    ]
    angle_deg: Annotated[
        list[Annotated[float, Field(ge=-180, le=180)]], Field(min_length=1, max_length=MAX_WHISKERS)
    ]

    @model_validator(mode="after")
    def _same_count(self) -> WhiskerFrameMsg:
        if len(self.hall) != len(self.angle_deg):
            raise ValueError("hall and angle_deg must have one entry per whisker")
        return self


class ContactMsg(Message):
    """A detected contact: the whisker, its shaft angle at onset, and when the onset happened."""

    seq: Seq
    whisker: WhiskerId
    angle_deg: Annotated[float, Field(ge=-90, le=90)]
    onset_frame_seq: Seq
    onset_t_ns: TimeNs
    detected_t_ns: TimeNs
    magnitude: Annotated[float, Field(ge=0, le=1e6)]
    samples_above: Annotated[int, Field(ge=1, le=10_000)]
    # Where along the shaft (common/science/radial.py): the Hall slope per radian of the base's
    # turn past the onset, and the radius it implies (mm from the base) with its standard
    # deviation; None when the frames up to detection could not give a slope.
    slope_counts_per_rad: Annotated[float, Field(gt=0, le=1e10)] | None = None
    radius_mm: Annotated[float, Field(ge=0, le=1000)] | None = None
    radius_sd_mm: Annotated[float, Field(ge=0, le=1000)] | None = None


class WhiskersCommand(StrEnum):
    BASELINE = "baseline"
    ARM = "arm"
    DISARM = "disarm"
    CALIBRATE_RADIUS = "calibrate_radius"


class WhiskersCmdMsg(Command):
    """baseline: learn the noise floor for `duration_s` of free whisking; arm/disarm detection;
    calibrate_radius: contact `contact_seq` was a press on a rod `radius_mm` from its whisker's
    base (the radial calibration routine): fit that whisker's constants to its slope."""

    command: WhiskersCommand
    request_id: Seq = 0
    duration_s: Annotated[float, Field(gt=0, le=60)] = 1.0
    contact_seq: Seq | None = None
    radius_mm: Annotated[float, Field(gt=0, le=1000)] | None = None


class WhiskersStatusMsg(Message):
    """Detector state: thresholds (counts) per whisker once a baseline exists, armed or not."""

    request_id: Seq
    armed: bool
    baseline_ready: bool
    thresholds: list[Annotated[float, Field(ge=0, le=1e6)]]
    link_up: bool
    # Radial calibration presses the service has fitted its constants to (all whiskers), and
    # why the press just asked for was not used ("" if it was, or none was asked).
    radial_presses: Seq = 0
    refusal: str = ""


# ---------------------------------------------------------------- deap


class DeapMode(StrEnum):
    OFF = "off"
    HOLD = "hold"
    WHISK = "whisk"


class DeapCmdMsg(Command):
    """Whisking pattern request. A command holds for `lease_s`: the trial that needs HV renews it
    as it progresses, and the deap service drives HV to zero when the lease runs out (a silent
    or stalled controller is a stop). HV comes on only after an arm: a command with `arm` set
    (the start of a whisking phase) or `bellabot ctl deap arm`; any closing of the HV gate
    disarms."""

    mode: DeapMode
    frequency_hz: Annotated[float, Field(ge=0, le=20)] = 2.0
    amplitude_deg: Annotated[float, Field(ge=0, le=45)] = 20.0
    lease_s: Annotated[float, Field(gt=0, le=MAX_LEASE_S)] = 1.0
    arm: bool = False


class DeapCtlCommand(StrEnum):
    # The operator re-arms HV after a fault (the controller's lease must be fresh).
    ARM = "arm"
    STATUS = "status"


class DeapCtlMsg(Command):
    command: DeapCtlCommand


class DeapStateMsg(Message):
    mode: DeapMode
    hv_enabled: bool
    setpoints_v: list[Annotated[float, Field(ge=0, le=BOARD_MAX_V)]]
    measured_v: list[Annotated[float, Field(ge=0, le=BOARD_MAX_V)]]
    watchdog_tripped: bool
    lease_expired: bool
    # The HV gate: armed, and why it is closed ("" while HV may be on).
    armed: bool = False
    closed_because: Annotated[str, Field(max_length=200)] = ""
    # The emergency stop is latched (`bellabot ctl estop`): nothing re-arms until released.
    estop: bool = False
    # When the board's status this state reports was read (wall clock, ns): the board's state as
    # of then, not as of its arrival (a stalled service's state can arrive late). None from a
    # deap service before it was sent.
    status_t_ns: TimeNs | None = None


# ---------------------------------------------------------------- neck


class NeckCommand(StrEnum):
    MOVE = "move"
    EXPLORE = "explore"
    STOP = "stop"
    # A run starts: clear a fault latched after the controller link was lost (if the
    # controller answers now), as `bellabot ctl neck ack` does.
    ACK = "ack"


class NeckCmdMsg(Command):
    """move: go to a pose; explore: advance along the head's forward axis in steps until stopped
    or `distance_mm` is covered; stop: end an explore after the current step."""

    request_id: Seq
    command: NeckCommand
    xyz_mm: Vec3 | None = None
    quat: Quat | None = None
    distance_mm: Annotated[float, Field(ge=0, le=500)] = 0.0
    speed_mm_s: Annotated[float, Field(gt=0, le=1000)] = 100.0
    ori_speed_deg_s: Annotated[float, Field(gt=0, le=500)] = 100.0

    @model_validator(mode="after")
    def _pose_for_move(self) -> NeckCmdMsg:
        if self.command is NeckCommand.MOVE and (self.xyz_mm is None or self.quat is None):
            raise ValueError("move needs xyz_mm and quat")
        return self


class NeckReplyMsg(Message):
    request_id: Seq
    # None: the command could not be read (its request id could), and is refused.
    command: NeckCommand | None
    ok: bool
    error: str = ""
    xyz_mm: Vec3
    quat: Quat
    finished_t_ns: TimeNs


class NeckPoseMsg(Message):
    seq: Seq
    t_ns: TimeNs
    xyz_mm: Vec3
    quat: Quat
    moving: bool
    # Why the neck refuses to move ("" when it would): no commander, controller link lost, ...
    fault: Annotated[str, Field(max_length=200)] = ""
    # The emergency stop is latched (`bellabot ctl estop`): nothing moves until released.
    estop: bool = False


class NeckCtlCommand(StrEnum):
    # The operator acknowledges a fault latched after a lost controller link.
    ACK = "ack"
    STATUS = "status"


class NeckCtlMsg(Command):
    command: NeckCtlCommand


# ---------------------------------------------------------------- the emergency stop


class EstopMsg(Command):
    """`bellabot ctl estop`: straight to the deap and neck services (and the orchestrator,
    which pauses the run), past the orchestrator's commands. Engaging latches HV off and the arm
    still in both until a release; an engage is acted on whatever its stamp (stopping is never
    the hazard), a release only if fresh and never replayed, like any command."""

    engage: bool

    @property
    def safe_unstamped(self) -> bool:
        return self.engage


# ---------------------------------------------------------------- camera

# Whether the learner learns from a trial's observation: "frozen" marks the evaluation trials
# (the orient error a lab can measure), which teach nothing and get no learner update.
Learning = Literal["learn", "frozen"]


class CaptureMsg(Command):
    """Capture the first frame after `after_t_ns` and measure the ball at `depth_mm`."""

    request_id: Seq
    trial: Seq
    contact_seq: Seq
    after_t_ns: TimeNs
    depth_mm: Annotated[float, Field(gt=0, le=5000)]
    # Carried to the observation as it is.
    learning: Learning = "learn"


class ObservationMsg(Message):
    """Orient error e = image centre − ball, mm at the requested depth (if the ball was seen)."""

    request_id: Seq
    trial: Seq
    contact_seq: Seq
    detected: bool
    error_mm: Vec2 | None = None
    ball_px: Vec2 | None = None
    radius_px: Annotated[float, Field(ge=0, le=1e4)] = 0.0
    frame_t_ns: TimeNs
    jpeg: bytes = b""
    # The captured frame's (width, height) in pixels, which `ball_px` and `radius_px` are in
    # (the JPEG is a smaller thumbnail); None: unknown (a sender older than this field).
    frame_size_px: (
        Annotated[list[Annotated[int, Field(ge=1, le=100_000)]], Field(min_length=2, max_length=2)]
        | None
    ) = None
    # The capture's: a frozen observation teaches the learner nothing.
    learning: Learning = "learn"


# ---------------------------------------------------------------- map and learner


class EstimateMsg(Message):
    """The map's estimate of a contact: the assumed tip projected to the camera plane (the
    learner codes it on its own fibres)."""

    contact_seq: Seq
    whisker: WhiskerId
    angle_deg: Annotated[float, Field(ge=-90, le=90)]
    estimate_mm: Vec2
    onset_t_ns: TimeNs
    # Where along the assumed shaft the estimate is, from the contact's radius (a fraction of
    # the length); None: at the tip, as the paper's map assumes.
    fraction: Annotated[float, Field(gt=0, le=1)] | None = None


class BeliefMsg(Message):
    """The map's belief about the head (the reply on `map/belief`): the assumed geometry alone,
    as the map service built it (nothing of the morph, seed or file it was built from)."""

    belief: Belief


class BiasMsg(Message):
    """Learner's bias z for a contact and the resulting orient target (estimate + z)."""

    contact_seq: Seq
    estimate_mm: Vec2
    bias_mm: Vec2
    target_mm: Vec2
    learner: str
    updates: Seq
    onset_t_ns: TimeNs
    # The estimate's fraction along the shaft (EstimateMsg.fraction), for the trial record.
    fraction: Annotated[float, Field(gt=0, le=1)] | None = None


class LearnerUpdateMsg(Message):
    """Published after each learning step: the trial it learned from, and the weights."""

    trial: Seq
    contact_seq: Seq
    learner: str
    updates: Seq
    error_mm: Vec2
    weights: list[Annotated[list[float], Field(min_length=2, max_length=2)]]


class LearnerCommand(StrEnum):
    SAVE = "save"
    LOAD = "load"
    RESET = "reset"
    STATUS = "status"
    # The lab put a new whisker in: forget what is known of that one's shaft.
    REPLACED = "replaced"


class LearnerCtlMsg(Command):
    command: LearnerCommand
    # save/load: the NAME of a saved state in the learner's state folder, never a path.
    path: str = ""
    # For REPLACED: which whisker (1-based) was swapped.
    whisker: WhiskerId | None = None


class CtlReplyMsg(Message):
    ok: bool
    message: str


# ---------------------------------------------------------------- orchestrator


class Phase(StrEnum):
    IDLE = "idle"
    BASELINE = "baseline"
    WAIT_BALL = "wait_ball"
    EXPLORE = "explore"
    RECOIL = "recoil"
    ORIENT = "orient"
    CAPTURE = "capture"
    RESET = "reset"
    PAUSED = "paused"
    DONE = "done"
    FAULT = "fault"


class OrchestratorCommand(StrEnum):
    START = "start"
    CALIBRATE_RADIAL = "calibrate_radial"
    PAUSE = "pause"
    RESUME = "resume"
    STOP = "stop"
    BALL_PLACED = "ball_placed"
    # The operator finds no spot on the asked shaft that its whisker meets before a neighbour:
    # the learner is told that touch is refused and asked for another.
    BALL_UNREACHABLE = "ball_unreachable"
    STATUS = "status"


# The training protocols by name (the values of common.offline.experiment.TrainingProtocol; the
# wire does not import the experiment): for which whisker the ball is placed, trial after trial.
TrainingProtocolName = Literal["random", "tapping", "active"]
# Tapping: contacts on one ball position before it moves to another whisker.
Taps = Annotated[int, Field(ge=1, le=10_000)]


class OrchestratorCtlMsg(Command):
    command: OrchestratorCommand
    contacts: Annotated[int, Field(ge=1, le=1_000_000)] = 100
    # start: the run's protocol, which the ball placement follows (the emulator's, or at a real
    # rig the person's, who reads it from `ctl status`).
    protocol: TrainingProtocolName = "random"
    taps: Taps = 15
    # start: frozen trials (learning off) before the training and as many after, for the orient
    # error a lab can measure; 0: none.
    eval_contacts: Annotated[int, Field(ge=0, le=100_000)] = 0


class PlacementMsg(Message):
    """Where the next ball should stand: in an active run, the touch (whisker, whisk angle)
    the learner expects to teach its map most (`learner/placement`); in the radial calibration
    routine, a press on a rod at a known radius."""

    whisker: WhiskerId
    angle_deg: Annotated[float, Field(ge=-90, le=90)]
    # How it was chosen: the largest expected shrink of the learner's summed predictive variance
    # ("variance", gain in mm²); for a learner without a posterior, the touch farthest from
    # every one it has learned from ("coverage", gain in mm of map distance); or the radial
    # calibration routine's next press ("routine", gain 0).
    chosen_by: Literal["variance", "coverage", "routine"]
    gain: Annotated[float, Field(ge=0, le=1e12)]
    # A calibration press: the rod this far from the whisker's base along the shaft (mm);
    # None: wherever the ball meets it.
    radius_mm: Annotated[float, Field(gt=0, le=1000)] | None = None


class StateMsg(Message):
    phase: Phase
    trial: Seq
    contacts_target: Seq
    contacts_done: Seq
    failed_trials: Seq
    last_error_mm: Annotated[float, Field(ge=0, le=1e5)] | None = None
    message: str = ""
    t_ns: TimeNs
    # The run's protocol and taps, which the emulator's ball placement follows; None before a
    # run has one (and in a payload from an orchestrator that did not announce it).
    protocol: TrainingProtocolName | None = None
    taps: Taps | None = None
    # An active run's training trial, while it waits for its ball: where the operator (or the
    # emulator) stands it; None: anywhere the protocol's placement says (a frozen trial's is
    # random).
    placement: PlacementMsg | None = None


# Which part of a run a trial belongs to: the training, the frozen trials before or after it, or
# a press of the radial calibration routine (a run of its own, `ctl calibrate-radial`).
RunPhase = Literal["train", "eval-before", "eval-after", "radial-calibration"]


class TrialMsg(Message):
    """One record per trial (behaviour cycle)."""

    trial: Seq
    ok: bool
    reason: str = ""
    whisker: WhiskerId | None = None
    contact_seq: Seq | None = None
    angle_deg: float | None = None
    estimate_mm: Vec2 | None = None
    # Where along the shaft the estimate was (EstimateMsg.fraction; None: the tip).
    estimate_fraction: Annotated[float, Field(gt=0, le=1)] | None = None
    # An active run's training trial: the touch the learner asked for (the whisker that met
    # the ball is `whisker`; another may have met it first).
    placement: PlacementMsg | None = None
    # How long the learner took to answer that placement query (s; None: none was asked).
    placement_query_s: Annotated[float, Field(ge=0, le=3600)] | None = None
    # Touches refused before that one (no ball on their shaft met first by their whisker).
    unreachable_touches: Annotated[int, Field(ge=0, le=1000)] = 0
    bias_mm: Vec2 | None = None
    target_mm: Vec2 | None = None
    error_mm: Vec2 | None = None
    learner_updates: Seq = 0
    onset_t_ns: TimeNs = 0
    orient_cmd_t_ns: TimeNs = 0
    cycle_s: Annotated[float, Field(ge=0, le=3600)] = 0.0
    phase_s: dict[str, Annotated[float, Field(ge=0, le=3600)]] = Field(default_factory=dict)
    # Of each phase's time, what the rig physically needs: its moves at the commanded speeds,
    # for the explore the advance until the contact, for the capture the camera's settle and
    # next frame (by the camera host's clock); the rest is software.
    motion_s: dict[str, Annotated[float, Field(ge=0, le=3600)]] = Field(default_factory=dict)
    run_phase: RunPhase = "train"


# ---------------------------------------------------------------- every service


class HealthMsg(Message):
    """A service's health, published a few times a second: also its heartbeat (the orchestrator
    renews HV only while the services a phase waits on are heard; the deap and neck gates only
    while the commander is)."""

    service: str
    host: str
    pid: int
    # The process's command sender (`service@host#session`), whose session its liveliness token
    # names too: the commander's heartbeat is told from another orchestrator's by it.
    sender: Sender = ""
    uptime_s: Annotated[float, Field(ge=0)]
    messages_in: Seq
    messages_out: Seq
    rejected: Seq
    seq_gaps: Seq
    router_connected: bool
    extra: dict[str, float | int | str | bool] = Field(default_factory=dict)


class ClockMsg(Message):
    """A service's wall clock as it answered (the reply on `<service>/clock`): `bellabot
    doctor` compares it with its own, half the round trip taken off."""

    service: Annotated[str, Field(max_length=64)]
    host: Annotated[str, Field(max_length=128)]
    t_ns: TimeNs


# ---------------------------------------------------------------- emulator only


class ContactTruthMsg(Message):
    """Emulator ground truth of a contact onset (evaluation only)."""

    t_ns: TimeNs
    whisker: WhiskerId
    whisk_angle_deg: float
    contact_head_mm: Vec3
    contact_world_mm: Vec3
    true_tip_head_mm: Vec3


# A true shaft as the emulator sends it: this many points from its base to its tip.
TRUE_SHAFT_POINTS = 23


class TrueHeadMsg(Message):
    """Emulator ground truth: the head as the emulator built it, each shaft at rest (bent or
    drawn) as points from its base to its tip, head frame, whisker 1 first (evaluation only:
    `view` draws it beside the assumed head; a real rig has none)."""

    t_ns: TimeNs
    shafts_mm: Annotated[
        list[Annotated[list[Vec3], Field(min_length=2, max_length=1001)]],
        Field(min_length=1, max_length=1024),
    ]


class SimDevice(StrEnum):
    SENSOR_BOARD = "sensor_board"
    DEAP_BOARD = "deap_board"


class SimFaultMsg(Message):
    """Emulator only: pull one emulated board's cable for a while, as a person at the rig might."""

    device: SimDevice
    unplug_s: float = Field(gt=0, le=60)


class SimFlickMsg(Message):
    """Emulator only: flick one whisker by hand, as the operator does when the wiring check
    (`bellabot doctor --wiring`) asks: push its tip forward for `push_s` and let go."""

    whisker: int = Field(ge=1, le=MAX_WHISKERS)
    push_s: float = Field(default=0.3, gt=0, le=5)


class BallReadyMsg(Message):
    """The emulator stood a trial's ball, as the operator's `ctl ball-placed` says at a real
    rig: when, and for which trial; never where (the orchestrator must not learn the truth)."""

    t_ns: TimeNs
    # The orchestrator's trial this ball was asked for (an active run waits for it); None:
    # placed when a trial ended, for whichever comes next.
    trial: Seq | None = None
    # The touch it was asked for (the waiting state's own, echoed), so a ball stood for an
    # earlier ask of the same trial is told apart; None: none was named.
    placement: PlacementMsg | None = None
    # No spot on the asked shaft was met before a neighbour's (as the operator's `ctl
    # ball-unreachable`); the ball stands anyway, at the last spot tried.
    unreachable: bool = False


class TouchRefusedMsg(Message):
    """A touch the rig cannot give (`orchestrator/refused_touch`): the operator or the emulator
    found no spot on the asked shaft that its whisker meets before a neighbour's. The learner
    does not ask for it again."""

    t_ns: TimeNs
    trial: Seq
    whisker: WhiskerId
    angle_deg: Annotated[float, Field(ge=-90, le=90)]


class BallPlacedMsg(Message):
    """Emulator ground truth: the ball's centre (world frame) after the sim placed it (for
    evaluation tools; a service hears `BallReadyMsg`)."""

    t_ns: TimeNs
    whisker: WhiskerId
    ball_world_mm: Vec3
    # The orchestrator's trial this ball was asked for (an active run waits for it); None:
    # placed when a trial ended, for whichever comes next.
    trial: Seq | None = None
