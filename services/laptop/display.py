"""How `bellabot echo` shows a message: one readable line or one JSON line per payload.

Large arrays are summarised (shape, element type, range) and binary fields shown by size, so a
500 Hz stream stays readable; `full` shows everything (binary as base64 in JSON).
"""

from __future__ import annotations

import base64
import json
from enum import Enum
from typing import Any

from bellabot.services.laptop.catalog import Decoded

# Arrays with more leaf values than this are summarised unless `full`.
ARRAY_LIMIT = 8


def _leaves(value: list) -> list:
    flat: list = []
    for item in value:
        if isinstance(item, list):
            flat.extend(_leaves(item))
        else:
            flat.append(item)
    return flat


def _shape(value: list) -> list[int]:
    """Dimensions of a regular nested list (just the length for a ragged one)."""
    shape = [len(value)]
    if value and all(isinstance(item, list) for item in value):
        inner = {tuple(_shape(item)) for item in value}
        if len(inner) == 1:
            shape.extend(inner.pop())
    return shape


def _element_type(leaves: list) -> str:
    names = {
        "bool" if isinstance(v, bool) else type(v).__name__ if v is not None else "null"
        for v in leaves
    }
    if names <= {"int", "float"} and names:
        return "float" if "float" in names else "int"
    return names.pop() if len(names) == 1 else "mixed"


def array_summary(value: list) -> dict[str, Any]:
    """Shape, element type and (for numbers) the range of an array."""
    leaves = _leaves(value)
    kind = _element_type(leaves)
    summary: dict[str, Any] = {"shape": _shape(value), "type": kind}
    if kind in ("int", "float") and leaves:
        summary["min"] = min(leaves)
        summary["max"] = max(leaves)
    return summary


def _number(value: float) -> str:
    return f"{value:.6g}"


def _text(value: Any, full: bool) -> str:
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    if isinstance(value, Enum):
        return str(value.value)
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return _number(value)
    if isinstance(value, list):
        if not full and len(_leaves(value)) > ARRAY_LIMIT:
            summary = array_summary(value)
            dims = "×".join(str(d) for d in summary["shape"])
            if "min" in summary:
                low, high = _text(summary["min"], full), _text(summary["max"], full)
                return f"[{dims} {summary['type']}, {low}..{high}]"
            return f"[{dims} {summary['type']}]"
        return "[" + ", ".join(_text(item, full) for item in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_text(v, full)}" for k, v in value.items()) + "}"
    return str(value)


def _plain(value: Any, full: bool) -> Any:
    if isinstance(value, bytes):
        return base64.b64encode(value).decode("ascii") if full else {"bytes": len(value)}
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, list):
        if not full and len(_leaves(value)) > ARRAY_LIMIT:
            return array_summary(value)
        return [_plain(item, full) for item in value]
    if isinstance(value, dict):
        return {k: _plain(v, full) for k, v in value.items()}
    return value


def text_line(decoded: Decoded, full: bool = False) -> str:
    """`key Schema field=value ...`, or `key Schema <undecodable: why>`."""
    if decoded.message is None:
        return f"{decoded.key} {decoded.schema} <undecodable: {decoded.error}>"
    fields = decoded.message.model_dump(mode="python")
    body = " ".join(f"{name}={_text(value, full)}" for name, value in fields.items())
    return f"{decoded.key} {decoded.schema} {body}"


def json_line(decoded: Decoded, received_ns: int, full: bool = False) -> str:
    """One JSON object: key, schema, receive time and fields (or the decode error)."""
    record: dict[str, Any] = {"key": decoded.key, "schema": decoded.schema, "t_rx_ns": received_ns}
    if decoded.message is None:
        record["error"] = decoded.error
    else:
        record["fields"] = _plain(decoded.message.model_dump(mode="python"), full)
    return json.dumps(record, ensure_ascii=False)
