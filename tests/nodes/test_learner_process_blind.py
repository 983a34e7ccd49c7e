"""The learner cannot see the truth, part two (the belief and the config: tests/unit/
test_learner_blind.py): nothing the learner service imports is the emulator or reads the array
file, and a running learner process, with the emulator's ground-truth keys published on its
router, never subscribes to them and never opens the array file.

Observed, not assumed: a fresh interpreter's `sys.modules` and an audit hook on every `open`
(`sys.addaudithook`), and zenoh's matching status of publishers on the truth keys, which turns
true as soon as any subscriber anywhere on the router matches them (checked to do so with a
publisher on a key the learner does subscribe to)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from support import free_port, wait_until

from bellabot.common.runtime.session import Mode, ZenohSettings, session_config
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE, load_array_spec
from bellabot.common.wire.codec import encode
from bellabot.common.wire.keys import RigKeys, parse_alive
from bellabot.common.wire.messages import BeliefMsg
from bellabot.services.launch import processes
from bellabot.services.launch.processes import CollectedLines

RIG = "blind"
# Modules that hold or produce the truth: the emulated rig and its devices, the offline world.
TRUTH_MODULES = ("bellabot.services.sim", "bellabot.common.offline")
# A fresh interpreter that notes every file opened, imports or runs what argv[1] says, and
# prints its modules and those files as JSON.
PROBE = """
import json, sys
opened = []
sys.addaudithook(lambda event, args: opened.append(str(args[0])) if event == "open" else None)
exec(sys.argv[1])
print(json.dumps({"modules": sorted(sys.modules), "opened": opened}))
"""
# `bellabot ARGS…` under an audit hook that writes every file it opens (but code) to stderr.
AUDITED = """
import sys
def note(event, args):
    if event == "open" and not str(args[0]).endswith((".py", ".pyc", ".so")):
        sys.__stderr__.write(f"AUDIT open {args[0]}\\n")
        sys.__stderr__.flush()
sys.addaudithook(note)
from bellabot.services.cli.main import main
sys.argv = ["bellabot", *sys.argv[1:]]
main()
"""


def probe(code: str) -> dict[str, list[str]]:
    done = subprocess.run(
        [sys.executable, "-c", PROBE, code], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def truth_modules(modules: list[str]) -> list[str]:
    return [m for m in modules if m.startswith(TRUTH_MODULES) or ".emulator" in m]


def array_files(opened: list[str]) -> list[str]:
    return [p for p in opened if p.endswith(".toml") or Path(p).name == DEFAULT_ARRAY_FILE.name]


def test_nothing_the_learner_service_imports_is_the_emulator_or_reads_the_array_file() -> None:
    learner = probe("import bellabot.services.learner.service")
    assert "bellabot.services.learner.service" in learner["modules"]
    assert truth_modules(learner["modules"]) == []
    assert array_files(learner["opened"]) == []
    # `bellabot run learner` goes through the CLI, which keeps the emulator out too.
    command = probe("import bellabot.services.cli.main")
    assert [m for m in command["modules"] if m.startswith("bellabot.services.sim")] == []
    # The probe sees both when they happen: the emulated rig's module, the array file read.
    sim = probe("import bellabot.services.sim.rig")
    assert "bellabot.services.sim.rig" in truth_modules(sim["modules"])
    reading = probe(
        "from bellabot.common.science.geometry import load_array_spec; load_array_spec()"
    )
    assert str(DEFAULT_ARRAY_FILE) in array_files(reading["opened"])


def serve_belief(session: zenoh.Session) -> zenoh.Queryable:
    """A stand-in for the map, serving the belief of the shipped head (whisker 8 bent)."""
    key = RigKeys(RIG).belief
    payload = encode(BeliefMsg(belief=Belief.of(load_array_spec(), None)))

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply(key, payload)

    return session.declare_queryable(key, answer)


@pytest.mark.timeout(120)
def test_a_running_learner_never_subscribes_to_the_truth_nor_opens_the_array_file() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = RigKeys(RIG)
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(endpoint,))
    alive: set[str] = set()
    ever_matched: set[str] = set()

    def on_token(sample: zenoh.Sample) -> None:
        parsed = parse_alive(str(sample.key_expr))
        if parsed is not None and sample.kind == zenoh.SampleKind.PUT:
            alive.add(parsed[1])

    with zenoh.open(session_config(settings)) as router:
        watcher = router.liveliness().declare_subscriber(keys.all_alive(), on_token, history=True)
        stand_in_map = serve_belief(router)
        publishers = {
            key: router.declare_publisher(key)
            for key in (keys.sim_contact_truth, keys.sim_ball, keys.contact, keys.observation)
        }
        listeners = [
            publisher.declare_matching_listener(
                lambda status, key=key: ever_matched.add(key) if status.matching else None
            )
            for key, publisher in publishers.items()
        ]
        output = CollectedLines()
        learner = processes.start(
            [
                sys.executable,
                "-c",
                AUDITED,
                *("run", "learner", "--connect", endpoint, "--rig", RIG),
            ],
            output,
        )
        try:
            assert wait_until(lambda: "learner" in alive, 60.0), output.stderr[-20:]
            # It declares its subscribers before its token: the keys it listens on match now.
            assert wait_until(lambda: {keys.contact, keys.observation} <= ever_matched, 10.0), (
                ever_matched
            )
            for key in (keys.contact, keys.observation):
                assert publishers[key].matching_status.matching
            for key in (keys.sim_contact_truth, keys.sim_ball):
                assert not publishers[key].matching_status.matching, key
            assert ever_matched.isdisjoint({keys.sim_contact_truth, keys.sim_ball})
            assert learner.alive()
        finally:
            learner.stop(10.0)
            output.finish(10.0)
            for listener in listeners:
                listener.undeclare()
            for publisher in publishers.values():
                publisher.undeclare()
            stand_in_map.undeclare()
            watcher.undeclare()
    opened = [line.removeprefix("AUDIT open ") for line in output.stderr if "AUDIT open" in line]
    assert opened, "the audit hook reports the files the process opens"
    assert array_files(opened) == [], array_files(opened)
    assert ever_matched.isdisjoint({keys.sim_contact_truth, keys.sim_ball})
