"""The deap service: whisking pattern → per-whisker voltage setpoints, within limits.

Runs its own 50 Hz loop (the board's watchdog needs a command at least every watchdog period, and
the pattern needs a smooth update). HV goes to zero when the commanded mode is off, when the
controller's lease runs out (its commands stopped), when the whisker stream goes silent, and on
shutdown.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.messages import DeapCmdMsg, DeapMode, DeapStateMsg, WhiskerFrameMsg
from bellabot.common.service import ServiceRuntime
from bellabot.common.whisking import SetpointLimiter, pattern_voltages
from bellabot.services.deap.driver import DeapBoardDriver, DeapBoardError, DeapLinkError


class DeapConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # pyserial URL of the DEAP board.
    url: str = "socket://127.0.0.1:5101"
    baudrate: int = Field(default=115200, gt=0)
    channels: int = Field(default=20, ge=1, le=255)
    # Safety: never command above this (V); the board's hardware limit is 4 kV.
    vmax_v: float = Field(default=4000.0, gt=0, le=4000)
    # Safety: largest setpoint change per second (V/s); protects the membranes from steps.
    slew_v_per_s: float = Field(default=60000.0, gt=0)
    # Volts that drive a whisker to full protraction (the actuator model's full scale).
    full_scale_v: float = Field(default=4000.0, gt=0, le=4000)
    # Whisk range of the actuators (±deg); patterns are clipped to it.
    range_deg: float = Field(default=20.0, gt=0, le=45)
    # Setpoint update rate; also feeds the board's watchdog.
    update_hz: float = Field(default=50.0, ge=5, le=500)
    # Safety: HV to zero when the whisker stream has been silent this long (s) while whisking.
    stream_silence_s: float = Field(default=1.0, gt=0, le=60)
    # The board's own watchdog (ms): HV drops there too if this service hangs.
    board_watchdog_ms: int = Field(default=500, ge=20, le=5000)


class DeapService:
    def __init__(self, runtime: ServiceRuntime, config: DeapConfig) -> None:
        self.runtime = runtime
        self.config = config
        self.state_out = runtime.outlet(runtime.keys.deap_state, block=False)
        self.lock = threading.Lock()
        self.command = DeapCmdMsg(mode=DeapMode.OFF)
        self.lease_until = 0.0
        self.last_frame = 0.0
        self.limiter = SetpointLimiter(config.channels, config.vmax_v, config.slew_v_per_s)
        self.driver = DeapBoardDriver(config.url, config.baudrate, vmax_v=config.vmax_v)
        self.link_up = False
        self.hv_on = False
        self.pattern_t0 = time.monotonic()
        self.lease_expired = False
        self.status = None
        self.thread = threading.Thread(target=self.loop, name="deap-loop", daemon=True)

    def on_command(self, command: DeapCmdMsg) -> None:
        with self.lock:
            if command.mode is DeapMode.WHISK and self.command.mode is not DeapMode.WHISK:
                self.pattern_t0 = time.monotonic()
            self.command = command
            self.lease_until = time.monotonic() + command.lease_s

    def on_frame(self, frame: WhiskerFrameMsg) -> None:
        self.last_frame = time.monotonic()

    def wanted(self, now: float) -> tuple[DeapMode, np.ndarray | None]:
        """The mode in force and the voltages it asks for (None = keep the last ones)."""
        with self.lock:
            command = self.command
            expired = command.mode is not DeapMode.OFF and now > self.lease_until
            silent = now - self.last_frame > self.config.stream_silence_s
        if expired and not self.lease_expired:
            self.runtime.log.warning("deap: controller lease expired; HV to zero")
        self.lease_expired = expired
        if expired or command.mode is DeapMode.OFF:
            return DeapMode.OFF, np.zeros(self.config.channels)
        if command.mode is DeapMode.WHISK and silent:
            self.runtime.limited.warning("silent", "deap: whisker stream silent; HV to zero")
            return DeapMode.OFF, np.zeros(self.config.channels)
        if command.mode is DeapMode.HOLD:
            return DeapMode.HOLD, None
        volts = pattern_voltages(
            now - self.pattern_t0,
            self.config.channels,
            command.frequency_hz,
            command.amplitude_deg,
            self.config.range_deg,
            self.config.full_scale_v,
        )
        return DeapMode.WHISK, volts

    def apply(self, mode: DeapMode, volts: np.ndarray | None, dt: float) -> None:
        if mode is DeapMode.OFF:
            self.limiter.reset()
            if self.hv_on:
                self.driver.set_voltages(np.zeros(self.config.channels))
                self.driver.disable_hv()
                self.hv_on = False
            self.status = self.driver.status()
            return
        if not self.hv_on:
            self.driver.enable_hv()
            self.hv_on = True
        if volts is not None:
            self.driver.set_voltages(self.limiter.step(volts, dt))
        self.status = self.driver.status()

    def loop(self) -> None:
        period = 1.0 / self.config.update_hz
        last = time.monotonic()
        while not self.runtime.stop.is_set():
            now = time.monotonic()
            try:
                if not self.link_up:
                    self.connect()
                if self.link_up:
                    mode, volts = self.wanted(now)
                    self.apply(mode, volts, now - last)
            except (DeapLinkError, DeapBoardError) as exc:
                self.runtime.limited.warning("link", f"deap: board link problem: {exc}")
                self.link_up = False
                self.hv_on = False
                self.driver.close()
                self.driver = DeapBoardDriver(
                    self.config.url, self.config.baudrate, vmax_v=self.config.vmax_v
                )
            last = now
            self.runtime.stop.wait(max(0.0, period - (time.monotonic() - now)))

    def connect(self) -> None:
        self.driver.open()
        identity = self.driver.identify()
        self.driver.set_watchdog(self.config.board_watchdog_ms)
        self.driver.disable_hv()
        self.link_up = True
        self.runtime.log.info(
            "DEAP board %s: %d channels, hardware limit %d V",
            identity.firmware,
            identity.n_channels,
            identity.vmax_v,
        )

    def publish_state(self) -> None:
        status = self.status
        if status is None:
            return
        with self.lock:
            mode = DeapMode.OFF if self.lease_expired else self.command.mode
        self.state_out.put(
            DeapStateMsg(
                mode=mode,
                hv_enabled=status.hv_enabled,
                setpoints_v=status.setpoints_v.tolist(),
                measured_v=status.measured_v.tolist(),
                watchdog_tripped=status.watchdog_tripped,
                lease_expired=self.lease_expired,
            )
        )
        self.runtime.counters.extra.update(hv_enabled=status.hv_enabled, link_up=self.link_up)

    def shutdown(self) -> None:
        """HV off first, then close (close() also disables HV, best effort)."""
        self.runtime.stop.set()
        self.thread.join(timeout=2.0)
        if self.link_up:
            try:
                self.driver.set_voltages(np.zeros(self.config.channels))
                self.driver.disable_hv()
            except (DeapLinkError, DeapBoardError) as exc:
                self.runtime.log.warning("deap: could not confirm HV off at shutdown: %s", exc)
        self.driver.close()
        self.runtime.log.info("deap: HV off, board closed")


def run(runtime: ServiceRuntime, config: DeapConfig) -> None:
    service = DeapService(runtime, config)
    runtime.subscribe(runtime.keys.deap_cmd, DeapCmdMsg, service.on_command)
    runtime.subscribe(runtime.keys.whisker_stream, WhiskerFrameMsg, service.on_frame)
    service.thread.start()
    try:
        runtime.run(service.publish_state, tick_period_s=0.1)
    finally:
        service.shutdown()
