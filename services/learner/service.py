"""The learner service: the adaptive filter's bias for each estimate, learning from each orient
error, and its weights kept safe (checkpointed atomically after every update)."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.geometry import DEFAULT_ARRAY_FILE, WhiskerArray, load_array_spec
from bellabot.common.learner import Learner, LearnerStateError, read_state, save_state
from bellabot.common.learners import DEFAULT_LEARNER, GeometryLearner
from bellabot.common.learners import make_learner as build_learner
from bellabot.common.messages import (
    BiasMsg,
    CtlReplyMsg,
    EstimateMsg,
    LearnerCommand,
    LearnerCtlMsg,
    LearnerUpdateMsg,
    ObservationMsg,
)
from bellabot.common.morph import MorphParams, MorphType, seeded_assumed_array
from bellabot.common.sensory_map import MapParams
from bellabot.common.service import ServiceRuntime

PENDING_CONTACTS = 256


class LearnerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # One of LEARNER_NAMES: the paper's filter, or a calibrator of issue 8.
    learner: str = Field(default=DEFAULT_LEARNER)
    # The whisker array, for the orient's fixed depth that some learners need.
    array: Path = DEFAULT_ARRAY_FILE
    # The map's belief (as in the map service's config, which the launcher copies here): the
    # geometry learner models the geometry the map assumes.
    morph: MorphType | None = None
    morph_params: MorphParams = MorphParams()
    seed: int = 0
    # Learning rate β of eqs 3-4.
    beta: float = Field(default=0.5, ge=0, lt=2)
    map: MapParams = MapParams()
    # Weights are checkpointed here after every update and reloaded at start (None: memory only).
    state_file: Path | None = None


def make_learner(config: LearnerConfig) -> Learner:
    """The configured learner (UnknownLearnerError, a ValueError, names the bad one)."""
    truth = WhiskerArray.from_spec(load_array_spec(config.array))
    assumed = seeded_assumed_array(truth, config.morph, config.morph_params, config.seed)
    return build_learner(
        config.learner,
        config.map,
        config.beta,
        orient_depth_mm=truth.orient_depth_mm,
        assumed=assumed,
    )


class LearnerService:
    def __init__(self, runtime: ServiceRuntime, config: LearnerConfig) -> None:
        self.runtime = runtime
        self.config = config
        self.learner = make_learner(config)
        self.pending: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.biases = runtime.outlet(runtime.keys.bias, block=True)
        self.updates = runtime.outlet(runtime.keys.learner_update, block=True)
        if config.state_file is not None and config.state_file.exists():
            self.learner.load_state(read_state(config.state_file))
            runtime.log.info(
                "learner: resumed %d updates from %s", self.learner.updates, config.state_file
            )

    def on_estimate(self, estimate: EstimateMsg) -> None:
        xy = np.array(estimate.estimate_mm)
        try:
            features = self.learner.features(xy, estimate.whisker - 1, estimate.angle_deg)
        except ValueError as exc:
            self.runtime.counters.rejected += 1
            self.runtime.limited.warning("estimate", f"learner: estimate refused: {exc}")
            return
        bias = self.learner.bias(features)
        self.pending[estimate.contact_seq] = (xy, features)
        while len(self.pending) > PENDING_CONTACTS:
            self.pending.popitem(last=False)
        self.biases.put(
            BiasMsg(
                contact_seq=estimate.contact_seq,
                estimate_mm=xy.tolist(),
                bias_mm=bias.tolist(),
                target_mm=(xy + bias).tolist(),
                learner=self.learner.name,
                updates=self.learner.updates,
                onset_t_ns=estimate.onset_t_ns,
            )
        )

    def on_observation(self, observation: ObservationMsg) -> None:
        if not observation.detected or observation.error_mm is None:
            return
        entry = self.pending.pop(observation.contact_seq, None)
        if entry is None:
            self.runtime.limited.warning(
                "unknown", f"learner: observation for unknown contact {observation.contact_seq}"
            )
            return
        _, features = entry
        error = np.array(observation.error_mm)
        self.learner.learn(features, error)
        if self.config.state_file is not None:
            save_state(self.config.state_file, self.learner.state())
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

    def on_ctl(self, request: LearnerCtlMsg) -> CtlReplyMsg:
        if request.command is LearnerCommand.RESET:
            self.learner.reset()
            return CtlReplyMsg(ok=True, message="weights reset to zero")
        if request.command is LearnerCommand.STATUS:
            forgotten = (
                f", {self.learner.forgotten} shafts forgotten"
                if isinstance(self.learner, GeometryLearner)
                else ""
            )
            return CtlReplyMsg(
                ok=True,
                message=f"{self.learner.name}: {self.learner.updates} updates{forgotten}",
            )
        if request.command is LearnerCommand.REPLACED:
            return self._replaced(request.whisker)
        path = Path(request.path) if request.path else self.config.state_file
        if path is None:
            return CtlReplyMsg(ok=False, message="path: no file given and no state_file set")
        if request.command is LearnerCommand.SAVE:
            save_state(path, self.learner.state())
            return CtlReplyMsg(ok=True, message=f"saved {self.learner.updates} updates to {path}")
        try:
            self.learner.load_state(read_state(path))
        except LearnerStateError as exc:
            return CtlReplyMsg(ok=False, message=str(exc))
        return CtlReplyMsg(ok=True, message=f"loaded {self.learner.updates} updates from {path}")

    def _replaced(self, whisker: int | None) -> CtlReplyMsg:
        if whisker is None:
            return CtlReplyMsg(ok=False, message="whisker: say which whisker was replaced")
        if not isinstance(self.learner, GeometryLearner):
            return CtlReplyMsg(
                ok=False,
                message=f"learner {self.learner.name!r} models no single whisker: it re-learns "
                "the new one from its touches (or reset it)",
            )
        try:
            self.learner.whisker_replaced(whisker - 1)
        except ValueError as exc:
            return CtlReplyMsg(ok=False, message=f"whisker: {exc}")
        self.runtime.log.info("learner: whisker %d replaced, its shaft forgotten", whisker)
        return CtlReplyMsg(
            ok=True, message=f"whisker {whisker}: shaft forgotten, re-fits next touch"
        )

    def tick(self) -> None:
        self.runtime.counters.extra.update(updates=self.learner.updates)


def run(runtime: ServiceRuntime, config: LearnerConfig) -> None:
    service = LearnerService(runtime, config)
    runtime.subscribe(runtime.keys.estimate, EstimateMsg, service.on_estimate)
    runtime.subscribe(runtime.keys.observation, ObservationMsg, service.on_observation)
    runtime.queryable(runtime.keys.learner_ctl, LearnerCtlMsg, service.on_ctl)
    runtime.run(service.tick, tick_period_s=1.0)
