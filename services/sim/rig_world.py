"""The emulated rig's physics, stepped at the sensor board's 500 Hz.

Pure state and maths (no sockets, no zenoh): given the head pose (from the emulated arm) and the
DEAP voltages (from the emulated board) it moves the whiskers with a non-linear, lagged actuator,
finds ball contacts on the *true* (possibly bent) shafts, and produces what the sensor board
measures — two Hall axes per whisker (deflection, vibration, self-motion noise, sensor noise) and
the shaft-encoder angle — plus the ground truth of every contact onset, for evaluation only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.heads.sensing import (
    CameraSensing,
    HallChain,
    OffsetDrift,
    SensingDraw,
    WhiskerSensing,
)
from bellabot.common.offline.experiment import Placement
from bellabot.common.offline.radial import RadialWorld
from bellabot.common.science.actuator import BOARD_MAX_V, voltage_to_angle
from bellabot.common.science.clamp import clamp
from bellabot.common.science.geometry import WhiskerArray, rotate
from bellabot.common.science.radial import (
    FollicleNmmPerRad,
    HallCountsPerRad,
    ModulusMpa,
    NominalWhisker,
    ShaftDiameterMm,
)
from bellabot.common.science.whisking import SetpointLimiter, pattern_voltages
from bellabot.common.science.world import World
from bellabot.services.sim.whisker_mechanics import WhiskerBeam, solve_pinned_contact

# The one world's defaults (the emulator is that world unless its config says otherwise).
ONE_WORLD = World()

HALL_FULL_SCALE = 32767
SHAFT_SAMPLES = 23
# A timed ball stands at least this far (mm, centre to shaft: a radius and 2 mm of margin)
# from every whisker at rest, or it is placed as a random approach places it.
REST_CLEARANCE_MM = 10.0
# An asked ball is checked at every this many samples of the protraction (2 ms each; the ball
# moves a quarter of a mm in two).
CHECK_STRIDE = 2
# A contact's ring is summed into the Hall signal for this many decay times (e^-30 of it is
# left after: far below a count), then no longer computed.
RING_SPAN_DECAYS = 30.0


class ActuatorParams(BaseModel):
    """DEAP whisker actuator: strain grows with the square of the voltage, then lags."""

    model_config = ConfigDict(extra="forbid")

    # Voltage that drives a whisker to full protraction (+whisk range); 0 V = full retraction.
    full_scale_v: float = Field(default=BOARD_MAX_V, gt=0, le=BOARD_MAX_V)
    # Mechanical time constant of the membrane and whisker (first-order lag).
    lag_s: float = Field(default=0.03, gt=0, le=1)


# The whisker as designed (the radial estimate starts from the same values): the emulated head
# is built to it, each whisker then off by the tolerances of a printed head (the offline radial
# world's: common.offline.radial.RadialWorld).
_DESIGN = NominalWhisker()
_BUILT = RadialWorld()


class HallParams(BaseModel):
    """The Hall sensor under each whisker's magnet."""

    model_config = ConfigDict(extra="forbid")

    # Counts per radian of the follicle's rotation θ_f (the magnet's tilt over the IC), on each
    # axis: full scale at ~0.9°, so a tip contact held a few degrees past first touch nears full
    # scale while one degree of it is ~7× the detector's threshold at full whisking speed.
    counts_per_rad: HallCountsPerRad = _DESIGN.hall_counts_per_rad
    # Each whisker's gain is this fraction off it at most (uniform, drawn once from the sim's
    # seed): the magnet's glue line and the IC's height differ from whisker to whisker.
    gain_tolerance: float = Field(default=_BUILT.hall_gain_tolerance, ge=0, lt=1)
    # White sensor noise, counts (standard deviation).
    noise_counts: float = Field(default=25.0, ge=0)
    # Re-afferent (self-motion) noise: standard deviation per °/s of whisking speed.
    reafferent_counts_per_deg_s: float = Field(default=0.5, ge=0)
    # Contact onset rings the shaft: amplitude per mm/s of approach speed, frequency, decay.
    ring_counts_per_mm_s: float = Field(default=6.0, ge=0)
    ring_hz: float = Field(default=90.0, gt=0)
    ring_decay_s: float = Field(default=0.04, gt=0)
    # Encoder noise, degrees (standard deviation).
    encoder_noise_deg: float = Field(default=0.05, ge=0)


