"""The emulated rig's physics, stepped at the sensor board's 500 Hz.

Pure state and maths (no sockets, no zenoh): given the head pose (from the emulated arm) and the
DEAP voltages (from the emulated board) it moves the whiskers with a non-linear, lagged actuator,
finds ball contacts on the *true* (possibly bent) shafts, and produces what the sensor board
measures — two Hall axes per whisker (deflection, vibration, self-motion noise, sensor noise) and
the shaft-encoder angle — plus the ground truth of every contact onset, for evaluation only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.offline.experiment import Placement
from bellabot.common.science.actuator import voltage_to_angle
from bellabot.common.science.geometry import WhiskerArray

HALL_FULL_SCALE = 32767
SHAFT_SAMPLES = 23


class ActuatorParams(BaseModel):
    """DEAP whisker actuator: strain grows with the square of the voltage, then lags."""

    model_config = ConfigDict(extra="forbid")

    # Voltage that drives a whisker to full protraction (+whisk range); 0 V = full retraction.
    full_scale_v: float = Field(default=4000.0, gt=0, le=4000)
    # Mechanical time constant of the membrane and whisker (first-order lag).
    lag_s: float = Field(default=0.03, gt=0, le=1)


class HallParams(BaseModel):
    """The Hall sensor under each whisker's magnet."""

    model_config = ConfigDict(extra="forbid")

    # Counts per mm of shaft deflection at the contact (spring model of the follicle plug).
    counts_per_mm: float = Field(default=5000.0, gt=0)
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


