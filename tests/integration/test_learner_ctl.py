"""A real learner process under `bellabot ctl learner do`: save and load by name only, a corrupt
checkpoint kept aside, one-line refusals, and the learner still answering after them."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import zenoh
from support import BellabotProcess, bellabot, free_port, wait_until

from bellabot.common.runtime.session import Mode, ZenohSettings, session_config
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import load_array_spec
from bellabot.common.science.learners import make_learner
from bellabot.common.science.sensory_map import MapParams
from bellabot.common.wire.codec import encode
from bellabot.common.wire.keys import RigKeys, parse_alive
from bellabot.common.wire.messages import BeliefMsg

BELIEF = Belief.of(load_array_spec(), None)


def serve_belief(session: zenoh.Session, rig: str) -> zenoh.Queryable:
    """A stand-in for the map: the learner waits for a belief before it listens."""
    key = RigKeys(rig).belief
    payload = encode(BeliefMsg(belief=BELIEF))

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply(key, payload)

    return session.declare_queryable(key, answer)


def test_a_running_learner_loads_and_saves_by_name_only(tmp_path: Path) -> None:
    """`bellabot run learner` starting on a corrupt checkpoint, then `bellabot ctl learner do`:
    it comes up from zero with the checkpoint kept aside; a path to a valid state outside its
    state folder (`learner-states` beside the checkpoint) and a JSON list in it are refused like
    a missing name, in one line; a name saves and loads there; and it still answers afterwards."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    folder = tmp_path / "state"
    folder.mkdir()
    (folder / "learner.json").write_text("[1, 2, 3]")
    states = folder / "learner-states"
    states.mkdir()
    (states / "list.json").write_text("[1, 2]")
    outside = tmp_path / "outside.json"
    outside.write_text(json.dumps(make_learner("paper", MapParams(), 0.5).state()))
    config = tmp_path / "learner-config.json"
    config.write_text(json.dumps({"rig": "files", "state_file": str(folder / "learner.json")}))
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(endpoint,))
    alive: set[str] = set()

    def on_token(sample: zenoh.Sample) -> None:
        parsed = parse_alive(str(sample.key_expr))
        if parsed is not None and sample.kind == zenoh.SampleKind.PUT:
            alive.add(parsed[1])

    def ctl(*args: str) -> subprocess.CompletedProcess[str]:
        return bellabot("ctl", "learner", "do", *args, "--rig", "files", "--connect", endpoint)

    with zenoh.open(session_config(settings)) as router:
        watcher = router.liveliness().declare_subscriber(
            RigKeys("files").all_alive(), on_token, history=True
        )
        stand_in_map = serve_belief(router, "files")
        learner = BellabotProcess("run", "learner", "--config", str(config), "--connect", endpoint)
        try:
            assert wait_until(lambda: "learner" in alive, 30.0), learner.stderr_lines
            status = ctl("status")
            assert (status.returncode, status.stdout.strip()) == (0, "paper: 0 updates")
            assert wait_until(lambda: any(" ERROR " in line for line in learner.stderr_lines))
            errors = [line for line in learner.stderr_lines if " ERROR " in line]
            assert len(errors) == 1 and "learner.json.corrupt-" in errors[0], errors
            assert not (folder / "learner.json").exists()
            missing = ctl("load", "--name", "nothing.json")
            assert missing.returncode == 1 and "cannot read" in missing.stdout
            for name in (str(outside), "../outside.json"):
                forbidden = ctl("load", "--path", name)
                assert (forbidden.returncode, forbidden.stdout) == (1, missing.stdout), name
            listed = ctl("load", "--path", "list.json")
            assert (listed.returncode, listed.stdout) == (1, missing.stdout)
            assert listed.stdout.count("\n") == 1, listed.stdout
            saved = ctl("save", "--name", "mine.json")
            assert saved.returncode == 0, saved.stdout + saved.stderr
            assert json.loads((states / "mine.json").read_text())["learner"] == "paper"
            loaded = ctl("load", "--path", "mine.json")
            assert loaded.returncode == 0, loaded.stdout + loaded.stderr
            assert ctl("status").returncode == 0
            assert not any("Traceback" in line for line in learner.stderr_lines)
        finally:
            learner.stop()
            stand_in_map.undeclare()
            watcher.undeclare()