class WhiskerParams(BaseModel):
    """Each whisker's mechanics (docs/whisker.md): a tapered photopolymer shaft in a compliant
    follicle; the length is the array's."""

    model_config = ConfigDict(extra="forbid")

    # The paper's shaft: circular, tapering linearly from the base to the tip (mm).
    base_diameter_mm: ShaftDiameterMm = _DESIGN.base_diameter_mm
    tip_diameter_mm: ShaftDiameterMm = _DESIGN.tip_diameter_mm
    # Young's modulus (MPa): 2 GPa, the middle of the 1-3 GPa of cured acrylate photopolymers
    # (nanocure-25 publishes none we could find).
    youngs_modulus_mpa: ModulusMpa = _DESIGN.youngs_modulus_mpa
    # Manufacturing tolerance: each whisker's modulus is this fraction off nominal at most
    # (uniform, drawn once from the sim's seed), so EI varies ±10 % from shaft to shaft.
    stiffness_tolerance: float = Field(default=0.1, ge=0, lt=1)
    # Follicle (polyurethane plug) rotational stiffness k_f, N·mm/rad: E·I/L of a ~3 mm wide,
    # ~2 mm long plug of a ~5 MPa elastomer; it makes the follicle take ~20 % of the turn at a
    # contact near the tip (r = 100 mm), which puts the Hall signal in the detector's range.
    follicle_nmm_per_rad: FollicleNmmPerRad = _DESIGN.follicle_nmm_per_rad
    # Each follicle's k_f is this fraction off it at most (uniform, drawn once from the seed):
    # hand-cast plugs.
    follicle_tolerance: float = Field(default=_BUILT.follicle_tolerance, ge=0, lt=1)
    # Coulomb friction of the shaft on the ball (dry polymer on polymer, typically 0.2-0.5).
    friction: float = Field(default=0.3, ge=0, le=2)


class ExploreParams(BaseModel):
    """How the rig explores, as the emulator needs it to time a ball's approach: the
    orchestrator's advance and whisking, the DEAP service's setpoint rate, clamp and slew. The
    defaults are theirs (a test holds them equal); a rig file that changes the orchestrator's
    whisking or speed sets the same here (docs/whisker.md, "Where the ball is met")."""

    model_config = ConfigDict(extra="forbid")

    speed_mm_s: float = Field(default=60.0, gt=0, le=250)
    whisk_hz: float = Field(default=2.0, gt=0, le=20)
    whisk_amplitude_deg: float = Field(default=20.0, gt=0, le=45)
    update_hz: float = Field(default=50.0, gt=0, le=500)
    vmax_v: float = Field(default=BOARD_MAX_V, gt=0, le=BOARD_MAX_V)
    slew_v_per_s: float = Field(default=60000.0, gt=0)


class RigWorldParams(BaseModel):
    """The emulated rig's physics: the ball and where it stands, the actuators, the Hall sensors
    (the `world` table of a sim config)."""

    model_config = ConfigDict(extra="forbid")

    # The ball and the placement range are the one World's (bellabot.common.science.world)
    # unless a sim config says otherwise; `placing()` is the World they make.
    ball_radius_mm: float = Field(default=ONE_WORLD.ball_radius_mm, gt=0, le=100)
    # How far beyond the touch point (along the head's forward axis) the ball stands, so that
    # the explore must advance before the contact. "timed": as far as the head advances while
    # the whisker protracts from rest to the placement's angle, so the whisker sweeps into the
    # ball at that angle and fraction, the ball on its sweep side (the one world's contact).
    # "random": uniformly within the range below, wherever the whisk then is; the shaft then
    # meets the ball near its tip, from either side (as a hand-placed ball on a real rig may).
    approach: Literal["timed", "random"] = "timed"
    approach_mm_min: float = Field(default=15.0, ge=0)
    approach_mm_max: float = Field(default=30.0, ge=0)
    explore: ExploreParams = ExploreParams()
    # Balls are placed for touch angles this far inside the whisk range: the lagged, slew-limited
    # actuators do not quite reach the ends of their sweep at the whisking frequency.
    sweep_margin_deg: float = Field(default=ONE_WORLD.sweep_margin_deg, ge=0, le=40)
    # Balls stand for contacts between these fractions of the real shaft's length (`demo
    # --shaft-range`), the one World's unless a sim config says otherwise.
    contact_fraction_min: float = Field(default=ONE_WORLD.contact_fraction_min, gt=0, le=1)
    contact_fraction_max: float = Field(default=ONE_WORLD.contact_fraction_max, gt=0, le=1)
    actuator: ActuatorParams = ActuatorParams()
    hall: HallParams = HallParams()
    whisker: WhiskerParams = WhiskerParams()
    # A drawn head's sensing (common/heads/sensing.py, `sensed_params`), one per whisker: the
    # follicle's hardening and the Hall chain's field, gain, offset, saturation and drift.
    # Empty: the linear follicle and Hall of the printed head.
    whisker_sensing: tuple[WhiskerSensing, ...] = ()
    # The camera's noise, blur and missed detections (the defaults: the clean emulated camera).
    camera: CameraSensing = CameraSensing()

    def placing(self, world: World = ONE_WORLD) -> World:
        """The world the emulator places balls in: `world` with this ball, margin and part of
        the shaft (validated: a range upside down is refused)."""
        return World.model_validate(
            {
                **world.model_dump(),
                "ball_radius_mm": self.ball_radius_mm,
                "sweep_margin_deg": self.sweep_margin_deg,
                "contact_fraction_min": self.contact_fraction_min,
                "contact_fraction_max": self.contact_fraction_max,
            }
        )


@dataclass(frozen=True)
class ContactTruth:
    """Where a contact really happened (head frame at that instant, and world frame)."""

    t_s: float
    whisker: int
    whisk_angle_deg: float
    contact_head_mm: np.ndarray
    contact_world_mm: np.ndarray
    true_tip_head_mm: np.ndarray


