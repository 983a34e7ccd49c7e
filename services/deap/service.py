"""The deap service: whisking pattern → per-whisker voltage setpoints, behind one HV gate.

Everything runs on the service's one loop: commands, whisker frames and operator control arrive
as handlers, and the setpoint update is its tick (the board's watchdog needs a command at least
every watchdog period, the pattern a smooth update). `HvController` holds the gate
(`gate.HvGate`): HV is on only while the controller's lease is fresh, the whisker stream is live
(in every mode), the board link has been healthy since the last arm (no update gap longer than
the board's watchdog) and the board reports no watchdog trip, the emergency stop is released
and the commander holding the run (the orchestrator whose token came first) is present and
heard; the runtime lets only its commands through. A closing ramps the outputs down at the slew
limit and disables HV; after it only an arm brings HV back, from the setpoints the board
reports.

The board comes in through its interface (`DeapBoard`; `run()` builds the driver from the config,
tests pass `FakeDeapBoard`). Bringing the link up in a known state is the driver's `connect`;
the controller only decides when: at start and after every fault.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import ConfigDict, Field, model_validator

from bellabot.common.devices.config import old_fields_validator, with_board
from bellabot.common.devices.deap_board import codec as deap_board
from bellabot.common.devices.deap_board import device as deap_device
from bellabot.common.devices.deap_board.config import (
    DeapBoardConfig,
    EmulatedDeapBoard,
)
from bellabot.common.devices.deap_board.driver import (
    DeapBoard,
    DeapBoardError,
    DeapLimitError,
    DeapLinkError,
)
from bellabot.common.estop import EstopLatch
from bellabot.common.head import WHISKER_COUNT, HeadConfig, Restated
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.actuator import BOARD_MAX_V
from bellabot.common.science.whisking import SetpointLimiter, pattern_voltages
from bellabot.common.wire import topics
from bellabot.common.wire.commands import RunHolder
from bellabot.common.wire.messages import (
    CtlReplyMsg,
    DeapCmdMsg,
    DeapCtlCommand,
    DeapCtlMsg,
    DeapMode,
    DeapStateMsg,
    EstopMsg,
    WhiskerFrameMsg,
)
from bellabot.services.deap.gate import COMMANDED_OFF, GateInputs, HvGate

# Safety: the fastest change the membranes and the board's output stage are rated for (V/s).
BOARD_MAX_SLEW_V_PER_S = 100_000.0
# Safety: the slowest ramp from vmax_v to 0 V a config may ask for (s): the estop's HV off
# within 0.5 s, and a silent service's within 1 s, include it.
MAX_RAMP_DOWN_S = 0.4
# The deap state is published every this many setpoint updates.
STATE_EVERY = 5


class BoardRefused(Exception):
    """The board answers, but is not the head's: another channel count than its whiskers."""


