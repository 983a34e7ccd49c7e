"""Packet framing shared by the serial boards: COBS byte stuffing, 0x00 delimiter, CRC-16.

On the wire a packet is ``COBS(payload || CRC16_BE(payload)) || 0x00``. COBS guarantees the
body never contains 0x00, so a receiver that joins mid-stream or sees a corrupt byte resyncs at
the next delimiter. The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no
final XOR), which ``binascii.crc_hqx`` computes in C.
"""

from __future__ import annotations

import binascii
from typing import Literal

from cobs import cobs

DELIMITER = 0x00
CRC_BYTES = 2
CRC_INIT = 0xFFFF
# Largest encoded packet the splitter accepts; anything longer is line noise, not a packet.
DEFAULT_MAX_PACKET_BYTES = 2048

FrameErrorKind = Literal["cobs", "crc", "short"]


class FrameError(ValueError):
    """A packet failed COBS decoding, was too short to hold a CRC, or failed its CRC."""

    def __init__(self, kind: FrameErrorKind, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind: FrameErrorKind = kind


class ProtocolError(ValueError):
    """A packet passed its CRC but its payload is not a valid message of the protocol."""


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value for b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, CRC_INIT)


def encode_packet(payload: bytes) -> bytes:
    """Append the CRC, COBS-encode, and terminate with the 0x00 delimiter."""
    body = payload + crc16_ccitt_false(payload).to_bytes(CRC_BYTES, "big")
    return cobs.encode(body) + b"\x00"


def decode_packet(encoded: bytes) -> bytes:
    """Return the payload of one encoded packet (a trailing delimiter, if present, is ignored).

    Raises FrameError with kind "short" (empty, or no room for payload and CRC), "cobs"
    (invalid stuffing) or "crc" (checksum mismatch).
    """
    if encoded.endswith(b"\x00"):
        encoded = encoded[:-1]
    if not encoded:
        raise FrameError("short", "empty packet")
    try:
        body = cobs.decode(encoded)
    except cobs.DecodeError as exc:
        raise FrameError("cobs", str(exc)) from exc
    if len(body) <= CRC_BYTES:
        raise FrameError("short", f"{len(body)} decoded bytes, need payload and CRC")
    payload = body[:-CRC_BYTES]
    received_crc = int.from_bytes(body[-CRC_BYTES:], "big")
    computed_crc = crc16_ccitt_false(payload)
    if received_crc != computed_crc:
        raise FrameError("crc", f"received 0x{received_crc:04X}, computed 0x{computed_crc:04X}")
    return payload


class PacketSplitter:
    """Cuts an arbitrary byte stream into encoded packets at each 0x00 delimiter.

    Chunks may split or merge packets anywhere; the splitter keeps the partial tail between
    calls. Empty packets (consecutive delimiters) are skipped. A run longer than
    ``max_packet_bytes`` without a delimiter is discarded up to the next delimiter and counted
    in ``overflows``, so garbage cannot grow the buffer without bound.
    """

    def __init__(self, max_packet_bytes: int = DEFAULT_MAX_PACKET_BYTES) -> None:
        self._max_packet_bytes = max_packet_bytes
        self._buffer = bytearray()
        self._discarding = False
        self.overflows = 0

    def reset(self) -> None:
        """Forget any partial packet, e.g. after the link was reopened."""
        self._buffer.clear()
        self._discarding = False

    def feed(self, chunk: bytes) -> list[bytes]:
        """Add bytes; return the complete encoded packets (without delimiter) they finished."""
        packets: list[bytes] = []
        start = 0
        while (end := chunk.find(DELIMITER, start)) >= 0:
            piece = chunk[start:end]
            start = end + 1
            if self._discarding:
                self._discarding = False
                continue
            if self._buffer:
                self._buffer += piece
                piece = bytes(self._buffer)
                self._buffer.clear()
            if len(piece) > self._max_packet_bytes:
                self.overflows += 1
            elif piece:
                packets.append(piece)
        if not self._discarding:
            self._buffer += chunk[start:]
            if len(self._buffer) > self._max_packet_bytes:
                self.overflows += 1
                self._buffer.clear()
                self._discarding = True
        return packets