@dataclass
class Sample:
    hall_counts: np.ndarray
    angle_deg: np.ndarray


class RigWorld:
    """Whiskers, ball and head; step(dt) advances it and returns what the sensor board reads."""

    def __init__(
        self,
        truth: WhiskerArray,
        params: RigWorldParams,
        seed: int = 0,
        tapers: np.ndarray | None = None,
    ) -> None:
        """`tapers`: per whisker, its (base, tip) diameters as factors of nominal (a drawn
        head's; None: as designed)."""
        self.truth = truth
        self.params = params
        self.rng = np.random.default_rng(seed)
        self.time_s = 0.0
        self.angles = voltage_to_angle(
            np.zeros(truth.count), truth.whisk_range_deg, params.actuator.full_scale_v
        )
        self.velocity = np.zeros(truth.count)
        self.head_rotation = np.eye(3)
        self.head_position = np.zeros(3)
        self.ball_world: np.ndarray | None = None
        # A contact pins the shaft: where along it (fraction of its length, NaN = free) and the
        # pinned point on the ball (world frame); intruding = the rigid shaft is in the ball.
        self.pin_fraction = np.full(truth.count, np.nan)
        self.pin_world = np.zeros((truth.count, 3))
        self.intruding = np.zeros(truth.count, dtype=bool)
        # The follicle's rotation θ_f per whisker, as a head-frame vector along the push it feels.
        self.follicle_rotation = np.zeros((truth.count, 3))
        self.beams = whisker_beams(truth, params.whisker, seed, tapers)
        self.follicles, self.gains = built_tolerances(truth.count, params, seed)
        sensing = params.whisker_sensing
        if sensing and len(sensing) != truth.count:
            raise ValueError(f"world.whisker_sensing: {len(sensing)} whiskers, not {truth.count}")
        self.hardening = np.array([w.follicle_hardening for w in sensing] or [0.0] * truth.count)
        self.hall_chain = HallChain.of(sensing, self.gains) if sensing else None
        self.drift = OffsetDrift(sensing, seed) if sensing else None
        self.ring_amplitude = np.zeros((truth.count, 2))
        # A flick by hand (the wiring check asks the emulator for one): the whisker, pushed
        # forward along its sweep by this tilt until this time, then let go.
        self.flicked = 0
        self.flick_tilt_rad = 0.0
        self.flick_until_s = -np.inf
        self.ring_started = np.zeros(truth.count)
        # Until when the latest ring is summed (RING_SPAN_DECAYS after it started).
        self._ringing_until_s = RING_SPAN_DECAYS * params.hall.ring_decay_s
        self._protraction = protraction(params, truth.whisk_range_deg)
        self.explore_lag = ExploreLag(params, truth.whisk_range_deg)
        self._shafts = ShaftSamples(truth)
        self._clearance = Clearance(self._shafts.radii_mm)

    def set_head_pose(self, rotation: np.ndarray, position_mm: np.ndarray) -> None:
        """Head (= camera) frame in the world: columns of rotation are the head's axes."""
        self.head_rotation = np.asarray(rotation, dtype=float)
        self.head_position = np.asarray(position_mm, dtype=float)

    def to_head(self, world_mm: np.ndarray) -> np.ndarray:
        return self.head_rotation.T @ (np.asarray(world_mm) - self.head_position)

    def to_world(self, head_mm: np.ndarray) -> np.ndarray:
        return self.head_rotation @ np.asarray(head_mm) + self.head_position

    def ball_in_camera(self) -> np.ndarray | None:
        """The ball's centre in the camera frame, or None when there is no ball or it is behind."""
        if self.ball_world is None:
            return None
        ball = self.to_head(self.ball_world)
        return ball if ball[2] > 1.0 else None

    def place_ball(self, placement: Placement) -> np.ndarray:
        """Stand the ball where `placement.whisker`, sweeping, touches it at the placement's
        angle and fraction once the head has advanced the approach (`RigWorldParams.approach`).
        Returns the ball's world position (the head pose now is the explore start pose)."""
        touch, sweep, timed = self._touch(placement)
        if timed is None:
            approach = self.rng.uniform(self.params.approach_mm_min, self.params.approach_mm_max)
        else:
            approach = timed
        ball_head = touch + sweep * self.params.ball_radius_mm + np.array([0.0, 0.0, approach])
        self.ball_world = self.to_world(ball_head)
        self._release(np.arange(self.truth.count))
        self.intruding[:] = False
        return self.ball_world.copy()

    def first_met(self, placement: Placement) -> int | None:
        """The whisker that a ball placed for `placement` meets first on the explore's first
        protraction, as an operator checks before confirming an asked ball: the whiskers
        protract in phase while the head advances, so a neighbour may reach the ball before the
        asked whisker does. Checked at three lags (`ExploreLag.spread_s`): well before the
        earliest the explore has shown lately (the head may set off before the whisking), the
        median, and past the latest; None when no whisker meets it, or when the lags disagree."""
        first = self.first_met_by_lag(placement, self.explore_lag.spread_s())
        return first[0] if len(set(first)) == 1 else None

    def first_met_by_lag(self, placement: Placement, lags_s: np.ndarray) -> list[int | None]:
        """Per lag (s, lowest first; negative: the head set off before the whisking), the
        whisker that meets first the ball placed for `placement` (None: none does on the first
        protraction). The ball stands where it would (a random approach at its range's
        middle)."""
        touch, sweep, timed = self._touch(placement)
        params = self.params
        approach = (
            timed if timed is not None else 0.5 * (params.approach_mm_min + params.approach_mm_max)
        )
        ball_head = touch + sweep * params.ball_radius_mm + np.array([0.0, 0.0, approach])
        times, angles = self._protraction.from_time(float(lags_s[0]))
        times, angles = times[::CHECK_STRIDE], angles[::CHECK_STRIDE]
        near = self._shafts.within_reach(
            ball_head, params.explore.speed_mm_s * float(times[-1]), params.ball_radius_mm
        )
        if not len(near):
            return [None] * len(lags_s)
        advanced = params.explore.speed_mm_s * np.maximum(times[:, None] - lags_s[None, :], 0.0)
        balls = np.broadcast_to(ball_head, (*advanced.shape, 3)).copy()
        balls[..., 2] -= advanced
        gaps = self._shafts.gaps(near, angles, balls)
        first: list[int | None] = []
        for slot in range(len(lags_s)):
            hits = np.flatnonzero((gaps[:, slot] < params.ball_radius_mm).any(axis=1))
            first.append(int(near[np.argmin(gaps[hits[0], slot])]) if len(hits) else None)
        return first

    def _touch(self, placement: Placement) -> tuple[np.ndarray, np.ndarray, float | None]:
        """The placement's touch point, its whisker's sweep direction there, and the timed
        approach (None: the random one)."""
        whisker = placement.whisker
        reach = self.params.placing().placement_range_deg(self.truth.whisk_range_deg)
        angle = float(np.clip(placement.angle_deg, -reach, reach))
        touch = self.truth.shaft_point(np.array(whisker), np.array(angle), placement.fraction)
        sweep = np.cross(self.truth.axes[whisker], touch - self.truth.bases[whisker])
        sweep /= np.linalg.norm(sweep)
        timed = (
            self._timed_approach_mm(touch, sweep, angle)
            if self.params.approach == "timed"
            else None
        )
        return touch, sweep, timed

    def _timed_approach_mm(
        self, touch: np.ndarray, sweep: np.ndarray, angle: float
    ) -> float | None:
        """How far the head advances while the whisker protracts from rest into the ball; None
        when a ball that far ahead would stand against a whisker still at rest when the explore
        starts (whiskers whisk in phase, so no timing avoids it)."""
        ahead = self.params.explore.speed_mm_s * max(
            self._protraction.time_to(angle) - self.explore_lag.lag_s(), 0.0
        )
        ball = touch + sweep * self.params.ball_radius_mm + np.array([0.0, 0.0, ahead])
        shafts = self._shafts.at(np.full(self.truth.count, -self.truth.whisk_range_deg))
        clear = np.min(np.linalg.norm(shafts - ball, axis=2)) > REST_CLEARANCE_MM
        return ahead if clear else None

    def step(
        self, dt_s: float, volts: np.ndarray, hv_enabled: bool
    ) -> tuple[Sample, list[ContactTruth]]:
        """Advance by dt under the given actuator voltages; return the sensor sample and any
        contact onsets."""
        self.time_s += dt_s
        actuator = self.params.actuator
        drive = np.asarray(volts, dtype=float) if hv_enabled else np.zeros(self.truth.count)
        self.explore_lag.observe(self.time_s, float(drive.max()), self.head_position)
        target = voltage_to_angle(drive, self.truth.whisk_range_deg, actuator.full_scale_v)
        alpha = 1.0 - math.exp(-dt_s / actuator.lag_s)
        previous = self.angles
        self.angles = previous + alpha * (target - previous)
        self.velocity = (self.angles - previous) / dt_s if dt_s > 0 else self.velocity * 0
        onsets = self._contacts(dt_s)
        return self._sense(dt_s), onsets

    def _contacts(self, dt_s: float) -> list[ContactTruth]:
        ball_head = self.ball_in_camera()
        if ball_head is None:
            self._release(np.arange(self.truth.count))
            self.intruding[:] = False
            return []
        radius = self.params.ball_radius_mm
        if np.isnan(self.pin_fraction).all() and self._clearance.holds(ball_head, self.angles):
            return []
        gap, contact_points, fractions = self._shafts.nearest(self.angles, ball_head)
        self._clearance.searched(ball_head, self.angles, float(gap.min()) - radius)
        previous = self.intruding
        self.intruding = gap < radius
        free = np.isnan(self.pin_fraction)
        touched = np.flatnonzero(self.intruding & ~previous & free)
        for whisker in touched:
            outward = (contact_points[whisker] - ball_head) / max(gap[whisker], 1e-9)
            self.pin_fraction[whisker] = fractions[whisker]
            self.pin_world[whisker] = self.to_world(ball_head + radius * outward)
        for whisker in np.flatnonzero(~np.isnan(self.pin_fraction)):
            self._press(int(whisker), ball_head)
        onsets = []
        for whisker in touched:
            speed = (radius - gap[whisker]) / max(dt_s, 1e-6)
            self.ring_amplitude[whisker] = self.params.hall.ring_counts_per_mm_s * speed
            self.ring_started[whisker] = self.time_s
            self._ringing_until_s = self.time_s + RING_SPAN_DECAYS * self.params.hall.ring_decay_s
            onsets.append(
                ContactTruth(
                    t_s=self.time_s,
                    whisker=int(whisker),
                    whisk_angle_deg=float(self.angles[whisker]),
                    contact_head_mm=contact_points[whisker].copy(),
                    contact_world_mm=self.to_world(contact_points[whisker]),
                    true_tip_head_mm=self.truth.true_tip(
                        np.array(whisker), np.array(self.angles[whisker])
                    ),
                )
            )
        return onsets

    def flick(self, whisker: int, push_s: float, counts: float) -> None:
        """Push a whisker's (0-based) tip forward, the way it whisks, by about `counts` of Hall
        deflection for `push_s`, and let go: the operator's flick of the wiring check."""
        self.flicked = whisker
        self.flick_tilt_rad = counts / self.params.hall.counts_per_rad
        self.flick_until_s = self.time_s + push_s

    def _follicle_tilt(self) -> np.ndarray:
        """Each follicle's rotation: the ball's pushes, and a flick while it lasts."""
        if self.time_s >= self.flick_until_s:
            return self.follicle_rotation
        rotation = self.follicle_rotation.copy()
        sweep, _ = self._local_axes()
        rotation[self.flicked] += self.flick_tilt_rad * sweep[self.flicked]
        return rotation

    def _press(self, whisker: int, ball_head: np.ndarray) -> None:
        """The quasi-static state of one pinned whisker: where the actuator would carry the
        pinned point of a rigid shaft, against where the ball holds it. The shaft slides freely
        along its own axis (it is inextensible and carries transverse load only); across it the
        pin sticks within the friction cone and slips along the ball beyond it."""
        radius = self.params.ball_radius_mm
        fraction = float(self.pin_fraction[whisker])
        pin = self.to_head(self.pin_world[whisker])
        point, tangent, speed = self._shaft_at(whisker, fraction)
        fraction += float(np.dot(pin - point, tangent)) / speed
        if not 0.0 <= fraction <= 1.0:
            self._release(np.array([whisker]))  # slid off the tip (or the base)
            return
        point, tangent, _ = self._shaft_at(whisker, fraction)
        outward = _across(pin - ball_head, tangent)
        side = np.cross(tangent, outward)
        offset = point - pin
        solution = solve_pinned_contact(
            self.beams[whisker],
            float(self.follicles[whisker]),
            fraction * self.beams[whisker].length_mm,
            normal_intrusion_mm=-float(np.dot(offset, outward)),
            tangential_intrusion_mm=float(np.dot(offset, side)),
            friction=self.params.whisker.friction,
            hardening=float(self.hardening[whisker]),
        )
        if solution.normal_force_n <= 0:
            self._release(np.array([whisker]))  # the shaft has left the ball
            return
        slipped = pin + solution.slip_mm * side - ball_head
        self.pin_world[whisker] = self.to_world(
            ball_head + radius * slipped / np.linalg.norm(slipped)
        )
        self.pin_fraction[whisker] = fraction
        push = solution.normal_force_n * outward - solution.tangential_force_n * side
        self.follicle_rotation[whisker] = (
            solution.follicle_rotation_rad * push / np.linalg.norm(push)
        )

    def _shaft_at(self, whisker: int, fraction: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The rigid shaft at `fraction` now: the point, the unit tangent, and mm per fraction."""
        angle = np.radians(self.angles[whisker])
        local, derivative = self.truth.local_shaft(np.array(whisker), np.array(fraction))
        tangent = rotate(derivative, self.truth.axes[whisker], angle)
        speed = float(np.linalg.norm(tangent))
        point = self.truth.bases[whisker] + rotate(local, self.truth.axes[whisker], angle)
        return point, tangent / speed, speed

    def _release(self, whiskers: np.ndarray) -> None:
        self.pin_fraction[whiskers] = np.nan
        self.follicle_rotation[whiskers] = 0.0

    def _local_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Per whisker: the sweep direction at the tip and the whisk axis (the Hall axes)."""
        tips = self.truth.assumed_tip(np.arange(self.truth.count), self.angles)
        sweep = np.cross(self.truth.axes, tips - self.truth.bases)
        sweep /= np.linalg.norm(sweep, axis=1, keepdims=True)
        return sweep, self.truth.axes

    def _sense(self, dt_s: float) -> Sample:
        hall = self.params.hall
        count = self.truth.count
        counts = np.zeros((count, 2))
        rotation = self._follicle_tilt()
        if rotation.any():
            sweep, axis = self._local_axes()
            if self.hall_chain is None:
                tilt = rotation * self.gains[:, None]
                counts[:, 0] = np.sum(tilt * sweep, axis=1)
                counts[:, 1] = np.sum(tilt * axis, axis=1)
            else:
                tilt = np.stack(
                    [
                        np.sum(rotation * sweep, axis=1),
                        np.sum(rotation * axis, axis=1),
                    ],
                    axis=1,
                )
                counts = self.hall_chain.field_counts(tilt)
        if self.time_s < self._ringing_until_s:
            since = self.time_s - self.ring_started
            envelope = np.exp(-since / hall.ring_decay_s)[:, None]
            phase = np.sin(2 * np.pi * hall.ring_hz * since)[:, None]
            counts += self.ring_amplitude * envelope * phase * np.array([1.0, 0.5])
        # The step's standard normals in one call, in the order of the draws Generator.normal
        # made for the Hall axes then the encoder, scaled here (this runs 500 times a second).
        normals = self.rng.standard_normal(3 * count)
        noise = hall.noise_counts + hall.reafferent_counts_per_deg_s * np.abs(self.velocity)
        counts += normals[: 2 * count].reshape(count, 2) * noise[:, None]
        if self.hall_chain is not None and self.drift is not None:
            counts = self.hall_chain.read(counts, self.drift.step(dt_s, self.time_s))
        np.rint(counts, out=counts)
        clamp(counts, -HALL_FULL_SCALE, HALL_FULL_SCALE, out=counts)
        angles = self.angles + hall.encoder_noise_deg * normals[2 * count :]
        return Sample(hall_counts=counts.astype(np.int16), angle_deg=angles)


class ShaftSamples:
    """Every whisker's shaft as a polyline of SHAFT_SAMPLES points, and the point nearest to a
    ball on each, for all whiskers in one vectorised step. The whisk's rotation about each axis
    (Rodrigues) is split into the parts that do not depend on the angle, computed once, so a
    step only weighs them by cos and sin; a rotation keeps the segments' lengths."""

    def __init__(self, truth: WhiskerArray) -> None:
        fractions = np.linspace(0.0, 1.0, SHAFT_SAMPLES)[None, :]
        local, _ = truth.local_shaft(np.arange(truth.count)[:, None], fractions)
        axes = np.broadcast_to(truth.axes[:, None, :], local.shape)
        along = axes * np.sum(axes * local, axis=2, keepdims=True)
        self._bases_plus_along = truth.bases[:, None, :] + along
        self._across = local - along
        self._turned = np.cross(axes, local)
        self._segment_squared = np.sum(np.diff(local, axis=1) ** 2, axis=2)
        self._rows = np.arange(truth.count)
        self._bases = truth.bases
        # How far from its base a shaft's polyline reaches at any angle (its farthest sample).
        self._reach = np.max(np.linalg.norm(local, axis=2), axis=1)
        # How far from its whisk axis: the most a point of it moves per radian of whisk.
        self.radii_mm = np.max(np.linalg.norm(self._across, axis=2), axis=1)

    def at(self, angles_deg: np.ndarray) -> np.ndarray:
        """(whiskers, SHAFT_SAMPLES, 3) shaft points at these whisk angles (head frame)."""
        radians = np.radians(angles_deg)[:, None, None]
        return (
            self._bases_plus_along + self._across * np.cos(radians) + self._turned * np.sin(radians)
        )

    def within_reach(self, start: np.ndarray, back_mm: float, radius_mm: float) -> np.ndarray:
        """The whiskers that may touch a ball moving from `start` `back_mm` towards the head
        (-z), at any whisk angle."""
        offsets = start - self._bases
        along = np.clip(offsets[:, 2], 0.0, back_mm)
        offsets[:, 2] -= along
        squared = np.einsum("wk,wk->w", offsets, offsets)
        return np.flatnonzero(squared <= (self._reach + radius_mm) ** 2)

    def gaps(self, rows: np.ndarray, angles_deg: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(times, points, rows): at each time, every whisker at that time's whisk angle, the
        distance from each of that time's points (times, points, 3) to each of these whiskers'
        shafts."""
        radians = np.radians(angles_deg)[:, None, None, None]
        samples = (
            self._bases_plus_along[rows]
            + self._across[rows] * np.cos(radians)
            + self._turned[rows] * np.sin(radians)
        )
        starts = samples[:, :, :-1]
        segments = samples[:, :, 1:] - starts
        offsets = points[:, :, None, None, :] - starts[:, None]
        t = np.einsum("tpwsk,twsk->tpws", offsets, segments) / self._segment_squared[rows]
        clamp(t, 0.0, 1.0, out=t)
        away = offsets - t[..., None] * segments[:, None]
        return np.sqrt(np.einsum("tpwsk,tpwsk->tpws", away, away).min(axis=3))

    def nearest(
        self, angles_deg: np.ndarray, point: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per whisker at these angles: the distance from `point` to its shaft, the nearest
        shaft point, and its fraction of the shaft's length (head frame)."""
        samples = self.at(angles_deg)
        starts = samples[:, :-1]
        segments = samples[:, 1:] - starts
        offsets = point - starts
        t = np.einsum("wsk,wsk->ws", offsets, segments) / self._segment_squared
        clamp(t, 0.0, 1.0, out=t)
        away = offsets - t[..., None] * segments
        squared = np.einsum("wsk,wsk->ws", away, away)
        nearest = np.argmin(squared, axis=1)
        rows = self._rows
        along = t[rows, nearest]
        closest = starts[rows, nearest] + along[:, None] * segments[rows, nearest]
        fractions = (nearest + along) / (SHAFT_SAMPLES - 1)
        return np.sqrt(squared[rows, nearest]), closest, fractions


class Clearance:
    """Whether a shaft can have reached the ball since the shafts were last searched, without
    searching them again. A shaft's polyline turns about its whisk axis, so each of its points
    moves at most its distance from the axis times the angle turned (the chord is shorter than
    the arc); the ball (head frame) moves by its own displacement. While the two together stay
    below the gap the last search found beyond the ball's radius, every shaft is still clear of
    the ball: the search would find no touch, so the step skips it (a ball within reach for most
    of a trial is searched near a touch only)."""

    def __init__(self, radii_mm: np.ndarray) -> None:
        self._radii_rad = np.radians(radii_mm)
        self._ball: np.ndarray | None = None
        self._angles_deg = np.zeros_like(radii_mm)
        self._margin_mm = 0.0

    def holds(self, ball_head: np.ndarray, angles_deg: np.ndarray) -> bool:
        """Every shaft at these angles still clear of the ball there (False: search them)."""
        if self._ball is None:
            return False
        dx, dy, dz = (ball_head - self._ball).tolist()
        turned = float(np.max(self._radii_rad * np.abs(angles_deg - self._angles_deg)))
        return math.sqrt(dx * dx + dy * dy + dz * dz) + turned < self._margin_mm

    def searched(self, ball_head: np.ndarray, angles_deg: np.ndarray, margin_mm: float) -> None:
        """A search found every shaft at least `margin_mm` beyond the ball's surface (negative:
        one is in the ball, so the next step searches again)."""
        if margin_mm > 0.0:
            self._ball = np.array(ball_head, dtype=float)
            self._angles_deg = np.array(angles_deg, dtype=float)
            self._margin_mm = margin_mm
        else:
            self._ball = None


class ExploreLag:
    """How late the head starts after the whisking, measured on every explore: the orchestrator
    asks for the two one after the other, through two services and two device links, so the
    head sets off some milliseconds after the whiskers. A timed ball is placed for the median of
    the last few (none measured yet: no lag)."""

    # Lags beyond this are not an explore's (the baseline whisks with the head still).
    LONGEST_S = 0.2
    KEPT = 5
    # An asked ball is checked this much (s) earlier and later than the lags kept: on a loaded
    # machine the whisking started up to 0.15 s after the head set off (a neighbour at rest met
    # the ball 0.16 s into the explore), which a lag measured from the whisking cannot see.
    EARLY_MARGIN_S = 0.15
    LATE_MARGIN_S = 0.03

    def __init__(self, params: RigWorldParams, range_deg: float) -> None:
        self._explore = params.explore
        self._full_scale_v = params.actuator.full_scale_v
        self._range_deg = range_deg
        self._whisk_started_s: float | None = None
        self._head_at_start: np.ndarray | None = None
        self.lags_s: list[float] = []

    def observe(self, time_s: float, drive_v: float, head_mm: np.ndarray) -> None:
        """One world step: the highest voltage driven (0 with HV off) and the head's position."""
        if drive_v <= 0.0:
            self._whisk_started_s = None
            return
        if self._whisk_started_s is None:
            self._whisk_started_s = time_s - self._pattern_time_s(drive_v)
            self._head_at_start = np.array(head_mm, dtype=float)
            return
        if self._head_at_start is None:
            return
        moved = math.dist(head_mm, self._head_at_start)
        if moved > 0.01:
            started = time_s - moved / self._explore.speed_mm_s
            lag = started - self._whisk_started_s
            if 0.0 <= lag <= self.LONGEST_S:
                self.lags_s = [*self.lags_s[-(self.KEPT - 1) :], lag]
            self._head_at_start = None

    def lag_s(self) -> float:
        return float(np.median(self.lags_s)) if self.lags_s else 0.0

    def spread_s(self) -> np.ndarray:
        """The lags an asked ball is checked at, lowest first: EARLY_MARGIN_S below the lowest
        kept (negative: the head set off before the whisking, which a lag measured from the
        whisking's start cannot see), the median and LATE_MARGIN_S above the highest (none
        measured yet: no lag and the margins)."""
        kept = self.lags_s or [0.0]
        low, high = min(kept) - self.EARLY_MARGIN_S, max(kept) + self.LATE_MARGIN_S
        return np.array([low, self.lag_s(), high])

    def _pattern_time_s(self, drive_v: float) -> float:
        """How far into the whisking pattern (from rest) a first setpoint of this voltage is."""
        angle = float(voltage_to_angle(drive_v, self._range_deg, self._full_scale_v))
        cosine = np.clip(-angle / self._explore.whisk_amplitude_deg, -1.0, 1.0)
        return float(np.arccos(cosine) / (2.0 * np.pi * self._explore.whisk_hz))


@dataclass(frozen=True)
class Protraction:
    """A whisker's angle through the explore's first protraction, from rest (0 V, fully
    retracted) at the moment the whisking starts, sampled at the sensor board's 2 ms."""

    times_s: np.ndarray
    angles_deg: np.ndarray

    def from_time(self, start_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The times and angles from `start_s` on: before the whisking starts (a negative
        start), the whiskers at rest, sampled as the protraction is."""
        if start_s >= 0.0:
            return self.times_s, self.angles_deg
        step = float(self.times_s[1] - self.times_s[0])
        before = -np.arange(1, int(np.ceil(-start_s / step)) + 1)[::-1] * step
        rest = np.full(len(before), self.angles_deg[0])
        return np.concatenate([before, self.times_s]), np.concatenate([rest, self.angles_deg])

    def time_to(self, angle_deg: float) -> float:
        """When the protracting whisker first reaches `angle_deg` (its peak's time beyond it)."""
        reached = np.flatnonzero(self.angles_deg >= angle_deg)
        index = int(reached[0]) if len(reached) else int(np.argmax(self.angles_deg))
        return float(self.times_s[index])


def protraction(params: RigWorldParams, range_deg: float, dt_s: float = 0.002) -> Protraction:
    """The emulator's own actuator driven as the DEAP service drives it while exploring: the
    whisking pattern's setpoints, clamped and slew-limited at the service's update rate, through
    the actuator's quadratic strain and lag; half a whisk period (the protraction)."""
    explore, actuator = params.explore, params.actuator
    update_s = 1.0 / explore.update_hz
    limiter = SetpointLimiter(1, explore.vmax_v, explore.slew_v_per_s, 2.0 * update_s)
    alpha = 1.0 - np.exp(-dt_s / actuator.lag_s)
    steps = int(np.ceil(0.5 / explore.whisk_hz / dt_s)) + 1
    times = np.arange(steps) * dt_s
    angles = np.empty(steps)
    angle, volts, next_update = -range_deg, np.zeros(1), 0.0
    for step, t in enumerate(times):
        if t >= next_update - 1e-12:
            amplitude, full_scale = explore.whisk_amplitude_deg, actuator.full_scale_v
            wanted = pattern_voltages(t, 1, explore.whisk_hz, amplitude, range_deg, full_scale)
            volts = limiter.step(wanted, update_s)
            next_update += update_s
        target = float(voltage_to_angle(volts, range_deg, actuator.full_scale_v)[0])
        angle += alpha * (target - angle)
        angles[step] = angle
    return Protraction(times, angles)


def whisker_beams(
    truth: WhiskerArray, params: WhiskerParams, seed: int, tapers: np.ndarray | None = None
) -> list[WhiskerBeam]:
    """Each whisker's shaft, its modulus off nominal by the manufacturing tolerance (a draw of its
    own from the seed, so that the beams do not shift the world's other random streams), its
    diameters the design's times `tapers` (per whisker: base, tip) when given."""
    spread = np.random.default_rng((seed, 4)).uniform(-1.0, 1.0, truth.count)
    scales = np.ones((truth.count, 2)) if tapers is None else np.asarray(tapers, dtype=float)
    return [
        WhiskerBeam(
            length_mm=float(length),
            base_diameter_mm=params.base_diameter_mm * float(base),
            tip_diameter_mm=params.tip_diameter_mm * float(tip),
            youngs_modulus_mpa=params.youngs_modulus_mpa * (1.0 + params.stiffness_tolerance * s),
        )
        for length, s, (base, tip) in zip(truth.lengths, spread, scales, strict=True)
    ]


def built_tolerances(
    count: int, params: RigWorldParams, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Each whisker's follicle stiffness (N·mm/rad) and Hall gain (counts/rad), off nominal by
    the head's tolerances (draws of their own from the seed, as the beams')."""
    rng = np.random.default_rng((seed, 5))
    follicle, hall = params.whisker, params.hall
    follicles = follicle.follicle_nmm_per_rad * (
        1.0 + follicle.follicle_tolerance * rng.uniform(-1.0, 1.0, count)
    )
    gains = hall.counts_per_rad * (1.0 + hall.gain_tolerance * rng.uniform(-1.0, 1.0, count))
    return follicles, gains


def sensed_params(base: RigWorldParams, sensing: SensingDraw) -> RigWorldParams:
    """The sim's world with a drawn head's sensing: its follicles, Hall chains and camera."""
    return base.model_copy(update={"whisker_sensing": sensing.whiskers, "camera": sensing.camera})


def _across(vector: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """The unit part of `vector` perpendicular to the unit `tangent` (zero if it has none: a ball
    met end-on, which pushes the shaft along its axis and so bends nothing)."""
    across = vector - np.dot(vector, tangent) * tangent
    norm = float(np.linalg.norm(across))
    return across / norm if norm > 1e-9 else np.zeros(3)