class DeapConfig(HeadConfig):
    """One channel per whisker of the head's array file (`array`)."""

    model_config = ConfigDict(extra="forbid")
    RESTATED: ClassVar[dict[tuple[str, ...], Restated]] = {("channels",): WHISKER_COUNT}

    rig: str = "sim"
    # The DEAP board, by type: serial (port, baudrate), socket (host, port), emulated (the port
    # `bellabot sim` serves it on) or fake (in memory). Older configs' url and baudrate still
    # load, read into it.
    board: DeapBoardConfig = EmulatedDeapBoard()
    # Safety: never command above this (V); the board's hardware limit is 4 kV.
    vmax_v: float = Field(default=BOARD_MAX_V, gt=0, le=BOARD_MAX_V)
    # Safety: largest setpoint change per second (V/s), at most the board's rating; protects the
    # membranes from steps.
    slew_v_per_s: float = Field(default=60000.0, gt=0, le=BOARD_MAX_SLEW_V_PER_S)
    # Volts that drive a whisker to full protraction (the actuator model's full scale).
    full_scale_v: float = Field(default=BOARD_MAX_V, gt=0, le=BOARD_MAX_V)
    # Whisk range of the actuators (±deg); patterns are clipped to it.
    range_deg: float = Field(default=20.0, gt=0, le=45)
    # Setpoint update rate; also feeds the board's watchdog.
    update_hz: float = Field(default=50.0, ge=20, le=500)
    # Safety: HV to zero when the whisker stream has been silent this long (s), in every mode.
    stream_silence_s: float = Field(default=1.0, gt=0, le=1.0)
    # Safety: the board's own watchdog (ms) drops HV if this service stalls or dies.
    board_watchdog_ms: int = Field(
        default=deap_board.DEFAULT_WATCHDOG_MS, ge=deap_board.WATCHDOG_MIN_MS, le=200
    )
    # Safety: HV to zero when the commander holding the run has not been heard (its
    # heartbeat) for this long (s): a frozen or cut-off orchestrator holds no HV.
    commander_silence_s: float = Field(default=0.5, gt=0, le=1.0)
    # Safety: the emergency stop's latch is kept in this file, so a restart comes up latched;
    # None: in memory only.
    estop_file: Path | None = None
    # Safety, for the first energising of a head (docs/bring-up.md): only these whiskers (ids
    # from 1) are ever driven; every other channel is held at 0 V. None: every whisker.
    energised_whiskers: list[int] | None = None

    _old_board_fields = old_fields_validator(with_board, "deap")

    @model_validator(mode="after")
    def _ramps_down_in_time(self) -> DeapConfig:
        ramp_s = self.vmax_v / self.slew_v_per_s
        if ramp_s > MAX_RAMP_DOWN_S:
            raise ValueError(
                f"slew_v_per_s: {self.slew_v_per_s:g} V/s takes {ramp_s:.2f} s from vmax_v = "
                f"{self.vmax_v:g} V to 0 V; HV must be off within {MAX_RAMP_DOWN_S:g} s"
            )
        return self

    @model_validator(mode="after")
    def _watchdog_fed(self) -> DeapConfig:
        period_ms = 1000.0 / self.update_hz
        if period_ms > self.board_watchdog_ms / 4:
            raise ValueError(
                f"update_hz: {self.update_hz:g} Hz updates every {period_ms:.0f} ms; the board's "
                f"{self.board_watchdog_ms} ms watchdog needs at least four updates per period"
            )
        return self

    @model_validator(mode="after")
    def _energised_whiskers_of_the_head(self) -> DeapConfig:
        chosen = self.energised_whiskers
        if chosen is None:
            return self
        count = self.head.count
        if (
            not chosen
            or len(set(chosen)) != len(chosen)
            or not all(1 <= w <= count for w in chosen)
        ):
            raise ValueError(
                f"energised_whiskers: {chosen} must name whiskers of the head (1-{count}), each "
                "once, at least one (leave it out to drive every whisker)"
            )
        return self

    @property
    def channels(self) -> int:
        """The board's channels: one per whisker of the head."""
        return self.head.count

    @property
    def energised(self) -> list[bool] | None:
        """Per channel, whether the bring-up profile lets it be driven (None: every one)."""
        if self.energised_whiskers is None:
            return None
        return [index + 1 in self.energised_whiskers for index in range(self.channels)]

    @property
    def max_dt_s(self) -> float:
        """The longest time one update may slew over: two periods (a stall is not a step)."""
        return 2.0 / self.update_hz


