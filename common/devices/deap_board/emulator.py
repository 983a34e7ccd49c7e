"""The emulated DEAP high-voltage board: the real wire protocol over a ByteLinkServer, its
hardware voltage limit, output lag and command watchdog. The host-side driver cannot tell it from
the hardware."""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from bellabot.common.devices.deap_board import codec as deap_board
from bellabot.common.devices.deap_board.codec import (
    DeapCommand,
    DeapCommandError,
    DeapErrorCode,
    DeapIdentity,
    DeapRequest,
    DeapStatus,
    SetVoltagesRequest,
    SetWatchdogRequest,
)
from bellabot.common.devices.framing import (
    FrameError,
    PacketSplitter,
    ProtocolError,
    decode_packet,
    encode_packet,
)
from bellabot.common.devices.transport import ByteLinkServer
from bellabot.common.science.actuator import BOARD_MAX_V

log = logging.getLogger("bellabot.sim")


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
        vmax_hw_v: float = BOARD_MAX_V,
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

    def output(self) -> tuple[np.ndarray, bool]:
        """Output volts per channel and whether HV is on, both at this instant, for the world
        model (one lock and one clock reading per world step)."""
        with self._lock:
            self._advance(time.monotonic())
            return self._measured.copy(), self._hv_enabled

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
            return deap_board.REPLIES.pack_nak(exc.tag, exc.command, exc.code)
        except ProtocolError as exc:
            log.debug("DEAP emulator dropped an untagged packet: %s", exc)
            return None
        if request.command is DeapCommand.GET_STATUS:
            return deap_board.pack_status(request.tag, self._status())
        if request.command is DeapCommand.IDENTIFY:
            return deap_board.REPLIES.pack_identity(request.tag, self.identity)
        return deap_board.REPLIES.pack_ack(request.tag, request.command)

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
