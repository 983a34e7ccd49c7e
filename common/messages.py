"""Wire message schemas (pydantic v2). Units: mm, degrees, seconds; frames named per field."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from bellabot.common.codec import Message

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class ContactTruthMsg(Message):
    """Emulator ground truth of a contact onset (evaluation only)."""

    t_s: float
    whisker: int = Field(ge=1, le=1024)
    whisk_angle_deg: float
    contact_head_mm: Vec3
    contact_world_mm: Vec3
    true_tip_head_mm: Vec3


class BallPlacedMsg(Message):
    """Emulator ground truth: the ball's centre (world frame) after the sim placed it."""

    t_s: float
    whisker: int = Field(ge=1, le=1024)
    ball_world_mm: Vec3
