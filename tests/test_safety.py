"""Safety around the 4 kV board and the arm, proven by doing the damage: commands that stop, a
whisker stream that dies, a controller that disappears, voltages asked above the limit."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh
from support import BellabotProcess, command_payload, free_port, wait_until

from bellabot.common.codec import decode
from bellabot.common.keys import RigKeys
from bellabot.common.messages import (
    DeapCmdMsg,
    DeapMode,
    DeapStateMsg,
    NeckCmdMsg,
    NeckCommand,
    NeckPoseMsg,
    NeckReplyMsg,
)
from bellabot.common.zenoh_session import Mode, ZenohSettings, session_config

RIG = "safety"
VMAX = 2500.0
# How often a test plays the controller, re-sending its whisk command (as the orchestrator does).
COMMAND_PERIOD_S = 0.2


@dataclass
class Rig:
    router: zenoh.Session
    endpoint: str
    keys: RigKeys
    states: list[DeapStateMsg]
    poses: list[NeckPoseMsg]
    replies: list[NeckReplyMsg]
    whiskers: BellabotProcess


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ports = {name: str(free_port()) for name in ("abb", "logger", "sensor", "deap")}
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(endpoint,))
    keys = RigKeys(RIG)
    with zenoh.open(session_config(settings)) as router:
        states: list[DeapStateMsg] = []
        poses: list[NeckPoseMsg] = []
        replies: list[NeckReplyMsg] = []
        router.declare_subscriber(
            keys.deap_state, lambda s: states.append(decode(bytes(s.payload), DeapStateMsg))
        )
        router.declare_subscriber(
            keys.neck_pose, lambda s: poses.append(decode(bytes(s.payload), NeckPoseMsg))
        )
        router.declare_subscriber(
            keys.neck_reply, lambda s: replies.append(decode(bytes(s.payload), NeckReplyMsg))
        )
        common = ("--rig", RIG, "--connect", endpoint)
        sim = BellabotProcess(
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
            *common,
        )
        whiskers = BellabotProcess(
            "run", "whiskers", "--url", f"socket://127.0.0.1:{ports['sensor']}", *common
        )
        deap = BellabotProcess(
            "run",
            "deap",
            "--url",
            f"socket://127.0.0.1:{ports['deap']}",
            "--vmax-v",
            str(VMAX),
            *common,
        )
        neck = BellabotProcess(
            "run", "neck", "--port", ports["abb"], "--logger-port", ports["logger"], *common
        )
        try:
            assert wait_until(lambda: bool(states) and bool(poses), 40.0), deap.stderr_lines
            yield Rig(router, endpoint, keys, states, poses, replies, whiskers)
        finally:
            for child in (neck, deap, whiskers, sim):
                child.stop()


def whisk(rig: Rig, lease_s: float) -> None:
    command = DeapCmdMsg(mode=DeapMode.WHISK, frequency_hz=2.0, amplitude_deg=20.0, lease_s=lease_s)
    rig.router.put(rig.keys.deap_cmd, command_payload(command))


def test_hv_drops_when_the_commands_stop(rig: Rig) -> None:
    whisk(rig, lease_s=0.8)
    assert wait_until(lambda: rig.states[-1].hv_enabled, 5.0), "whisking never turned HV on"
    sent = time.monotonic()
    assert wait_until(lambda: not rig.states[-1].hv_enabled, 5.0), "HV stayed on"
    off_after = time.monotonic() - sent
    assert rig.states[-1].lease_expired
    assert off_after < 0.8 + 0.5, off_after
    assert wait_until(lambda: max(rig.states[-1].measured_v) < 50.0, 5.0)


def test_voltage_never_exceeds_the_configured_maximum(rig: Rig) -> None:
    seen_before = len(rig.states)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        whisk(rig, lease_s=0.5)
        time.sleep(COMMAND_PERIOD_S)
    peaks = [max(s.setpoints_v) for s in rig.states[seen_before:] if s.hv_enabled]
    assert peaks, "no whisking state seen"
    assert max(peaks) <= VMAX + 1e-6
    assert max(peaks) > 0.8 * VMAX, "the pattern should reach near the limit"


def test_hv_drops_when_the_whisker_stream_goes_silent(rig: Rig) -> None:
    stop = time.monotonic() + 20.0
    whisk(rig, lease_s=2.0)
    assert wait_until(lambda: rig.states[-1].hv_enabled, 5.0)
    rig.whiskers.stop()
    silenced = time.monotonic()
    while time.monotonic() < stop and rig.states[-1].hv_enabled:
        whisk(rig, lease_s=2.0)
        wait_until(lambda: not rig.states[-1].hv_enabled, COMMAND_PERIOD_S)
    assert not rig.states[-1].hv_enabled, "HV stayed on with no whisker stream"
    assert time.monotonic() - silenced < 1.0 + 1.5


def test_the_neck_stops_when_the_orchestrator_disappears(rig: Rig) -> None:
    token = rig.router.liveliness().declare_token(rig.keys.alive("orchestrator", "test"))
    start = np.array(rig.poses[-1].xyz_mm)
    rig.router.put(
        rig.keys.neck_cmd,
        command_payload(
            NeckCmdMsg(
                request_id=901, command=NeckCommand.EXPLORE, distance_mm=60.0, speed_mm_s=20.0
            )
        ),
    )
    assert wait_until(lambda: np.linalg.norm(np.array(rig.poses[-1].xyz_mm) - start) > 4.0, 5.0)
    token.undeclare()
    assert wait_until(lambda: any(r.request_id == 901 for r in rig.replies), 10.0)
    reply = next(r for r in rig.replies if r.request_id == 901)
    travelled = float(np.linalg.norm(np.array(reply.xyz_mm) - start))
    assert travelled < 30.0, f"the explore went on for {travelled:.0f} mm without a controller"
    rig.router.put(
        rig.keys.neck_cmd,
        command_payload(
            NeckCmdMsg(
                request_id=902,
                command=NeckCommand.MOVE,
                xyz_mm=start.tolist(),
                quat=rig.poses[-1].quat,
            )
        ),
    )
    assert wait_until(lambda: any(r.request_id == 902 for r in rig.replies), 10.0)
