"""Safety around the 4 kV board and the arm, proven by doing the damage: commands that stop, a
whisker stream that dies (in every mode), a board link that drops, a service that stalls, a
controller that disappears or never was, turns and poses the arm must not take, voltages asked
above the limit. Each test names the hazard it closes in docs/safety.md."""

from __future__ import annotations

import itertools
import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest
import zenoh
from support import (
    BellabotProcess,
    StandInCommander,
    bellabot,
    command_payload,
    free_port,
    wait_until,
)

from bellabot.common.runtime.session import Mode, ZenohSettings, session_config
from bellabot.common.science.transforms import matrix_to_quat, quat_angle_deg, quat_to_matrix
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import (
    CtlReplyMsg,
    DeapCmdMsg,
    DeapCtlCommand,
    DeapCtlMsg,
    DeapMode,
    DeapStateMsg,
    HealthMsg,
    NeckCmdMsg,
    NeckCommand,
    NeckPoseMsg,
    NeckReplyMsg,
    SimDevice,
    SimFaultMsg,
)

RIG = "safety"
VMAX = 2500.0
# A slow slew, so that a step shows: 7500 V/s at 50 Hz allows 150 V per update (and VMAX to
# 0 V takes 0.33 s, within the 0.4 s any config must allow).
SLEW_V_PER_S = 7500.0
# How often a test plays the controller, renewing its whisk command (as a trial does).
COMMAND_PERIOD_S = 0.2


@dataclass
class Rig:
    router: zenoh.Session
    endpoint: str
    keys: RigKeys
    ports: dict[str, str]
    states: list[tuple[float, DeapStateMsg]]
    poses: list[NeckPoseMsg]
    replies: list[NeckReplyMsg]
    health: dict[str, HealthMsg]
    children: dict[str, BellabotProcess] = field(default_factory=dict)

    def latest(self) -> DeapStateMsg:
        return self.states[-1][1]

    def states_since(self, t: float) -> list[DeapStateMsg]:
        return [state for received, state in list(self.states) if received >= t]

    def states_read_since(self, t_ns: int) -> list[DeapStateMsg]:
        """The states of board statuses read at or after `t_ns` (wall clock), whenever they
        arrived: a state sent before a stall and delivered after it is not one of them."""
        states = [state for _, state in list(self.states)]
        assert all(state.status_t_ns for state in states), "a deap state without its read time"
        return [state for state in states if state.status_t_ns >= t_ns]

    def read_since(self, t_ns: int) -> DeapStateMsg | None:
        """The latest state of a board status read at or after `t_ns`: what the deap says after
        an action, never a state of before it (on a loaded machine one came late enough that a
        test took the last test's HV for its own arm, and stalled the deap before the arm)."""
        read = self.states_read_since(t_ns)
        return read[-1] if read else None

    def start_whiskers(self) -> None:
        self.children["whiskers"] = BellabotProcess(
            "run", "whiskers", "--url", f"socket://127.0.0.1:{self.ports['sensor']}", *self.common
        )

    @property
    def common(self) -> tuple[str, ...]:
        return ("--rig", RIG, "--connect", self.endpoint)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ports = {name: str(free_port()) for name in ("abb", "logger", "sensor", "deap")}
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(endpoint,))
    keys = RigKeys(RIG)
    deap_config = tmp_path_factory.mktemp("deap") / "deap.json"
    deap_config.write_text(f'{{"slew_v_per_s": {SLEW_V_PER_S}}}')
    with zenoh.open(session_config(settings)) as router:
        rig = Rig(router, endpoint, keys, ports, [], [], [], {})
        router.declare_subscriber(
            keys.deap_state,
            lambda s: rig.states.append((time.monotonic(), decode(bytes(s.payload), DeapStateMsg))),
        )
        router.declare_subscriber(
            keys.neck_pose, lambda s: rig.poses.append(decode(bytes(s.payload), NeckPoseMsg))
        )
        router.declare_subscriber(
            keys.neck_reply, lambda s: rig.replies.append(decode(bytes(s.payload), NeckReplyMsg))
        )
        router.declare_subscriber(
            keys.all_health(),
            lambda s: rig.health.__setitem__(
                str(s.key_expr).split("/")[-2], decode(bytes(s.payload), HealthMsg)
            ),
        )
        rig.children["sim"] = BellabotProcess(
            "sim",
            "--abb-port",
            ports["abb"],
            "--abb-logger-port",
            ports["logger"],
            "--sensor-port",
            ports["sensor"],
            "--deap-port",
            ports["deap"],
            "--camera-port",
            "0",
            *rig.common,
        )
        rig.start_whiskers()
        rig.children["deap"] = BellabotProcess(
            "run",
            "deap",
            "--config",
            str(deap_config),
            "--url",
            f"socket://127.0.0.1:{ports['deap']}",
            "--vmax-v",
            str(VMAX),
            *rig.common,
        )
        rig.children["neck"] = BellabotProcess(
            "run", "neck", "--port", ports["abb"], "--logger-port", ports["logger"], *rig.common
        )
        try:
            assert wait_until(lambda: bool(rig.states) and bool(rig.poses), 40.0), rig.children[
                "deap"
            ].stderr_lines
            assert wait_until(lambda: "whiskers" in rig.health, 20.0)
            started = time.time_ns()
            assert wait_until(lambda: deap_ready(rig, started, commanded=False), 20.0), (
                rig.latest().closed_because
            )
            yield rig
        finally:
            for name in ("neck", "deap", "whiskers", "sim"):
                rig.children[name].stop()


