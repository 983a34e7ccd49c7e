"""Which message model each rig key carries, for the laptop tools: the wire's topic table
(`bellabot.common.wire.topics`), read by key. Patterns are relative to the rig prefix
(`bellabot/<rig>/`), so one table serves every rig.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import zenoh

from bellabot.common.wire.codec import DecodeError, Message, decode
from bellabot.common.wire.keys import ROOT, RigKeys
from bellabot.common.wire.topics import Kind, Topic, topic_of


def split_key(key: str) -> tuple[str, str] | None:
    """(rig, key relative to the rig) of a rig key, or None if it is not one."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


@functools.lru_cache(maxsize=4096)
def kind_of(key: str) -> Topic | None:
    """The published topic of a concrete key, or None for a key no bellabot schema describes
    (queries and tokens are not recorded either). Kept per key: a recorder asks it for every
    payload, and matching a key against the topic table is a tenth of its time."""
    parts = split_key(key)
    topic = topic_of(parts[1]) if parts is not None else None
    if topic is None or topic.kind is not Kind.PUBLISH or topic.model is None:
        return None
    return topic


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
    kind: Topic | None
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
        assert kind.model is not None
        return Decoded(key, kind, decode(payload, kind.model))
    except DecodeError as exc:
        return Decoded(key, kind, None, str(exc))
