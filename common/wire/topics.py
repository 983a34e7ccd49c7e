"""Every topic of the rig in one typed table: key template → payload model → congestion,
priority, reliability, and who publishes and who listens.

Each key is stated once, here, as a `Topic` constant named after it. Services declare publishers
and subscribers from a `Topic` (the runtime takes the model and the QoS from it), tools decode
with `Topic.decode`, `RigKeys` takes its key attributes from this table, the laptop tools'
catalog is this table, the router's access control reads who publishes what from it, and
`docs/keys.md` is rendered from it (`topics_doc`; `bellabot keys --write docs/keys.md`). No
zenoh here: the runtime maps these settings onto zenoh's.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Generic, TypeVar

from bellabot.common.wire.codec import Message, decode
from bellabot.common.wire.messages import (
    BallPlacedMsg,
    BallReadyMsg,
    BeliefMsg,
    BiasMsg,
    CaptureMsg,
    ClockMsg,
    ContactMsg,
    ContactTruthMsg,
    CtlReplyMsg,
    DeapCmdMsg,
    DeapCtlMsg,
    DeapStateMsg,
    EstimateMsg,
    EstopMsg,
    HealthMsg,
    LearnerCtlMsg,
    LearnerUpdateMsg,
    NeckCmdMsg,
    NeckCtlMsg,
    NeckPoseMsg,
    NeckReplyMsg,
    ObservationMsg,
    OrchestratorCtlMsg,
    PlacementMsg,
    SimFaultMsg,
    SimFlickMsg,
    StateMsg,
    TouchRefusedMsg,
    TrialMsg,
    TrueHeadMsg,
    WhiskerFrameMsg,
    WhiskersCmdMsg,
    WhiskersStatusMsg,
)

ROOT = "bellabot"
# The rig's services (each also publishes health and holds a liveliness token, as do the router
# and the emulator).
SERVICES = ("whiskers", "deap", "neck", "camera", "map", "learner", "orchestrator")
# The publisher that is no service: the operator's tools on the operator's host (the emergency
# stop), which the router's access control grants to that host's certificate.
OPERATOR = "operator"


class Kind(StrEnum):
    PUBLISH = "publish"  # put by its publishers, subscribed by others
    QUERY = "query"  # a queryable: a request answered by its one server
    TOKEN = "token"  # a liveliness token


class Congestion(StrEnum):
    BLOCK = "block"  # must arrive: the publisher waits rather than drop
    DROP = "drop"  # a stream: a slow subscriber must never stall the publisher


class Priority(StrEnum):
    """zenoh's priorities, highest first (the runtime maps them)."""

    REAL_TIME = "real_time"
    INTERACTIVE_HIGH = "interactive_high"
    INTERACTIVE_LOW = "interactive_low"
    DATA_HIGH = "data_high"
    DATA = "data"
    DATA_LOW = "data_low"
    BACKGROUND = "background"


ModelT = TypeVar("ModelT", bound=Message)
ReplyT = TypeVar("ReplyT", bound=Message)


@dataclass(frozen=True)
class Topic(Generic[ModelT, ReplyT]):
    """One key of the rig and everything stated about it (typed by its model and reply)."""

    name: str
    # Relative to `bellabot/<rig>/`; `{service}`, `{host}`, `{stage}` are filled in per key.
    path: str
    kind: Kind
    # The payload (for a query, the request), validated on receive; None: opaque or a token.
    model: type[ModelT] | None
    publishers: tuple[str, ...]
    subscribers: str
    payload: str
    rate: str
    congestion: Congestion = Congestion.BLOCK
    priority: Priority = Priority.DATA
    reliable: bool = True
    reply: type[ReplyT] | None = None

    @property
    def message_model(self) -> type[ModelT]:
        """The model (a query's: its request's); TypeError for a topic that carries none."""
        if self.model is None:
            raise TypeError(f"{self.name} carries no model")
        return self.model

    @property
    def reply_model(self) -> type[ReplyT]:
        """A query's answer's model; TypeError for a topic that has no reply."""
        if self.reply is None:
            raise TypeError(f"{self.name} has no reply")
        return self.reply

    def decode(self, payload: bytes) -> ModelT:
        """A payload of this key as its model (a query's: its request); DecodeError if it is
        no such payload. How a tool reads a rig key: the model is the table's."""
        return decode(payload, self.message_model)

    def decode_reply(self, payload: bytes) -> ReplyT:
        """A query's answer as its reply model; DecodeError if it is no such answer."""
        return decode(payload, self.reply_model)

    def key(self, rig: str, **fields: str | int) -> str:
        return f"{ROOT}/{rig}/{self.path.format(**fields)}"

    @property
    def pattern(self) -> str:
        """The path with every `{field}` as `*` (one key chunk each)."""
        chunks = self.path.split("/")
        return "/".join("*" if c.startswith("{") else c for c in chunks)

    @property
    def sequenced(self) -> bool:
        """Its payloads carry `seq`, so gaps can be counted."""
        return self.model is not None and "seq" in self.model.model_fields

    @property
    def drop(self) -> bool:
        return self.congestion is Congestion.DROP

    def matches(self, relative_key: str) -> bool:
        wanted, chunks = self.pattern.split("/"), relative_key.split("/")
        return len(wanted) == len(chunks) and all(
            w == "*" or w == c for w, c in zip(wanted, chunks, strict=True)
        )