def whisk_command(lease_s: float, arm: bool, mode: DeapMode = DeapMode.WHISK) -> DeapCmdMsg:
    return DeapCmdMsg(mode=mode, frequency_hz=2.0, amplitude_deg=20.0, lease_s=lease_s, arm=arm)


def whisk(
    rig: Rig,
    boss: StandInCommander,
    lease_s: float,
    arm: bool = True,
    mode: DeapMode = DeapMode.WHISK,
) -> int:
    """Send a whisk command; when (wall clock, ns), to judge the deap's states read since."""
    sent_ns = time.time_ns()
    boss.send(rig.keys.deap_cmd, whisk_command(lease_s, arm, mode))
    return sent_ns


@contextmanager
def commanding(rig: Rig) -> Iterator[StandInCommander]:
    """An orchestrator holding the run (token, heartbeat, its own stamps) until the block ends,
    once the deap and the neck follow it; on leaving, once the neck has seen it go."""
    assert wait_until(lambda: "commander" in rig.poses[-1].fault, 5.0), rig.poses[-1].fault
    entered = time.time_ns()
    with StandInCommander(rig.router, RIG) as boss:
        assert wait_until(lambda: rig.poses[-1].fault == "", 5.0), rig.poses[-1].fault
        assert wait_until(lambda: deap_ready(rig, entered), 20.0), rig.latest().closed_because
        yield boss
    left = time.time_ns()
    assert wait_until(lambda: "commander" in rig.poses[-1].fault, 5.0), rig.poses[-1].fault
    assert wait_until(lambda: "commander" in closed_since(rig, left), 5.0), rig.latest()


@contextmanager
def renewing(
    rig: Rig, boss: StandInCommander, mode: DeapMode = DeapMode.WHISK
) -> Iterator[threading.Event]:
    """Play a controller whose trial goes on: renew the lease (never re-arming) every period."""
    stop = threading.Event()

    def renew() -> None:
        while not stop.wait(COMMAND_PERIOD_S):
            whisk(rig, boss, lease_s=1.0, arm=False, mode=mode)

    thread = threading.Thread(target=renew, daemon=True)
    thread.start()
    try:
        yield stop
    finally:
        stop.set()
        thread.join()


def hv_on(rig: Rig, since_ns: int) -> bool:
    state = rig.read_since(since_ns)
    return state is not None and state.hv_enabled


def hv_on_and_high(rig: Rig, since_ns: int) -> bool:
    state = rig.read_since(since_ns)
    return state is not None and state.hv_enabled and max(state.setpoints_v) > 0.5 * VMAX


def mode_since(rig: Rig, since_ns: int) -> DeapMode | None:
    state = rig.read_since(since_ns)
    return None if state is None else state.mode


