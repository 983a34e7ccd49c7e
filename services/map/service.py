"""The map service: contact → the map's estimate (the assumed tip in the camera plane, or with
`radial` the point at the contact's estimated radius along the assumed shaft), for the record:
the learner works the same estimate out of the same belief. It owns
the geometry the map *believes* (possibly morphed on purpose), built once from its config, and
serves it on `map/belief` to everyone who models the map (learner, demo, recorder): the head
alone, never the morph, seed or file it was built from."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict

from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE, load_array_spec
from bellabot.common.science.morph import MorphParams, MorphType
from bellabot.common.wire import topics
from bellabot.common.wire.messages import BeliefMsg, ContactMsg, EstimateMsg, whisker_index


class MapConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    array: Path = DEFAULT_ARRAY_FILE
    # Distort the assumed geometry on purpose (paper §III); None = the array file as built.
    morph: MorphType | None = None
    morph_params: MorphParams = MorphParams()
    # Seed of a random (type 4) morph; the same seed gives the same map as `bellabot experiment`.
    seed: int = 0
    # Write the Gaussian where the contact was met along the shaft (its radius_mm, from the
    # whiskers service's radial estimate) instead of at the tip, when the contact says.
    radial: bool = False

    def belief(self) -> Belief:
        """The map's belief, as this config states it."""
        return Belief.of(
            load_array_spec(self.array), self.morph, self.morph_params, self.seed, self.radial
        )


class MapService:
    def __init__(self, runtime: ServiceRuntime, config: MapConfig) -> None:
        self.runtime = runtime
        self.belief = config.belief()
        self.estimates = runtime.publisher(topics.ESTIMATE)

    def on_belief(self) -> BeliefMsg:
        return BeliefMsg(belief=self.belief)

    def on_contact(self, contact: ContactMsg) -> None:
        """The estimate for the record (the learner works it out from the contact itself, so
        this hop is off the path that decides the orient)."""
        try:
            estimate, fraction = self.belief.contact_estimate(
                whisker_index(contact.whisker), contact.angle_deg, contact.radius_mm
            )
        except ValueError as exc:
            self.runtime.counters.rejected += 1
            self.runtime.limited.warning("whisker", f"map: {exc}")
            return
        self.estimates.put(
            EstimateMsg(
                contact_seq=contact.seq,
                whisker=contact.whisker,
                angle_deg=contact.angle_deg,
                estimate_mm=estimate.tolist(),
                onset_t_ns=contact.onset_t_ns,
                fraction=fraction,
            )
        )


def run(runtime: ServiceRuntime, config: MapConfig) -> None:
    service = MapService(runtime, config)
    runtime.subscribe(topics.CONTACT, service.on_contact)
    runtime.queryable(topics.BELIEF, service.on_belief)
    runtime.run()