_PUB, _QUERY = Kind.PUBLISH, Kind.QUERY
DROP = Congestion.DROP

# The topics, in the order docs/keys.md lists them.

WHISKER_STREAM = Topic(
    "whisker_stream",
    path="whiskers/stream",
    kind=_PUB,
    model=WhiskerFrameMsg,
    publishers=("whiskers",),
    subscribers="deap (stream-silence safety), laptop tools",
    payload="seq, device time, 20 × (2 Hall counts, shaft angle)",
    rate="500 Hz",
    congestion=DROP,
)

CONTACT = Topic(
    "contact",
    path="whiskers/contact",
    kind=_PUB,
    model=ContactMsg,
    publishers=("whiskers",),
    subscribers="learner, map, orchestrator",
    payload="whisker, angle at onset, onset frame and time, magnitude",
    rate="per contact",
)

WHISKERS_CMD = Topic(
    "whiskers_cmd",
    path="whiskers/cmd",
    kind=_PUB,
    model=WhiskersCmdMsg,
    publishers=("orchestrator",),
    subscribers="whiskers",
    payload="baseline (duration) / arm / disarm",
    rate="per phase",
)

WHISKERS_STATUS = Topic(
    "whiskers_status",
    path="whiskers/status",
    kind=_PUB,
    model=WhiskersStatusMsg,
    publishers=("whiskers",),
    subscribers="orchestrator",
    payload="armed, baseline ready, thresholds",
    rate="on change",
)

DEAP_CMD = Topic(
    "deap_cmd",
    path="deap/cmd",
    kind=_PUB,
    model=DeapCmdMsg,
    publishers=("orchestrator",),
    subscribers="deap",
    payload="off / hold / whisk (frequency, amplitude), lease (≤ 2 s), arm (the start of a "
    "whisking phase)",
    rate="every lease/3 (≈ 3 Hz) while a trial needs HV, and on change",
)

DEAP_STATE = Topic(
    "deap_state",
    path="deap/state",
    kind=_PUB,
    model=DeapStateMsg,
    publishers=("deap",),
    subscribers="laptop tools",
    payload="mode, HV, setpoints, measured volts, watchdog, lease, armed, why the HV gate is "
    "closed",
    rate="10 Hz",
    congestion=DROP,
)

DEAP_CTL = Topic(
    "deap_ctl",
    path="deap/ctl",
    kind=_QUERY,
    model=DeapCtlMsg,
    publishers=("deap",),
    subscribers="`bellabot ctl deap arm|status`",
    payload="arm (re-arm HV after a fault, if every condition holds) / status",
    rate="on request",
    reply=CtlReplyMsg,
)

NECK_CMD = Topic(
    "neck_cmd",
    path="neck/cmd",
    kind=_PUB,
    model=NeckCmdMsg,
    publishers=("orchestrator",),
    subscribers="neck",
    payload="move (pose) / explore (distance, speed) / stop / ack (a run's start clears a fault "
    "latched after a lost controller link)",
    rate="per phase",
)

NECK_REPLY = Topic(
    "neck_reply",
    path="neck/reply",
    kind=_PUB,
    model=NeckReplyMsg,
    publishers=("neck",),
    subscribers="orchestrator",
    payload="request id, ok or the refusal reason, pose, finish time",
    rate="per command",
)

NECK_POSE = Topic(
    "neck_pose",
    path="neck/pose",
    kind=_PUB,
    model=NeckPoseMsg,
    publishers=("neck",),
    subscribers="orchestrator, laptop tools",
    payload="seq, time, xyz, quaternion, moving, why the neck would refuse a move (no commander, "
    "controller link lost)",
    rate="≥ 50 Hz (100 Hz from the logger)",
    congestion=DROP,
)

NECK_CTL = Topic(
    "neck_ctl",
    path="neck/ctl",
    kind=_QUERY,
    model=NeckCtlMsg,
    publishers=("neck",),
    subscribers="`bellabot ctl neck ack|status`",
    payload="ack (clear a fault latched after a lost controller link, if the controller "
    "answers) / status",
    rate="on request",
    reply=CtlReplyMsg,
)