def closed_since(rig: Rig, since_ns: int) -> str:
    """Why HV is off in the latest state read since (None read yet: "")."""
    state = rig.read_since(since_ns)
    return "" if state is None else state.closed_because


def stream_flows(rig: Rig) -> bool:
    return not rig.latest().closed_because.startswith("whisker stream silent")


def silence_whiskers(rig: Rig, still_on: str) -> None:
    """Stop the whisker stream: HV must go off within the lease (1 s) and the ramp down at the
    slew limit (`still_on` says what failed if it does not)."""
    rig.children["whiskers"].stop()
    silenced = time.monotonic()
    assert wait_until(lambda: not rig.latest().hv_enabled, 3.0), still_on
    assert time.monotonic() - silenced < 1.0 + VMAX / SLEW_V_PER_S + 0.5


def deap_ready(rig: Rig, since_ns: int, commanded: bool = True) -> bool:
    """The deap service hears the stream and its board and (`commanded`) follows a commander,
    in a state read since `since_ns`: an arm would be taken."""
    state = rig.read_since(since_ns)
    blockers = ("whisker stream silent", "board link down") + (("commander",) if commanded else ())
    return state is not None and not any(why in state.closed_because for why in blockers)


def test_hv_drops_when_the_commands_stop(rig: Rig) -> None:
    with commanding(rig) as boss:
        armed = whisk(rig, boss, lease_s=0.8)
        assert wait_until(lambda: hv_on(rig, armed), 5.0), "whisking never turned HV on"
        sent = time.monotonic()
        assert wait_until(lambda: not rig.latest().hv_enabled, 5.0), "HV stayed on"
        off_after = time.monotonic() - sent
        assert rig.latest().lease_expired
        # The lease, then the ramp down at the slew limit.
        assert off_after < 0.8 + VMAX / SLEW_V_PER_S + 0.5, off_after
        assert wait_until(lambda: max(rig.latest().measured_v) < 50.0, 5.0)


def test_voltage_never_exceeds_the_configured_maximum(rig: Rig) -> None:
    with commanding(rig) as boss:
        started = time.monotonic()
        whisk(rig, boss, lease_s=1.0)
        with renewing(rig, boss):
            assert wait_until(lambda: time.monotonic() - started > 4.0, 5.0)
    peaks = [max(s.setpoints_v) for s in rig.states_since(started) if s.hv_enabled]
    assert peaks, "no whisking state seen"
    assert max(peaks) <= VMAX + 1e-6
    assert max(peaks) > 0.8 * VMAX, "the pattern should reach near the limit"


def test_a_replayed_arm_does_not_bring_hv_back(rig: Rig) -> None:
    """A command captured on the network and sent again, soon (a repeated sequence number) or
    later (stale), is refused and counted; it neither renews the lease nor re-arms."""

    def refused(reason: str) -> int:
        return int(rig.health["deap"].extra.get(f"refused_{reason}", 0))

    replayed_before, stale_before = refused("replayed"), refused("stale")
    with commanding(rig) as boss:
        captured = boss.payload(whisk_command(lease_s=1.0, arm=True))
        armed = time.time_ns()
        rig.router.put(rig.keys.deap_cmd, captured)
        sent = time.monotonic()
        assert wait_until(lambda: hv_on(rig, armed), 5.0)
        # Replayed 0.7 s on, still fresh: had it renewed the lease, HV would stay on 0.7 s longer.
        assert wait_until(lambda: time.monotonic() > sent + 0.7, 1.0)
        rig.router.put(rig.keys.deap_cmd, captured)
        assert wait_until(lambda: refused("replayed") > replayed_before, 5.0), rig.health["deap"]
        assert wait_until(lambda: not rig.latest().hv_enabled, 5.0), "the lease did not run out"
        # The lease (1 s) and the ramp down at the slew limit; a renewed lease ends 0.7 s later.
        assert time.monotonic() - sent < 1.0 + VMAX / SLEW_V_PER_S + 0.35, "the replay renewed it"
        later = time.monotonic()
        rig.router.put(rig.keys.deap_cmd, captured)
        assert wait_until(lambda: refused("stale") > stale_before, 5.0), rig.health["deap"]
        assert not any(s.hv_enabled for s in rig.states_since(later))


