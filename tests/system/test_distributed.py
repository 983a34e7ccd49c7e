"""The distributed rig on localhost: every service its own process, real zenoh, the emulator
behind the real drivers."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support import (
    BellabotProcess,
    StandInOperator,
    command_payload,
    contact_on,
    demo_args,
    demo_argv,
    free_port,
    ok_trials,
    wait_until,
)

from bellabot.common.runtime.session import Mode, ZenohSettings, session_config
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.keys import RigKeys, parse_alive
from bellabot.common.wire.messages import (
    BeliefMsg,
    BiasMsg,
    ContactMsg,
    CtlReplyMsg,
    DeapStateMsg,
    HealthMsg,
    LearnerCommand,
    LearnerCtlMsg,
    LearnerUpdateMsg,
    NeckPoseMsg,
    ObservationMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
    SimDevice,
    SimFaultMsg,
    StateMsg,
    WhiskersStatusMsg,
)
from bellabot.common.wire.topics import SERVICES


@pytest.fixture
def lonely_port() -> int:
    return free_port()


@pytest.fixture
def service_before_router(lonely_port: int) -> Iterator[BellabotProcess]:
    child = BellabotProcess(
        "run", "map", "--connect", f"tcp/127.0.0.1:{lonely_port}", "--rig", "lonely"
    )
    yield child
    child.stop()


def test_a_service_started_before_the_router_says_so_and_joins_later(
    service_before_router: BellabotProcess, lonely_port: int
) -> None:
    assert wait_until(
        lambda: any("cannot reach" in line for line in service_before_router.stderr_lines), 20.0
    ), service_before_router.stderr_lines
    alive: set[str] = set()
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(f"tcp/127.0.0.1:{lonely_port}",))
    with zenoh.open(session_config(settings)) as router:

        def on_token(sample: zenoh.Sample) -> None:
            parsed = parse_alive(str(sample.key_expr))
            if parsed and sample.kind == zenoh.SampleKind.PUT:
                alive.add(parsed[1])

        watcher = router.liveliness().declare_subscriber(
            RigKeys("lonely").all_alive(), on_token, history=True
        )
        assert wait_until(lambda: "map" in alive, 20.0), service_before_router.stderr_lines
        watcher.undeclare()


def test_bad_payloads_are_counted_not_fatal(lonely_port: int) -> None:
    """Garbage and out-of-range messages on the map's input: rejected, counted, still serving."""
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(f"tcp/127.0.0.1:{lonely_port}",))
    keys = RigKeys("lonely")
    with zenoh.open(session_config(settings)) as router:
        child = BellabotProcess(
            "run", "map", "--connect", f"tcp/127.0.0.1:{lonely_port}", "--rig", "lonely"
        )
        try:
            health: list[dict] = []
            estimates: list[bytes] = []
            router.declare_subscriber(
                keys.health("map"),
                lambda s: health.append(decode(bytes(s.payload), HealthMsg).model_dump()),
            )
            router.declare_subscriber(keys.estimate, lambda s: estimates.append(bytes(s.payload)))
            assert wait_until(lambda: bool(health), 30.0), child.stderr_lines
            good = ContactMsg(
                seq=1,
                whisker=3,
                angle_deg=5.0,
                onset_frame_seq=10,
                onset_t_ns=1,
                detected_t_ns=2,
                magnitude=900.0,
                samples_above=5,
            )
            bad_range = encode(good)[:-1] + b"\xff"
            for payload in (b"\x00garbage", b"\x93\x01\x02\x03", bad_range, encode(good)):
                router.put(keys.contact, payload)
            assert wait_until(lambda: len(estimates) == 1, 10.0)
            assert wait_until(lambda: health[-1]["rejected"] >= 3, 10.0), health[-1]
        finally:
            child.stop()


