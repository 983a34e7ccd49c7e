"""The orchestrator's config: the cycle's distances and speeds, the lease, the phase timeouts,
and where the run keeps its records and progress."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.science.radial import RadialRoutine
from bellabot.common.science.world import World
from bellabot.common.wire.messages import MAX_LEASE_S


class PhaseTimeouts(BaseModel):
    """Longest each phase may take (s) before the trial is abandoned as failed."""

    model_config = ConfigDict(extra="forbid")

    baseline_s: float = Field(default=10.0, gt=0)
    wait_ball_s: float = Field(default=3600.0, gt=0)
    explore_s: float = Field(default=10.0, gt=0)
    recoil_s: float = Field(default=5.0, gt=0)
    orient_s: float = Field(default=10.0, gt=0)
    capture_s: float = Field(default=5.0, gt=0)
    reset_s: float = Field(default=15.0, gt=0)


class OrchestratorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # "auto": the emulator places the ball; "confirm": wait for `bellabot ctl ball-placed`.
    ball: str = Field(default="auto", pattern="^(auto|confirm)$")
    # Explore: how far the head may advance looking for a contact, and how fast.
    explore_mm: float = Field(default=70.0, gt=0, le=300)
    explore_speed_mm_s: float = Field(default=60.0, gt=0, le=250)
    # Recoil: after a contact, back off along the head's axis to this far behind the contact
    # pose, for safety. The one World's
    # (bellabot.common.science.world): the launcher hands every part the same value, and the
    # offline model and evaluators orient from this pose too.
    recoil_mm: float = Field(default=World().recoil_mm, ge=0, le=100)
    move_speed_mm_s: float = Field(default=200.0, gt=0, le=1000)
    ori_speed_deg_s: float = Field(default=150.0, gt=0, le=500)
    whisk_hz: float = Field(default=2.0, gt=0, le=20)
    whisk_amplitude_deg: float = Field(default=20.0, gt=0, le=45)
    # The whisker noise floor is learned this far behind the start pose (nothing to touch).
    baseline_backoff_mm: float = Field(default=50.0, ge=0, le=300)
    baseline_s: float = Field(default=1.5, gt=0, le=30)
    # Safety: while a trial needs HV its thread renews the deap lease every third of this (s);
    # the deap service drops HV lease_s after the last renewal (a stalled trial).
    lease_s: float = Field(default=1.0, ge=0.1, le=MAX_LEASE_S)
    # Run progress, saved atomically after every trial: a restarted orchestrator resumes from it.
    run_file: Path | None = None
    # Every trial record is appended here (fsync'd) as well as published.
    records_file: Path | None = None
    timeouts: PhaseTimeouts = PhaseTimeouts()
    # The radial calibration routine `ctl calibrate-radial` runs: the rod at these fractions of
    # each whisker's length (the map's array file), pressed this often at each.
    radial_routine: RadialRoutine = RadialRoutine()
    # A press met this far (°) from the whisk angle it asked for did not meet the rod where it
    # stands (the tip swept past its side, or the rod is not where the press says): it is not
    # taught, and is asked for again.
    press_angle_tolerance_deg: float = Field(default=2.0, gt=0, le=20)
