"""Whisker sensor board messages (payloads inside framing.encode_packet), little-endian.

The board streams one STREAM frame per sample period (500 Hz) with raw Hall counts and the
shaft-encoder angle of every whisker. Host commands carry a one-byte tag that the board echoes
in its reply, so a late reply to an abandoned request is never taken for the current one.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from bellabot.common.devices import board_messages as board
from bellabot.common.devices.board_messages import COMMAND, BoardCommandError
from bellabot.common.devices.framing import ProtocolError

SEQ_MODULUS = 1 << 32
HALL_FULL_SCALE_COUNTS = 32767
ANGLE_COUNTS_PER_DEG = 100  # shaft-encoder angle travels as int16 in 0.01° units
ANGLE_LIMIT_DEG = 32767 / ANGLE_COUNTS_PER_DEG
MAX_WHISKERS = 255
# The stream's rate, as the whiskers service assumes it (detection counts samples at it).
FRAME_RATE_HZ = 500

STREAM_HEADER = struct.Struct("<BIQB")  # type, seq, t_device_us, n_whiskers
VALUES_PER_WHISKER = 3  # hall_x, hall_y, angle
WHISKER_DTYPE = np.dtype("<i2")
_HEADER_BYTES = STREAM_HEADER.size
_WHISKER_BYTES = VALUES_PER_WHISKER * WHISKER_DTYPE.itemsize


class SensorCommand(IntEnum):
    """Host→board message types."""

    START_STREAM = 0x01
    STOP_STREAM = 0x02
    IDENTIFY = 0x03


class SensorMessage(IntEnum):
    """Board→host message types."""

    STREAM = 0x80
    IDENT = 0x81
    ACK = 0x82
    NAK = 0x83


_STREAM_KIND = int(SensorMessage.STREAM)
_REPLY_KINDS = (SensorMessage.IDENT, SensorMessage.ACK, SensorMessage.NAK)


class SensorErrorCode(IntEnum):
    """Reason carried by a NAK."""

    UNKNOWN_COMMAND = 0x01
    BAD_LENGTH = 0x02


@dataclass(frozen=True, eq=False)
class SensorFrame:
    """One sample of all whiskers as the board measured it."""

    seq: int
    t_device_us: int
    hall: np.ndarray  # shape (n, 2) int16 raw Hall counts (x, y), ±32767 full scale
    angle_deg: np.ndarray  # shape (n,) float, shaft-encoder angle in degrees

    @property
    def n_whiskers(self) -> int:
        return int(self.hall.shape[0])


@dataclass(frozen=True)
class BoardIdentity:
    """What the board says it is, so the host can check it talks to the right hardware (IDENT,
    in its field order: the count is its whiskers, the u16 field its stream rate)."""

    firmware: str
    n_whiskers: int
    rate_hz: int
    serial_number: int


class SensorAck(board.Ack):
    """The sensor board's ACK."""


class SensorNak(board.Nak):
    """The sensor board's NAK (its code a SensorErrorCode)."""


SensorReply = BoardIdentity | SensorAck | SensorNak
# The board's IDENT, ACK and NAK, packed (board side) and parsed (host side).
REPLIES = board.BoardReplies(_REPLY_KINDS, BoardIdentity, SensorAck, SensorNak)


def stream_payload_size(n_whiskers: int) -> int:
    """Payload bytes of a STREAM frame (before CRC and COBS)."""
    return STREAM_HEADER.size + VALUES_PER_WHISKER * WHISKER_DTYPE.itemsize * n_whiskers


def missing_frames(expected_seq: int, received_seq: int) -> int:
    """Frames lost between the expected and the received sequence number, modulo 2**32.

    A received number "behind" the expected one (half the counter range or more ahead, i.e. a
    board reset or a duplicate) is not a loss and yields 0.
    """
    delta = (received_seq - expected_seq) % SEQ_MODULUS
    return delta if delta < SEQ_MODULUS // 2 else 0


