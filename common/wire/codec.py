"""The msgpack codec: every payload is a pydantic message with a schema version, validated on
receive. A bad payload raises DecodeError (counted and dropped by the caller), never a crash."""

from __future__ import annotations

import functools
import threading
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from bellabot.common.config import describe_validation_error

SCHEMA_KEY = "v"
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024

MessageT = TypeVar("MessageT", bound="Message")


class DecodeError(ValueError):
    """A payload that is not msgpack, not a map, of another schema version, or invalid."""


class Message(BaseModel):
    """Base of every wire message; `schema_version` is written into each payload as `v`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    schema_version: ClassVar[int] = 1


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode {type(value).__name__}")


_packers = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's packer: reusing it saves a buffer allocation per message on 500 Hz keys."""
    packer = getattr(_packers, "packer", None)
    if packer is None:
        packer = _packers.packer = msgpack.Packer(default=_plain, use_bin_type=True)
    return packer


def encode(message: Message) -> bytes:
    body = message.model_dump(mode="python")
    body[SCHEMA_KEY] = message.schema_version
    return _packer().pack(body)


@functools.cache
def _field_names(model: type[Message]) -> tuple[str, ...]:
    return tuple(model.model_fields)


def encode_fields(model: type[Message], fields: dict[str, Any]) -> bytes:
    """The payload of `model` from values the caller vouches for, without building the model.

    For hot paths only (the 500 Hz whisker stream), whose values come from an already checked
    source: the bytes are those of encode(model(**fields)) when every field is given with plain
    values (ints, floats, lists; an ndarray becomes a list as in encode). Receivers validate as
    usual.
    """
    names = _field_names(model)
    if len(fields) != len(names):
        raise ValueError(f"{model.__name__}: fields {sorted(fields)}, expected {sorted(names)}")
    body = {name: fields[name] for name in names}
    body[SCHEMA_KEY] = model.schema_version
    return _packer().pack(body)


def decode(payload: bytes, model: type[MessageT]) -> MessageT:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"{model.__name__}: payload of {len(payload)} B exceeds the limit")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise DecodeError(f"{model.__name__}: not msgpack: {exc}") from None
    if not isinstance(body, dict):
        raise DecodeError(f"{model.__name__}: payload is not a map")
    version = body.pop(SCHEMA_KEY, None)
    if version != model.schema_version:
        raise DecodeError(
            f"{model.__name__}: schema version {version!r}, expected {model.schema_version}"
        )
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        raise DecodeError(describe_validation_error(model.__name__, exc)) from None


def readable_fields(payload: bytes) -> dict[str, Any] | None:
    """The map a payload holds, unvalidated (None if it is no msgpack map): for answering a
    malformed command by the request id it carries, never for acting on it."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
        return None
    return body if isinstance(body, dict) else None
