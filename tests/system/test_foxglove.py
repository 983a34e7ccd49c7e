"""The rig in Foxglove, checked with clients that are not bellabot's: the Foxglove WebSocket
protocol's own client (`@foxglove/ws-protocol`) connects to `bellabot view` during a short demo
and decodes its channels by their schemas; the MCAP project's reader (`@mcap/core`) reads the
recording `bellabot record` made of the same demo; and `bellabot replay` of that recording feeds
`view`. The clients live in tests/js (Node); without Node these tests are skipped."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import BellabotProcess, demo_argv, free_port, wait_until

JS = Path(__file__).resolve().parents[1] / "js"
CONTACTS = 6
WELL_KNOWN = {
    "/camera/image": "foxglove.CompressedImage",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/map/scene": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransforms",
    "/events": "foxglove.Log",
}


@pytest.fixture(scope="module")
def node() -> str:
    """Node, with the clients' packages installed from tests/js/package-lock.json."""
    found = shutil.which("node")
    npm = shutil.which("npm")
    if found is None or npm is None:
        pytest.skip("Node.js and npm are needed for the Foxglove and MCAP clients (tests/js)")
    installed = JS / "node_modules" / ".package-lock.json"
    lock = JS / "package-lock.json"
    if not installed.exists() or installed.read_bytes() != lock.read_bytes():
        done = subprocess.run(
            [npm, "ci", "--no-audit", "--no-fund", "--prefix", str(JS)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr[-2000:]
    return found


def client_lines(done: subprocess.CompletedProcess[str]) -> dict[str, dict]:
    assert done.returncode == 0, done.stderr[-2000:]
    return {row["topic"]: row for row in map(json.loads, done.stdout.splitlines())}


def watch(node: str, port: int, timeout_s: float, *topics: str) -> subprocess.Popen[str]:
    """The protocol's own client on `bellabot view`: one line per channel when every topic
    has a message, or at the deadline."""
    return subprocess.Popen(
        [node, str(JS / "ws_client.mjs"), f"ws://127.0.0.1:{port}", str(timeout_s), *topics],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def serving(view: BellabotProcess) -> bool:
    return any("Foxglove: ws://" in line for line in view.stderr_lines)


@pytest.fixture(scope="module")
def watched_demo(
    node: str, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[dict[str, dict], Path, subprocess.CompletedProcess[str]]]:
    """A short demo with `view` and `record` on its router from the start, and the ws client
    watching until it has decoded every channel a lab looks at."""
    out = tmp_path_factory.mktemp("watched")
    router, foxglove_port = free_port(), free_port()
    recording = out / "run.mcap"
    demo = subprocess.Popen(
        demo_argv(CONTACTS, out / "demo", router),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    connect = ("--connect", f"tcp/127.0.0.1:{router}")
    view = BellabotProcess("view", *connect, "--port", str(foxglove_port), "--duration", "300")
    recorder = BellabotProcess("record", *connect, "-o", str(recording), "--duration", "300")
    try:
        assert wait_until(lambda: serving(view), 30.0), view.stderr_lines[-20:]
        wanted = ("/camera/image", "/camera/annotations", "/map/scene", "/whiskers/signals")
        client = watch(node, foxglove_port, 150.0, *wanted, "/tf", "/errors")
        stdout, stderr = client.communicate(timeout=200)
        seen = client_lines(
            subprocess.CompletedProcess(client.args, client.returncode, stdout, stderr)
        )
        _, demo_err = demo.communicate(timeout=300)
        assert demo.returncode == 0, demo_err[-3000:]
    finally:
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            demo.wait(timeout=60)
        view.stop()
    recorder.process.send_signal(signal.SIGINT)
    assert recorder.process.wait(timeout=30) == 0, recorder.stderr_lines[-20:]
    recorder.stop()
    read = subprocess.run(
        [node, str(JS / "mcap_read.mjs"), str(recording)], capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    yield seen, recording, read


@pytest.mark.slow
def test_a_foxglove_client_decodes_the_image_scene_and_whisker_channels_of_view(
    watched_demo,
) -> None:
    seen, _, _ = watched_demo
    for topic, schema in WELL_KNOWN.items():
        assert seen[topic]["schemaName"] == schema and seen[topic]["encoding"] == "protobuf"
    image = seen["/camera/image"]["first"]
    assert image["format"] == "jpeg" and image["data"]["length"] > 1000
    assert image["data"]["first"] == 0xFF, "a JPEG starts FF D8"
    annotations = seen["/camera/annotations"]["first"]
    assert annotations["points"]["length"] == 1, "the aim's cross"
    scene = seen["/map/scene"]
    assert scene["messages"] >= 2 and scene["first"]["entities"]["length"] >= 1
    signals = seen["/whiskers/signals"]
    assert signals["schemaName"] == "bellabot.view.WhiskerSignals" and signals["encoding"] == "json"
    assert signals["first"]["angle_deg"]["length"] == 20
    assert signals["first"]["hall_x"]["length"] == 20
    assert seen["/tf"]["first"]["transforms"]["length"] >= 1
    assert all(row["error"] is None for row in seen.values()), seen


@pytest.mark.slow
def test_an_mcap_reader_not_bellabots_finds_the_well_known_schemas_of_record(
    watched_demo,
) -> None:
    _, _, read = watched_demo
    channels = client_lines(read)
    for topic, schema in WELL_KNOWN.items():
        row = channels[topic]
        assert (row["schemaName"], row["schemaEncoding"]) == (schema, "protobuf"), row
        assert row["messages"] >= 1 and row["error"] is None, row
    assert channels["/camera/image"]["messages"] >= CONTACTS
    assert channels["/camera/image"]["first"]["format"] == "jpeg"
    scene_entities = {channels["/map/scene"]["first"]["entities"]["first"]["id"]}
    assert scene_entities, channels["/map/scene"]
    assert channels["/whiskers/signals"]["first"]["angle_deg"]["length"] == 20
    trial = channels["bellabot/sim/orchestrator/trial"]
    assert (trial["schemaName"], trial["schemaEncoding"]) == ("bellabot.TrialMsg", "jsonschema")
    assert trial["messages"] >= CONTACTS


@pytest.mark.slow
def test_replay_of_a_recording_feeds_view(node: str, watched_demo) -> None:
    """`bellabot replay` publishes the recording into its own rig; `view --rig` on that rig
    shows the recorded camera view and scene."""
    _, recording, _ = watched_demo
    router_port, foxglove_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    router = BellabotProcess("router", "--listen", endpoint, "--rig", "replay")
    view = BellabotProcess(
        "view", "--connect", endpoint, "--rig", "replay", "--port", str(foxglove_port),
        "--duration", "120",
    )  # fmt: skip
    replay = None
    try:
        assert wait_until(lambda: serving(view), 30.0), view.stderr_lines[-20:]
        client = watch(node, foxglove_port, 90.0, "/camera/image", "/whiskers/signals")
        replay = BellabotProcess(
            "replay", str(recording), "--rig", "replay", "--connect", endpoint, "--speed", "4"
        )
        stdout, stderr = client.communicate(timeout=120)
        seen = client_lines(
            subprocess.CompletedProcess(client.args, client.returncode, stdout, stderr)
        )
    finally:
        for child in (replay, view, router):
            if child is not None:
                child.stop()
    assert seen["/camera/image"]["messages"] >= 1, seen["/camera/image"]
    assert seen["/camera/image"]["first"]["format"] == "jpeg"
    assert seen["/whiskers/signals"]["messages"] >= 1
