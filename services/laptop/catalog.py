"""Which message model each rig key carries: the one key-pattern → model table of the laptop tools.

The patterns are built from `RigKeys`, so a key renamed there is renamed here too; they are
relative to the rig prefix (`bellabot/<rig>/`), so one table serves every rig.
"""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

from bellabot.common.wire.codec import DecodeError, Message, decode
from bellabot.common.wire.keys import ROOT, RigKeys
from bellabot.common.wire.messages import (
    BallPlacedMsg,
    BiasMsg,
    CaptureMsg,
    ContactMsg,
    ContactTruthMsg,
    DeapCmdMsg,
    DeapStateMsg,
    EstimateMsg,
    HealthMsg,
    LearnerUpdateMsg,
    NeckCmdMsg,
    NeckPoseMsg,
    NeckReplyMsg,
    ObservationMsg,
    StateMsg,
    TrialMsg,
    WhiskerFrameMsg,
    WhiskersCmdMsg,
    WhiskersStatusMsg,
)

_TEMPLATE = RigKeys("RIG")


def _relative(key: str) -> str:
    return key.removeprefix(_TEMPLATE.prefix + "/")


@dataclass(frozen=True)
class KeyKind:
    """What one key pattern carries, and whether its publisher drops under congestion."""

    pattern: str
    model: type[Message]
    drop: bool = False

    @property
    def sequenced(self) -> bool:
        """Its payloads carry `seq`, so gaps can be counted."""
        return "seq" in self.model.model_fields

    def matches(self, relative_key: str) -> bool:
        wanted = self.pattern.split("/")
        chunks = relative_key.split("/")
        return len(wanted) == len(chunks) and all(
            w == "*" or w == c for w, c in zip(wanted, chunks, strict=True)
        )


CATALOG: tuple[KeyKind, ...] = (
    KeyKind(_relative(_TEMPLATE.whisker_stream), WhiskerFrameMsg, drop=True),
    KeyKind(_relative(_TEMPLATE.contact), ContactMsg),
    KeyKind(_relative(_TEMPLATE.whiskers_cmd), WhiskersCmdMsg),
    KeyKind(_relative(_TEMPLATE.whiskers_status), WhiskersStatusMsg),
    KeyKind(_relative(_TEMPLATE.deap_cmd), DeapCmdMsg),
    KeyKind(_relative(_TEMPLATE.deap_state), DeapStateMsg, drop=True),
    KeyKind(_relative(_TEMPLATE.neck_cmd), NeckCmdMsg),
    KeyKind(_relative(_TEMPLATE.neck_reply), NeckReplyMsg),
    KeyKind(_relative(_TEMPLATE.neck_pose), NeckPoseMsg, drop=True),
    KeyKind(_relative(_TEMPLATE.camera_cmd), CaptureMsg),
    KeyKind(_relative(_TEMPLATE.observation), ObservationMsg),
    KeyKind(_relative(_TEMPLATE.estimate), EstimateMsg),
    KeyKind(_relative(_TEMPLATE.bias), BiasMsg),
    KeyKind(_relative(_TEMPLATE.learner_update), LearnerUpdateMsg),
    KeyKind(_relative(_TEMPLATE.orchestrator_state), StateMsg),
    KeyKind(_relative(_TEMPLATE.trial), TrialMsg),
    KeyKind(_relative(_TEMPLATE.health("*")), HealthMsg, drop=True),
    KeyKind(_relative(_TEMPLATE.sim_contact_truth), ContactTruthMsg),
    KeyKind(_relative(_TEMPLATE.sim_ball), BallPlacedMsg),
)

MODELS: dict[str, type[Message]] = {kind.model.__name__: kind.model for kind in CATALOG}


def split_key(key: str) -> tuple[str, str] | None:
    """(rig, key relative to the rig) of a rig key, or None if it is not one."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def kind_of(key: str) -> KeyKind | None:
    """The catalog entry of a concrete key, or None for a key no bellabot schema describes."""
    parts = split_key(key)
    if parts is None:
        return None
    return next((kind for kind in CATALOG if kind.matches(parts[1])), None)


def in_rig(key: str, rig: str) -> str:
    """The same key in another rig's namespace (replays never reach the recorded rig)."""
    parts = split_key(key)
    if parts is None:
        raise ValueError(f"{key!r} is not a bellabot rig key")
    return f"{RigKeys(rig).prefix}/{parts[1]}"


def resolve(expression: str, rig: str) -> str:
    """A key expression as the user typed it: absolute (`bellabot/...`) or relative to the rig
    (`whiskers/contact`); ValueError if zenoh would not accept it."""
    text = expression.strip()
    absolute = text == ROOT or text.startswith(ROOT + "/")
    full = text if absolute else f"{RigKeys(rig).prefix}/{text.strip('/')}"
    try:
        zenoh.KeyExpr(full)
    except (zenoh.ZError, ValueError) as exc:
        reason = str(exc).split(" at /")[0]
        raise ValueError(f"{expression!r} is not a key expression: {reason}") from None
    return full


@dataclass(frozen=True)
class Decoded:
    """One received payload: its message, or why it could not be read."""

    key: str
    kind: KeyKind | None
    message: Message | None
    error: str = ""

    @property
    def schema(self) -> str:
        return self.kind.model.__name__ if self.kind else "?"


def decode_payload(key: str, payload: bytes) -> Decoded:
    """Decode by key; an unknown key or a bad payload comes back with `error` set, never raises."""
    kind = kind_of(key)
    if kind is None:
        return Decoded(key, None, None, "no bellabot schema for this key")
    try:
        return Decoded(key, kind, decode(payload, kind.model))
    except DecodeError as exc:
        return Decoded(key, kind, None, str(exc))
