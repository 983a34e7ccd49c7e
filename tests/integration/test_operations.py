"""Operating the rig: `bellabot ctl` against running services, and `bellabot up` supervising a
host's share (restart after a crash, clean stop on Ctrl-C)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support import (
    BellabotProcess,
    StandInCommander,
    bellabot,
    bellabot_process,
    free_port,
    wait_until,
)

from bellabot.common.runtime.session import (
    Mode,
    ZenohSettings,
    open_when_reachable,
    session_config,
)
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.keys import RigKeys, parse_alive
from bellabot.common.wire.messages import (
    NeckCmdMsg,
    NeckCommand,
    NeckPoseMsg,
    NeckReplyMsg,
    Phase,
    StateMsg,
)


def watch_alive(session: zenoh.Session, rig: str) -> tuple[set[str], object]:
    alive: set[str] = set()

    def on_token(sample: zenoh.Sample) -> None:
        parsed = parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            alive.add(parsed[1])
        else:
            alive.discard(parsed[1])

    watcher = session.liveliness().declare_subscriber(
        RigKeys(rig).all_alive(), on_token, history=True
    )
    return alive, watcher


def test_ctl_talks_to_the_learner(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(endpoint,))
    state = tmp_path / "weights.json"
    with zenoh.open(session_config(settings)) as router:
        alive, watcher = watch_alive(router, "ops")
        learner = BellabotProcess(
            "run", "learner", "--connect", endpoint, "--rig", "ops", "--state-file", str(state)
        )
        map_ = None
        try:
            # It asks the map for its belief before it listens, and says it is waiting.
            assert wait_until(
                lambda: any("waiting for the map's belief" in x for x in learner.stderr_lines),
                30.0,
            ), learner.stderr_lines
            assert "learner" not in alive
            map_ = BellabotProcess(
                *("run", "map", "--connect", endpoint, "--rig", "ops", "--morph", "4"),
                *("--seed", "7"),
            )
            assert wait_until(lambda: "learner" in alive, 30.0), learner.stderr_lines
            assert any(
                "the map's belief: head 'bellabot-20'" in line and "seed" not in line
                for line in learner.stderr_lines
            ), learner.stderr_lines
            status = bellabot(
                "ctl", "learner", "do", "status", "--rig", "ops", "--connect", endpoint
            )
            assert status.returncode == 0, status.stderr
            assert "paper: 0 updates" in status.stdout
            saved = bellabot("ctl", "learner", "do", "save", "--rig", "ops", "--connect", endpoint)
            assert saved.returncode == 0, saved.stderr
            assert json.loads(state.read_text())["format"] == "bellabot-learner"
            missing = tmp_path / "nowhere.json"
            load = bellabot(
                "ctl",
                "learner",
                "do",
                "load",
                "--path",
                str(missing),
                "--rig",
                "ops",
                "--connect",
                endpoint,
            )
            assert load.returncode == 1
            assert "cannot read" in load.stdout
            replaced = bellabot(
                *("ctl", "learner", "do", "replaced", "--whisker", "3"),
                *("--rig", "ops", "--connect", endpoint),
            )
            assert replaced.returncode == 1
            assert "models no single whisker" in replaced.stdout
            unnamed = bellabot(
                "ctl", "learner", "do", "replaced", "--rig", "ops", "--connect", endpoint
            )
            assert unnamed.returncode == 2
            assert unnamed.stderr.strip().count("\n") == 0 and "--whisker" in unnamed.stderr
            nobody = bellabot("ctl", "status", "--rig", "ops", "--connect", endpoint)
            assert nobody.returncode == 2
            assert "no answer" in nobody.stderr
        finally:
            learner.stop()
            if map_ is not None:
                map_.stop()
            watcher.undeclare()


def test_up_restarts_a_crashed_service_and_stops_cleanly(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(
        f'rig = "upr"\nrouter_endpoints = ["{endpoint}"]\n\n[[hosts]]\nname = "here"\n'
        f'router = true\nrouter_listen = ["{endpoint}"]\nservices = ["map", "learner"]\n'
    )
    logs = tmp_path / "logs"
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bellabot.services",
            "up",
            "--rig-file",
            str(rig_file),
            "--host",
            "here",
            "--log-dir",
            str(logs),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        client = ZenohSettings(Mode.CLIENT, connect=(endpoint,))
        with open_when_reachable(client, 30.0) as s:
            alive, watcher = watch_alive(s, "upr")
            assert wait_until(lambda: {"map", "learner", "router"} <= alive, 40.0), alive
            pids = subprocess.run(
                ["pgrep", "-f", f"{logs}/config/learner.json"], capture_output=True, text=True
            ).stdout.split()
            assert len(pids) == 1
            os.kill(int(pids[0]), signal.SIGKILL)
            assert wait_until(lambda: "learner" not in alive, 10.0)
            assert wait_until(lambda: "learner" in alive, 20.0), "the learner was not restarted"
            watcher.undeclare()
        up.send_signal(signal.SIGINT)
        up.wait(timeout=30)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(timeout=10)
    assert up.returncode == 0, up.stderr.read()
    left = subprocess.run(["pgrep", "-f", str(logs)], capture_output=True, text=True)
    assert left.stdout.strip() == ""
    assert "restarting" in (logs / "learner.log").read_text() or "exited" in up.stderr.read()


def test_up_rejects_a_bad_rig_file(tmp_path: Path) -> None:
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(
        'rig = "x"\nrouter_endpoints = ["tcp/127.0.0.1:1"]\n[[hosts]]\nname = "a"\n'
        'services = ["wiskers"]\n'
    )
    done = bellabot("up", "--rig-file", str(rig_file), "--host", "a")
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0
    assert "services" in done.stderr and "wiskers" in done.stderr
    missing_host = tmp_path / "ok.toml"
    missing_host.write_text(
        'rig = "x"\nrouter_endpoints = ["tcp/127.0.0.1:1"]\n[[hosts]]\nname = "a"\n'
    )
    done = bellabot("up", "--rig-file", str(missing_host), "--host", "b")
    assert done.returncode == 2 and "--host" in done.stderr


def test_shipped_rig_files_are_valid_and_never_scout() -> None:
    from bellabot.services.launch.deployment import load_rig_file

    deploy = Path(__file__).resolve().parents[2] / "deploy"
    for name in ("rig.toml", "sim.toml"):
        rig = load_rig_file(deploy / name)
        assert rig.hosts
    for config in (deploy / "zenoh").glob("*.json5"):
        text = config.read_text()
        assert "multicast: { enabled: false }" in text, config


def test_the_learner_takes_no_belief_of_its_own_from_a_rig_file_or_config(
    tmp_path: Path,
) -> None:
    """The launcher hands the learner nothing of the map's config (the learner asks the map);
    a rig file or learner config that still states the belief for the learner is one line
    naming the field. The seed is the learner's own (its tie-breaks), not the map's."""
    from pydantic import ValidationError

    from bellabot.services.launch.deployment import RigFile, host_specs

    host = {"name": "pc", "services": ["map", "learner"]}
    rig = RigFile(
        rig="x",
        router_endpoints=["tcp/127.0.0.1:1"],
        hosts=[host],
        services={"map": {"morph": 4, "seed": 7}, "learner": {"learner": "geometry"}},
    )
    host_specs(rig, "pc", tmp_path)
    learner = json.loads((tmp_path / "learner.json").read_text())
    assert learner == {"rig": "x", "learner": "geometry"}
    assert json.loads((tmp_path / "map.json").read_text())["morph"] == 4
    for field, value in (("morph", 4), ("morph_params", {}), ("array", "a.toml")):
        with pytest.raises(ValidationError, match=rf"services.learner.{field}: .*map's belief"):
            RigFile(
                rig="x",
                router_endpoints=["tcp/127.0.0.1:1"],
                hosts=[host],
                services={"map": {"seed": 7}, "learner": {field: value}},
            )
    old = tmp_path / "old-learner.json"
    old.write_text(json.dumps({"learner": "geometry", "morph": 4}))
    refused = bellabot("run", "learner", "--config", str(old))
    assert refused.returncode == 2
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1 and "morph: the learner now takes the map's belief" in lines[0], lines


def test_neck_streams_pose_and_refuses_targets_outside_the_workspace(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    abb, logger = free_port(), free_port()
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(endpoint,))
    keys = RigKeys("necktest")
    with zenoh.open(session_config(settings)) as router:
        poses: list[NeckPoseMsg] = []
        replies: list[NeckReplyMsg] = []
        router.declare_subscriber(
            keys.neck_pose, lambda s: poses.append(decode(bytes(s.payload), NeckPoseMsg))
        )
        router.declare_subscriber(
            keys.neck_reply, lambda s: replies.append(decode(bytes(s.payload), NeckReplyMsg))
        )
        alive, watcher = watch_alive(router, "necktest")
        commander = StandInCommander(router, "necktest").__enter__()
        sim = BellabotProcess(
            "sim",
            "--abb-port",
            str(abb),
            "--abb-logger-port",
            str(logger),
            "--sensor-port",
            "0",
            "--deap-port",
            "0",
            "--camera-port",
            "0",
            "--rig",
            "necktest",
            "--connect",
            endpoint,
        )
        neck = BellabotProcess(
            "run",
            "neck",
            "--port",
            str(abb),
            "--logger-port",
            str(logger),
            "--rig",
            "necktest",
            "--connect",
            endpoint,
        )
        try:
            assert wait_until(lambda: {"sim", "neck"} <= alive, 30.0), neck.stderr_lines
            assert wait_until(lambda: len(poses) > 20, 10.0)
            first = len(poses)
            started = time.monotonic()
            assert wait_until(lambda: time.monotonic() - started > 2.0, 3.0)
            rate = (len(poses) - first) / (time.monotonic() - started)
            assert rate >= 50, rate
            assert wait_until(lambda: poses[-1].fault == "", 10.0), "the neck saw no commander"
            here = np.array(poses[-1].xyz_mm)
            outside = NeckCmdMsg(
                request_id=7,
                command=NeckCommand.MOVE,
                xyz_mm=(here + np.array([0, 0, 2000.0])).tolist(),
                quat=poses[-1].quat,
            )
            commander.send(keys.neck_cmd, outside)
            assert wait_until(lambda: any(r.request_id == 7 for r in replies), 10.0)
            reply = next(r for r in replies if r.request_id == 7)
            assert not reply.ok and "outside workspace" in reply.error
            assert np.allclose(reply.xyz_mm, here, atol=0.5), "a refused move must not move"
            inside = NeckCmdMsg(
                request_id=8,
                command=NeckCommand.MOVE,
                xyz_mm=(here + np.array([0, 20.0, 0])).tolist(),
                quat=poses[-1].quat,
                speed_mm_s=100.0,
            )
            commander.send(keys.neck_cmd, inside)
            assert wait_until(lambda: any(r.request_id == 8 for r in replies), 10.0)
            done = next(r for r in replies if r.request_id == 8)
            assert done.ok and np.allclose(done.xyz_mm, here + np.array([0, 20.0, 0]), atol=0.5)
        finally:
            neck.stop()
            sim.stop()
            watcher.undeclare()
            commander.leave()


def test_up_says_a_runs_fault_and_how_to_resume(tmp_path: Path) -> None:
    """`up` on the orchestrator's host keeps the rig up through a run's fault and says what it
    is and how to go on (here the state a faulted run announces, put on its key)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(
        f'rig = "upf"\nrouter_endpoints = ["{endpoint}"]\n\n[[hosts]]\nname = "here"\n'
        f'router = true\nrouter_listen = ["{endpoint}"]\nservices = ["orchestrator"]\n'
    )
    fault = "the neck service fell silent; paused: `bellabot ctl resume` goes on once it answers"
    keys = RigKeys("upf")
    with bellabot_process(
        "up", "--rig-file", str(rig_file), "--host", "here", "--log-dir", str(tmp_path / "logs")
    ) as up:
        client = ZenohSettings(Mode.CLIENT, connect=(endpoint,))
        with open_when_reachable(client, 30.0) as session:
            alive, watcher = watch_alive(session, "upf")
            assert wait_until(lambda: "orchestrator" in alive, 40.0), up.stderr_lines[-5:]
            said = lambda: " ".join(up.stderr_lines)  # noqa: E731

            def announce(phase: Phase, message: str) -> None:
                state = StateMsg(
                    phase=phase,
                    trial=3,
                    contacts_target=10,
                    contacts_done=2,
                    failed_trials=1,
                    message=message,
                    t_ns=time.time_ns(),
                )
                session.put(keys.orchestrator_state, encode(state))

            assert wait_until(lambda: announce(Phase.FAULT, fault) or "faulted" in said(), 20.0)
            assert "bellabot ctl resume" in said() and "the neck service fell silent" in said()
            assert wait_until(lambda: announce(Phase.EXPLORE, "") or "goes on" in said(), 20.0)
            watcher.undeclare()
        assert up.process.poll() is None, "up ended with the run's fault"
