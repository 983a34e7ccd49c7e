"""A run's config, which the experiment runs and the run recorder reports: a module of its own, so
that the experiment (which takes the recorder's results) and the recorder (which takes the
config and its world) import it, not each other."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.heads.drawn import HeadKind
from bellabot.common.offline.protocols import TrainingProtocol
from bellabot.common.offline.radial import RadialWorld
from bellabot.common.science.criteria import PlacementCriterion
from bellabot.common.science.morph import MorphParams, MorphType
from bellabot.common.science.radial import RadialRoutine
from bellabot.common.science.sensory_map import MapParams
from bellabot.common.science.world import World


class WorldParams(World):
    """The one world (`bellabot.common.science.world`), plus what only the offline model needs:
    the camera's measurement noise and the angles map error is evaluated at."""

    # Standard deviation of the camera's orient-error measurement, mm per axis.
    camera_noise_mm: float = Field(default=0.5, ge=0, le=50)
    # Chance that the camera's detector finds no ball in a trial's view (a drawn camera's, from
    # a stream of its own): the trial is unseen.
    camera_miss_rate: float = Field(default=0.0, ge=0, lt=1)
    # Whisk angles (spanning the placement range) over which map error is evaluated.
    eval_angles: int = Field(default=5, ge=1, le=101)


class ExperimentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    morph: MorphType | None = MorphType.EXPAND_ROTATE
    protocol: TrainingProtocol = TrainingProtocol.RANDOM
    contacts: int = Field(default=300, ge=1, le=1_000_000)
    seed: int = 0
    # Learning rate β of eqs 3-4 (fraction of an error corrected at the contact's own spot).
    beta: float = Field(default=0.5, ge=0, lt=2)
    # Tapping: contacts on one whisker before the ball moves to another.
    taps: int = Field(default=15, ge=1, le=10_000)
    # Frozen contacts (fresh placements of the protocol, learning off) before and after the
    # training, for the orient error a lab can measure; 0: none.
    eval_contacts: int = Field(default=0, ge=0, le=100_000)
    morph_params: MorphParams = MorphParams()
    map: MapParams = MapParams()
    world: WorldParams = WorldParams()
    # Estimate where along the shaft each contact is from the whisker's slope
    # (common/offline/radial.py) and write the map's Gaussian there instead of at the tip.
    radial: bool = False
    radial_world: RadialWorld = RadialWorld()
    radial_routine: RadialRoutine = RadialRoutine()
    # The real head: the nominal array's own, or one drawn about it from the seed.
    head: HeadKind = HeadKind.DEFAULT
    # How an active run chooses its touches (the others ignore it): `plan` is shipped; the
    # rest are the baselines it is judged against (studies/active-placement).
    criterion: PlacementCriterion = PlacementCriterion.PLAN
