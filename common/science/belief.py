"""What the map believes about the head, as one value built in one place.

The map service owns it (from its config) and serves it on `map/belief`; the learner, the demo,
the recorder and the report fetch it rather than rebuild it, and the offline experiment builds
it with the same function. It is the head as the map assumes it (bases possibly morphed on
purpose, every bend zeroed) and nothing else: not the morph, its magnitudes, the seed or the
array file it was built from, from which the true bases could be rebuilt (issue 26). Whoever
needs a run's seed or morph takes it from its own config or the run's summary.

A random morph draws from a stream of its own (`morph_stream`), so that a run's other draws
(its ball plan, its camera noise: the seed's plain stream) do not depend on the map: an emulator
places a run's balls without building one.
"""

from __future__ import annotations

import logging
from functools import cached_property
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator, model_validator

from bellabot.common.science.geometry import WhiskerArray, WhiskerArraySpec, WhiskerSpec
from bellabot.common.science.morph import MorphParams, MorphType, morphed_bases

# The nearest to the base a radial estimate may put a contact (a fraction of the length): a
# contact there would not bend the shaft, and the estimate's table starts there.
MIN_FRACTION = 0.05

# A unit vector of a received belief may be off by this much in norm and is then taken as sent.
UNIT_TOLERANCE = 1e-9
_UNIT_FIELDS = ("rest_direction", "whisk_axis")
# Where an older map's belief said it came from (a recording, a belief.json, an older map on the
# wire): read and ignored, said in one log line.
RETIRED_FIELDS = ("morph", "morph_params", "seed", "array_file")

log = logging.getLogger("bellabot.belief")


def _as_sent(raw: Any, checked: WhiskerSpec) -> WhiskerSpec:
    """The checked whisker with its unit vectors exactly as sent: re-normalising a unit vector
    moves it by an ulp, and a learner's map would then differ from the map's in the last bit."""
    if not isinstance(raw, dict):
        return checked
    exact: dict[str, list[float]] = {}
    for name in _UNIT_FIELDS:
        vector = [float(c) for c in raw[name]]
        if abs(float(np.linalg.norm(vector)) - 1.0) > UNIT_TOLERANCE:
            raise ValueError(f"whisker {checked.id}: {name} is not a unit vector")
        exact[name] = vector
    return checked.model_copy(update=exact)


