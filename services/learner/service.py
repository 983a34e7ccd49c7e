"""The learner service: the adaptive filter's bias for each contact's estimate, learning from
each orient error, and its weights kept safe (checkpointed atomically after every update).

It models the map it calibrates: at start it asks the map for its belief (`map/belief`) and
waits, saying so in its log, until the map answers. From then on it works each contact's
estimate out of that belief itself, as the map does for the record, so the map is no hop of the
path that decides the orient; one calibration cycle (bellabot.common.science.cycle) proposes a
target per estimate and learns from each orient error.

`ctl learner do save|load NAME` comes from the network: NAME is a plain file name in the
learner's state folder, never a path, and a refused name reads like a missing one, so the
service cannot be used to read, write or probe any other file of its host. The folder is the
learner's own (by default `learner-states` beside the checkpoint, whose folder holds the run's
other files), and holds only its states: save writes nothing else there, and load answers for
anything else there (a file that is no JSON, of another format, above the size cap) in the words
it uses for a missing name. Without a NAME, save and load mean the checkpoint itself."""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

from bellabot.common.persist import (
    FileTooLargeError,
    is_plain_name,
    read_regular_file_in,
    set_aside,
    write_text_atomic_in,
)
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.active import ActivePlacement
from bellabot.common.science.belief import Belief
from bellabot.common.science.cycle import CalibrationCycle, Proposal
from bellabot.common.science.learners import DEFAULT_LEARNER, whisker_model_of
from bellabot.common.science.learners import make_learner as build_learner
from bellabot.common.science.learners.base import (
    STATE_FORMAT,
    STATE_MAX_BYTES,
    Learner,
    LearnerStateError,
    parse_state,
    read_state,
    save_state,
)
from bellabot.common.science.sensory_map import MapParams
from bellabot.common.science.world import World
from bellabot.common.wire import topics
from bellabot.common.wire.codec import DecodeError
from bellabot.common.wire.messages import (
    BiasMsg,
    ContactMsg,
    CtlReplyMsg,
    LearnerCommand,
    LearnerCtlMsg,
    LearnerUpdateMsg,
    ObservationMsg,
    PlacementMsg,
    TouchRefusedMsg,
    whisker_id,
    whisker_index,
)

PENDING_CONTACTS = 256
# One answer for a name that is missing, one that may not be read (a path, a link, a FIFO, a
# hidden file) and a file that is no learner state (not JSON, another format, above the size
# cap): the difference would tell a remote caller what exists on the learner's host. A learner
# state that does not fit this learner (another kind, version or map) is refused saying why.
LOAD_REFUSED = "load: cannot read a saved state of that name in the learner's state folder"
# The state folder when none is configured: a folder of the learner's own beside its checkpoint.
STATES_FOLDER = "learner-states"
SAVE_REFUSED = (
    "save: cannot write a saved state of that name in the learner's state folder (a plain "
    "name, no path; an existing file of that name must be a learner state, not a link)"
)
NO_STATE_FOLDER = "no state folder: set state_dir (or state_file) in the learner's config"
# Fields of the map's belief that the learner's config once repeated; the map serves it now.
RETIRED_FIELDS = ("array", "morph", "morph_params")
RETIRED = (
    "the learner now takes the map's belief (map/belief) from the map service: set it in the "
    "map's config only"
)


class LearnerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # One of LEARNER_NAMES: the paper's filter, or one of the calibrators compared with it.
    learner: str = Field(default=DEFAULT_LEARNER)
    # Learning rate β of eqs 3-4.
    beta: float = Field(default=0.5, ge=0, lt=2)
    map: MapParams = MapParams()
    # Weights are checkpointed here after every update and reloaded at start (None: memory only).
    # A checkpoint that cannot be used at start is renamed <name>.corrupt-<time> beside it and
    # the learner starts from zero.
    state_file: Path | None = None
    # The one folder `ctl learner do save|load NAME` may touch: NAME is a plain file name in it
    # (None: `learner-states` beside state_file; with neither set, save and load by name are
    # refused). A folder of the learner's own: it should hold only saved states. save may make
    # the folder itself, never its parents.
    state_dir: Path | None = None
    # The largest state save writes and load reads (bytes): room for the biggest learner's
    # state at the default map (rbf, 6.3 MB), and a bound on what a load can make it read.
    state_max_bytes: int = Field(default=STATE_MAX_BYTES, ge=1024, le=2**31)
    # Active placement: the touches it asks for stay this far inside the whisk range (°), where
    # a ball can be placed (the one World's sweep margin; the launcher hands it the same).
    sweep_margin_deg: float = Field(default=World().sweep_margin_deg, ge=0, le=40)
    # Seed of active placement's random tie-breaks: the learner's own (the map's belief carries
    # no seed); the demo hands it the run's.
    seed: int = 0

    @model_validator(mode="before")
    @classmethod
    def _no_belief_of_its_own(cls, data: object) -> object:
        """A config that still states the map's belief is refused, naming the field."""
        if isinstance(data, dict):
            for name in RETIRED_FIELDS:
                if name in data:
                    detail = InitErrorDetails(
                        type=PydanticCustomError("retired", RETIRED), loc=(name,), input=data[name]
                    )
                    raise ValidationError.from_exception_data(cls.__name__, [detail])
        return data

    @field_validator("state_file")
    @classmethod
    def _plain_checkpoint_name(cls, path: Path | None) -> Path | None:
        if path is not None and not is_plain_name(path.name):
            raise ValueError(
                f"{path.name!r} is not a plain file name (letters, digits, . _ + -; no leading dot)"
            )
        return path

    def state_folder(self) -> Path | None:
        """The folder of saved states."""
        if self.state_dir is not None:
            return self.state_dir
        return self.state_file.parent / STATES_FOLDER if self.state_file is not None else None


def make_learner(config: LearnerConfig, belief: Belief) -> Learner:
    """The configured learner of the map that believes `belief` (UnknownLearnerError, a
    ValueError, names a bad learner)."""
    return build_learner(
        config.learner,
        config.map,
        config.beta,
        orient_depth_mm=belief.depth_mm,
        assumed=belief.assumed(),
    )


def ask_belief(runtime: ServiceRuntime) -> Belief | None:
    """The map's belief, asked for until the map answers; None if told to stop first."""
    key = runtime.keys.belief

    def waiting(attempts: int) -> None:
        runtime.limited.warning(
            "belief",
            f"learner: waiting for the map's belief on {key} (attempt {attempts}): no map "
            "answered; retrying",
        )

    while not runtime.stop.is_set():
        try:
            belief = runtime.belief(waiting)
        except DecodeError as exc:
            runtime.limited.warning("belief", f"learner: the answer on {key} is no belief: {exc}")
            runtime.stop.wait(1.0)
            continue
        if belief is not None:
            runtime.log.info("learner: the map's belief: %s", belief.describe())
        return belief
    return None