class RigWorldParams(BaseModel):
    """The emulated rig's physics: the ball and where it stands, the actuators, the Hall sensors
    (the `world` table of a sim config)."""

    model_config = ConfigDict(extra="forbid")

    ball_radius_mm: float = Field(default=8.0, gt=0, le=100)
    # The ball is placed this far beyond the touch point along the head's forward axis, so the
    # explore phase must advance about this much before the contact.
    approach_mm_min: float = Field(default=15.0, ge=0)
    approach_mm_max: float = Field(default=30.0, ge=0)
    # Balls are placed for touch angles this far inside the whisk range: the lagged, slew-limited
    # actuators do not quite reach the ends of their sweep at the whisking frequency.
    sweep_margin_deg: float = Field(default=8.0, ge=0, le=40)
    actuator: ActuatorParams = ActuatorParams()
    hall: HallParams = HallParams()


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

    def __init__(self, truth: WhiskerArray, params: RigWorldParams, seed: int = 0) -> None:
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
        self.penetration = np.zeros(truth.count)
        self.ring_amplitude = np.zeros((truth.count, 2))
        self.ring_started = np.zeros(truth.count)
        self._index = np.repeat(np.arange(truth.count), SHAFT_SAMPLES)
        self._fractions = np.tile(np.linspace(0.0, 1.0, SHAFT_SAMPLES), truth.count)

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
        """Stand the ball where `placement.whisker`, sweeping, touches it near the placement's
        angle and fraction once the head has advanced a random approach distance. Returns the
        ball's world position (the head pose now is the explore start pose)."""
        whisker = placement.whisker
        reach = self.truth.whisk_range_deg - self.params.sweep_margin_deg
        angle = float(np.clip(placement.angle_deg, -reach, reach))
        touch = self.truth.shaft_point(np.array(whisker), np.array(angle), placement.fraction)
        sweep = np.cross(self.truth.axes[whisker], touch - self.truth.bases[whisker])
        sweep /= np.linalg.norm(sweep)
        approach = self.rng.uniform(self.params.approach_mm_min, self.params.approach_mm_max)
        radius = self.params.ball_radius_mm
        ball_head = touch + sweep * radius + np.array([0.0, 0.0, approach])
        self.ball_world = self.to_world(ball_head)
        self.penetration[:] = 0.0
        return self.ball_world.copy()

    def step(
        self, dt_s: float, volts: np.ndarray, hv_enabled: bool
    ) -> tuple[Sample, list[ContactTruth]]:
        """Advance by dt under the given actuator voltages; return the sensor sample and any
        contact onsets."""
        self.time_s += dt_s
        actuator = self.params.actuator
        drive = np.asarray(volts, dtype=float) if hv_enabled else np.zeros(self.truth.count)
        target = voltage_to_angle(drive, self.truth.whisk_range_deg, actuator.full_scale_v)
        alpha = 1.0 - np.exp(-dt_s / actuator.lag_s)
        previous = self.angles.copy()
        self.angles = self.angles + alpha * (target - self.angles)
        self.velocity = (self.angles - previous) / dt_s if dt_s > 0 else self.velocity * 0
        onsets = self._contacts(dt_s)
        return self._sense(), onsets

    def _contacts(self, dt_s: float) -> list[ContactTruth]:
        ball_head = self.ball_in_camera()
        if ball_head is None:
            self.penetration[:] = 0.0
            return []
        angles = np.repeat(self.angles, SHAFT_SAMPLES)
        points = self.truth.shaft_point(self._index, angles, self._fractions)
        points = points.reshape(self.truth.count, SHAFT_SAMPLES, 3)
        starts, ends = points[:, :-1], points[:, 1:]
        segments = ends - starts
        t = np.clip(
            np.sum((ball_head - starts) * segments, axis=2) / np.sum(segments**2, axis=2), 0, 1
        )
        closest = starts + t[..., None] * segments
        distance = np.linalg.norm(closest - ball_head, axis=2)
        nearest = np.argmin(distance, axis=1)
        rows = np.arange(self.truth.count)
        gap = distance[rows, nearest]
        contact_points = closest[rows, nearest]
        previous = self.penetration
        self.penetration = np.maximum(0.0, self.params.ball_radius_mm - gap)
        self._normals = (contact_points - ball_head) / np.maximum(gap, 1e-9)[:, None]
        onsets = []
        for whisker in np.flatnonzero((self.penetration > 0) & (previous <= 0)):
            speed = self.penetration[whisker] / max(dt_s, 1e-6)
            self.ring_amplitude[whisker] = self.params.hall.ring_counts_per_mm_s * speed
            self.ring_started[whisker] = self.time_s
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

    def _local_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Per whisker: the sweep direction at the tip and the whisk axis (the Hall axes)."""
        tips = self.truth.assumed_tip(np.arange(self.truth.count), self.angles)
        sweep = np.cross(self.truth.axes, tips - self.truth.bases)
        sweep /= np.linalg.norm(sweep, axis=1, keepdims=True)
        return sweep, self.truth.axes

    def _sense(self) -> Sample:
        hall = self.params.hall
        count = self.truth.count
        counts = np.zeros((count, 2))
        touching = self.penetration > 0
        if touching.any():
            sweep, axis = self._local_axes()
            push = self._normals * self.penetration[:, None] * hall.counts_per_mm
            counts[:, 0] = np.where(touching, np.sum(push * sweep, axis=1), 0.0)
            counts[:, 1] = np.where(touching, np.sum(push * axis, axis=1), 0.0)
        since = self.time_s - self.ring_started
        envelope = np.exp(-since / hall.ring_decay_s)[:, None]
        phase = np.sin(2 * np.pi * hall.ring_hz * since)[:, None]
        counts += self.ring_amplitude * envelope * phase * np.array([1.0, 0.5])
        self_motion = hall.reafferent_counts_per_deg_s * np.abs(self.velocity)[:, None]
        counts += self.rng.normal(0.0, 1.0, (count, 2)) * (hall.noise_counts + self_motion)
        counts = np.clip(np.rint(counts), -HALL_FULL_SCALE, HALL_FULL_SCALE).astype(np.int16)
        angles = self.angles + self.rng.normal(0.0, hall.encoder_noise_deg, count)
        return Sample(hall_counts=counts, angle_deg=angles)
