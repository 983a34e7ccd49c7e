"""The tagged messages both serial boards speak (payloads inside framing.encode_packet).

A command is (type, tag, arguments…); the board answers it with the same tag, in an IDENT, ACK
or NAK of one layout on both boards (each board has its own type numbers and its own meaning of
IDENT's count and u16 field), so a late reply to an abandoned request is never taken for the
current one.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from enum import IntEnum
from typing import TypeVar

from bellabot.common.devices.framing import ProtocolError

MAX_FIRMWARE_BYTES = 64

COMMAND = struct.Struct("<BB")  # type, tag
IDENT_HEADER = struct.Struct("<BBBHI")  # type, tag, count, a u16 field, serial_number
ACK = struct.Struct("<BBB")  # type, tag, command
NAK = struct.Struct("<BBBB")  # type, tag, command, error code

Identity = TypeVar("Identity")
Ack = TypeVar("Ack")
Nak = TypeVar("Nak")


class BoardCommandError(ProtocolError):
    """Board side: a tagged command the board must NAK with ``code``."""

    def __init__(self, tag: int, command: int, code: IntEnum) -> None:
        super().__init__(f"command 0x{command:02X} (tag {tag}): {code.name}")
        self.tag = tag
        self.command = command
        self.code = code


def command_header(payload: bytes) -> tuple[int, int]:
    """Board side: (type, tag) of a command; ProtocolError when it has no tag (nothing to NAK)."""
    if len(payload) < COMMAND.size:
        raise ProtocolError(f"command of {len(payload)} bytes has no tag")
    return COMMAND.unpack_from(payload)


def pack_identity(
    kind: int, tag: int, count: int, field: int, serial_number: int, firmware: str
) -> bytes:
    encoded = firmware.encode("utf-8")
    if len(encoded) > MAX_FIRMWARE_BYTES:
        raise ValueError(f"firmware string longer than {MAX_FIRMWARE_BYTES} bytes")
    return IDENT_HEADER.pack(kind, tag, count, field, serial_number) + encoded


def pack_ack(kind: int, tag: int, command: int) -> bytes:
    return ACK.pack(kind, tag, command)


def pack_nak(kind: int, tag: int, command: int, code: int) -> bytes:
    return NAK.pack(kind, tag, command, code)


def parse_reply(
    payload: bytes,
    kinds: tuple[int, int, int],
    identity: Callable[[str, int, int, int], Identity],
    ack: Callable[[int], Ack],
    nak: Callable[[int, int], Nak],
) -> tuple[int, Identity | Ack | Nak]:
    """Host side: (tag, reply) of an IDENT, ACK or NAK (`kinds`: the board's type numbers of
    the three), made by the board's constructors; raises ProtocolError for anything else."""
    if not payload:
        raise ProtocolError("empty reply")
    kind = payload[0]
    ident_kind, ack_kind, nak_kind = kinds
    try:
        if kind == ident_kind and len(payload) >= IDENT_HEADER.size:
            _, tag, count, field, serial = IDENT_HEADER.unpack_from(payload)
            firmware = payload[IDENT_HEADER.size :].decode("utf-8")
            return tag, identity(firmware, count, field, serial)
        if kind == ack_kind and len(payload) == ACK.size:
            _, tag, command = ACK.unpack(payload)
            return tag, ack(command)
        if kind == nak_kind and len(payload) == NAK.size:
            _, tag, command, code = NAK.unpack(payload)
            return tag, nak(command, code)
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"IDENT firmware string is not UTF-8: {exc}") from exc
    raise ProtocolError(f"unexpected reply type 0x{kind:02X} with {len(payload)} bytes")
