"""The HV gate and the deap service's controller, stepped on a clock the test owns, over a fake
board: every path that must close the gate (the emergency stop and the commander holding the run
among them), and that only an arm opens it again."""

from __future__ import annotations

import itertools
import logging
import time

import numpy as np
import pytest
from fake_rig import FakeRuntime
from support import TEST_COMMANDER, TEST_STAMPER, holding, smaller_head, wait_until

from bellabot.common.devices.deap_board.fake import FakeDeapBoard
from bellabot.common.estop import EstopLatch
from bellabot.common.science.whisking import SetpointLimiter
from bellabot.common.wire.commands import sender_of
from bellabot.common.wire.messages import (
    DeapCmdMsg,
    DeapCtlCommand,
    DeapCtlMsg,
    DeapMode,
    DeapStateMsg,
    EstopMsg,
    WhiskerFrameMsg,
)
from bellabot.services.deap.gate import GateInputs, HvGate
from bellabot.services.deap.service import STATE_EVERY, DeapConfig, DeapService, HvController

CHANNELS = 4
CONFIG = DeapConfig(
    array=smaller_head(CHANNELS), vmax_v=3000.0, slew_v_per_s=8000.0, update_hz=50.0
)
PERIOD = 1.0 / CONFIG.update_hz
MAX_STEP = CONFIG.slew_v_per_s * CONFIG.max_dt_s


class Bench:
    """A controller on a fake board, a clock, a live stream and a renewing controller."""

    def __init__(self, config: DeapConfig = CONFIG) -> None:
        self.board = FakeDeapBoard(CHANNELS)
        self.events: list[str] = []
        self.now = 100.0
        self.holder = holding(self.now)
        self.controller = HvController(
            config,
            self.board,
            lambda level, line: self.events.append(line),
            self.holder,
            EstopLatch(None, logging.getLogger("test")),
        )
        self.mode = DeapMode.WHISK
        self.beating = True

    def command(self, mode: DeapMode, arm: bool = False) -> None:
        self.mode = mode
        self.controller.on_command(DeapCmdMsg(mode=mode, lease_s=1.0, arm=arm), self.now, 0.0)

    def run(self, seconds: float, stream: bool = True, renew: bool = True) -> None:
        for _ in range(round(seconds / PERIOD)):
            self.now += PERIOD
            if self.beating:
                self.holder.heard(sender_of(TEST_COMMANDER), self.now)
            if stream:
                self.controller.on_frame(self.now)
            if renew:
                self.command(self.mode)
            self.controller.step(self.now)

    def whisking(self, seconds: float = 0.5) -> None:
        self.run(0.1)
        self.command(DeapMode.WHISK, arm=True)
        self.run(seconds)
        assert self.board.hv and self.board.setpoints.max() > 500.0


def steps(sent: list[np.ndarray]) -> float:
    return max(float(np.abs(b - a).max()) for a, b in itertools.pairwise(sent))


def inputs(now: float = 10.0, **changes: object) -> GateInputs:
    fields = {"now": now, "mode": DeapMode.WHISK, "lease_until": now + 1, "last_frame": now}
    return GateInputs(**(fields | {"link_up": True} | changes))


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"link_up": False}, "board link down"),
        ({"last_frame": 8.0}, "whisker stream silent"),
        ({"mode": DeapMode.HOLD, "last_frame": 8.0}, "whisker stream silent"),
        ({"mode": DeapMode.OFF}, "commanded off"),
        ({"lease_until": 9.9}, "controller lease expired"),
        ({"estop": "estop latched by ctl"}, "estop latched"),
        ({"commander": "no commander: no orchestrator"}, "no commander"),
    ],
)
def test_each_condition_closes_the_gate_and_disarms_it(change: dict, reason: str) -> None:
    gate = HvGate(stream_silence_s=0.5)
    assert gate.arm(inputs()) == ""
    assert gate.update(inputs()) == ""
    assert gate.update(inputs(**change)).startswith(reason)
    assert not gate.armed
    assert gate.update(inputs()).startswith("not armed"), "closed stays closed"
    assert gate.arm(inputs(**change)).startswith(reason), "no arm while a condition fails"
    assert gate.arm(inputs()) == "" and gate.update(inputs()) == ""


def test_hv_never_comes_on_without_an_arm() -> None:
    bench = Bench()
    bench.run(1.0)
    assert not bench.board.hv and not bench.board.sent
    bench.whisking()