ESTOP = Topic(
    "estop",
    path="estop",
    kind=_PUB,
    model=EstopMsg,
    publishers=(OPERATOR,),
    subscribers="deap, neck (latch HV off and the arm still), orchestrator (pauses the run)",
    payload="engage / release (`bellabot ctl estop [--release]`, from an operator host)",
    rate="on request",
    priority=Priority.REAL_TIME,
)

CAMERA_CMD = Topic(
    "camera_cmd",
    path="camera/cmd",
    kind=_PUB,
    model=CaptureMsg,
    publishers=("orchestrator",),
    subscribers="camera",
    payload="trial, contact, capture after t, depth",
    rate="per orient",
)

OBSERVATION = Topic(
    "observation",
    path="camera/observation",
    kind=_PUB,
    model=ObservationMsg,
    publishers=("camera",),
    subscribers="learner, orchestrator, recorders",
    payload="orient error (mm), ball pixel, JPEG thumbnail",
    rate="per orient",
)

ESTIMATE = Topic(
    "estimate",
    path="map/estimate",
    kind=_PUB,
    model=EstimateMsg,
    publishers=("map",),
    subscribers="recorders and laptop tools (off the orient's path)",
    payload="contact, whisker, whisk angle, estimate (mm)",
    rate="per contact",
)

BELIEF = Topic(
    "belief",
    path="map/belief",
    kind=_QUERY,
    model=None,
    publishers=("map",),
    subscribers="learner (at start), orchestrator (at a run's start), demo, `bellabot record`; "
    "any host may ask",
    payload="the map's belief: the assumed head (bases possibly morphed, every whisker "
    "straight), and nothing of the morph, seed or file it was built from",
    rate="on request (the same answer for the map's lifetime)",
    reply=BeliefMsg,
)

BIAS = Topic(
    "bias",
    path="learner/bias",
    kind=_PUB,
    model=BiasMsg,
    publishers=("learner",),
    subscribers="orchestrator",
    payload="estimate, bias z, orient target",
    rate="per contact",
)

LEARNER_UPDATE = Topic(
    "learner_update",
    path="learner/update",
    kind=_PUB,
    model=LearnerUpdateMsg,
    publishers=("learner",),
    subscribers="orchestrator, demo evaluator, recorders",
    payload="trial, error, weights",
    rate="per learning step",
)

LEARNER_CTL = Topic(
    "learner_ctl",
    path="learner/ctl",
    kind=_QUERY,
    model=LearnerCtlMsg,
    publishers=("learner",),
    subscribers="`bellabot ctl learner do …`",
    payload="save / load (a name in the learner's state folder) / reset / status / replaced",
    rate="on request",
    reply=CtlReplyMsg,
)

LEARNER_PLACEMENT = Topic(
    "learner_placement",
    path="learner/placement",
    kind=_QUERY,
    model=None,
    publishers=("learner",),
    subscribers="orchestrator (an active run, before each training trial); any host may ask",
    payload="the touch (whisker, whisk angle) the learner expects to teach its map most",
    rate="on request",
    reply=PlacementMsg,
)

ORCHESTRATOR_STATE = Topic(
    "orchestrator_state",
    path="orchestrator/state",
    kind=_PUB,
    model=StateMsg,
    publishers=("orchestrator",),
    subscribers="demo, sim, laptop tools",
    payload="phase, trial, contacts done, last error, the run's protocol, where an active "
    "run's next ball goes",
    rate="on every phase change",
)

TRIAL = Topic(
    "trial",
    path="orchestrator/trial",
    kind=_PUB,
    model=TrialMsg,
    publishers=("orchestrator",),
    subscribers="demo, recorders",
    payload="one record per trial (ok or why not), timings per phase",
    rate="per trial",
)

REFUSED_TOUCH = Topic(
    "refused_touch",
    path="orchestrator/refused_touch",
    kind=_PUB,
    model=TouchRefusedMsg,
    publishers=("orchestrator",),
    subscribers="learner (does not ask for that touch again)",
    payload="a touch the rig cannot give: no ball on the asked shaft is met first by its whisker",
    rate="when the operator or the emulator says so, before an active trial explores",
)

ORCHESTRATOR_CTL = Topic(
    "orchestrator_ctl",
    path="orchestrator/ctl",
    kind=_QUERY,
    model=OrchestratorCtlMsg,
    publishers=("orchestrator",),
    subscribers="`bellabot ctl …`",
    payload="start / pause / resume / stop / ball_placed / ball_unreachable / status",
    rate="on request",
    reply=CtlReplyMsg,
)

