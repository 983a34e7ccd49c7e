"""The orchestrator's config: the cycle's distances and speeds, the lease, the phase timeouts,
and where the run keeps its records and progress."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.science.radial import RadialRoutine
from bellabot.common.science.world import World
from bellabot.common.wire.messages import MAX_LEASE_S

# Safety: no phase waits longer than this (s) for what it waits on. Waiting is never what keeps
# HV on (only the services' progress renews the lease), but a bound on every wait keeps a trial
# from hanging on a message that was lost.
MAX_PHASE_TIMEOUT_S = 30.0


class PhaseTimeouts(BaseModel):
    """Longest each phase may take (s) before the trial is abandoned as failed; each at most
    MAX_PHASE_TIMEOUT_S."""

    model_config = ConfigDict(extra="forbid")

    # The baseline's moves and the whiskers' noise floor (a 1.5 s baseline and two short moves).
    baseline_s: float = Field(default=10.0, gt=0, le=MAX_PHASE_TIMEOUT_S)
    # How often a trial waiting for its ball announces again where it goes (a person may take
    # as long as they need: nothing needs HV or moves while it waits).
    wait_ball_s: float = Field(default=30.0, gt=0, le=MAX_PHASE_TIMEOUT_S)
    # The board's word that it whisks (HV on, WHISK) after the whisk command, before the head
    # sets off or the baseline is taken: the deap's next update and its state, tens of ms.
    whisk_s: float = Field(default=3.0, gt=0, le=MAX_PHASE_TIMEOUT_S)
    # The explore's advance until a contact (70 mm at 60 mm/s is about 1.2 s).
    explore_s: float = Field(default=10.0, gt=0, le=MAX_PHASE_TIMEOUT_S)
    # The explore's stop and the recoil's 10 mm move.
    recoil_s: float = Field(default=5.0, gt=0, le=MAX_PHASE_TIMEOUT_S)
    # The learner's bias and the orient's turn (up to ~66° at 150°/s).
    orient_s: float = Field(default=10.0, gt=0, le=MAX_PHASE_TIMEOUT_S)
    # The camera's frame after the orient, and the learner's update.
    capture_s: float = Field(default=5.0, gt=0, le=MAX_PHASE_TIMEOUT_S)
    # Each of the reset's two moves back to the start pose.
    reset_s: float = Field(default=15.0, gt=0, le=MAX_PHASE_TIMEOUT_S)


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
    # Safety: while a trial needs HV its thread renews the deap lease every third of this (s),
    # and only while the services its phase waits on are heard; the deap service drops HV
    # lease_s after the last renewal (a stalled trial).
    lease_s: float = Field(default=1.0, ge=0.1, le=MAX_LEASE_S)
    # Safety: a service a phase waits on (or the deap, while the phase needs HV) not heard for
    # this long (s) ends the trial: HV off at once, the arm stopped, the run paused in FAULT
    # with the reason; `ctl resume` goes on once every service answers.
    silence_s: float = Field(default=0.5, gt=0, le=0.75)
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
    # A press that fails this many times in a row (another whisker meets its rod first on every
    # attempt: a curved neighbour crossing it) is skipped, said in the log and the routine's
    # last state; the whisker keeps the fit of its other presses (or its nominal constants).
    press_attempts: int = Field(default=5, ge=1, le=100)
    # An active trial whose asked ball cannot be stood where its whisker meets it first (the
    # operator's `ctl ball-unreachable`, or the emulator's word) asks the learner for another
    # touch at most this many times; then the ball is met where it stands.
    unreachable_asks: int = Field(default=5, ge=0, le=100)