def test_the_pattern_ramps_within_the_slew_limit_and_a_stall_is_no_step() -> None:
    bench = Bench()
    bench.whisking()
    before = len(bench.board.sent)
    bench.now += 0.15  # the loop stalled, within the board's watchdog (200 ms)
    bench.controller.on_frame(bench.now)
    bench.command(DeapMode.WHISK)
    bench.controller.step(bench.now)
    assert steps(bench.board.sent) <= MAX_STEP + 1e-9
    assert len(bench.board.sent) == before + 1


@pytest.mark.parametrize("mode", [DeapMode.WHISK, DeapMode.HOLD])
def test_a_silent_stream_ramps_hv_down_in_every_mode_and_it_stays_off(mode: DeapMode) -> None:
    bench = Bench()
    bench.whisking()
    bench.command(mode)
    bench.run(0.2)
    bench.run(CONFIG.stream_silence_s + 1.0, stream=False)
    assert not bench.board.hv
    assert steps(bench.board.sent) <= MAX_STEP + 1e-9, "the ramp down is slew-limited too"
    assert bench.board.sent[-1].max() == 0.0
    bench.run(1.0)
    assert not bench.board.hv, "the stream came back, but no one re-armed"


def test_pause_turns_hv_off_at_the_slew_limit() -> None:
    bench = Bench()
    bench.whisking()
    high = bench.board.setpoints.max()
    bench.command(DeapMode.OFF)
    bench.run(high / CONFIG.slew_v_per_s + 0.1)
    assert not bench.board.hv
    assert steps(bench.board.sent) <= MAX_STEP + 1e-9


def test_after_a_link_loss_hv_waits_for_an_arm_and_restarts_from_the_board() -> None:
    bench = Bench()
    bench.whisking()
    bench.board.fail_next = True
    bench.run(0.6)
    assert any("board link lost" in event for event in bench.events)
    assert not bench.board.hv, "reconnected and re-enabled HV by itself"
    assert not bench.controller.gate.armed
    sent = len(bench.board.sent)
    bench.command(DeapMode.WHISK, arm=True)
    bench.run(0.5)
    assert bench.board.hv
    first = bench.board.sent[sent]
    assert first.max() <= MAX_STEP + 1e-9, "the limiter must start from the board's 0 V"


def test_after_a_link_fault_the_state_claims_nothing_of_the_board_it_cannot_read() -> None:
    """The link fails mid-update (an integration run under load showed it after a stall): the
    controller disarms and closes the link; its state must not go on reporting the last status it
    read (HV on, volts up) as the board's, and it says why HV is off."""
    bench = Bench()
    bench.whisking()
    bench.board.unplugged = True
    bench.run(PERIOD)
    assert not bench.controller.gate.armed
    state = bench.controller.state(bench.now)
    assert state is None or not state.hv_enabled, state
    assert state is None or state.closed_because, state


def test_a_watchdog_trip_in_the_board_status_disarms() -> None:
    bench = Bench()
    bench.whisking()
    bench.board.trip()
    bench.run(0.5)
    assert not bench.board.hv and not bench.controller.gate.armed
    assert "watchdog" in bench.controller.gate.disarmed_because
    bench.command(DeapMode.WHISK, arm=True)
    sent = len(bench.board.sent)
    bench.run(0.2)
    assert bench.board.hv and bench.board.sent[sent].max() <= MAX_STEP + 1e-9


def stall(bench: Bench, seconds: float) -> None:
    """The service's loop stops for `seconds` (frozen, starved) while every input stays fresh."""
    bench.now += seconds
    bench.holder.heard(sender_of(TEST_COMMANDER), bench.now)
    bench.controller.on_frame(bench.now)
    bench.command(DeapMode.WHISK)
    bench.controller.step(bench.now)


def test_a_stall_past_the_boards_watchdog_disarms_though_the_board_reports_no_trip() -> None:
    """A board whose watchdog failed (or an emulator that did not see the gap) may not trip
    when this service stalls: the service does not lean on it alone. An update gap past the
    watchdog period it set means the board went unfed, so HV needs a re-arm."""
    bench = Bench()
    bench.whisking()
    stall(bench, 2 * CONFIG.board_watchdog_ms / 1000.0)
    assert not bench.controller.gate.armed
    assert "watchdog" in bench.controller.gate.disarmed_because
    bench.run(0.5)
    assert not bench.board.hv, "HV stayed on after the stall"
    assert steps(bench.board.sent) <= MAX_STEP + 1e-9, "the ramp down is slew-limited"
    bench.command(DeapMode.WHISK, arm=True)
    bench.run(0.3)
    assert bench.board.hv, "a re-arm brings HV back"


