"""Host driver for the whisker sensor board, over any pyserial URL (device, pty, socket://).

A reader thread owns the port: it decodes the 500 Hz stream, hands frames to the caller's
callback, routes command replies back to the waiting caller, counts every defect of the link,
and reopens the port with backoff when it disappears (USB unplug, pty closed, TCP drop).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import serial
from serial.urlhandler import protocol_socket

from bellabot.common.backoff import Backoff
from bellabot.common.devices import serial_link
from bellabot.common.devices.framing import (
    FrameError,
    PacketSplitter,
    ProtocolError,
    decode_packet,
    encode_packet,
)
from bellabot.common.devices.sensor_board import codec as sensor_board
from bellabot.common.devices.sensor_board.codec import (
    BoardIdentity,
    SensorAck,
    SensorCommand,
    SensorFrame,
    SensorMessage,
    SensorNak,
    SensorReply,
)
from bellabot.common.devices.sensor_board.config import BAUDRATE
from bellabot.common.devices.serial_link import (
    READ_CHUNK_BYTES,
    REQUEST_ATTEMPTS,
    BoardRefusedError,
    read_available,
)
from bellabot.common.devices.threads import joined

log = logging.getLogger("bellabot.whiskers")

MAX_BACKOFF_FACTOR = 10  # reconnect backoff doubles up to this multiple of the base backoff
JOIN_TIMEOUT_S = 2.0

FrameCallback = Callable[[SensorFrame, int], None]
_STREAM_KIND = int(SensorMessage.STREAM)
# Port classes (exactly these, not wrappers such as spy://) whose descriptor carries the board's
# bytes unaltered, so a plain os.read() suffices.
_RAW_PORTS = (serial.Serial, protocol_socket.Serial)


@dataclass
class LinkCounters:
    """Link health since the driver was made; SensorBoardDriver.counters() gives a snapshot."""

    frames: int = 0  # STREAM frames decoded and delivered
    crc_errors: int = 0  # packets whose CRC failed
    framing_errors: int = 0  # COBS failures, runt packets, runs too long to be a packet
    protocol_errors: int = 0  # CRC-valid packets that are not a valid message
    seq_gaps: int = 0  # frames missing according to the board's sequence counter
    reconnects: int = 0  # times the port was reopened after being lost
    bytes: int = 0  # bytes received
    partial_after_open: int = 0  # undecodable first packet after (re)opening: joined mid-packet
    callback_errors: int = 0  # exceptions raised by on_frame


class SensorBoardError(BoardRefusedError):
    """The board refused a command (NAK)."""

    def __init__(self, command: SensorCommand, code: int) -> None:
        super().__init__("sensor board", command, code, sensor_board.SensorErrorCode)


class SensorLinkError(ConnectionError):
    """No usable reply: the link is down or the board did not answer after a retry."""


class SensorBoard(Protocol):
    """What the whisker service needs from a sensor board backend (frames go to the callback
    it was made with, on the backend's own thread)."""

    def connect(self) -> BoardIdentity: ...

    def counters(self) -> LinkCounters: ...

    def close(self) -> None: ...


BoardFactory = Callable[[FrameCallback], SensorBoard]


@dataclass
class _PendingRequest:
    tag: int
    done: threading.Event
    reply: SensorReply | None = None


class SensorBoardDriver:
    """Whisker sensor board over pyserial; frames go to ``on_frame(frame, t_host_ns)``.

    ``t_host_ns`` is time.monotonic_ns() when the bytes of the frame were read. The callback
    runs on the reader thread and must return quickly (the stream is 500 frames/s).
    ``read_timeout_s`` bounds each wait for input and each wait for a command reply.
    """

    def __init__(
        self,
        url: str,
        baudrate: int = BAUDRATE,
        read_timeout_s: float = 0.2,
        reconnect_backoff_s: float = 0.2,
        *,
        on_frame: FrameCallback | None = None,
    ) -> None:
        self._url = url
        self._baudrate = baudrate
        self._read_timeout_s = read_timeout_s
        self._reconnect_backoff_s = reconnect_backoff_s
        self._on_frame = on_frame
        self._port_lock = threading.Lock()  # guards _port swaps and writes
        self._port: serial.SerialBase | None = None
        self._command_lock = threading.Lock()  # one request/response at a time
        self._state_lock = threading.Lock()  # guards the fields below
        self._counters = LinkCounters()
        self._pending: _PendingRequest | None = None
        self._tag = 0
        self._want_stream = False
        self._expected_seq: int | None = None
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._splitter = PacketSplitter()
        self._overflows_seen = 0
        self._expect_partial = False

    def open(self) -> None:
        """Open the port (raises SensorLinkError if it cannot) and start the reader thread."""
        if self._reader is not None:
            raise RuntimeError("driver already open")
        try:
            port = self._open_port()
        except (serial.SerialException, OSError) as exc:
            raise SensorLinkError(f"cannot open {self._url}: {exc}") from exc
        self._install(port)
        self._stop.clear()
        self._reader = threading.Thread(
            target=self._run, args=(port,), name="bellabot-sensor-reader", daemon=True
        )
        self._reader.start()
        log.info("sensor board link open on %s", self._url)

    def connect(self) -> BoardIdentity:
        """Open the link, identify the board and start its stream. On any failure the link is
        closed again, so a later connect starts afresh. Once connected the driver keeps the link
        itself: a lost port is reopened with backoff and the stream resumed."""
        try:
            self.open()
            identity = self.identify()
            self.start_stream()
        except (SensorLinkError, SensorBoardError):
            self.close()
            raise
        return identity

    def identify(self) -> BoardIdentity:
        reply = self._request(SensorCommand.IDENTIFY)
        if not isinstance(reply, BoardIdentity):
            raise SensorLinkError(f"IDENTIFY answered with {reply!r}")
        return reply

    def start_stream(self) -> None:
        """Ask for the stream; the wish survives reconnects until stop_stream()."""
        with self._state_lock:
            self._want_stream = True
            self._expected_seq = None
        self._request_ack(SensorCommand.START_STREAM)

    def stop_stream(self) -> None:
        with self._state_lock:
            self._want_stream = False
        self._request_ack(SensorCommand.STOP_STREAM)

    def counters(self) -> LinkCounters:
        with self._state_lock:
            return dataclasses.replace(self._counters)

    def close(self) -> None:
        """Stop the reader thread and close the port."""
        self._stop.set()
        if self._reader is not None:
            joined(self._reader, JOIN_TIMEOUT_S, log, "sensor reader thread")
            self._reader = None
        self._drop_port()
        log.info("sensor board link closed")

    def _open_port(self) -> serial.SerialBase:
        return serial_link.open_port(self._url, self._baudrate, self._read_timeout_s)

    def _install(self, port: serial.SerialBase) -> None:
        self._splitter.reset()
        self._expect_partial = True
        with self._port_lock:
            self._port = port

    def _drop_port(self) -> None:
        with self._port_lock:
            port, self._port = self._port, None
        serial_link.close_port(port, self._url, log)

    def _write(self, data: bytes) -> None:
        with self._port_lock:
            if self._port is None:
                raise SensorLinkError(f"link to {self._url} is down")
            try:
                self._port.write(data)
            except (serial.SerialException, OSError) as exc:
                raise SensorLinkError(f"write to {self._url} failed: {exc}") from exc

    def _next_tag(self) -> int:
        with self._state_lock:
            self._tag = (self._tag + 1) % 256
            return self._tag

    def _request(self, command: SensorCommand) -> SensorReply:
        """Send a command and wait for the reply with its tag; retry once on silence."""
        with self._command_lock:
            for attempt in range(1, REQUEST_ATTEMPTS + 1):
                pending = _PendingRequest(self._next_tag(), threading.Event())
                with self._state_lock:
                    self._pending = pending
                try:
                    self._write(encode_packet(sensor_board.pack_command(pending.tag, command)))
                    answered = pending.done.wait(self._read_timeout_s)
                finally:
                    with self._state_lock:
                        self._pending = None
                if answered and pending.reply is not None:
                    reply = pending.reply
                    break
                log.warning("no reply to %s (attempt %d)", command.name, attempt)
            else:
                raise SensorLinkError(f"no reply to {command.name} after {REQUEST_ATTEMPTS} tries")
        if isinstance(reply, SensorNak):
            raise SensorBoardError(command, reply.code)
        return reply

    def _request_ack(self, command: SensorCommand) -> None:
        reply = self._request(command)
        if reply != SensorAck(command):
            raise SensorLinkError(f"{command.name} answered with {reply!r}")

    def _run(self, port: serial.SerialBase) -> None:
        active: serial.SerialBase | None = port
        while not self._stop.is_set():
            if active is None:
                active = self._reconnect()
                continue
            try:
                chunk = self._read(active)
            except (serial.SerialException, OSError, ValueError) as exc:
                log.warning("sensor board link on %s lost: %s", self._url, exc)
                self._drop_port()
                active = None
                continue
            if chunk:
                self._ingest(chunk, time.monotonic_ns())

    def _read(self, port: serial.SerialBase) -> bytes:
        """Wait up to the read timeout for input; everything received so far (maybe b"").

        A frame arrives every 2 ms, so for device, pty and socket ports this is one select and
        one read on the descriptor (pyserial's read adds two selects per call); other URL kinds
        go through pyserial. Readable but empty means the other end is gone, as in pyserial.
        """
        if type(port) not in _RAW_PORTS:
            return read_available(port, self._read_timeout_s)
        fd = port.fileno()
        ready, _, _ = select.select([fd], [], [], self._read_timeout_s)
        if not ready:
            return b""
        try:
            chunk = os.read(fd, READ_CHUNK_BYTES)
        except BlockingIOError:
            return b""
        if not chunk:
            raise serial.SerialException(f"{self._url} reports input but gave none (disconnected)")
        return chunk

    def _reconnect(self) -> serial.SerialBase | None:
        """Reopen with doubling backoff until it works or close() is called."""
        backoff = Backoff(self._reconnect_backoff_s, MAX_BACKOFF_FACTOR * self._reconnect_backoff_s)
        while not self._stop.wait(backoff.next_s()):
            try:
                port = self._open_port()
            except (serial.SerialException, OSError) as exc:
                log.debug("reopening %s failed: %s", self._url, exc)
                continue
            self._install(port)
            with self._state_lock:
                self._counters.reconnects += 1
                resume = self._want_stream
            log.info("sensor board link on %s reconnected (resume stream: %s)", self._url, resume)
            if resume:
                self._send_unanswered(SensorCommand.START_STREAM)
            return port
        return None

    def _send_unanswered(self, command: SensorCommand) -> None:
        """Fire a command from the reader thread; its reply matches no pending request."""
        try:
            self._write(encode_packet(sensor_board.pack_command(self._next_tag(), command)))
        except SensorLinkError as exc:
            log.debug("could not send %s: %s", command.name, exc)

    def _ingest(self, chunk: bytes, t_host_ns: int) -> None:
        packets = self._splitter.feed(chunk)
        with self._state_lock:
            self._counters.bytes += len(chunk)
            if self._splitter.overflows != self._overflows_seen:
                self._counters.framing_errors += self._splitter.overflows - self._overflows_seen
                self._overflows_seen = self._splitter.overflows
        for packet in packets:
            try:
                payload = decode_packet(packet)
            except FrameError as exc:
                self._count_bad_packet(exc)
                continue
            self._expect_partial = False
            if payload[0] == _STREAM_KIND:
                self._deliver(payload, t_host_ns)
            else:
                self._route_reply(payload)

    def _count_bad_packet(self, exc: FrameError) -> None:
        log.debug("bad packet from sensor board: %s", exc)
        with self._state_lock:
            if self._expect_partial:
                self._counters.partial_after_open += 1
            elif exc.kind == "crc":
                self._counters.crc_errors += 1
            else:
                self._counters.framing_errors += 1
        self._expect_partial = False

    def _count_malformed(self, what: str, exc: ProtocolError) -> None:
        log.debug("malformed %s: %s", what, exc)
        with self._state_lock:
            self._counters.protocol_errors += 1

    def _deliver(self, payload: bytes, t_host_ns: int) -> None:
        try:
            frame = sensor_board.unpack_stream_frame(payload)
        except ProtocolError as exc:
            self._count_malformed("STREAM frame", exc)
            return
        with self._state_lock:
            expected = self._expected_seq
            if expected is not None and frame.seq != expected:
                self._counters.seq_gaps += sensor_board.missing_frames(expected, frame.seq)
            self._expected_seq = (frame.seq + 1) % sensor_board.SEQ_MODULUS
            self._counters.frames += 1
        if self._on_frame is None:
            return
        try:
            self._on_frame(frame, t_host_ns)
        except Exception:
            with self._state_lock:
                self._counters.callback_errors += 1
                first = self._counters.callback_errors == 1
            if first:
                log.exception("on_frame callback failed (further failures are only counted)")

    def _route_reply(self, payload: bytes) -> None:
        try:
            tag, reply = sensor_board.parse_reply(payload)
        except ProtocolError as exc:
            self._count_malformed("reply", exc)
            return
        with self._state_lock:
            pending = self._pending
            if pending is None or pending.tag != tag or pending.done.is_set():
                log.debug("reply %r with tag %d matches no request", reply, tag)
                return
            pending.reply = reply
            pending.done.set()