HEALTH = Topic(
    "health",
    path="{service}/health",
    kind=_PUB,
    model=HealthMsg,
    publishers=(*SERVICES, "router", "sim"),
    subscribers="`bellabot list`, tests",
    payload="uptime, messages in/out, rejected, seq gaps, router connected, extras; the "
    "sender its commands carry: also the service's heartbeat",
    rate="10 Hz",
    congestion=DROP,
)

CLOCK = Topic(
    "clock",
    path="{service}/clock",
    kind=_QUERY,
    model=None,
    publishers=(*SERVICES, "router", "sim"),
    subscribers="`bellabot doctor` (the rig's clocks within 5 ms of each other); any host may ask",
    payload="the service, its host and its wall clock (`time.time_ns()`) as it answered",
    rate="on request",
    reply=ClockMsg,
)

ALIVE = Topic(
    "alive",
    path="alive/{service}/{host}/{session}",
    kind=Kind.TOKEN,
    model=None,
    publishers=(*SERVICES, "router", "sim"),
    subscribers="demo, `bellabot list`, the deap and the neck (the commander holding the run "
    "must be present)",
    payload="a liveliness token, declared once the service is listening; `session` is the "
    "session of its process's command sender (`service@host#session`)",
    rate="token",
)

SIM_CONTACT_TRUTH = Topic(
    "sim_contact_truth",
    path="sim/truth/contact",
    kind=_PUB,
    model=ContactTruthMsg,
    publishers=("sim",),
    subscribers="evaluation tools, tests (never calibration code)",
    payload="true contact point and tip",
    rate="per true contact",
)

SIM_BALL = Topic(
    "sim_ball",
    path="sim/truth/ball",
    kind=_PUB,
    model=BallPlacedMsg,
    publishers=("sim",),
    subscribers="evaluation tools (`view`'s scene, `record`), tests (never a service)",
    payload="ball position (world), the trial it was asked for",
    rate="per placement",
)

SIM_HEAD_TRUTH = Topic(
    "sim_head_truth",
    path="sim/truth/head",
    kind=_PUB,
    model=TrueHeadMsg,
    publishers=("sim",),
    subscribers="evaluation tools (`view`'s head, `record`), tests (never a service)",
    payload="each true shaft at rest, bent or drawn, as points from base to tip (head frame)",
    rate="every 2 s",
)

SIM_BALL_READY = Topic(
    "sim_ball_ready",
    path="sim/ball_ready",
    kind=_PUB,
    model=BallReadyMsg,
    publishers=("sim",),
    subscribers="orchestrator (an active run's wait for its ball, as for `ctl ball-placed`)",
    payload="the trial the ball was stood for, and when; no position",
    rate="per placement",
)

SIM_FAULT = Topic(
    "sim_fault",
    path="sim/fault",
    kind=_QUERY,
    model=SimFaultMsg,
    publishers=("sim",),
    subscribers="fault-injection tests",
    payload="unplug the sensor or DEAP board's link for N s",
    rate="on request",
    reply=CtlReplyMsg,
)

SIM_FLICK = Topic(
    "sim_flick",
    path="sim/flick",
    kind=_QUERY,
    model=SimFlickMsg,
    publishers=("sim",),
    subscribers="`bellabot doctor --wiring` on an emulated rig (sim-only: no real rig serves it)",
    payload="flick whisker N (1-based) by hand: its tip pushed forward for push_s, let go",
    rate="on request",
    reply=CtlReplyMsg,
)

BENCH_FLOOR = Topic(
    "bench_floor",
    path="bench/floor/{stage}",
    kind=_PUB,
    model=None,
    publishers=("bench",),
    subscribers="the bench",
    payload="`bellabot bench` only (rig `bench`): stage N of the bare relay chain, opaque padded "
    "bytes (an 8-byte event id) sized as the real message of that hop",
    rate="per bench event",
)

# Every topic this module defines, in the order defined (the order docs/keys.md lists them):
# a new topic is its constant above and nothing else.
TOPICS: tuple[Topic, ...] = tuple(
    value for value in dict(globals()).values() if isinstance(value, Topic)
)

BY_NAME: dict[str, Topic] = {topic.name: topic for topic in TOPICS}
# The emulator's ground truth: for evaluation tools and tests, never for a service.
TRUTH_TOPICS: tuple[Topic, ...] = tuple(t for t in TOPICS if t.path.startswith("sim/truth/"))
# Every message model a topic carries (requests and replies too), by class name.
MODELS: dict[str, type[Message]] = {
    model.__name__: model
    for topic in TOPICS
    for model in (topic.model, topic.reply)
    if model is not None
}


def topic_of(relative_key: str) -> Topic | None:
    """The topic a concrete key (relative to its rig) belongs to, if any."""
    return next((topic for topic in TOPICS if topic.matches(relative_key)), None)
