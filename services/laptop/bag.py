"""Recordings as MCAP: one channel per zenoh key, one JSON Schema per message type, JSON messages.

Why JSON + JSON Schema: it is the self-describing encoding that Foxglove (and `mcap cat --json`)
decodes and plots with no plugin, field by field; msgpack has no schema encoding MCAP tools know.
Binary fields (the camera's JPEG) are base64 strings with `"contentEncoding": "base64"` in the
schema, as Foxglove expects, and each observation's JPEG is also written to a
`foxglove.CompressedImage` channel `<key>/jpeg` so the Image panel shows it. Every wire channel
carries its zenoh key in the channel metadata (`zenoh_key`); replay republishes those channels only.
Payloads on keys no bellabot schema describes are kept on schemaless JSON channels.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import IO, Any

import msgpack
from mcap.reader import make_reader
from mcap.writer import Writer
from pydantic import ValidationError

from bellabot.common.codec import SCHEMA_KEY, Message, encode
from bellabot.common.messages import ObservationMsg
from bellabot.common.service import SequenceTracker
from bellabot.services.laptop.catalog import MODELS, KeyKind, decode_payload

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
KEY_METADATA = "zenoh_key"
SCHEMA_PREFIX = "bellabot."
IMAGE_SCHEMA = "foxglove.CompressedImage"
IMAGE_TOPIC_SUFFIX = "/jpeg"
PROFILE = "bellabot"

COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": IMAGE_SCHEMA,
    "description": "A compressed image (the camera observation's JPEG thumbnail)",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


class BagError(ValueError):
    """A recording that cannot be read back (unknown schema, invalid message)."""


def _binary_as_base64(node: Any) -> None:
    if isinstance(node, dict):
        if node.get("format") == "binary":
            node.pop("format")
            node["contentEncoding"] = "base64"
        for value in node.values():
            _binary_as_base64(value)
    elif isinstance(node, list):
        for value in node:
            _binary_as_base64(value)


def message_schema(model: type[Message]) -> dict[str, Any]:
    """The model's JSON Schema as MCAP tools read it: bytes as base64, plus the version `v`."""
    schema = model.model_json_schema()
    _binary_as_base64(schema)
    schema["properties"][SCHEMA_KEY] = {
        "type": "integer",
        "const": model.schema_version,
        "description": "schema version of the wire message",
    }
    schema["required"] = [*schema.get("required", []), SCHEMA_KEY]
    return schema


def _jsonable(value: Any) -> Any:
    if isinstance(value, bytes):
        return base64.b64encode(value).decode("ascii")
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def to_json(message: Message) -> bytes:
    body = _jsonable(message.model_dump(mode="python"))
    body[SCHEMA_KEY] = message.schema_version
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()


def _bytes_fields(model: type[Message]) -> list[str]:
    return [name for name, info in model.model_fields.items() if info.annotation is bytes]


def from_json(model: type[Message], data: bytes) -> Message:
    """The message a JSON body was written from (BagError if it does not fit the model)."""
    body = json.loads(data)
    version = body.pop(SCHEMA_KEY, None)
    if version != model.schema_version:
        raise BagError(f"{model.__name__}: recorded with schema version {version!r}")
    for name in _bytes_fields(model):
        if isinstance(body.get(name), str):
            body[name] = base64.b64decode(body[name])
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        raise BagError(f"{model.__name__}: {exc.errors()[0]['msg']}") from None


@dataclass
class KeyTally:
    """What happened to one key's payloads during a recording."""

    messages: int = 0
    bytes: int = 0
    seq_gaps: int = 0
    undecodable: int = 0
    last_error: str = ""


@dataclass
class _Channels:
    schemas: dict[str, int] = field(default_factory=dict)
    channels: dict[str, int] = field(default_factory=dict)