class HvController:
    """The gate, the limiter and the board, stepped on one thread with the time passed in."""

    def __init__(
        self,
        config: DeapConfig,
        board: DeapBoard,
        on_event: Callable[[int, str], None],
        commander: RunHolder,
        estop: EstopLatch,
    ) -> None:
        """`on_event(level, line)`: one log line per event (logging levels: routine gate
        changes are INFO, faults WARNING); `commander`: the run's holder the runtime follows;
        `estop`: the emergency stop's latch."""
        self.config = config
        self.board = board
        self.on_event = on_event
        self.commander = commander
        self.estop = estop
        self.gate = HvGate(config.stream_silence_s)
        self.limiter = SetpointLimiter(
            config.channels,
            config.vmax_v,
            config.slew_v_per_s,
            config.max_dt_s,
            energised=config.energised,
        )
        self.command = DeapCmdMsg(mode=DeapMode.OFF)
        self.lease_until = -np.inf
        self.last_frame = -np.inf
        self.pattern_t0 = 0.0
        self.last_step: float | None = None
        self.link_up = False
        self.hv_on = False
        self.closed_because = "not started"
        self.status: deap_board.DeapStatus | None = None
        self.status_t_ns = 0

    # ------------------------------------------------------------ inputs

    def inputs(self, now: float) -> GateInputs:
        return GateInputs(
            now,
            self.command.mode,
            self.lease_until,
            self.last_frame,
            self.link_up,
            estop=self.estop.why,
            commander=self.commander.unmet(now),
        )

    def on_commander(self) -> None:
        """The holder of the run changed (or went): the last one's command and lease end with
        it, so nothing carries over to the next."""
        self.command = DeapCmdMsg(mode=DeapMode.OFF)
        self.lease_until = -np.inf

    def on_estop(self, command: EstopMsg) -> None:
        """Engaged: the gate closes now (the next update ramps down) and nothing arms until a
        release; a release arms nothing by itself."""
        if not self.estop.apply(command):
            return
        if self.estop.engaged:
            self.gate.disarm(self.estop.why)
            self.on_event(logging.WARNING, f"{self.estop.why}: HV off")
        else:
            self.on_event(logging.WARNING, f"estop released by {command.sender}; HV needs an arm")

    def on_command(self, command: DeapCmdMsg, now: float, age_s: float) -> None:
        """A fresh command: its lease counts from when it was sent, not when it arrived."""
        starts_whisking = command.mode is DeapMode.WHISK and (
            command.arm or self.command.mode is not DeapMode.WHISK
        )
        if starts_whisking:
            self.pattern_t0 = now
        self.command = command
        self.lease_until = now + command.lease_s - max(age_s, 0.0)
        if command.arm:
            refused = self.gate.arm(self.inputs(now))
            if refused:
                self.on_event(logging.WARNING, f"arm from {command.sender} refused: {refused}")

    def on_frame(self, now: float) -> None:
        self.last_frame = now

    def arm(self, now: float) -> str:
        """The operator's re-arm; "" if armed, else why not."""
        return self.gate.arm(self.inputs(now))

    # ------------------------------------------------------------ the update

    def step(self, now: float) -> None:
        """One update: the gate decides, the outputs follow, the board's status is checked."""
        dt = 0.0 if self.last_step is None else now - self.last_step
        self.last_step = now
        try:
            if not self.link_up:
                self._connect()
            elif self.gate.armed and dt > self.config.board_watchdog_ms / 1000.0:
                self._stalled(dt)
            closed = self.gate.update(self.inputs(now))
            self._note(closed)
            if closed:
                self._ramp_down(dt)
            else:
                self._drive(now, dt)
            self._read_status()
        except BoardRefused as exc:
            self.fault(str(exc))
        except (DeapLinkError, DeapBoardError, DeapLimitError) as exc:
            self.fault(f"board link lost: {exc}")

    def fault(self, reason: str) -> None:
        """Disarm, try to leave the board at 0 V with HV off, and close the link: the next
        update connects afresh. Until it does, the board's state is unknown: no state is
        published (the last status read, HV on and volts up, is no longer the board's)."""
        self.gate.disarm(reason)
        self.closed_because = f"not armed since: {reason}"
        self.status = None
        self.on_event(logging.WARNING, f"fault: {reason}")
        if self.link_up:
            try:
                self.board.set_voltages(np.zeros(self.config.channels))
                self.board.disable_hv()
            except (DeapLinkError, DeapBoardError, DeapLimitError):
                pass  # the board's watchdog drops HV within its period anyway
        self.link_up = self.hv_on = False
        self.board.close()

    def _stalled(self, gap_s: float) -> None:
        """The updates stopped for longer than the board's watchdog: the board went unfed, so
        the link was not healthy since the arm, whether or not its watchdog tripped (it may have
        failed, or not seen the gap). Disarm, then take the board's own word on its outputs."""
        self.gate.disarm(
            f"updates stalled {gap_s:.2f} s, past the board's "
            f"{self.config.board_watchdog_ms} ms watchdog"
        )
        self.on_event(logging.WARNING, f"{self.gate.disarmed_because}: HV off")
        self._read_status()

    def _note(self, closed: str) -> None:
        """One log line when the gate opens, closes or closes for another reason."""
        if closed != self.closed_because:
            routine = not closed or closed.endswith(COMMANDED_OFF)
            self.on_event(
                logging.INFO if routine else logging.WARNING,
                f"HV gate closed: {closed}" if closed else "HV gate open",
            )
        self.closed_because = closed

    def _connect(self) -> None:
        identity = self.board.connect(self.config.board_watchdog_ms)
        if identity.n_channels != self.config.channels:
            raise BoardRefused(
                f"DEAP board {identity.firmware} (serial {identity.serial_number}) has "
                f"{identity.n_channels} channels, the head ({self.config.array}) "
                f"{self.config.channels} whiskers: refused (another head's board, or another "
                "array file?)"
            )
        self._read_board()
        self.limiter.restart_from(self.status.setpoints_v)
        self.link_up = True
        self.on_event(
            logging.INFO,
            f"DEAP board {identity.firmware}: {identity.n_channels} channels, hardware limit "
            f"{identity.vmax_v} V, watchdog {self.config.board_watchdog_ms} ms"
            + (
                f"; bring-up profile: only whiskers {self.config.energised_whiskers} are driven"
                if self.config.energised_whiskers
                else ""
            ),
        )

    def _drive(self, now: float, dt: float) -> None:
        if not self.hv_on:
            self.board.enable_hv()
            self.hv_on = True
            self.limiter.restart_from(self.board.status().setpoints_v)
        if self.command.mode is DeapMode.HOLD:
            wanted = self.limiter.last
        else:
            wanted = pattern_voltages(
                now - self.pattern_t0,
                self.config.channels,
                self.command.frequency_hz,
                self.command.amplitude_deg,
                self.config.range_deg,
                self.config.full_scale_v,
            )
        self.board.set_voltages(self.limiter.step(wanted, dt))

    def _ramp_down(self, dt: float) -> None:
        """At the slew limit to 0 V, then HV off."""
        if not self.hv_on:
            return
        volts = self.limiter.step(np.zeros(self.config.channels), dt)
        self.board.set_voltages(volts)
        if not volts.any():
            self.board.disable_hv()
            self.hv_on = False

    def _read_status(self) -> None:
        """The board's own word: a watchdog trip or HV it dropped is a fault."""
        status = self._read_board()
        if self.hv_on and (status.watchdog_tripped or not status.hv_enabled):
            why = "the board's watchdog tripped" if status.watchdog_tripped else "HV dropped"
            self.gate.disarm(why)
            self.hv_on = False
            self.limiter.restart_from(status.setpoints_v)
        elif not self.hv_on and status.hv_enabled:
            self.board.disable_hv()

    def _read_board(self) -> deap_board.DeapStatus:
        """The board's status, kept with the time it was asked for: the board was so at least
        that late (a stall between the ask and the reply cannot make it look newer)."""
        asked_ns = time.time_ns()
        status = self.status = self.board.status()
        self.status_t_ns = asked_ns
        return status

    # ------------------------------------------------------------ outputs

    def state(self, now: float) -> DeapStateMsg | None:
        status = self.status
        if status is None:
            return None
        expired = self.command.mode is not DeapMode.OFF and now > self.lease_until
        return DeapStateMsg(
            mode=self.command.mode if not self.closed_because else DeapMode.OFF,
            hv_enabled=status.hv_enabled,
            setpoints_v=status.setpoints_v.tolist(),
            measured_v=status.measured_v.tolist(),
            watchdog_tripped=status.watchdog_tripped,
            lease_expired=expired,
            armed=self.gate.armed,
            closed_because=self.closed_because[:200],
            estop=self.estop.engaged,
            status_t_ns=self.status_t_ns,
        )

    def shutdown(self) -> None:
        """HV off first, then close (the driver's close also disables HV, best effort)."""
        try:
            if self.link_up:
                self.board.set_voltages(np.zeros(self.config.channels))
                self.board.disable_hv()
        finally:
            self.board.close()


