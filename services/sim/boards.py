"""Emulated sensor and DEAP boards that speak the real wire protocols over a ByteLinkServer.

The host-side drivers cannot tell them from the hardware: same framing, same messages, same
timing behaviour (500 Hz stream on absolute deadlines, DEAP watchdog and output lag), plus
fault injection hooks that tests use to prove the drivers cope.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np
from cobs import cobs

from bellabot.common.protocols import deap_board, sensor_board
from bellabot.common.protocols.deap_board import (
    DeapCommand,
    DeapCommandError,
    DeapErrorCode,
    DeapIdentity,
    DeapRequest,
    DeapStatus,
    SetVoltagesRequest,
    SetWatchdogRequest,
)
from bellabot.common.protocols.framing import (
    FrameError,
    PacketSplitter,
    ProtocolError,
    decode_packet,
    encode_packet,
)
from bellabot.common.protocols.sensor_board import (
    BoardIdentity,
    SensorCommand,
    SensorCommandError,
    SensorFrame,
)
from bellabot.services.sim.transport import ByteLinkServer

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


class SensorBoardEmulator:
    """Whisker sensor board: streams ``sample()`` at ``rate_hz`` while the host asks it to.

    Takes ownership of ``link``: start() starts it, stop() closes it.
    """

    def __init__(
        self,
        n_whiskers: int,
        sample: SampleFn,
        rate_hz: float = 500.0,
        *,
        link: ByteLinkServer,
        serial_number: int = 1,
        firmware: str = "bellabot-sensor-emulator 1.0",
    ) -> None:
        if not 1 <= n_whiskers <= sensor_board.MAX_WHISKERS:
            raise ValueError(f"n_whiskers must be 1..{sensor_board.MAX_WHISKERS}")
        if not 0 < rate_hz <= 10_000:
            raise ValueError("rate_hz must be in (0, 10000]")
        self._n = n_whiskers
        self._sample = sample
        self._rate_hz = rate_hz
        self._link = link
        self.identity = BoardIdentity(firmware, n_whiskers, round(rate_hz), serial_number)
        self._splitter = PacketSplitter()
        self._cond = threading.Condition()
        self._streaming = False
        self._stopping = False
        self._seq = 0
        self._drop_next = False
        self._corrupt_next = False
        self._frames_sent = 0
        self._deadline_skips = 0
        self._boot_ns = time.perf_counter_ns()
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

    @property
    def deadline_skips(self) -> int:
        """Sample deadlines skipped because the emulator fell too far behind."""
        with self._cond:
            return self._deadline_skips

    def start(self) -> None:
        self._link.start(self._on_bytes)
        self._thread = threading.Thread(
            target=self._run, name="bellabot-sim-sensor-board", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(STOP_TIMEOUT_S)
            if self._thread.is_alive():
                log.error("sensor board emulator thread did not stop")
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

    def _run(self) -> None:
        try:
            while self._wait_for_streaming():
                self._stream()
        except Exception:
            log.exception("sensor board emulator crashed")

    def _wait_for_streaming(self) -> bool:
        with self._cond:
            while not (self._streaming or self._stopping):
                self._cond.wait()
            return not self._stopping

    def _stream(self) -> None:
        """Emit frames on absolute deadlines until streaming stops."""
        period_s = 1.0 / self._rate_hz
        deadline = time.perf_counter()
        while True:
            with self._cond:
                if self._stopping or not self._streaming:
                    return
                now = time.perf_counter()
                if now < deadline:
                    self._cond.wait(deadline - now)
                    continue
                due = math.floor((now - deadline) / period_s) + 1
                if due > MAX_CATCH_UP_FRAMES:
                    skipped = due - MAX_CATCH_UP_FRAMES
                    deadline += skipped * period_s
                    self._deadline_skips += skipped
                    log.debug("sensor emulator %d frames due, skipped %d", due, skipped)
            self._emit_frame()
            deadline += period_s

    def _emit_frame(self) -> None:
        with self._cond:
            seq = self._seq
            self._seq = (seq + 1) % sensor_board.SEQ_MODULUS
            drop, self._drop_next = self._drop_next, False
            corrupt, self._corrupt_next = self._corrupt_next, False
        hall, angle_deg = self._sample()
        t_device_us = (time.perf_counter_ns() - self._boot_ns) // 1000
        if drop:
            return
        full_scale = sensor_board.HALL_FULL_SCALE_COUNTS
        frame = SensorFrame(
            seq=seq,
            t_device_us=t_device_us,
            hall=np.clip(np.rint(hall), -full_scale, full_scale).astype(np.int16),
            angle_deg=np.clip(
                angle_deg, -sensor_board.ANGLE_LIMIT_DEG, sensor_board.ANGLE_LIMIT_DEG
            ),
        )
        if frame.hall.shape != (self._n, 2) or frame.angle_deg.shape != (self._n,):
            raise ValueError(f"sample() gave hall {frame.hall.shape}, angle {angle_deg.shape}")
        packet = encode_packet(sensor_board.pack_stream_frame(frame))
        if corrupt:
            packet = flip_payload_bit(packet, CORRUPT_BYTE_INDEX)
        self._link.send(packet)
        with self._cond:
            self._frames_sent += 1

    def _on_bytes(self, data: bytes) -> None:
        for packet in self._splitter.feed(data):
            try:
                reply = self._reply_to(decode_packet(packet))
            except (FrameError, ProtocolError) as exc:
                log.debug("sensor emulator ignored a bad packet: %s", exc)
                continue
            self._link.send(encode_packet(reply))

    def _reply_to(self, payload: bytes) -> bytes:
        try:
            tag, command = sensor_board.parse_command(payload)
        except SensorCommandError as exc:
            return sensor_board.pack_nak(exc.tag, exc.command, exc.code)
        if command is SensorCommand.IDENTIFY:
            return sensor_board.pack_identity(tag, self.identity)
        with self._cond:
            self._streaming = command is SensorCommand.START_STREAM
            self._cond.notify_all()
        return sensor_board.pack_ack(tag, command)


class DeapBoardEmulator:
    """DEAP HV board: setpoints, hardware Vmax, first-order output lag, command watchdog.

    The state evolves analytically on every access, so the watchdog trips at exactly the
    instant ``watchdog_ms`` after the last command without a timer thread. Takes ownership of
    ``link``: start() starts it, stop() closes it.
    """

    def __init__(
        self,
        n_channels: int,
        link: ByteLinkServer,
        vmax_hw_v: float = 4000.0,
        lag_s: float = 0.02,
        *,
        watchdog_ms: int = deap_board.DEFAULT_WATCHDOG_MS,
        serial_number: int = 1,
        firmware: str = "bellabot-deap-emulator 1.0",
    ) -> None:
        if not 1 <= n_channels <= deap_board.MAX_CHANNELS:
            raise ValueError(f"n_channels must be 1..{deap_board.MAX_CHANNELS}")
        if not 0 < vmax_hw_v <= deap_board.U16_MAX:
            raise ValueError(f"vmax_hw_v must be in (0, {deap_board.U16_MAX}]")
        if lag_s <= 0:
            raise ValueError("lag_s must be positive")
        self._link = link
        self._vmax_hw_v = vmax_hw_v
        self._lag_s = lag_s
        self.identity = DeapIdentity(firmware, n_channels, int(vmax_hw_v), serial_number)
        self._splitter = PacketSplitter()
        self._lock = threading.Lock()
        self._hv_enabled = False
        self._tripped = False
        self._watchdog_ms = watchdog_ms
        self._setpoints = np.zeros(n_channels)
        self._measured = np.zeros(n_channels)
        self._t_state = time.monotonic()
        self._t_last_command = self._t_state
        self._commands_received = 0

    @property
    def hv_enabled(self) -> bool:
        with self._lock:
            self._advance(time.monotonic())
            return self._hv_enabled

    @property
    def watchdog_tripped(self) -> bool:
        with self._lock:
            self._advance(time.monotonic())
            return self._tripped

    @property
    def commands_received(self) -> int:
        """Packets with a valid CRC, whatever they asked for."""
        with self._lock:
            return self._commands_received

    def measured_voltages(self) -> np.ndarray:
        """Output volts per channel now, for the world model."""
        with self._lock:
            self._advance(time.monotonic())
            return self._measured.copy()

    def setpoints(self) -> np.ndarray:
        with self._lock:
            self._advance(time.monotonic())
            return self._setpoints.copy()

    def start(self) -> None:
        with self._lock:
            self._t_state = self._t_last_command = time.monotonic()
        self._link.start(self._on_bytes)

    def stop(self) -> None:
        self._link.close()

    def _evolve_to(self, t: float) -> None:
        """First-order lag of the outputs toward the setpoints over [t_state, t]."""
        if t <= self._t_state:
            return
        decay = math.exp(-(t - self._t_state) / self._lag_s)
        self._measured = self._setpoints + (self._measured - self._setpoints) * decay
        self._t_state = t

    def _advance(self, now: float) -> None:
        """Bring the state to ``now``, tripping the watchdog at its exact deadline if missed."""
        trip_at = self._t_last_command + self._watchdog_ms / 1000.0
        if self._hv_enabled and now >= trip_at:
            self._evolve_to(trip_at)
            self._hv_enabled = False
            self._tripped = True
            self._setpoints[:] = 0.0
            log.warning("DEAP emulator watchdog tripped: no command for %d ms", self._watchdog_ms)
        self._evolve_to(now)

    def _on_bytes(self, data: bytes) -> None:
        for packet in self._splitter.feed(data):
            try:
                payload = decode_packet(packet)
            except FrameError as exc:
                log.debug("DEAP emulator ignored a bad packet: %s", exc)
                continue
            with self._lock:
                now = time.monotonic()
                self._advance(now)
                self._commands_received += 1
                self._t_last_command = now
                reply = self._execute(payload)
            if reply is not None:
                self._link.send(encode_packet(reply))

    def _status(self) -> DeapStatus:
        return DeapStatus(
            hv_enabled=self._hv_enabled,
            watchdog_tripped=self._tripped,
            vmax_v=int(self._vmax_hw_v),
            watchdog_ms=self._watchdog_ms,
            setpoints_v=self._setpoints.copy(),
            measured_v=self._measured.copy(),
        )

    def _execute(self, payload: bytes) -> bytes | None:
        """Apply one command to the state (lock held); the reply, or None if untagged."""
        try:
            request = deap_board.parse_command(payload)
            self._apply(request)
        except DeapCommandError as exc:
            log.info("DEAP emulator NAK: %s", exc)
            return deap_board.pack_nak(exc.tag, exc.command, exc.code)
        except ProtocolError as exc:
            log.debug("DEAP emulator dropped an untagged packet: %s", exc)
            return None
        if request.command is DeapCommand.GET_STATUS:
            return deap_board.pack_status(request.tag, self._status())
        if request.command is DeapCommand.IDENTIFY:
            return deap_board.pack_identity(request.tag, self.identity)
        return deap_board.pack_ack(request.tag, request.command)

    def _apply(self, request: DeapRequest) -> None:
        def refuse(code: DeapErrorCode) -> DeapCommandError:
            return DeapCommandError(request.tag, request.command, code)

        if isinstance(request, SetVoltagesRequest):
            if len(request.volts) != len(self._setpoints):
                raise refuse(DeapErrorCode.CHANNEL_COUNT)
            if request.volts.max() > self._vmax_hw_v:
                raise refuse(DeapErrorCode.OVER_VOLTAGE)
            if not self._hv_enabled and request.volts.any():
                raise refuse(DeapErrorCode.HV_OFF)
            self._setpoints[:] = request.volts
        elif isinstance(request, SetWatchdogRequest):
            if not deap_board.WATCHDOG_MIN_MS <= request.watchdog_ms <= deap_board.WATCHDOG_MAX_MS:
                raise refuse(DeapErrorCode.BAD_VALUE)
            self._watchdog_ms = request.watchdog_ms
        elif request.command is DeapCommand.HV_ENABLE and not self._hv_enabled:
            self._hv_enabled = True
            self._tripped = False
            self._setpoints[:] = 0.0
        elif request.command is DeapCommand.HV_DISABLE:
            self._hv_enabled = False
            self._setpoints[:] = 0.0
