"""The open_abb RAPID socket-server protocol (robotics/open_abb RAPID/SERVER.mod) as pure functions.

Requests are ASCII ``"CC p1 p2 ... #"``: a two-digit instruction code, parameters each followed by
one space, and ``#`` as the terminator. Replies are ``"<code> <ok> <data>"`` with the code unpadded,
``ok`` 1 (SERVER_OK) or 0 (SERVER_BAD_MSG), and *no terminator*: the standard server sends one
string per reply and relies on the client reading it in one piece. This module therefore frames
replies by their shape (see `reply_framing`) so that a client never assumes one recv() is one reply.

The one bellabot extension: a not-ok reply may carry a reason in double quotes, e.g.
``1 0 "unreachable: ..."``. Standard clients only look at the ok flag, so they are unaffected.

The pose stream of RAPID/LOGGER.mod (port 5001) is at the end: its messages also lack a
terminator and are framed by the '#' that starts each one (`LoggerSplitter`).
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

PING = 0
MOVE_LINEAR = 1
MOVE_JOINTS = 2
GET_CARTESIAN = 3
GET_JOINTS = 4
GET_EXTERNAL_AXES = 5
SET_TOOL = 6
SET_WORK_OBJECT = 7
SET_SPEED = 8
SET_ZONE = 9
GET_INFO = 98
CLOSE = 99

SERVER_OK = 1
SERVER_BAD_MSG = 0

REQUEST_TERMINATOR = "#"
# SocketReceive \Str on the controller holds at most 80 characters; longer requests are truncated.
MAX_REQUEST_CHARS = 80
# Code used in replies to requests whose instruction code could not be read.
UNPARSEABLE_CODE = -1

# Number of space-separated data fields of an ok reply, for the codes whose reply carries numbers.
NUMERIC_REPLY_FIELDS: dict[int, int] = {GET_CARTESIAN: 7, GET_JOINTS: 6, GET_EXTERNAL_AXES: 6}
# Separator of the three fields (serial number, RobotWare version, robot type) of an info reply.
INFO_SEPARATOR = "*"
REASON_QUOTE = '"'

# Decimals the standard server writes (NumToStr): mm and degrees with 2, quaternions with 3.
MM_DECIMALS = 2
DEG_DECIMALS = 2
QUAT_DECIMALS = 3
# Decimals this project's client writes into requests: finer than open_abb's abb.py (0.1 mm) while
# a full MoveL request still fits in MAX_REQUEST_CHARS.
REQUEST_MM_DECIMALS = 3
REQUEST_QUAT_DECIMALS = 6
REQUEST_DEG_DECIMALS = 3


class AbbProtocolError(ValueError):
    """A request or reply that does not follow the grammar."""


@dataclass(frozen=True)
class AbbRequest:
    """One instruction for the server: code and numeric parameters in protocol units."""

    code: int
    params: tuple[float, ...] = ()


@dataclass(frozen=True)
class AbbReply:
    """One server reply; `data` is the text after the ok flag (numbers, info or a reason)."""

    code: int
    ok: bool
    data: str = ""

    def numbers(self) -> tuple[float, ...]:
        """The data fields as floats (cartesian, joints, external axes)."""
        try:
            return tuple(float(field) for field in self.data.split())
        except ValueError as error:
            raise AbbProtocolError(f"non-numeric reply data {self.data!r}") from error

    def reason(self) -> str:
        """The refusal reason of a not-ok reply; empty when the server gave none (standard)."""
        text = self.data.strip()
        if len(text) >= 2 and text.startswith(REASON_QUOTE) and text.endswith(REASON_QUOTE):
            return text[1:-1]
        return text


def _format_number(value: float, decimals: int) -> str:
    if not math.isfinite(value):
        raise ValueError(f"non-finite parameter {value!r}")
    text = f"{value:.{decimals}f}"
    # "-0.000" is valid but reads like a sign error in logs.
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def format_request(request: AbbRequest, decimals: Sequence[int] | None = None) -> str:
    """``"CC p1 ... #"``; `decimals` gives per-parameter precision (default 3)."""
    if not 0 <= request.code <= 99:
        raise ValueError(f"instruction code {request.code} outside 0..99")
    places = list(decimals) if decimals is not None else [3] * len(request.params)
    if len(places) != len(request.params):
        raise ValueError("one decimals entry per parameter is required")
    parts = [f"{request.code:02d}"]
    parts += [_format_number(value, n) for value, n in zip(request.params, places, strict=True)]
    text = " ".join(parts) + " " + REQUEST_TERMINATOR
    if len(text) > MAX_REQUEST_CHARS:
        raise ValueError(
            f"request of {len(text)} chars exceeds the controller's {MAX_REQUEST_CHARS}"
        )
    return text


def format_pose_request(code: int, xyz_mm: Sequence[float], quat: Sequence[float]) -> str:
    """A request carrying ``x y z q0 qx qy qz`` (MoveL, set tool, set work object)."""
    if len(xyz_mm) != 3 or len(quat) != 4:
        raise ValueError("a pose is 3 coordinates (mm) and a 4-element quaternion (q0 qx qy qz)")
    params = tuple(float(v) for v in (*xyz_mm, *quat))
    decimals = [REQUEST_MM_DECIMALS] * 3 + [REQUEST_QUAT_DECIMALS] * 4
    return format_request(AbbRequest(code, params), decimals)


def parse_request(text: str) -> AbbRequest:
    """Parse one request (terminator included or not); tolerant of a missing space before '#'."""
    body = text.split(REQUEST_TERMINATOR, 1)[0]
    fields = body.split()
    if not fields:
        raise AbbProtocolError("empty request")
    try:
        code = int(fields[0])
    except ValueError as error:
        raise AbbProtocolError(f"unreadable instruction code {fields[0]!r}") from error
    try:
        params = tuple(float(field) for field in fields[1:])
    except ValueError as error:
        raise AbbProtocolError(f"unreadable parameter in {body!r}") from error
    if not all(math.isfinite(value) for value in params):
        raise AbbProtocolError(f"non-finite parameter in {body!r}")
    return AbbRequest(code, params)


def format_reply(reply: AbbReply) -> str:
    """``"<code> <ok> <data>"`` exactly as SERVER.mod composes it (note the space before data)."""
    return f"{reply.code} {SERVER_OK if reply.ok else SERVER_BAD_MSG} {reply.data}"


def format_refusal(code: int, reason: str) -> str:
    """A not-ok reply with the quoted-reason extension; quotes inside the reason are replaced."""
    clean = " ".join(reason.replace(REASON_QUOTE, "'").split())
    return format_reply(AbbReply(code, False, f"{REASON_QUOTE}{clean}{REASON_QUOTE}"))


def format_numbers(values: Sequence[float], decimals: Sequence[int]) -> str:
    """Space-separated reply data fields with the server's fixed decimals."""
    return " ".join(_format_number(v, n) for v, n in zip(values, decimals, strict=True))