def test_the_geometry_learner_serves_contacts_it_can_model_and_counts_the_rest(
    lonely_port: int, tmp_path: Path
) -> None:
    """The learner service running `geometry`: a contact on a whisker the head does not have
    is refused and counted, a good one gets the bias that aims at D·(x, y)/z of the assumed tip,
    its orient error teaches it, and told of a replaced whisker it forgets that one's shaft."""
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(f"tcp/127.0.0.1:{lonely_port}",))
    keys = RigKeys("lonely")
    config = tmp_path / "learner.json"
    config.write_text(json.dumps({"rig": "lonely", "learner": "geometry"}))
    truth = WhiskerArray.from_spec(load_array_spec())
    tip = truth.assumed_tip(np.array(2), np.array(5.0))
    belief = encode(BeliefMsg(belief=Belief.of(truth.spec, None)))

    def stand_in_map(query: zenoh.Query) -> None:
        with query:
            query.reply(keys.belief, belief)

    with zenoh.open(session_config(settings)) as router:
        router.declare_queryable(keys.belief, stand_in_map)
        child = BellabotProcess(
            "run", "learner", "--config", str(config), "--connect", f"tcp/127.0.0.1:{lonely_port}"
        )
        try:
            health: list[dict] = []
            biases: list[BiasMsg] = []
            updates: list[LearnerUpdateMsg] = []
            router.declare_subscriber(
                keys.health("learner"),
                lambda s: health.append(decode(bytes(s.payload), HealthMsg).model_dump()),
            )
            router.declare_subscriber(
                keys.bias, lambda s: biases.append(decode(bytes(s.payload), BiasMsg))
            )
            router.declare_subscriber(
                keys.learner_update,
                lambda s: updates.append(decode(bytes(s.payload), LearnerUpdateMsg)),
            )
            assert wait_until(lambda: bool(health), 30.0), child.stderr_lines
            for seq, whisker in ((1, truth.count + 5), (2, 3)):
                router.put(keys.contact, encode(contact_on(seq, whisker, 5.0)))
            assert wait_until(lambda: len(biases) == 1, 10.0), child.stderr_lines
            assert wait_until(lambda: health[-1]["rejected"] >= 1, 10.0), health[-1]
            assert biases[0].contact_seq == 2 and biases[0].learner == "geometry"
            aimed = truth.orient_depth_mm * tip[:2] / tip[2]
            assert np.allclose(biases[0].target_mm, aimed)
            observation = ObservationMsg(
                request_id=1,
                trial=1,
                contact_seq=2,
                detected=True,
                error_mm=[4.0, -3.0],
                frame_t_ns=1,
            )
            router.put(keys.observation, encode(observation))
            assert wait_until(lambda: len(updates) == 1, 10.0), child.stderr_lines
            assert updates[0].updates == 1 and np.any(updates[0].weights)

            def ask(request: LearnerCtlMsg) -> CtlReplyMsg:
                replies = list(
                    router.get(keys.learner_ctl, payload=command_payload(request), timeout=10)
                )
                assert len(replies) == 1 and replies[0].ok is not None, replies
                return decode(bytes(replies[0].ok.payload), CtlReplyMsg)

            status = LearnerCtlMsg(command=LearnerCommand.STATUS)
            assert ask(status).message == "geometry: 1 updates, 0 shafts forgotten"
            told = ask(LearnerCtlMsg(command=LearnerCommand.REPLACED, whisker=3))
            assert told.ok, told.message
            assert ask(status).message == "geometry: 1 updates, 1 shafts forgotten"
            beyond = ask(LearnerCtlMsg(command=LearnerCommand.REPLACED, whisker=truth.count + 1))
            assert not beyond.ok and "out of range" in beyond.message
            unnamed = ask(LearnerCtlMsg(command=LearnerCommand.REPLACED))
            assert not unnamed.ok and "whisker" in unnamed.message
        finally:
            child.stop()


# A kill every 2 trials from the 3rd, the last at the 15th; the run goes on 5 more. (Offline,
# 20 contacts of the geometry learner leave 0.08-0.18 of the initial map error, seeds 0-3.)
KILLED_RUN_CONTACTS = 20