class Belief(BaseModel):
    """The geometry the map believes in: the head it assumes, and nothing of where it came from."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # The head as the map assumes it: the array as built, its bases morphed if the map's config
    # says so, every whisker straight (bend_mm 0).
    head: WhiskerArraySpec
    # Where the map writes a contact: at the radius along the shaft the whiskers service
    # estimated (the radial map), when the contact carries one; else at the tip.
    radial: bool = False

    @model_validator(mode="before")
    @classmethod
    def _without_its_source(cls, data: Any) -> Any:
        """An older belief's morph, magnitudes, seed and array file are dropped, said once."""
        if not isinstance(data, dict):
            return data
        retired = [name for name in RETIRED_FIELDS if name in data]
        if not retired:
            return data
        log.info(
            "belief: %s of an older map ignored (a belief carries only the head it assumes)",
            ", ".join(retired),
        )
        return {name: value for name, value in data.items() if name not in RETIRED_FIELDS}

    @field_validator("head", mode="before")
    @classmethod
    def _exact(cls, head: Any) -> Any:
        """A head from the wire or a file, checked as any array is, its unit vectors kept."""
        if not isinstance(head, dict) or not isinstance(head.get("whiskers"), list):
            return head
        checked = WhiskerArraySpec.model_validate(head)
        whiskers = [
            _as_sent(raw, w) for raw, w in zip(head["whiskers"], checked.whiskers, strict=True)
        ]
        return checked.model_copy(update={"whiskers": whiskers})

    @field_validator("head")
    @classmethod
    def _straight(cls, head: WhiskerArraySpec) -> WhiskerArraySpec:
        for whisker in head.whiskers:
            if whisker.bend_mm != 0.0:
                raise ValueError(
                    f"whisker {whisker.id}: bend_mm must be 0 (the map assumes straight shafts)"
                )
            if whisker.shape_mm is not None:
                raise ValueError(
                    f"whisker {whisker.id}: shape_mm must be unset (the map assumes straight "
                    "shafts)"
                )
        return head

    @classmethod
    def of(
        cls,
        truth: WhiskerArraySpec,
        morph: MorphType | None,
        params: MorphParams | None = None,
        seed: int = 0,
        radial: bool = False,
    ) -> Belief:
        """The map's belief about the head `truth` (the one function that builds it). The
        morph, seed and file shape the head; the belief keeps none of them."""
        shaped = [w.id for w in truth.whiskers if w.shape_mm is not None]
        if shaped:
            raise ValueError(
                f"whisker {shaped[0]}: a shaped head is a head as built, not what the lab "
                "believes: build the belief from the nominal array"
            )
        params = params or MorphParams()
        array = WhiskerArray.from_spec(truth)
        bases = (
            array.bases
            if morph is None
            else morphed_bases(array, morph, params, morph_stream(seed))
        )
        whiskers = [
            spec.model_copy(
                update={
                    "base_mm": [float(c) for c in base],
                    "bend_mm": 0.0,
                    "bend_direction": [0.0, 0.0, 0.0],
                }
            )
            for spec, base in zip(truth.whiskers, bases, strict=True)
        ]
        return cls(head=truth.model_copy(update={"whiskers": whiskers}), radial=radial)

    def __eq__(self, other: object) -> bool:
        """Field by field: the array form cached beside the fields is no part of the value."""
        if not isinstance(other, Belief):
            return NotImplemented
        return all(getattr(self, name) == getattr(other, name) for name in Belief.model_fields)

    @cached_property
    def array(self) -> WhiskerArray:
        return WhiskerArray.from_spec(self.head)

    def assumed(self) -> WhiskerArray:
        """The assumed head in array form (computed once)."""
        return self.array

    @property
    def depth_mm(self) -> float:
        """The orient's fixed depth D (where the 2D estimate is placed)."""
        return self.head.orient_depth_mm

    def estimate(self, whisker: int, angle_deg: float) -> np.ndarray:
        """The map's estimate of a contact on whisker (0-based) at that whisk angle: the
        assumed tip's (x, y) in the camera plane."""
        return self.array.assumed_tip(np.array(whisker), np.array(angle_deg))[:2]

    def estimate_along(self, whisker: int, angle_deg: float, fraction: float) -> np.ndarray:
        """The estimate of a contact met at `fraction` of the assumed shaft's length (the
        radial estimate's): that point's (x, y) in the camera plane, as the tip's."""
        point = self.array.shaft_point(np.array(whisker), np.array(angle_deg), fraction)
        return point[:2]

    def fraction_of(self, whisker: int, radius_mm: float) -> float:
        """A radius along whisker (0-based) as a fraction of its assumed length, within
        (0, 1]: a radius past the tip is the tip."""
        length = float(self.array.lengths[whisker])
        return float(min(max(radius_mm / length, MIN_FRACTION), 1.0))

    def contact_estimate(
        self, whisker: int, angle_deg: float, radius_mm: float | None
    ) -> tuple[np.ndarray, float | None]:
        """The map's estimate of a contact on whisker (0-based) at that angle, and the fraction
        of the shaft it is placed at (None: the tip): what the map publishes and the learner
        works out for itself, off the same belief. ValueError for a whisker the head lacks."""
        count = self.head.whisker_count
        if not 0 <= whisker < count:
            raise ValueError(f"contact on whisker {whisker + 1}, the head has {count}")
        if not self.radial or radius_mm is None:
            return self.estimate(whisker, angle_deg), None
        fraction = self.fraction_of(whisker, radius_mm)
        return self.estimate_along(whisker, angle_deg, fraction), fraction

    def describe(self) -> str:
        """One line: which head, and how many whiskers."""
        return f"head {self.head.name!r}, {self.head.whisker_count} whiskers as the map assumes"


# A random morph's draws: a stream of their own beside the run's (seed alone).
_MORPH_STREAM = 0x30F4


def morph_stream(seed: int) -> np.random.Generator:
    """The random stream a seed's morph draws from (type 4: one direction per whisker)."""
    return np.random.default_rng([_MORPH_STREAM, seed])