def parse_reply(text: str) -> AbbReply:
    """Parse one complete reply."""
    head, _, rest = text.partition(" ")
    ok_text, _, data = rest.partition(" ")
    try:
        code = int(head)
        ok_flag = int(ok_text)
    except ValueError as error:
        raise AbbProtocolError(f"malformed reply {text!r}") from error
    if ok_flag not in (SERVER_OK, SERVER_BAD_MSG):
        raise AbbProtocolError(f"ok flag {ok_flag} is neither 0 nor 1 in {text!r}")
    return AbbReply(code, ok_flag == SERVER_OK, data)


class ReplyFraming(enum.Enum):
    """How much of a reply a client's buffer holds."""

    INCOMPLETE = "incomplete"
    # Every field is present but the last one has no terminator: more bytes may still belong to it.
    # A client accepts the reply once the stream stays quiet briefly.
    MAYBE_COMPLETE = "maybe_complete"
    COMPLETE = "complete"


def reply_framing(buffer: str, expected_code: int) -> ReplyFraming:
    """Classify a client's receive buffer holding the (start of the) reply to `expected_code`.

    Strict request/response means every byte after a request belongs to its reply; only the end
    of the reply is unknown. Ok replies without data (``"1 1 "``) end at the space after the flag,
    a quoted reason ends at the closing quote; numeric and info data can only be known complete
    by count, so they are MAYBE_COMPLETE once every field has started.
    """
    head, sep1, rest = buffer.partition(" ")
    if not sep1:
        _check_code_prefix(head, expected_code)
        return ReplyFraming.INCOMPLETE
    _check_code(head, expected_code)
    ok_text, sep2, data = rest.partition(" ")
    if not sep2:
        return ReplyFraming.INCOMPLETE
    if ok_text not in (str(SERVER_OK), str(SERVER_BAD_MSG)):
        raise AbbProtocolError(f"ok flag {ok_text!r} is neither 0 nor 1 in {buffer!r}")
    if ok_text == str(SERVER_BAD_MSG):
        return _reason_framing(data)
    if expected_code in NUMERIC_REPLY_FIELDS:
        fields = data.split()
        return (
            ReplyFraming.MAYBE_COMPLETE
            if len(fields) >= NUMERIC_REPLY_FIELDS[expected_code]
            else ReplyFraming.INCOMPLETE
        )
    if expected_code == GET_INFO:
        parts = data.split(INFO_SEPARATOR)
        return (
            ReplyFraming.MAYBE_COMPLETE if len(parts) >= 3 and parts[2] else ReplyFraming.INCOMPLETE
        )
    return ReplyFraming.COMPLETE