@pytest.mark.slow
def test_every_service_killed_in_turn_the_run_still_completes(tmp_path: Path) -> None:
    """SIGKILL each of the seven services once during a run of the geometry learner (the
    paper's filter runs in the other distributed tests): the supervisor restarts each, the
    learner reloads its checkpoint, posterior and all (no update but the one in flight is lost),
    and the run ends with its normal error reduction."""
    out, port = tmp_path / "faults", free_port()
    demo = subprocess.Popen(
        demo_argv(KILLED_RUN_CONTACTS, out, port, "--learner", "geometry"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    records = out / "records.jsonl"

    victims = ["learner", "map", "whiskers", "deap", "neck", "camera", "orchestrator"]
    killed: list[str] = []
    # A kill while a phase waits on that service pauses the run in FAULT: the operator resumes.
    operator = StandInOperator(f"tcp/127.0.0.1:{port}").__enter__()
    try:
        for step, victim in enumerate(victims):
            assert wait_until(lambda s=step: ok_trials(records) >= 3 + 2 * s, 120.0), demo.stderr
            pids = subprocess.run(
                ["pgrep", "-f", f"{out}/config/{victim}.json"], capture_output=True, text=True
            ).stdout.split()
            assert len(pids) == 1, (victim, pids)
            os.kill(int(pids[0]), signal.SIGKILL)
            killed.append(victim)
        demo.wait(timeout=300)
    finally:
        operator.__exit__()
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            demo.wait(timeout=60)
    assert killed == victims
    assert all("fell silent" in fault for fault in operator.faulted), operator.faulted
    assert demo.returncode == 0, demo.stderr.read()[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["contacts"] == KILLED_RUN_CONTACTS
    assert summary["learner"] == "geometry"
    assert summary["rms_mm"]["final"]["all"] < 0.7 * summary["rms_mm"]["initial"]["all"]
    assert json.loads((out / "learner.json").read_text())["learner"] == "geometry"
    updates = [
        json.loads(line)["learner_updates"]
        for line in records.read_text().splitlines()
        if json.loads(line)["ok"]
    ]
    lost = sum(max(0, earlier + 1 - later) for earlier, later in itertools.pairwise(updates))
    assert lost <= 1, f"learner updates went back by {lost}: {updates}"


class RigWatch:
    """A client on the demo's router that keeps what the test needs to judge the faults."""

    def __init__(self, session: zenoh.Session, keys: RigKeys) -> None:
        self.link: list[tuple[int, bool]] = []  # (receive time ns, link_up) of whiskers status
        self.pauses: list[str] = []
        self.reconnects = 0
        self.alive: set[str] = set()
        self._declared = [
            session.declare_subscriber(keys.whiskers_status, self._on_status),
            session.declare_subscriber(keys.orchestrator_state, self._on_state),
            session.declare_subscriber(keys.health("whiskers"), self._on_health),
            session.liveliness().declare_subscriber(keys.all_alive(), self._on_token, history=True),
        ]

    def _on_status(self, sample: zenoh.Sample) -> None:
        status = decode(bytes(sample.payload), WhiskersStatusMsg)
        self.link.append((time.time_ns(), status.link_up))

    def _on_state(self, sample: zenoh.Sample) -> None:
        state = decode(bytes(sample.payload), StateMsg)
        if state.phase is Phase.PAUSED:
            self.pauses.append(state.message)

    def _on_health(self, sample: zenoh.Sample) -> None:
        extra = decode(bytes(sample.payload), HealthMsg).extra
        self.reconnects = max(self.reconnects, int(extra.get("reconnects", 0)))

    def _on_token(self, sample: zenoh.Sample) -> None:
        parsed = parse_alive(str(sample.key_expr))
        if parsed is not None:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(
                parsed[1]
            )

    def stale_windows(self) -> list[tuple[int, int]]:
        """(first stale report, next flowing report) spans, in receive time."""
        windows, stale_since = [], None
        for t_ns, up in list(self.link):
            if not up and stale_since is None:
                stale_since = t_ns
            elif up and stale_since is not None:
                windows.append((stale_since, t_ns))
                stale_since = None
        return windows


# The orchestrator checks the stream where a trial starts (mid-trial, the explore and the orient
# each refuse a stale one): a stale window wholly inside one trial's orient, capture and reset
# leaves nothing to pause for. A pull much longer than a trial spans a trial's start: this demo's
# cycles ran 1.2 s median beside two CPU hogs, 1.4 s at most but for the router's restart (two
# runs); a 2 s pull fell inside one trial in a CI run, and the pause waited on never came.
UNPLUG_S = 8.0


@pytest.mark.slow
def test_sensor_unplug_and_router_restart_during_a_run(tmp_path: Path) -> None:
    """Pull the emulated sensor board's cable for UNPLUG_S, later SIGKILL the zenoh router: the
    whiskers service reconnects, the orchestrator pauses instead of orienting on a stale stream,
    everyone rejoins the restarted router, and the run finishes with its normal error reduction."""
    port, out, contacts = free_port(), tmp_path / "faults", 30
    keys = RigKeys("sim")
    demo = BellabotProcess(*demo_args(contacts, out, port))
    records = out / "records.jsonl"

    client = ZenohSettings(Mode.CLIENT, connect=(f"tcp/127.0.0.1:{port}",))
    try:
        assert wait_until(lambda: ok_trials(records) >= 4, 120.0), demo.stderr_lines[-20:]
        # The router's restart silences every service: the run pauses, and the operator resumes.
        with zenoh.open(session_config(client)) as session, StandInOperator(client.connect[0]):
            watch = RigWatch(session, keys)
            fault = SimFaultMsg(device=SimDevice.SENSOR_BOARD, unplug_s=UNPLUG_S)
            replies = list(session.get(keys.sim_fault, payload=encode(fault), timeout=10.0))
            assert [decode(bytes(r.ok.payload), CtlReplyMsg).ok for r in replies] == [True]
            assert wait_until(lambda: len(watch.stale_windows()) == 1, 20.0), watch.link
            assert wait_until(lambda: watch.reconnects >= 1, 10.0)
            # The pause's state and the reconnect travel on different keys: either may come first.
            assert wait_until(lambda: "waiting for the whiskers" in watch.pauses, 10.0), (
                watch.pauses
            )

            assert wait_until(lambda: ok_trials(records) >= 12, 120.0), demo.stderr_lines[-20:]
            assert wait_until(lambda: len(watch.alive) == len(SERVICES) + 2, 10.0), watch.alive
            routers = subprocess.run(
                ["pgrep", "-f", f"router --listen tcp/127.0.0.1:{port}"],
                capture_output=True,
                text=True,
            ).stdout.split()
            assert len(routers) == 1, routers
            os.kill(int(routers[0]), signal.SIGKILL)
            assert wait_until(lambda: "router" not in watch.alive, 20.0), watch.alive
            assert wait_until(lambda: len(watch.alive) == len(SERVICES) + 2, 60.0), watch.alive
            assert demo.process.wait(timeout=240) == 0, demo.stderr_lines[-30:]
            windows = watch.stale_windows()
    finally:
        demo.stop()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["contacts"] == contacts
    assert summary["rms_mm"]["final"]["all"] < 0.7 * summary["rms_mm"]["initial"]["all"]
    trials = [json.loads(line) for line in records.read_text().splitlines()]
    for t in trials:
        if t["ok"]:
            assert not any(start < t["orient_cmd_t_ns"] < end for start, end in windows), t


@pytest.mark.slow
def test_pause_is_a_safe_state_on_the_running_rig(tmp_path: Path) -> None:
    """`ctl pause` while the head is whisking: HV goes off at once and stays off through the
    pause (the sensor board unplugged meanwhile too), the arm is still once the move under way
    ends, and the run resumes and completes."""
    port, out, contacts = free_port(), tmp_path / "pause", 12
    keys = RigKeys("sim")
    demo = BellabotProcess(*demo_args(contacts, out, port))
    states: list[tuple[float, DeapStateMsg]] = []
    poses: list[tuple[float, NeckPoseMsg]] = []
    client = ZenohSettings(Mode.CLIENT, connect=(f"tcp/127.0.0.1:{port}",))

    def ctl(session: zenoh.Session, command: OrchestratorCommand) -> None:
        payload = command_payload(OrchestratorCtlMsg(command=command))
        replies = list(session.get(keys.orchestrator_ctl, payload=payload, timeout=10.0))
        assert [decode(bytes(r.ok.payload), CtlReplyMsg).ok for r in replies] == [True]

    try:
        assert wait_until(lambda: ok_trials(out / "records.jsonl") >= 3, 120.0), demo.stderr_lines
        with zenoh.open(session_config(client)) as session:
            session.declare_subscriber(
                keys.deap_state,
                lambda s: states.append((time.monotonic(), decode(bytes(s.payload), DeapStateMsg))),
            )
            session.declare_subscriber(
                keys.neck_pose,
                lambda s: poses.append((time.monotonic(), decode(bytes(s.payload), NeckPoseMsg))),
            )
            assert wait_until(lambda: bool(states) and states[-1][1].hv_enabled, 30.0)
            ctl(session, OrchestratorCommand.PAUSE)
            paused = time.monotonic()
            fault = SimFaultMsg(device=SimDevice.SENSOR_BOARD, unplug_s=2.0)
            assert wait_until(lambda: time.monotonic() > paused + 1.0, 2.0)
            session.get(keys.sim_fault, payload=encode(fault), timeout=5.0)
            assert wait_until(lambda: time.monotonic() > paused + 6.0, 7.0)
            during = [state for t, state in states if t > paused + 0.5]
            assert during and not any(state.hv_enabled for state in during), "HV on while paused"
            still = [pose.xyz_mm for t, pose in poses if t > paused + 2.0]
            assert still and np.ptp(np.array(still), axis=0).max() < 0.5, "the arm moved"
            ctl(session, OrchestratorCommand.RESUME)
            assert demo.process.wait(timeout=240) == 0, demo.stderr_lines[-30:]
    finally:
        demo.stop()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["contacts"] == contacts