def test_a_gap_within_the_boards_watchdog_keeps_hv_on() -> None:
    bench = Bench()
    bench.whisking()
    stall(bench, 0.5 * CONFIG.board_watchdog_ms / 1000.0)
    bench.run(0.2)
    assert bench.controller.gate.armed and bench.board.hv


def test_an_expired_lease_closes_even_while_the_stream_flows() -> None:
    bench = Bench()
    bench.whisking()
    bench.run(1.0 + 0.7, renew=False)
    assert not bench.board.hv
    assert "lease" in bench.controller.gate.disarmed_because


def test_a_stale_command_gives_only_what_is_left_of_its_lease() -> None:
    bench = Bench()
    bench.run(0.1)
    bench.controller.on_command(
        DeapCmdMsg(mode=DeapMode.WHISK, lease_s=1.0, arm=True), bench.now, age_s=0.9
    )
    bench.run(0.2, renew=False)
    assert not bench.board.hv, "a lease counts from when the command was sent"


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("slew_v_per_s", float("inf")),
        ("slew_v_per_s", 1e6),
        ("board_watchdog_ms", 5000),
        ("board_watchdog_ms", 10),
        ("stream_silence_s", 60.0),
        ("update_hz", 5.0),
        ("slew_v_per_s", 5000.0),  # 4 kV to 0 V in 0.8 s: HV not off within the estop's 0.5 s
        ("commander_silence_s", 5.0),
    ],
)
def test_loose_limits_are_refused(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        DeapConfig.model_validate({field: value})


def test_an_unexpected_error_in_an_update_is_a_fault_and_the_loop_goes_on() -> None:
    sent: list = []
    runtime = FakeRuntime(lambda key, message: sent.append(message))
    board = FakeDeapBoard(CHANNELS)
    service = DeapService(runtime, CONFIG, board, holding(time.monotonic(), silence_s=60.0))
    now = time.monotonic()
    service.controller.on_frame(now)
    service.controller.on_command(DeapCmdMsg(mode=DeapMode.WHISK, lease_s=1.0), now, 0.0)
    service.tick()
    service.controller.on_frame(time.monotonic())
    service.controller.on_command(
        DeapCmdMsg(mode=DeapMode.WHISK, lease_s=1.0, arm=True), time.monotonic(), 0.0
    )
    service.tick()
    assert board.hv
    board.status = lambda: (_ for _ in ()).throw(RuntimeError("a bug"))  # type: ignore[method-assign]
    service.tick()
    assert not board.hv and not service.controller.gate.armed
    assert "internal error" in service.controller.gate.disarmed_because


def test_a_pulled_cable_is_retried_every_update_and_each_connect_sets_the_watchdog() -> None:
    bench = Bench()
    bench.whisking()
    bench.board.unplugged = True
    bench.run(0.2)
    assert not bench.controller.link_up and not bench.controller.gate.armed
    connects = bench.board.connects
    bench.board.unplugged = False
    bench.run(0.1)
    assert bench.controller.link_up and bench.board.connects == connects + 1
    assert bench.board.watchdog_ms == CONFIG.board_watchdog_ms and not bench.board.hv
    bench.run(0.5)
    assert not bench.board.hv, "back, but no one re-armed"


def test_the_operators_arm_is_refused_until_every_condition_holds_and_the_state_says_why() -> None:
    sent: list = []
    runtime = FakeRuntime(lambda key, message: sent.append(message))
    board = FakeDeapBoard(CHANNELS)
    service = DeapService(runtime, CONFIG, board, holding(time.monotonic(), silence_s=60.0))
    frame = WhiskerFrameMsg(seq=1, t_device_us=0, t_ns=1, hall=[[0, 0]], angle_deg=[0.0])
    service.tick()
    arm = DeapCtlMsg(command=DeapCtlCommand.ARM)
    refused = service.on_ctl(arm)
    assert not refused.ok and "whisker stream silent" in refused.message
    service.on_frame(frame)
    service.on_command(TEST_STAMPER.stamp(DeapCmdMsg(mode=DeapMode.WHISK, lease_s=1.0)))
    assert service.on_ctl(arm).ok
    for _ in range(STATE_EVERY):
        service.on_frame(frame)
        service.tick()
    assert board.hv
    state = [m for m in sent if isinstance(m, DeapStateMsg)][-1]
    assert state.armed and state.hv_enabled and state.closed_because == ""
    status = service.on_ctl(DeapCtlMsg(command=DeapCtlCommand.STATUS))
    assert status.ok and status.message == "HV on"


def test_each_state_says_when_its_board_status_was_read_and_a_stalled_one_is_not_sent() -> None:
    """A service stopped (SIGSTOP) between reading the board and publishing sent the board's
    state from before the stall once it ran again: HV on, where the board had since tripped. A
    state carries when its status was read, and one read more than an update's slew time before
    it could be sent is dropped, so no late state claims HV the board no longer has."""
    sent: list = []
    runtime = FakeRuntime(lambda key, message: sent.append(message))
    board = FakeDeapBoard(CHANNELS)
    service = DeapService(runtime, CONFIG, board, holding(time.monotonic(), silence_s=60.0))
    before = time.time_ns()
    service.tick()
    read = service.controller.state(time.monotonic())
    assert read is not None and read.status_t_ns is not None
    assert before <= read.status_t_ns <= time.time_ns()
    stepped = time.monotonic() - 2 * CONFIG.max_dt_s
    service.publish_state(stepped)
    assert not [m for m in sent if isinstance(m, DeapStateMsg)]
    assert service.runtime.counters.extra["stale_states"] == 1
    service.publish_state(time.monotonic())
    assert [m.status_t_ns for m in sent if isinstance(m, DeapStateMsg)] == [read.status_t_ns]


def stating_service() -> tuple[DeapService, list, WhiskerFrameMsg]:
    """A deap service on a fake board after a few updates with the stream flowing."""
    sent: list = []
    runtime = FakeRuntime(lambda key, message: sent.append(message))
    service = DeapService(
        runtime, CONFIG, FakeDeapBoard(CHANNELS), holding(time.monotonic(), silence_s=60.0)
    )
    frame = WhiskerFrameMsg(seq=1, t_device_us=0, t_ns=1, hall=[[0, 0]], angle_deg=[0.0])
    for _ in range(STATE_EVERY):
        service.on_frame(frame)
        service.tick()
    return service, sent, frame


def states_of(sent: list) -> list[DeapStateMsg]:
    return [m for m in sent if isinstance(m, DeapStateMsg)]


def test_a_new_mode_is_applied_and_stated_at_once_not_at_the_next_update() -> None:
    """The orchestrator sets the head off only once a state says the board whisks: a command
    that changes the mode runs an update of its own, HV on already, and states it; a renewal of
    the same mode waits for the periodic state."""
    service, sent, frame = stating_service()
    stated = len(states_of(sent))
    assert wait_until(lambda: time.monotonic() - service.controller.last_step >= PERIOD / 2)
    service.on_frame(frame)
    service.on_command(TEST_STAMPER.stamp(DeapCmdMsg(mode=DeapMode.WHISK, lease_s=1.0, arm=True)))
    states = states_of(sent)
    assert len(states) == stated + 1, "no state at the command that changed the mode"
    assert states[-1].mode is DeapMode.WHISK and states[-1].hv_enabled
    service.on_command(TEST_STAMPER.stamp(DeapCmdMsg(mode=DeapMode.WHISK, lease_s=1.0)))
    service.tick()
    assert len(states_of(sent)) == stated + 1, "a renewal of the same mode waits"


def test_a_flood_of_mode_changes_drives_the_board_no_faster_than_twice_the_update_rate() -> None:
    """A mode change within half an update period of the last update is applied, and stated,
    by the next periodic one: a flood of changes cannot keep the board's link busy."""
    service, _, frame = stating_service()
    board = service.controller.board
    updates = len(board.sent)
    started = time.monotonic()
    for index in range(200):
        mode = DeapMode.WHISK if index % 2 else DeapMode.HOLD
        service.on_frame(frame)
        service.on_command(TEST_STAMPER.stamp(DeapCmdMsg(mode=mode, lease_s=1.0, arm=True)))
    elapsed = time.monotonic() - started
    assert len(board.sent) - updates <= 1 + elapsed / (PERIOD / 2)


def test_the_estop_ramps_hv_down_and_latches_until_released_and_armed() -> None:
    bench = Bench()
    bench.whisking()
    high = bench.board.setpoints.max()
    bench.controller.on_estop(EstopMsg(engage=True))  # an engage counts unstamped
    bench.run(high / CONFIG.slew_v_per_s + 2 * PERIOD)
    assert not bench.board.hv and bench.board.sent[-1].max() == 0.0
    assert steps(bench.board.sent) <= MAX_STEP + 1e-9, "the estop ramps at the slew limit"
    bench.command(DeapMode.WHISK, arm=True)
    bench.run(0.5)
    assert not bench.board.hv, "the commander's arm is refused while latched"
    assert bench.controller.arm(bench.now).startswith("estop latched"), "and the operator's"
    assert bench.controller.state(bench.now).estop
    bench.controller.on_estop(EstopMsg(engage=False, sender="ctl@op#1.a"))
    bench.run(0.3)
    assert not bench.board.hv, "a release arms nothing by itself"
    bench.command(DeapMode.WHISK, arm=True)
    bench.run(0.3)
    assert bench.board.hv and not bench.controller.state(bench.now).estop


def test_hv_goes_when_the_commander_goes_or_falls_silent_and_its_lease_goes_with_it() -> None:
    bench = Bench()
    bench.whisking()
    ramp_s = CONFIG.vmax_v / CONFIG.slew_v_per_s
    bench.beating = False
    bench.run(0.5 + ramp_s + 0.1)
    assert not bench.board.hv, "a frozen commander holds no HV"
    assert "silent" in bench.controller.gate.disarmed_because
    bench.beating = True
    bench.run(PERIOD)
    bench.command(DeapMode.WHISK, arm=True)
    bench.run(0.3)
    assert bench.board.hv, "heard again, and armed"
    bench.holder.token(TEST_COMMANDER, False, bench.now)
    bench.controller.on_commander()
    bench.run(ramp_s + 0.1, renew=False)
    assert not bench.board.hv and "no commander" in bench.controller.gate.disarmed_because
    bench.holder.token(TEST_COMMANDER, True, bench.now)
    bench.controller.on_commander()
    assert bench.controller.arm(bench.now) != "", "the gone holder's lease did not carry over"


@pytest.mark.parametrize("energised", [[1], [3], [2, 4]])
def test_a_bring_up_profile_drives_only_its_whiskers_and_holds_the_rest_at_zero(
    energised: list[int],
) -> None:
    """The first energising of a head, one whisker at a time: every other channel's setpoint
    stays 0 V on every update, whatever the pattern asks."""
    bench = Bench(CONFIG.model_copy(update={"energised_whiskers": energised}))
    bench.whisking(seconds=2.0)
    sent = np.array(bench.board.sent)
    others = [index for index in range(CHANNELS) if index + 1 not in energised]
    assert not sent[:, others].any(), sent[:, others].max()
    assert all(sent[:, whisker - 1].max() > 500.0 for whisker in energised)
    assert steps(bench.board.sent) <= MAX_STEP + 1e-9


def test_a_channel_left_up_on_the_board_ramps_down_at_the_slew_limit_under_a_profile() -> None:
    """A board that reports volts on a channel the profile leaves out (left from a run before)
    is taken down at the slew limit, not stepped to 0 V."""
    limiter = SetpointLimiter(3, 3000.0, 8000.0, 0.04, energised=[True, False, False])
    limiter.restart_from(np.full(3, 2000.0))
    sent = [limiter.step(np.full(3, 2500.0), PERIOD) for _ in range(20)]
    assert sent[0][1] == pytest.approx(2000.0 - 8000.0 * PERIOD)
    assert sent[-1][1:].max() == 0.0 and sent[-1][0] == pytest.approx(2500.0)
    assert steps([np.full(3, 2000.0), *sent]) <= 8000.0 * PERIOD + 1e-9


@pytest.mark.parametrize("energised", [[0], [5], [1, 1], []])
def test_a_bring_up_profile_names_whiskers_of_the_head_once_each(energised: list[int]) -> None:
    with pytest.raises(ValueError, match="energised_whiskers"):
        DeapConfig.model_validate(
            {"array": str(smaller_head(CHANNELS)), "energised_whiskers": energised}
        )