def _reason_framing(data: str) -> ReplyFraming:
    if not data:
        return ReplyFraming.MAYBE_COMPLETE
    if data.startswith(REASON_QUOTE):
        closed = data.find(REASON_QUOTE, 1) >= 0
        return ReplyFraming.COMPLETE if closed else ReplyFraming.INCOMPLETE
    return ReplyFraming.MAYBE_COMPLETE


def _check_code_prefix(head: str, expected_code: int) -> None:
    if head and not str(expected_code).startswith(head):
        raise AbbProtocolError(f"reply starts {head!r}, expected code {expected_code}")


def _check_code(head: str, expected_code: int) -> None:
    if head != str(expected_code):
        raise AbbProtocolError(f"reply code {head!r} does not answer request {expected_code}")


class RequestSplitter:
    """Cuts a server's byte stream into requests at '#', whatever the TCP segmentation.

    SERVER.mod treats one SocketReceive as one request and drops anything after '#'; this splitter
    keeps the remainder, so coalesced requests are all served and split ones are reassembled.
    A tail longer than `max_pending_chars` without '#' cannot be a request: it is discarded and
    `overflowed` is set, so the server can drop a peer that does not speak the protocol.
    """

    def __init__(self, max_pending_chars: int = MAX_REQUEST_CHARS) -> None:
        self._pending = ""
        self._max_pending_chars = max_pending_chars
        self.overflowed = False

    def feed(self, data: bytes) -> list[str]:
        """Add received bytes; return every request completed by them (terminator included)."""
        self._pending += data.decode("ascii", errors="replace")
        requests: list[str] = []
        while True:
            end = self._pending.find(REQUEST_TERMINATOR)
            if end < 0:
                break
            requests.append(self._pending[: end + 1].strip())
            self._pending = self._pending[end + 1 :]
        if len(self._pending) > self._max_pending_chars:
            self._pending = ""
            self.overflowed = True
        return requests

    @property
    def pending(self) -> str:
        """Bytes received after the last complete request."""
        return self._pending


# ---------------------------------------------------------------- LOGGER.mod stream
#
# open_abb's RAPID/LOGGER.mod runs in its own task next to SERVER.mod and streams to one client:
# "# 0 <date> <time> <timer> x y z q0 qx qy qz" (cartesian, TCP of SERVER.mod's current tool in
# its current work object) and "# 1 <date> <time> <timer> j1 .. j6" (joints). Each message is
# one SocketSend with no terminator: the '#' that *starts* a message is the only delimiter.
# <date> and <time> (CDate, CTime) are read once when the logger task starts; <timer> is the
# seconds since then (ClkRead).

LOGGER_PORT = 5001
LOGGER_START = "#"
LOGGER_CARTESIAN = 0
LOGGER_JOINTS = 1
# Number of values after the timer, per message kind of the standard LOGGER.mod. Forks add other
# kinds (e.g. "# 2" force/torque); those parse with any number of values.
LOGGER_VALUE_FIELDS: dict[int, int] = {LOGGER_CARTESIAN: 7, LOGGER_JOINTS: 6}
# Decimals LOGGER.mod writes (NumToStr): timer s 2, mm 1, quaternion 3, joints 2.
LOGGER_TIMER_DECIMALS = 2
LOGGER_MM_DECIMALS = 1
LOGGER_QUAT_DECIMALS = 3
LOGGER_DEG_DECIMALS = 2
# A RAPID string holds at most 80 characters; text this long without a '#' is not the stream.
MAX_LOGGER_MESSAGE_CHARS = 200