class DeapService:
    def __init__(
        self,
        runtime: ServiceRuntime,
        config: DeapConfig,
        board: DeapBoard,
        commander: RunHolder | None = None,
    ) -> None:
        """`commander`: the run's holder the runtime follows (run() passes the runtime's; a
        test its own)."""
        self.runtime = runtime
        self.state_out = runtime.publisher(topics.DEAP_STATE)
        self.controller = HvController(
            config,
            board,
            self.log_event,
            commander or RunHolder(config.commander_silence_s),
            EstopLatch(config.estop_file, runtime.log),
        )
        self.steps = 0
        # A new mode is applied and stated by an update at once (the orchestrator waits for
        # the board to whisk before the head sets off), or, within half an update period of the
        # last (a flood of changes), by the next update; not at the next periodic state.
        self.state_due = False
        self.soonest_extra_update_s = 0.5 / config.update_hz

    def log_event(self, level: int, line: str) -> None:
        if level >= logging.WARNING:
            self.runtime.limited.warning(line, f"deap: {line}")
        else:
            self.runtime.log.info("deap: %s", line)

    def on_command(self, command: DeapCmdMsg) -> None:
        age_s = (time.time_ns() - command.sent_t_ns) / 1e9
        before = self.controller.command.mode
        now = time.monotonic()
        self.controller.on_command(command, now, age_s)
        if self.controller.command.mode is before:
            return
        self.state_due = True
        last = self.controller.last_step
        if last is None or now - last >= self.soonest_extra_update_s:
            self.tick()

    def on_frame(self, frame: WhiskerFrameMsg) -> None:
        self.controller.on_frame(time.monotonic())

    def on_estop(self, command: EstopMsg) -> None:
        self.controller.on_estop(command)
        self.tick()  # at once: the ramp starts now, not at the next update

    def on_ctl(self, request: DeapCtlMsg) -> CtlReplyMsg:
        now = time.monotonic()
        if request.command is DeapCtlCommand.ARM:
            refused = self.controller.arm(now)
            if refused:
                return CtlReplyMsg(ok=False, message=f"arm refused: {refused}")
            self.runtime.log.warning("deap: armed by the operator (%s)", request.sender)
            return CtlReplyMsg(ok=True, message="armed: HV follows the controller's lease")
        closed = self.controller.closed_because
        return CtlReplyMsg(ok=True, message=f"HV off: {closed}" if closed else "HV on")

    def tick(self) -> None:
        now = time.monotonic()
        try:
            self.controller.step(now)
        except Exception as exc:
            self.runtime.limited.exception("step", "deap: setpoint update failed")
            self.controller.fault(f"internal error: {type(exc).__name__}")
        self.steps += 1
        if self.steps % STATE_EVERY == 0 or self.state_due:
            self.state_due = False
            self.publish_state(now)

    def publish_state(self, now: float) -> None:
        """The state of the update at `now`; not sent if the service stalled since (its board
        status is older than an update may slew over: the next update reads it afresh)."""
        if time.monotonic() - now > self.controller.config.max_dt_s:
            extra = self.runtime.counters.extra
            extra["stale_states"] = extra.get("stale_states", 0) + 1
            return
        state = self.controller.state(now)
        if state is None:
            return
        self.state_out.put(state)
        self.runtime.counters.extra.update(
            hv_enabled=state.hv_enabled, armed=state.armed, link_up=self.controller.link_up
        )

    def shutdown(self) -> None:
        try:
            self.controller.shutdown()
        except (DeapLinkError, DeapBoardError, DeapLimitError) as exc:
            self.runtime.log.warning("deap: could not confirm HV off at shutdown: %s", exc)
        self.runtime.log.info("deap: HV off, board closed")


def hear_the_stream(runtime: ServiceRuntime, service: DeapService) -> None:
    """Each frame of the 500 Hz stream marks it alive on zenoh's thread, as it arrives: through
    the loop, the stream woke it 500 times a second (15 % of a core in the demo) for a time
    stamp. Its silence is the loop's to judge, at each update."""
    runtime.subscribe(topics.WHISKER_STREAM, service.on_frame, inline=True)


def run(runtime: ServiceRuntime, config: DeapConfig) -> None:
    for note in config.head_notes:
        runtime.log.info("deap: %s", note)
    holder = RunHolder(config.commander_silence_s)
    board = deap_device.open(config.board, config.vmax_v, config.channels)
    service = DeapService(runtime, config, board, holder)
    hear_the_stream(runtime, service)
    runtime.run_actuator(
        service,
        holder,
        service.controller.on_commander,
        commands=topics.DEAP_CMD,
        ctl=topics.DEAP_CTL,
        tick_hz=config.update_hz,
    )