class BagWriter:
    """Writes received payloads into an MCAP file, one channel per key (use from one thread)."""

    def __init__(self, output: IO[bytes], chunk_size: int = 1024 * 1024) -> None:
        self._writer = Writer(output, chunk_size=chunk_size)
        self._writer.start(profile=PROFILE, library="bellabot record")
        self._ids = _Channels()
        self._sequences: dict[str, SequenceTracker] = {}
        self.tallies: dict[str, KeyTally] = {}
        # Totals, readable from another thread while this one writes.
        self.messages_written = 0
        self.bytes_written = 0

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name, values)

    def _schema(self, name: str, schema: dict[str, Any]) -> int:
        if name not in self._ids.schemas:
            data = json.dumps(schema).encode()
            self._ids.schemas[name] = self._writer.register_schema(name, SCHEMA_ENCODING, data)
        return self._ids.schemas[name]

    def _channel(self, topic: str, schema_id: int, metadata: dict[str, str]) -> int:
        if topic not in self._ids.channels:
            self._ids.channels[topic] = self._writer.register_channel(
                topic, MESSAGE_ENCODING, schema_id, metadata
            )
        return self._ids.channels[topic]

    def add(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Decode by key and write; an unreadable payload is counted, a write error raises."""
        tally = self.tallies.setdefault(key, KeyTally())
        decoded = decode_payload(key, payload)
        if decoded.kind is None:
            self._add_raw(key, payload, log_time_ns, tally)
            return
        if decoded.message is None:
            tally.undecodable += 1
            tally.last_error = decoded.error
            return
        self._add_message(key, decoded.kind, decoded.message, log_time_ns, tally)

    def _add_message(
        self, key: str, kind: KeyKind, message: Message, log_time_ns: int, tally: KeyTally
    ) -> None:
        try:
            data = to_json(message)
        except ValueError as exc:
            tally.undecodable += 1
            tally.last_error = f"not representable as JSON: {exc}"
            return
        name = SCHEMA_PREFIX + kind.model.__name__
        channel = self._channel(
            key, self._schema(name, message_schema(kind.model)), {KEY_METADATA: key}
        )
        seq = getattr(message, "seq", None)
        if seq is not None:
            tally.seq_gaps += self._sequences.setdefault(key, SequenceTracker()).gap(seq)
        publish_ns = getattr(message, "t_ns", None) or log_time_ns
        sequence = (seq if seq is not None else tally.messages) & 0xFFFFFFFF
        self._writer.add_message(channel, log_time_ns, data, publish_ns, sequence)
        self._count(tally, len(data))
        if isinstance(message, ObservationMsg) and message.jpeg:
            self._add_image(key, message, log_time_ns, tally)

    def _add_image(
        self, key: str, message: ObservationMsg, log_time_ns: int, tally: KeyTally
    ) -> None:
        image = {
            "timestamp": {"sec": message.frame_t_ns // 10**9, "nsec": message.frame_t_ns % 10**9},
            "frame_id": "camera",
            "data": base64.b64encode(message.jpeg).decode("ascii"),
            "format": "jpeg",
        }
        data = json.dumps(image).encode()
        topic = key + IMAGE_TOPIC_SUFFIX
        channel = self._channel(
            topic, self._schema(IMAGE_SCHEMA, COMPRESSED_IMAGE_SCHEMA), {"view_of": key}
        )
        self._writer.add_message(
            channel,
            log_time_ns,
            data,
            message.frame_t_ns or log_time_ns,
            message.trial & 0xFFFFFFFF,
        )
        tally.bytes += len(data)
        self.bytes_written += len(data)

    def _add_raw(self, key: str, payload: bytes, log_time_ns: int, tally: KeyTally) -> None:
        try:
            body = msgpack.unpackb(payload, raw=False)
            data = json.dumps(_jsonable(body), allow_nan=False).encode()
        except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
            tally.undecodable += 1
            tally.last_error = "no bellabot schema for this key and not msgpack"
            return
        channel = self._channel(key, 0, {KEY_METADATA: key})
        self._writer.add_message(channel, log_time_ns, data, log_time_ns, tally.messages)
        self._count(tally, len(data))

    def _count(self, tally: KeyTally, size: int) -> None:
        tally.messages += 1
        tally.bytes += size
        self.messages_written += 1
        self.bytes_written += size

    def finish(self) -> None:
        """Write the summary and indexes (without them a reader must scan the whole file)."""
        self._writer.finish()


@dataclass(frozen=True)
class BagEntry:
    """One recorded wire message: a bellabot message, or the JSON body of an unknown key's."""

    key: str
    log_time_ns: int
    message: Message | None
    body: Any = None

    def payload(self) -> bytes:
        """The payload as it went over zenoh (msgpack)."""
        if self.message is not None:
            return encode(self.message)
        return msgpack.packb(self.body, use_bin_type=True)


def entries(path: Path) -> Iterator[BagEntry]:
    """The wire channels' messages in log-time order (image views are skipped)."""
    with path.open("rb") as handle:
        reader = make_reader(handle)
        for schema, channel, record in reader.iter_messages(log_time_order=True):
            key = channel.metadata.get(KEY_METADATA)
            if not key:
                continue
            if schema is None:
                yield BagEntry(key, record.log_time, None, json.loads(record.data))
                continue
            model = MODELS.get(schema.name.removeprefix(SCHEMA_PREFIX))
            if model is None:
                raise BagError(f"{key}: unknown schema {schema.name!r}")
            yield BagEntry(key, record.log_time, from_json(model, record.data))
