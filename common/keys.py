"""Every zenoh key expression of the rig, in one place: `bellabot/<rig>/<service>/<topic>`."""

from __future__ import annotations

import re

ROOT = "bellabot"
_RIG_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


def check_rig(rig: str) -> str:
    """A rig name is one key chunk: letters, digits, '-' and '_' (no '/', '*', '$')."""
    if not _RIG_NAME.match(rig):
        raise ValueError(f"rig name {rig!r} must match [A-Za-z0-9_-]+")
    return rig


def rig_prefix(rig: str) -> str:
    return f"{ROOT}/{check_rig(rig)}"


def sim_contact_truth(rig: str) -> str:
    """Emulator only: the true contact of every onset. No calibration code subscribes to it."""
    return f"{rig_prefix(rig)}/sim/truth/contact"


def sim_ball(rig: str) -> str:
    """Emulator only: where the sim placed the ball (world frame)."""
    return f"{rig_prefix(rig)}/sim/truth/ball"