def _beyond_full_scale(hall: np.ndarray) -> bool:
    """Any count beyond ±full scale; int16 counts (the board's own) only reach it at -32768, so
    their minimum alone says (this runs for every frame sent)."""
    if hall.dtype == np.int16:
        return bool(hall.min() < -HALL_FULL_SCALE_COUNTS)
    return bool(np.abs(hall.astype(np.int64)).max() > HALL_FULL_SCALE_COUNTS)


def pack_stream_frame(frame: SensorFrame) -> bytes:
    """Serialise a frame; raises ValueError for values the wire format cannot carry."""
    n = frame.n_whiskers
    if not 0 <= n <= MAX_WHISKERS:
        raise ValueError(f"{n} whiskers, the frame carries at most {MAX_WHISKERS}")
    if frame.hall.shape != (n, 2) or frame.angle_deg.shape != (n,):
        raise ValueError(f"hall {frame.hall.shape} / angle {frame.angle_deg.shape} for n={n}")
    if n and _beyond_full_scale(frame.hall):
        raise ValueError(f"Hall counts beyond ±{HALL_FULL_SCALE_COUNTS}")
    angle_counts = np.rint(np.asarray(frame.angle_deg, dtype=np.float64) * ANGLE_COUNTS_PER_DEG)
    # Not `<=` on NaN: a NaN maximum fails it, so a non-finite angle is refused too.
    if n and not np.abs(angle_counts).max() <= HALL_FULL_SCALE_COUNTS:
        raise ValueError(f"angle beyond ±{ANGLE_LIMIT_DEG}° (or not finite)")
    values = np.empty((n, VALUES_PER_WHISKER), dtype=WHISKER_DTYPE)
    values[:, :2] = frame.hall
    values[:, 2] = angle_counts
    header = STREAM_HEADER.pack(SensorMessage.STREAM, frame.seq % SEQ_MODULUS, frame.t_device_us, n)
    return header + values.tobytes()


def unpack_stream_frame(payload: bytes) -> SensorFrame:
    """Parse a STREAM payload; raises ProtocolError if its length disagrees with its count.

    It runs for every frame (500 Hz and more), hence the few numpy calls: hall is a read-only
    view into the payload, angle_deg the one array computed.
    """
    size = len(payload)
    if size < _HEADER_BYTES:
        raise ProtocolError(f"STREAM payload of {size} bytes is shorter than its header")
    kind, seq, t_device_us, n = STREAM_HEADER.unpack_from(payload)
    if kind != _STREAM_KIND:
        raise ProtocolError(f"message type 0x{kind:02X} is not STREAM")
    if size != _HEADER_BYTES + _WHISKER_BYTES * n:
        raise ProtocolError(f"STREAM for {n} whiskers has {size} bytes")
    values = np.ndarray((n, VALUES_PER_WHISKER), WHISKER_DTYPE, payload, _HEADER_BYTES)
    return SensorFrame(seq, t_device_us, values[:, :2], values[:, 2] / ANGLE_COUNTS_PER_DEG)


def pack_command(tag: int, command: SensorCommand) -> bytes:
    """Host→board command; the board answers with the same tag."""
    return COMMAND.pack(command, tag)


class SensorCommandError(BoardCommandError):
    """Board side: a tagged command the board must NAK with ``code`` (a SensorErrorCode)."""


def parse_command(payload: bytes) -> tuple[int, SensorCommand]:
    """Board side: (tag, command). Raises SensorCommandError (to NAK) or ProtocolError (no tag)."""
    kind, tag = board.command_header(payload)
    try:
        command = SensorCommand(kind)
    except ValueError:
        raise SensorCommandError(tag, kind, SensorErrorCode.UNKNOWN_COMMAND) from None
    if len(payload) != COMMAND.size:
        raise SensorCommandError(tag, kind, SensorErrorCode.BAD_LENGTH)
    return tag, command


def parse_reply(payload: bytes) -> tuple[int, SensorReply]:
    """Host side: (tag, reply) for IDENT/ACK/NAK; raises ProtocolError otherwise."""
    return REPLIES.parse_reply(payload)
