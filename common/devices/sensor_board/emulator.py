"""The emulated sensor board: the real wire protocol over a ByteLinkServer (pty or TCP), a 500 Hz
stream on absolute deadlines, and fault injection hooks that tests use to prove the driver copes.
The host-side driver cannot tell it from the hardware.

The stream is paced by the board's own thread, or by its owner: the emulated rig's world thread
steps at the board's rate and hands each step's sample over as it is made (offer()), so the
board sends each sample once, when it exists, with no second thread waking per frame."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np
from cobs import cobs

from bellabot.common.devices import framing
from bellabot.common.devices.sensor_board import codec as sensor_board
from bellabot.common.devices.sensor_board.codec import (
    BoardIdentity,
    SensorCommand,
    SensorCommandError,
    SensorFrame,
)
from bellabot.common.devices.threads import joined
from bellabot.common.devices.transport import ByteLinkServer
from bellabot.common.science.clamp import clamp

log = logging.getLogger("bellabot.sim")

# Frames the stream may emit back-to-back after a scheduling stall (100 ms of backlog, as a real
# board's USB buffer would hold); only older deadlines are skipped.
MAX_CATCH_UP_FRAMES = 50
# Byte of the unstuffed packet the corruption fault flips (inside the whisker data for any n>=1).
CORRUPT_BYTE_INDEX = sensor_board.STREAM_HEADER.size
STOP_TIMEOUT_S = 2.0

SampleFn = Callable[[], tuple[np.ndarray, np.ndarray]]


def flip_payload_bit(packet: bytes, byte_index: int, bit: int = 0) -> bytes:
    """The same encoded packet with one bit flipped after unstuffing: a sure CRC failure."""
    body = bytearray(cobs.decode(packet.rstrip(b"\x00")))
    body[byte_index] ^= 1 << bit
    return cobs.encode(bytes(body)) + b"\x00"


def _board_counts(hall: np.ndarray) -> np.ndarray:
    """The sample's Hall counts as the board's ADC gives them: int16 within ±full scale (counts
    already int16, as the sim's world makes them, need only their floor)."""
    full_scale = sensor_board.HALL_FULL_SCALE_COUNTS
    if hall.dtype == np.int16:
        return np.maximum(hall, np.int16(-full_scale))
    return clamp(np.rint(hall), -full_scale, full_scale).astype(np.int16)


class SensorBoardEmulator:
    """Whisker sensor board: streams ``sample()`` at ``rate_hz`` while the host asks it to, or,
    with ``sample`` None, each sample its owner offers at that rate, written to the link
    ``frames_per_write`` frames at a time (a USB serial bridge hands the host what arrived in
    its latency timer's window, not each frame on its own).

    Takes ownership of ``link``: start() starts it, stop() closes it.
    """

    def __init__(
        self,
        n_whiskers: int,
        sample: SampleFn | None,
        rate_hz: float = 500.0,
        *,
        link: ByteLinkServer,
        serial_number: int = 1,
        firmware: str = "bellabot-sensor-emulator 1.0",
        frames_per_write: int = 1,
    ) -> None:
        if not 1 <= n_whiskers <= sensor_board.MAX_WHISKERS:
            raise ValueError(f"n_whiskers must be 1..{sensor_board.MAX_WHISKERS}")
        if not 0 < rate_hz <= 10_000:
            raise ValueError("rate_hz must be in (0, 10000]")
        if frames_per_write < 1:
            raise ValueError("frames_per_write must be at least 1")
        self._n = n_whiskers
        self._sample = sample
        self._rate_hz = rate_hz
        self._link = link
        self.identity = BoardIdentity(firmware, n_whiskers, round(rate_hz), serial_number)
        self._splitter = framing.PacketSplitter()
        self._cond = threading.Condition()
        self._streaming = False
        self._stopping = False
        self._seq = 0
        self._drop_next = False
        self._corrupt_next = False
        self._frames_sent = 0
        # Offered frames not yet written (the owner's thread alone offers).
        self._frames_per_write = frames_per_write
        self._unwritten: list[bytes] = []
        self._boot_ns = time.monotonic_ns()
        self._thread: threading.Thread | None = None

    @property
    def streaming(self) -> bool:
        with self._cond:
            return self._streaming

    @property
    def frames_sent(self) -> int:
        """Frames handed to the link (dropped-by-fault frames excluded)."""
        with self._cond:
            return self._frames_sent

    def start(self) -> None:
        self._link.start(self._on_bytes)
        if self._sample is None:
            return
        self._thread = threading.Thread(
            target=self._run, args=(self._sample,), name="bellabot-sim-sensor-board", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            joined(self._thread, STOP_TIMEOUT_S, log, "sensor board emulator thread")
            self._thread = None
        self._link.close()

    def corrupt_next_frame(self) -> None:
        """Flip one bit in the next frame after its CRC was computed."""
        with self._cond:
            self._corrupt_next = True

    def drop_next_frame(self) -> None:
        """Consume the next sequence number without sending the frame."""
        with self._cond:
            self._drop_next = True

    def offer(self, hall: np.ndarray, angle_deg: np.ndarray, at_s: float) -> None:
        """The owner's sample for the frame due at `at_s` (time.monotonic): sent if the host has
        the stream on, with the frames offered before it once `frames_per_write` are waiting;
        dropped as a board not streaming drops its samples (with any still waiting)."""
        with self._cond:
            if self._stopping or not self._streaming:
                self._unwritten.clear()
                return
        packet = self._packet(at_s, hall, angle_deg)
        if packet is not None:
            self._unwritten.append(packet)
        if len(self._unwritten) >= self._frames_per_write:
            self._write(self._unwritten)
            self._unwritten = []

    def _run(self, sample: SampleFn) -> None:
        try:
            while self._wait_for_streaming():
                self._stream(sample)
        except Exception:
            log.exception("sensor board emulator crashed")

    def _wait_for_streaming(self) -> bool:
        with self._cond:
            while not (self._streaming or self._stopping):
                self._cond.wait()
            return not self._stopping

    def _stream(self, sample: SampleFn) -> None:
        """Emit frames on absolute deadlines until streaming stops."""
        period_s = 1.0 / self._rate_hz
        deadline = time.monotonic()
        while True:
            with self._cond:
                if self._stopping or not self._streaming:
                    return
                now = time.monotonic()
                if now < deadline:
                    self._cond.wait(deadline - now)
                    continue
                due = math.floor((now - deadline) / period_s) + 1
                if due > MAX_CATCH_UP_FRAMES:
                    skipped = due - MAX_CATCH_UP_FRAMES
                    deadline += skipped * period_s
                    log.debug("sensor emulator %d frames due, skipped %d", due, skipped)
            self._emit_frame(deadline, *sample())
            deadline += period_s

    def _emit_frame(self, deadline_s: float, hall: np.ndarray, angle_deg: np.ndarray) -> None:
        packet = self._packet(deadline_s, hall, angle_deg)
        if packet is not None:
            self._write([packet])

    def _write(self, packets: list[bytes]) -> None:
        """Frames' packets in one write to the link."""
        self._link.send(packets[0] if len(packets) == 1 else b"".join(packets))
        with self._cond:
            self._frames_sent += len(packets)

    def _packet(self, deadline_s: float, hall: np.ndarray, angle_deg: np.ndarray) -> bytes | None:
        """One frame's packet, stamped with its deadline as a real board stamps its sample with
        its timer (even when this process sends it late); None for a frame a fault drops."""
        with self._cond:
            seq = self._seq
            self._seq = (seq + 1) % sensor_board.SEQ_MODULUS
            drop, self._drop_next = self._drop_next, False
            corrupt, self._corrupt_next = self._corrupt_next, False
        t_device_us = max(0, int(deadline_s * 1e9) - self._boot_ns) // 1000
        if drop:
            return None
        limit_deg = sensor_board.ANGLE_LIMIT_DEG
        frame = SensorFrame(
            seq=seq,
            t_device_us=t_device_us,
            hall=_board_counts(hall),
            angle_deg=clamp(angle_deg, -limit_deg, limit_deg),
        )
        if frame.hall.shape != (self._n, 2) or frame.angle_deg.shape != (self._n,):
            raise ValueError(f"sample() gave hall {frame.hall.shape}, angle {angle_deg.shape}")
        packet = framing.encode_packet(sensor_board.pack_stream_frame(frame))
        return flip_payload_bit(packet, CORRUPT_BYTE_INDEX) if corrupt else packet

    def _on_bytes(self, data: bytes) -> None:
        for packet in self._splitter.feed(data):
            try:
                reply = self._reply_to(framing.decode_packet(packet))
            except (framing.FrameError, framing.ProtocolError) as exc:
                log.debug("sensor emulator ignored a bad packet: %s", exc)
                continue
            self._link.send(framing.encode_packet(reply))

    def _reply_to(self, payload: bytes) -> bytes:
        try:
            tag, command = sensor_board.parse_command(payload)
        except SensorCommandError as exc:
            return sensor_board.REPLIES.pack_nak(exc.tag, exc.command, exc.code)
        if command is SensorCommand.IDENTIFY:
            return sensor_board.REPLIES.pack_identity(tag, self.identity)
        with self._cond:
            self._streaming = command is SensorCommand.START_STREAM
            self._cond.notify_all()
        return sensor_board.REPLIES.pack_ack(tag, command)