_LOGGER_DATE = re.compile(r"\d{4}-\d{1,2}-\d{1,2}")
_LOGGER_TIME = re.compile(r"\d{1,2}:\d{1,2}:\d{1,2}")


@dataclass(frozen=True)
class LoggerMessage:
    """One logger message: kind, the logger task's start date and time, its timer, the values."""

    kind: int
    date: str
    time: str
    timer_s: float
    values: tuple[float, ...]


def format_logger_message(message: LoggerMessage) -> str:
    """``"# K date time timer v1 .. vn"`` with LOGGER.mod's decimals; standard kinds only."""
    if message.kind == LOGGER_CARTESIAN:
        decimals = [LOGGER_MM_DECIMALS] * 3 + [LOGGER_QUAT_DECIMALS] * 4
    elif message.kind == LOGGER_JOINTS:
        decimals = [LOGGER_DEG_DECIMALS] * 6
    else:
        raise ValueError(f"logger message kind {message.kind} is not 0 or 1")
    if len(message.values) != len(decimals):
        raise ValueError(f"kind {message.kind} carries {len(decimals)} values")
    if not (_LOGGER_DATE.fullmatch(message.date) and _LOGGER_TIME.fullmatch(message.time)):
        raise ValueError(f"date/time {message.date!r} {message.time!r} not CDate/CTime format")
    timer = _format_number(message.timer_s, LOGGER_TIMER_DECIMALS)
    numbers = format_numbers(message.values, decimals)
    return f"{LOGGER_START} {message.kind} {message.date} {message.time} {timer} {numbers}"


def parse_logger_message(text: str) -> LoggerMessage:
    """Parse one message (leading '#' included; surrounding whitespace and newlines allowed)."""
    body = text.strip()
    if not body.startswith(LOGGER_START) or LOGGER_START in body[1:]:
        raise AbbProtocolError(f"not one logger message: {text!r}")
    fields = body[1:].split()
    if len(fields) < 4:
        raise AbbProtocolError(f"logger message too short: {text!r}")
    kind_text, date, clock_time, timer_text, *value_texts = fields
    try:
        kind = int(kind_text)
        timer_s = float(timer_text)
        values = tuple(float(field) for field in value_texts)
    except ValueError as error:
        raise AbbProtocolError(f"unreadable field in logger message {text!r}") from error
    if not (_LOGGER_DATE.fullmatch(date) and _LOGGER_TIME.fullmatch(clock_time)):
        raise AbbProtocolError(f"no CDate/CTime fields in logger message {text!r}")
    if not (math.isfinite(timer_s) and all(math.isfinite(value) for value in values)):
        raise AbbProtocolError(f"non-finite field in logger message {text!r}")
    expected = LOGGER_VALUE_FIELDS.get(kind)
    if expected is not None and len(values) != expected:
        raise AbbProtocolError(f"logger kind {kind} needs {expected} values: {text!r}")
    return LoggerMessage(kind, date, clock_time, timer_s, values)


class LoggerSplitter:
    """Cuts the logger byte stream into messages at each leading '#', whatever the segmentation.

    A message is known complete only when the next '#' arrives, so each one is returned with the
    receive time of the chunk that delivered its *last* byte (not the one that framed it). Text
    before the first '#', and a message cut off at `max_message_chars`, are returned as they are
    so the caller counts them as bad.
    """

    def __init__(self, max_message_chars: int = MAX_LOGGER_MESSAGE_CHARS) -> None:
        self._pending = ""
        self._pending_ns = 0
        self._max_message_chars = max_message_chars

    def feed(self, data: bytes, t_ns: int) -> list[tuple[str, int]]:
        """Add bytes received at `t_ns`; return the (message, last-byte time) pairs they end."""
        messages: list[tuple[str, int]] = []
        for index, part in enumerate(data.decode("ascii", errors="replace").split(LOGGER_START)):
            if index > 0:
                self._emit(messages)
                self._pending = LOGGER_START
                self._pending_ns = t_ns
            if part:
                self._pending += part
                self._pending_ns = t_ns
            if len(self._pending) > self._max_message_chars:
                self._emit(messages)
                self._pending = ""
        return messages

    def _emit(self, messages: list[tuple[str, int]]) -> None:
        text = self._pending.strip()
        if text:
            messages.append((text, self._pending_ns))

    @property
    def pending(self) -> str:
        """Text of the message in progress (complete or not: only the next '#' tells)."""
        return self._pending