class LearnerService:
    def __init__(self, runtime: ServiceRuntime, config: LearnerConfig, belief: Belief) -> None:
        self.runtime = runtime
        self.config = config
        self.belief = belief
        self.learner = make_learner(config, belief)
        self.cycle = CalibrationCycle(belief, self.learner)
        reach = World(sweep_margin_deg=config.sweep_margin_deg).placement_range_deg(
            belief.assumed().whisk_range_deg
        )
        self.placement = ActivePlacement(self.cycle, reach, np.random.default_rng(config.seed))
        # Whether a run has asked for touches: then each next one is worked out right after the
        # contact it learns from.
        self.asked_for_touches = False
        self.pending: OrderedDict[int, Proposal] = OrderedDict()
        self.biases = runtime.publisher(topics.BIAS)
        self.updates = runtime.publisher(topics.LEARNER_UPDATE)
        self.checkpoint = config.state_file
        if self.checkpoint is not None:
            self._resume(self.checkpoint)
        # The touch to ask for next (None: stale, worked out when asked), so the query between
        # trials only hands it over; the first one too, before any run asks (a few milliseconds,
        # once): even an active run's first query, the likeliest to meet a busy machine.
        self.next_touch: tuple[int, PlacementMsg] | None = self._next_touch()

    def _resume(self, checkpoint: Path) -> None:
        """Reload the checkpoint; one that cannot be used is kept aside and the learner starts
        from zero (a crash here would only restart into the same file, forever)."""
        if not os.path.lexists(checkpoint):
            return
        try:
            self.learner.load_state(read_state(checkpoint, self.config.state_max_bytes))
        except LearnerStateError as exc:
            reason = str(exc).removeprefix(f"{checkpoint}: ")
            try:
                aside = set_aside(checkpoint, "corrupt")
            except OSError as aside_exc:
                self.checkpoint = None
                self.runtime.log.error(
                    "learner: checkpoint %s unusable (%s) and cannot be set aside (%s): "
                    "starting from zero, checkpoints off for this run so it is not overwritten",
                    checkpoint,
                    reason,
                    aside_exc.strerror,
                )
                return
            self.runtime.log.error(
                "learner: checkpoint %s unusable (%s): kept as %s, starting from zero",
                checkpoint,
                reason,
                aside.name,
            )
            return
        self.runtime.log.info(
            "learner: resumed %d updates from %s", self.learner.updates, checkpoint
        )

    def on_contact(self, contact: ContactMsg) -> None:
        """The map's estimate of the contact, off the map's belief, and the bias for it."""
        index = whisker_index(contact.whisker)
        try:
            estimate, fraction = self.belief.contact_estimate(
                index, contact.angle_deg, contact.radius_mm
            )
            proposal = self.cycle.propose(index, contact.angle_deg, estimate, fraction)
        except ValueError as exc:
            self.runtime.counters.rejected += 1
            self.runtime.limited.warning("contact", f"learner: contact refused: {exc}")
            return
        self.pending[contact.seq] = proposal
        while len(self.pending) > PENDING_CONTACTS:
            self.pending.popitem(last=False)
        self.biases.put(
            BiasMsg(
                contact_seq=contact.seq,
                estimate_mm=proposal.estimate.tolist(),
                bias_mm=proposal.bias.tolist(),
                target_mm=proposal.target.tolist(),
                learner=self.learner.name,
                updates=self.learner.updates,
                onset_t_ns=contact.onset_t_ns,
                fraction=fraction,
            )
        )

    def keep_checkpoint(self) -> None:
        """Checkpoint after an update; a disk that refuses it (full, say) loses nothing learned:
        the weights stay in memory, the update is still published, and the next update tries
        again (counted, and said rate-limited)."""
        if self.checkpoint is None:
            return
        try:
            save_state(self.checkpoint, self.learner.state())
        except OSError as exc:
            failures = int(self.runtime.counters.extra.get("checkpoint_failures", 0)) + 1
            self.runtime.counters.extra["checkpoint_failures"] = failures
            self.runtime.limited.warning(
                "checkpoint",
                f"learner: cannot checkpoint to {self.checkpoint}: {exc.strerror or exc}; the "
                "weights stay in memory and the next update tries again",
            )

    def on_observation(self, observation: ObservationMsg) -> None:
        if not observation.detected or observation.error_mm is None:
            return
        proposal = self.pending.pop(observation.contact_seq, None)
        if proposal is None:
            self.runtime.limited.warning(
                "unknown", f"learner: observation for unknown contact {observation.contact_seq}"
            )
            return
        if observation.learning == "frozen":
            return  # an evaluation trial: it measures the map, it does not teach it
        error = np.array(observation.error_mm)
        self.cycle.learn(proposal, error)
        self.placement.touched_at(proposal.whisker, proposal.angle_deg)
        self.next_touch = None
        self.updates.put(
            LearnerUpdateMsg(
                trial=observation.trial,
                contact_seq=observation.contact_seq,
                learner=self.learner.name,
                updates=self.learner.updates,
                error_mm=error.tolist(),
                weights=self.learner.weights.tolist(),
            )
        )
        self.runtime.post(self.after_update)

    def after_update(self) -> None:
        """On the loop, once the update is out (the trial waits for it, not for the disk): the
        checkpoint, and an active run's next touch."""
        self.keep_checkpoint()
        if self.asked_for_touches and self.next_touch is None:
            self.next_touch = self._next_touch()

    def on_placement(self) -> PlacementMsg:
        """The touch a contact is expected to teach the map most (an active run asks before
        each training trial; asking changes nothing)."""
        self.asked_for_touches = True
        if self.next_touch is None:
            self.next_touch = self._next_touch()
        pick, touch = self.next_touch
        self.placement.offered(pick)
        return touch

    def on_touch_refused(self, refused: TouchRefusedMsg) -> None:
        """The rig cannot give this touch (no ball on its shaft is met first by its whisker):
        never asked for again, and the next touch is worked out without it."""
        if not self.placement.refuse(whisker_index(refused.whisker), refused.angle_deg):
            extra = self.runtime.counters.extra
            extra["refusals_unknown"] = int(extra.get("refusals_unknown", 0)) + 1
            self.runtime.limited.warning(
                "refusal",
                f"learner: trial {refused.trial} refused whisker {refused.whisker} at "
                f"{refused.angle_deg:+.1f}°, which is no touch it asks for",
            )
            return
        self.runtime.log.info(
            "learner: trial %d: whisker %d at %+.1f° cannot be given, not asked for again",
            refused.trial,
            refused.whisker,
            refused.angle_deg,
        )
        self.next_touch = self._next_touch() if self.asked_for_touches else None

    def _next_touch(self) -> tuple[int, PlacementMsg]:
        pick, gain = self.placement.best()
        touch = PlacementMsg(
            whisker=whisker_id(int(self.placement.whiskers[pick])),
            angle_deg=float(self.placement.angles[pick]),
            chosen_by=self.placement.chosen_by,
            gain=max(gain, 0.0),
        )
        return pick, touch

    def on_ctl(self, request: LearnerCtlMsg) -> CtlReplyMsg:
        if request.command is LearnerCommand.RESET:
            self.learner.reset()
            self.next_touch = None
            if self.checkpoint is not None:
                save_state(self.checkpoint, self.learner.state())  # a restart keeps the reset
            return CtlReplyMsg(ok=True, message="weights reset to zero")
        if request.command is LearnerCommand.STATUS:
            model = whisker_model_of(self.learner)
            forgotten = f", {model.forgotten} shafts forgotten" if model is not None else ""
            return CtlReplyMsg(
                ok=True,
                message=f"{self.learner.name}: {self.learner.updates} updates{forgotten}",
            )
        if request.command is LearnerCommand.REPLACED:
            return self._replaced(request.whisker)
        if not request.path:
            return self._checkpoint_ctl(request.command)
        folder = self.config.state_folder()
        if folder is None:
            return CtlReplyMsg(ok=False, message=f"{request.command.value}: {NO_STATE_FOLDER}")
        if request.command is LearnerCommand.SAVE:
            return self._save(folder, request.path)
        return self._load(folder, request.path)

    def _checkpoint_ctl(self, command: LearnerCommand) -> CtlReplyMsg:
        """save or load without a name: the checkpoint (kept outside the state folder)."""
        checkpoint = self.checkpoint
        if checkpoint is None:
            if self.config.state_folder() is None:
                return CtlReplyMsg(ok=False, message=f"{command.value}: {NO_STATE_FOLDER}")
            return CtlReplyMsg(
                ok=False,
                message="path: give the name of a saved state (no checkpoint to default to)",
            )
        if command is LearnerCommand.SAVE:
            try:
                save_state(checkpoint, self.learner.state())
            except OSError as exc:
                return CtlReplyMsg(ok=False, message=f"save: the checkpoint: {exc.strerror}")
            return CtlReplyMsg(
                ok=True, message=f"saved {self.learner.updates} updates in the checkpoint"
            )
        return self._load(checkpoint.parent, checkpoint.name)

    def _save(self, folder: Path, name: str) -> CtlReplyMsg:
        """Write the state as `name` in the folder, replacing only a learner state."""
        text = json.dumps(self.learner.state())
        limit = self.config.state_max_bytes
        if len(text) > limit:
            return CtlReplyMsg(
                ok=False,
                message=f"save: the state is {len(text)} bytes, above state_max_bytes ({limit})",
            )
        if not is_plain_name(name) or not self._replaceable(folder, name):
            return CtlReplyMsg(ok=False, message=SAVE_REFUSED)
        try:
            write_text_atomic_in(folder, name, text)
        except OSError as exc:
            return CtlReplyMsg(
                ok=False, message=f"save: the state folder refused it: {exc.strerror}"
            )
        self.runtime.log.info("learner: saved %d updates as %s", self.learner.updates, name)
        return CtlReplyMsg(ok=True, message=f"saved {self.learner.updates} updates as {name}")

    def _replaceable(self, folder: Path, name: str) -> bool:
        """Nothing of that name yet, or a regular file that is a learner state."""
        try:
            existing = read_regular_file_in(folder, name, self.config.state_max_bytes)
        except FileNotFoundError:
            return True
        except OSError:
            return False
        try:
            return parse_state(existing).get("format") == STATE_FORMAT
        except LearnerStateError:
            return False

    def _load(self, folder: Path, name: str) -> CtlReplyMsg:
        """Replace the learner's state with the one saved as `name`, if every field is sane."""
        limit = self.config.state_max_bytes
        try:
            state = parse_state(read_regular_file_in(folder, name, limit))
        except FileTooLargeError:
            return self._no_state(name, f"above state_max_bytes ({limit} bytes)")
        except OSError as exc:
            return self._no_state(name, exc.strerror or type(exc).__name__)
        except LearnerStateError as exc:
            return self._no_state(name, str(exc))
        if state.get("format") != STATE_FORMAT:
            return self._no_state(name, f"format: not {STATE_FORMAT!r}")
        try:
            self.learner.load_state(state)
        except LearnerStateError as exc:
            return CtlReplyMsg(ok=False, message=f"load: {name}: {exc}")
        self.next_touch = None
        self.runtime.log.info("learner: loaded %d updates from %s", self.learner.updates, name)
        return CtlReplyMsg(ok=True, message=f"loaded {self.learner.updates} updates from {name}")

    def _no_state(self, name: str, reason: str) -> CtlReplyMsg:
        """The one answer for a name that is no learner state; the reason only in this host's
        log (rate-limited: the names come from the network)."""
        self.runtime.limited.warning("load", f"learner: load {name!r} refused: {reason}")
        return CtlReplyMsg(ok=False, message=LOAD_REFUSED)

    def _replaced(self, whisker: int | None) -> CtlReplyMsg:
        if whisker is None:
            return CtlReplyMsg(ok=False, message="whisker: say which whisker was replaced")
        model = whisker_model_of(self.learner)
        if model is None:
            return CtlReplyMsg(
                ok=False,
                message=f"learner {self.learner.name!r} models no single whisker: it re-learns "
                "the new one from its touches (or reset it)",
            )
        try:
            model.whisker_replaced(whisker_index(whisker))
        except ValueError as exc:
            return CtlReplyMsg(ok=False, message=f"whisker: {exc}")
        self.next_touch = None
        self.runtime.log.info("learner: whisker %d replaced, its shaft forgotten", whisker)
        return CtlReplyMsg(
            ok=True, message=f"whisker {whisker}: shaft forgotten, re-fits next touch"
        )

    def tick(self) -> None:
        self.runtime.counters.extra.update(updates=self.learner.updates)


def run(runtime: ServiceRuntime, config: LearnerConfig) -> None:
    belief = ask_belief(runtime)
    if belief is None:
        return
    service = LearnerService(runtime, config, belief)
    runtime.subscribe(topics.CONTACT, service.on_contact, inline=True)  # the contact path
    runtime.subscribe(topics.OBSERVATION, service.on_observation, inline=True)  # the capture's
    runtime.subscribe(topics.REFUSED_TOUCH, service.on_touch_refused)
    runtime.queryable(topics.LEARNER_CTL, service.on_ctl)
    runtime.queryable(topics.LEARNER_PLACEMENT, service.on_placement)
    runtime.run(service.tick, tick_period_s=1.0)