def test_hold_drops_hv_when_the_whisker_stream_goes_silent(rig: Rig) -> None:
    """HOLD keeps the last voltages while a trial recoils and orients: it must not outlive the
    whisker stream any more than whisking does."""
    with commanding(rig) as boss:
        armed = whisk(rig, boss, lease_s=1.0)
        with renewing(rig, boss):
            assert wait_until(lambda: hv_on_and_high(rig, armed), 5.0), rig.latest()
        held = whisk(rig, boss, lease_s=1.0, arm=False, mode=DeapMode.HOLD)
        with renewing(rig, boss, DeapMode.HOLD):
            assert wait_until(lambda: mode_since(rig, held) is DeapMode.HOLD, 5.0)
            assert rig.latest().hv_enabled
            silence_whiskers(rig, "HOLD kept HV on")
            rig.start_whiskers()
            assert wait_until(lambda: stream_flows(rig), 20.0)
            back = time.monotonic()
            assert wait_until(lambda: time.monotonic() - back > 1.0, 2.0)
            assert not any(s.hv_enabled for s in rig.states_since(back)), "HV back without an arm"


def test_hv_drops_when_the_whisker_stream_goes_silent(rig: Rig) -> None:
    with commanding(rig) as boss:
        armed = whisk(rig, boss, lease_s=1.0)
        with renewing(rig, boss):
            assert wait_until(lambda: hv_on(rig, armed), 5.0)
            silence_whiskers(rig, "HV stayed on")
    rig.start_whiskers()
    assert wait_until(lambda: stream_flows(rig), 20.0)


def assert_stays_off_then_ramps_on_arm(
    rig: Rig, by_cli: bool = False, since_ns: int | None = None
) -> None:
    """With the trial still renewing its lease, HV stays off: only an arm brings it back, and
    then from the board's own 0 V at the slew limit, not in one step. `since_ns`: from when (wall
    clock) every status read must show HV off (default: now)."""
    since_ns = time.time_ns() if since_ns is None else since_ns
    quiet = time.monotonic()
    assert wait_until(lambda: time.monotonic() - quiet > 2.0, 3.0)
    read = rig.states_read_since(since_ns)
    assert read, "no deap state read since"
    came_back = [s for s in read if s.hv_enabled]
    assert not came_back, (
        f"HV came back without an arm: {max(came_back[0].setpoints_v):.0f} V",
        came_back[:3],
        rig.children["deap"].stderr_lines[-15:],
    )
    assert not rig.latest().armed
    assert "not armed" in ctl_deap(rig, DeapCtlCommand.STATUS).message
    armed = time.time_ns()
    if by_cli:
        done = bellabot("ctl", "deap", "arm", *rig.common)
        assert done.returncode == 0 and "armed" in done.stdout, done.stderr
    else:
        reply = ctl_deap(rig, DeapCtlCommand.ARM)
        assert reply.ok, reply.message
    assert wait_until(lambda: hv_on_and_high(rig, armed), 5.0)
    first_on = next(s for s in rig.states_read_since(armed) if s.hv_enabled)
    # One state period (0.1 s) and one update later at most: slew × 0.15 s, not a jump.
    assert max(first_on.setpoints_v) <= SLEW_V_PER_S * 0.15 + 1.0, first_on.setpoints_v


