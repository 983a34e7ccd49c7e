"""The map service: contact → the map's estimate (assumed tip in the camera plane) and its
parallel-fibre code. It holds the geometry the map *believes* (possibly morphed on purpose)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict

from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE, WhiskerArray, load_array_spec
from bellabot.common.science.morph import MorphParams, MorphType, seeded_assumed_array
from bellabot.common.science.sensory_map import CoarseCoder, MapParams
from bellabot.common.wire.messages import ContactMsg, EstimateMsg


class MapConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    array: Path = DEFAULT_ARRAY_FILE
    # Distort the assumed geometry on purpose (paper §III); None = the array file as built.
    morph: MorphType | None = None
    morph_params: MorphParams = MorphParams()
    # Seed of a random (type 4) morph; the same seed gives the same map as `bellabot experiment`.
    seed: int = 0
    map: MapParams = MapParams()


class MapService:
    def __init__(self, runtime: ServiceRuntime, config: MapConfig) -> None:
        self.runtime = runtime
        truth = WhiskerArray.from_spec(load_array_spec(config.array))
        self.assumed = seeded_assumed_array(truth, config.morph, config.morph_params, config.seed)
        self.coder = CoarseCoder.uniform(config.map)
        self.estimates = runtime.outlet(runtime.keys.estimate, block=True)

    def on_contact(self, contact: ContactMsg) -> None:
        index = contact.whisker - 1
        if index >= self.assumed.count:
            self.runtime.counters.rejected += 1
            self.runtime.limited.warning(
                "whisker",
                f"map: contact on whisker {contact.whisker}, the array has {self.assumed.count}",
            )
            return
        estimate = self.assumed.assumed_tip(np.array(index), np.array(contact.angle_deg))[:2]
        self.estimates.put(
            EstimateMsg(
                contact_seq=contact.seq,
                whisker=contact.whisker,
                angle_deg=contact.angle_deg,
                estimate_mm=estimate.tolist(),
                fibres=self.coder.encode(estimate).tolist(),
                onset_t_ns=contact.onset_t_ns,
            )
        )


def run(runtime: ServiceRuntime, config: MapConfig) -> None:
    service = MapService(runtime, config)
    runtime.subscribe(runtime.keys.contact, ContactMsg, service.on_contact)
    runtime.run()