def ctl_deap(rig: Rig, command: DeapCtlCommand) -> CtlReplyMsg:
    payload = command_payload(DeapCtlMsg(command=command))
    replies = list(rig.router.get(rig.keys.deap_ctl, payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return decode(bytes(replies[0].ok.payload), CtlReplyMsg)


def test_hv_stays_off_after_a_board_link_loss_until_rearmed(rig: Rig) -> None:
    with commanding(rig) as boss:
        armed = whisk(rig, boss, lease_s=1.0)
        with renewing(rig, boss):
            assert wait_until(lambda: hv_on_and_high(rig, armed), 5.0), (
                rig.latest(),
                rig.children["deap"].stderr_lines[-10:],
            )
            fault = SimFaultMsg(device=SimDevice.DEAP_BOARD, unplug_s=0.6)
            replies = list(rig.router.get(rig.keys.sim_fault, payload=encode(fault), timeout=5.0))
            assert [decode(bytes(r.ok.payload), CtlReplyMsg).ok for r in replies] == [True]
            pulled = time.monotonic()
            assert wait_until(lambda: time.monotonic() - pulled > 1.5, 2.0)
            assert_stays_off_then_ramps_on_arm(rig, by_cli=True)


def test_a_tripped_board_watchdog_needs_a_rearm(rig: Rig) -> None:
    """The deap service stalls (SIGSTOP) past the board's watchdog: the board drops HV; when the
    service runs again it reads the trip from the board's status and keeps HV off."""
    deap = rig.children["deap"].process
    with commanding(rig) as boss:
        armed = whisk(rig, boss, lease_s=1.0)
        with renewing(rig, boss):
            assert wait_until(lambda: hv_on_and_high(rig, armed), 5.0), rig.latest()
            os.kill(deap.pid, signal.SIGSTOP)
            try:
                stalled = time.monotonic()
                assert wait_until(lambda: time.monotonic() - stalled > 0.8, 1.0)
            finally:
                os.kill(deap.pid, signal.SIGCONT)
                resumed_ns = time.time_ns()
            assert_stays_off_then_ramps_on_arm(rig, since_ns=resumed_ns)


def test_voltage_steps_stay_within_the_slew_limit(rig: Rig) -> None:
    with commanding(rig) as boss:
        started = time.monotonic()
        whisk(rig, boss, lease_s=1.0)
        with renewing(rig, boss):
            assert wait_until(lambda: time.monotonic() - started > 3.0, 4.0)
    observed = [(t, s) for t, s in list(rig.states) if t >= started and s.hv_enabled]
    steps = [
        (np.max(np.abs(np.subtract(b.setpoints_v, a.setpoints_v))), tb - ta)
        for (ta, a), (tb, b) in itertools.pairwise(observed)
    ]
    assert steps, "no whisking seen"
    # States are 0.1 s apart on the service's clock; the test's receive times jitter around it.
    assert max(step for step, _ in steps) <= SLEW_V_PER_S * 0.15, steps


# ---------------------------------------------------------------- the arm


def move_command(request_id: int, xyz: np.ndarray, quat: np.ndarray) -> NeckCmdMsg:
    return NeckCmdMsg(
        request_id=request_id,
        command=NeckCommand.MOVE,
        xyz_mm=[float(v) for v in xyz],
        quat=[float(v) for v in quat],
        speed_mm_s=100.0,
    )


def neck_move(
    rig: Rig, request_id: int, xyz: np.ndarray, quat: np.ndarray, boss: StandInCommander
) -> NeckReplyMsg:
    """A move from the orchestrator holding the run, and the neck's reply."""
    boss.send(rig.keys.neck_cmd, move_command(request_id, xyz, quat))
    assert wait_until(lambda: any(r.request_id == request_id for r in rig.replies), 15.0)
    return next(r for r in rig.replies if r.request_id == request_id)


def test_the_neck_does_not_move_without_a_commander(rig: Rig) -> None:
    here, quat = np.array(rig.poses[-1].xyz_mm), np.array(rig.poses[-1].quat)
    refused_before = refusals(rig, "neck", "no_commander")
    away = move_command(801, here + np.array([40.0, 0.0, 0.0]), quat)
    rig.router.put(rig.keys.neck_cmd, command_payload(away))
    assert wait_until(lambda: refusals(rig, "neck", "no_commander") > refused_before, 5.0)
    assert np.allclose(rig.poses[-1].xyz_mm, here, atol=0.5), "moved with no orchestrator"
    assert "commander" in rig.poses[-1].fault


def turned_about_x(quat: np.ndarray, degrees: float) -> np.ndarray:
    """The head's orientation turned about its own x axis (a nod)."""
    turn = np.radians(degrees)
    about_x = np.array(
        [[1, 0, 0], [0, np.cos(turn), -np.sin(turn)], [0, np.sin(turn), np.cos(turn)]]
    )
    return matrix_to_quat(quat_to_matrix(quat) @ about_x)


def test_the_neck_refuses_a_head_turned_beyond_its_limit(rig: Rig) -> None:
    here, quat = np.array(rig.poses[-1].xyz_mm), np.array(rig.poses[-1].quat)
    turned = turned_about_x(quat, 80.0)
    assert quat_angle_deg(quat, turned) == pytest.approx(80.0, abs=0.1)
    with commanding(rig) as boss:
        reply = neck_move(rig, 802, here, turned, boss)
        assert not reply.ok and "turn" in reply.error, reply
        assert quat_angle_deg(rig.poses[-1].quat, quat) < 0.5, "the head turned"
        assert neck_move(rig, 803, here, turned_about_x(quat, 10.0), boss).ok


def test_a_zero_quaternion_is_refused_and_the_neck_keeps_moving(rig: Rig) -> None:
    here, quat = np.array(rig.poses[-1].xyz_mm), np.array(rig.poses[-1].quat)
    unchecked = NeckCmdMsg.model_construct(
        request_id=804,
        command=NeckCommand.MOVE,
        xyz_mm=[float(v) for v in here],
        quat=[0.0, 0.0, 0.0, 0.0],
    )
    rejected = rig.health["neck"].rejected
    with commanding(rig) as boss:
        body = boss.stamper.stamp(unchecked).model_dump(mode="python") | {"v": 1}
        rig.router.put(rig.keys.neck_cmd, msgpack.packb(body))
        assert wait_until(lambda: rig.health["neck"].rejected > rejected, 5.0)
        assert wait_until(lambda: any(r.request_id == 804 for r in rig.replies), 5.0), (
            "the malformed command was never answered: its sender waits out its timeout"
        )
        refusal = next(r for r in rig.replies if r.request_id == 804)
        assert not refusal.ok and "malformed" in refusal.error
        assert neck_move(rig, 805, here + np.array([0.0, 10.0, 0.0]), quat, boss).ok


def explore_then(rig: Rig, request_id: int, end: str) -> float:
    """An explore from a stand-in orchestrator that then `end`s ("leave": gone; "freeze": its
    heartbeat stops, its token stays, as a SIGSTOPped one's does); how far the head went."""
    assert wait_until(lambda: "commander" in rig.poses[-1].fault, 5.0), rig.poses[-1].fault
    boss = StandInCommander(rig.router, RIG).__enter__()
    try:
        assert wait_until(lambda: rig.poses[-1].fault == "", 5.0), rig.poses[-1].fault
        start = np.array(rig.poses[-1].xyz_mm)
        explore = NeckCmdMsg(
            request_id=request_id, command=NeckCommand.EXPLORE, distance_mm=60.0, speed_mm_s=20.0
        )
        boss.send(rig.keys.neck_cmd, explore)
        moved = lambda: np.linalg.norm(np.array(rig.poses[-1].xyz_mm) - start)  # noqa: E731
        assert wait_until(lambda: moved() > 4.0, 5.0)
        if end == "leave":
            boss.leave()
        else:
            boss.beating = False
        assert wait_until(lambda: any(r.request_id == request_id for r in rig.replies), 10.0)
    finally:
        boss.leave()
    reply = next(r for r in rig.replies if r.request_id == request_id)
    with commanding(rig) as boss:
        assert neck_move(rig, request_id + 1, start, np.array(rig.poses[-1].quat), boss).ok
    return float(np.linalg.norm(np.array(reply.xyz_mm) - start))


@pytest.mark.parametrize("end", ["leave", "freeze"])
def test_the_neck_stops_when_the_orchestrator_disappears_or_freezes(rig: Rig, end: str) -> None:
    travelled = explore_then(rig, 901 if end == "leave" else 911, end)
    assert travelled < 30.0, f"the explore went on for {travelled:.0f} mm without a controller"


# ---------------------------------------------------------------- one commander, the estop


def refusals(rig: Rig, service: str, reason: str) -> int:
    return int(rig.health[service].extra.get(f"refused_{reason}", 0))


def test_a_second_commander_neither_arms_hv_nor_moves_the_arm(rig: Rig) -> None:
    """Observed on an open rig: a client that could put on deap/cmd armed HV during a pause
    (3,942 V while the orchestrator said "paused"), and one that declared
    alive/orchestrator/attacker moved the arm +40 mm with no orchestrator running."""
    here, quat = np.array(rig.poses[-1].xyz_mm), np.array(rig.poses[-1].quat)
    attacker = rig.router.liveliness().declare_token(f"{rig.keys.prefix}/alive/orchestrator/x")
    try:
        refused_before = refusals(rig, "neck", "no_commander")
        away = move_command(821, here + np.array([40.0, 0.0, 0.0]), quat)
        rig.router.put(rig.keys.neck_cmd, command_payload(away))
        assert wait_until(lambda: refusals(rig, "neck", "no_commander") > refused_before, 5.0)
        assert np.allclose(rig.poses[-1].xyz_mm, here, atol=0.5), "the attacker moved the arm"
    finally:
        attacker.undeclare()
    with commanding(rig) as holder, StandInCommander(rig.router, RIG, host="laptop") as second:
        deap_before = refusals(rig, "deap", "second_commander")
        neck_before = refusals(rig, "neck", "second_commander")
        tried = time.monotonic()
        whisk(rig, second, lease_s=1.0)
        with renewing(rig, second):
            assert wait_until(
                lambda: refusals(rig, "deap", "second_commander") > deap_before + 2, 5.0
            ), rig.health["deap"].extra
            assert not any(s.hv_enabled for s in rig.states_since(tried)), "the second armed HV"
            move = move_command(822, here + np.array([40.0, 0.0, 0.0]), quat)
            second.send(rig.keys.neck_cmd, move)
            assert wait_until(lambda: refusals(rig, "neck", "second_commander") > neck_before, 5.0)
        assert np.allclose(rig.poses[-1].xyz_mm, here, atol=0.5), "the second moved the arm"
        armed = whisk(rig, holder, lease_s=1.0)
        with renewing(rig, holder):
            assert wait_until(lambda: hv_on(rig, armed), 5.0), "the holder is followed"


def ctl(rig: Rig, *args: str) -> tuple[int, str]:
    done = bellabot("ctl", *args, *rig.common)
    return done.returncode, done.stdout + done.stderr


def test_the_estop_turns_hv_off_and_stops_the_arm_latched_until_released(rig: Rig) -> None:
    arrivals: list[float] = []
    watch = rig.router.declare_subscriber(
        rig.keys.estop, lambda _: arrivals.append(time.monotonic())
    )
    try:
        with commanding(rig) as boss:
            armed = whisk(rig, boss, lease_s=1.0)
            with renewing(rig, boss):
                assert wait_until(lambda: hv_on_and_high(rig, armed), 5.0), rig.latest()
                code, said = ctl(rig, "estop")
                assert code == 0 and "deap: estop latched" in said and "neck:" in said, said
                off = next(t for t, s in list(rig.states) if t >= arrivals[0] and not s.hv_enabled)
                # The ramp at the slew limit (at most 0.4 s for any accepted config), and a state.
                assert off - arrivals[0] < 0.5, f"HV off {off - arrivals[0]:.2f} s after the estop"
                latched = time.monotonic()
                whisk(rig, boss, lease_s=1.0, arm=True)  # the commander tries to re-arm
                assert wait_until(lambda: time.monotonic() - latched > 1.0, 2.0)
                assert not any(s.hv_enabled for s in rig.states_since(latched))
                assert "estop" in ctl_deap(rig, DeapCtlCommand.STATUS).message
                assert not ctl_deap(rig, DeapCtlCommand.ARM).ok, "the operator's arm neither"
                here, quat = np.array(rig.poses[-1].xyz_mm), np.array(rig.poses[-1].quat)
                moved = neck_move(rig, 831, here + np.array([0.0, 10.0, 0.0]), quat, boss)
                assert not moved.ok and "estop" in moved.error, moved
                assert rig.poses[-1].estop and rig.latest().estop
                code, said = ctl(rig, "estop", "--release")
                assert code == 0 and "released" in said, said
                assert not rig.latest().hv_enabled, "a release arms nothing"
                armed = whisk(rig, boss, lease_s=1.0, arm=True)
                assert wait_until(lambda: hv_on(rig, armed), 5.0), (
                    rig.latest(),
                    rig.children["deap"].stderr_lines[-15:],
                )
                assert neck_move(rig, 832, here, quat, boss).ok
    finally:
        watch.undeclare()
