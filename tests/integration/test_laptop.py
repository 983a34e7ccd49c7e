"""The analysis laptop's tools: key → schema mapping, echo's display, hz statistics, the MCAP
recording round trip, the report (from a run folder and from a recording), and the tools against
a live demo on localhost."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import signal
import socket
import subprocess
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from rich.console import Console
from support import (
    BellabotProcess,
    StandInOperator,
    bellabot,
    client_rows,
    demo_args,
    foxglove_watch,
    free_port,
    js_node,
    mcap_channels,
    wait_until,
)
from typer.testing import CliRunner

from bellabot.common.offline.experiment import Evaluator, ExperimentConfig, run_experiment
from bellabot.common.runtime.session import Mode, ZenohSettings, session_config
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners.paper import AdaptiveFilter
from bellabot.common.science.morph import MorphType
from bellabot.common.science.pointing import orient_error
from bellabot.common.science.sensory_map import CoarseCoder, MapParams
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import (
    BallPlacedMsg,
    BiasMsg,
    CaptureMsg,
    ContactMsg,
    ContactTruthMsg,
    DeapCmdMsg,
    DeapMode,
    DeapStateMsg,
    EstimateMsg,
    HealthMsg,
    LearnerUpdateMsg,
    NeckCmdMsg,
    NeckPoseMsg,
    NeckReplyMsg,
    ObservationMsg,
    StateMsg,
    TrialMsg,
    WhiskerFrameMsg,
    WhiskersCmdMsg,
    WhiskersStatusMsg,
)
from bellabot.services.cli.main import app
from bellabot.services.laptop import catalog, display, roster
from bellabot.services.laptop.bag import BagWriter, Recording, entries
from bellabot.services.laptop.live import subscribe_all
from bellabot.services.laptop.rates import KeyRate
from bellabot.services.laptop.recording import Recorder
from bellabot.services.laptop.report import BELIEF_METADATA

KEYS = RigKeys("sim")


# ------------------------------------------------------------------ key → model


def test_every_published_key_maps_to_its_payload_model() -> None:
    """The table of docs/keys.md, key by key."""
    expected = {
        KEYS.whisker_stream: WhiskerFrameMsg,
        KEYS.contact: ContactMsg,
        KEYS.whiskers_cmd: WhiskersCmdMsg,
        KEYS.whiskers_status: WhiskersStatusMsg,
        KEYS.deap_cmd: DeapCmdMsg,
        KEYS.deap_state: DeapStateMsg,
        KEYS.neck_cmd: NeckCmdMsg,
        KEYS.neck_reply: NeckReplyMsg,
        KEYS.neck_pose: NeckPoseMsg,
        KEYS.camera_cmd: CaptureMsg,
        KEYS.observation: ObservationMsg,
        KEYS.estimate: EstimateMsg,
        KEYS.bias: BiasMsg,
        KEYS.learner_update: LearnerUpdateMsg,
        KEYS.orchestrator_state: StateMsg,
        KEYS.trial: TrialMsg,
        KEYS.health("whiskers"): HealthMsg,
        KEYS.health("router"): HealthMsg,
        KEYS.sim_contact_truth: ContactTruthMsg,
        KEYS.sim_ball: BallPlacedMsg,
    }
    for key, model in expected.items():
        kind = catalog.kind_of(key)
        assert kind is not None and kind.model is model, key
        assert catalog.kind_of(key.replace("/sim/", "/other-rig/", 1)).model is model
    streams = {k for k, m in expected.items() if catalog.kind_of(k).drop}
    assert streams == {
        KEYS.whisker_stream,
        KEYS.deap_state,
        KEYS.neck_pose,
        KEYS.health("whiskers"),
        KEYS.health("router"),
    }
    assert catalog.kind_of(KEYS.whisker_stream).sequenced
    assert not catalog.kind_of(KEYS.trial).sequenced


def test_keys_without_a_schema_are_unknown() -> None:
    for key in ("bellabot/sim/whiskers", "other/sim/whiskers/stream", "bellabot/sim/a/b/c/d"):
        assert catalog.kind_of(key) is None
    assert catalog.kind_of(KEYS.learner_ctl) is None


def test_key_expressions_resolve_relative_to_the_rig_or_absolute() -> None:
    assert catalog.resolve("whiskers/contact", "sim") == "bellabot/sim/whiskers/contact"
    assert catalog.resolve("/whiskers/**", "lab-2") == "bellabot/lab-2/whiskers/**"
    assert catalog.resolve("bellabot/sim/**", "other") == "bellabot/sim/**"
    assert catalog.resolve("bellabot/*/neck/pose", "x") == "bellabot/*/neck/pose"
    with pytest.raises(ValueError, match="empty chunks"):
        catalog.resolve("whiskers//stream", "sim")
    assert catalog.in_rig("bellabot/sim/neck/cmd", "replay") == "bellabot/replay/neck/cmd"


def test_a_bad_payload_is_reported_not_raised() -> None:
    decoded = catalog.decode_payload(KEYS.contact, b"\x00garbage")
    assert decoded.message is None and "not msgpack" in decoded.error
    wrong_version = msgpack.packb({"v": 99, "seq": 1})
    assert "schema version 99" in catalog.decode_payload(KEYS.contact, wrong_version).error
    assert catalog.decode_payload("bellabot/sim/x/y", b"").kind is None


# ------------------------------------------------------------------ echo display


def frame(seq: int, lowest: int = -7, highest: int = 300) -> WhiskerFrameMsg:
    hall = [[0, 0] for _ in range(20)]
    hall[3][1], hall[17][0] = lowest, highest
    angles = [float(i) for i in range(20)]
    return WhiskerFrameMsg(seq=seq, t_device_us=5, t_ns=7, hall=hall, angle_deg=angles)


def test_large_arrays_are_summarised_and_binary_shown_by_size() -> None:
    line = display.text_line(catalog.decode_payload(KEYS.whisker_stream, encode(frame(42))))
    assert line.startswith("bellabot/sim/whiskers/stream WhiskerFrameMsg seq=42 ")
    assert "hall=[20×2 int, -7..300]" in line
    assert "angle_deg=[20 float, 0..19]" in line
    observation = ObservationMsg(
        request_id=1,
        trial=2,
        contact_seq=3,
        detected=True,
        error_mm=[1.5, -2.0],
        frame_t_ns=9,
        jpeg=b"\xff\xd8" + bytes(1000),
    )
    shown = display.text_line(catalog.decode_payload(KEYS.observation, encode(observation)))
    assert (
        "jpeg=<1002 bytes>" in shown and "error_mm=[1.5, -2]" in shown and "detected=true" in shown
    )


def test_full_shows_every_value_and_json_carries_base64() -> None:
    decoded = catalog.decode_payload(KEYS.whisker_stream, encode(frame(1)))
    assert "[300, 0]" in display.text_line(decoded, full=True)
    summary = json.loads(display.json_line(decoded, 123))
    assert summary["t_rx_ns"] == 123 and summary["schema"] == "WhiskerFrameMsg"
    assert summary["fields"]["hall"] == {"shape": [20, 2], "type": "int", "min": -7, "max": 300}
    assert json.loads(display.json_line(decoded, 0, full=True))["fields"]["hall"][17] == [300, 0]
    jpeg = bytes(range(256))
    observation = ObservationMsg(
        request_id=1, trial=2, contact_seq=3, detected=False, frame_t_ns=9, jpeg=jpeg
    )
    decoded = catalog.decode_payload(KEYS.observation, encode(observation))
    assert json.loads(display.json_line(decoded, 0))["fields"]["jpeg"] == {"bytes": 256}
    full = json.loads(display.json_line(decoded, 0, full=True))["fields"]["jpeg"]
    assert base64.b64decode(full) == jpeg


def test_undecodable_payloads_are_shown_as_such() -> None:
    decoded = catalog.decode_payload(KEYS.neck_pose, b"\x93\x01\x02\x03")
    assert display.text_line(decoded).startswith(
        "bellabot/sim/neck/pose NeckPoseMsg <undecodable: NeckPoseMsg: payload is not a map"
    )
    assert json.loads(display.json_line(decoded, 0))["error"].endswith("payload is not a map")


def test_overlapping_expressions_deliver_each_sample_once() -> None:
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(f"tcp/127.0.0.1:{free_port()}",))
    received: list[str] = []
    with zenoh.open(session_config(settings)) as session:
        subscribers = subscribe_all(
            session,
            ["bellabot/t/**", "bellabot/t/a/*", "bellabot/t/a/b"],
            lambda sample: received.append(sample[0]),
        )
        for key in ("bellabot/t/a/b", "bellabot/t/c", "bellabot/t/a/d", "bellabot/t/end"):
            session.put(key, b"x")
        assert wait_until(lambda: "bellabot/t/end" in received, 5.0)
        for subscriber in subscribers:
            subscriber.undeclare()
    assert received == ["bellabot/t/a/b", "bellabot/t/c", "bellabot/t/a/d", "bellabot/t/end"]


def test_roster_rows_pair_tokens_with_their_latest_health() -> None:
    health = HealthMsg(
        service="map", host="pc-2", pid=42, uptime_s=3725.0, messages_in=5, messages_out=6,
        rejected=1, seq_gaps=0, router_connected=False,
    )  # fmt: skip
    alive = [
        roster.Instance("sim", "pc-2", "map"),
        roster.Instance("lab", "pc-9", "neck"),
        roster.Instance("sim", "pc-1", "whiskers"),
    ]
    heard = {roster.health_instance("sim", health): roster.Heard(health, received_s=10.0)}
    rows = roster.rows(alive, heard, now_s=10.5)
    assert [(r.instance.rig, r.instance.host) for r in rows] == [
        ("lab", "pc-9"),
        ("sim", "pc-1"),
        ("sim", "pc-2"),
    ]
    assert rows[2].health == health and rows[2].age_s == pytest.approx(0.5)
    assert roster.missing_health(alive, heard) == {alive[1], alive[2]}
    console = Console(width=200, record=True)
    console.print(roster.table(rows))
    text = console.export_text()
    assert "1:02:05" in text and "NO" in text and "no health yet" in text


# ------------------------------------------------------------------ hz


def test_hz_rate_jitter_interval_range_and_gaps() -> None:
    rate = KeyRate("k", window_s=10.0)
    # Intervals 10, 10, 10, 30 ms: mean 15 ms, population std √75 ms.
    for arrival, seq in ((1.00, 0), (1.01, 1), (1.02, 2), (1.03, 5), (1.06, 6)):
        rate.add(arrival, seq)
    stats = rate.stats(now_s=1.06)
    assert stats.rate_hz == pytest.approx(1000 / 15)
    assert stats.jitter_ms == pytest.approx(75**0.5)
    assert (stats.min_interval_ms, stats.max_interval_ms) == pytest.approx((10.0, 30.0))
    assert stats.seq_gaps == 2 and stats.messages == 5
    rate.add(1.07, 0)  # the publisher restarted: no gap
    rate.add_undecodable(1.08)
    assert rate.stats(1.08).seq_gaps == 2
    assert rate.stats(1.08).undecodable == 1
    assert "rate 66.7 Hz" in stats.line() and "gaps 2" in stats.line()


def test_hz_forgets_arrivals_outside_the_window() -> None:
    rate = KeyRate("k", window_s=1.0)
    for arrival in (0.0, 0.5, 5.0, 5.1):
        rate.add(arrival)
    stats = rate.stats(now_s=5.2)
    assert stats.in_window == 2 and stats.messages == 4
    assert stats.rate_hz == pytest.approx(10.0)
    assert rate.stats(now_s=100.0).rate_hz is None


# ------------------------------------------------------------------ MCAP round trip


def observation(trial: int, jpeg: bytes) -> ObservationMsg:
    return ObservationMsg(
        request_id=trial,
        trial=trial,
        contact_seq=trial,
        detected=True,
        error_mm=[1.0, 2.0],
        ball_px=[300.0, 200.0],
        radius_px=9.0,
        frame_t_ns=1_700_000_000_123_456_789,
        jpeg=jpeg,
        frame_size_px=[640, 480],
    )


def test_mcap_round_trip_channels_schemas_and_losses(tmp_path: Path) -> None:
    # A real thumbnail (JPEG bytes are not valid UTF-8), 320 × 240 of a 640 × 480 frame.
    jpeg = cv2.imencode(".jpg", np.full((240, 320, 3), 90, np.uint8))[1].tobytes()
    trial = TrialMsg(trial=1, ok=True, whisker=4, estimate_mm=[1.0, 2.0], error_mm=[0.5, -0.5])
    health = HealthMsg(
        service="map",
        host="h",
        pid=1,
        uptime_s=2.0,
        messages_in=1,
        messages_out=2,
        rejected=0,
        seq_gaps=0,
        router_connected=True,
        extra={"connect_attempts": 1},
    )
    sent = [
        (KEYS.whisker_stream, encode(frame(0))),
        (KEYS.whisker_stream, encode(frame(1))),
        (KEYS.whisker_stream, encode(frame(4))),  # 2 frames lost
        (KEYS.whisker_stream, b"\x00garbage"),
        (KEYS.observation, encode(observation(1, jpeg))),
        (KEYS.trial, encode(trial)),
        (KEYS.health("map"), encode(health)),
        ("bellabot/sim/tool/note", msgpack.packb({"text": "hello", "n": 3})),
        ("bellabot/sim/tool/junk", b"\xc1"),
    ]
    path = tmp_path / "run.mcap"
    with path.open("wb") as handle:
        writer = BagWriter(handle)
        for index, (key, payload) in enumerate(sent):
            writer.add(key, payload, 1_000 + index)
        writer.finish()
    stream = writer.tallies[KEYS.whisker_stream]
    assert (stream.messages, stream.seq_gaps, stream.undecodable) == (3, 2, 1)
    assert writer.tallies["bellabot/sim/tool/junk"].undecodable == 1

    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    channels = {c.topic: c for c in summary.channels.values()}
    wire = {topic for topic, c in channels.items() if "zenoh_key" in c.metadata}
    assert wire == {
        KEYS.whisker_stream,
        KEYS.observation,
        KEYS.trial,
        KEYS.health("map"),
        "bellabot/sim/tool/note",
    }
    # Beside them, what Foxglove renders: the whisker signals (every frame, stamped by its
    # t_ns), the camera's view, the errors, the trial as an event, the health and the table of
    # every service's health.
    assert set(channels) - wire == {
        "/whiskers/signals",
        "/errors",
        "/camera/image",
        "/camera/annotations",
        "/events",
        "/health/map",
        "/services/health",
    }
    counts = summary.statistics.channel_message_counts
    assert counts[channels[KEYS.whisker_stream].id] == 3
    assert counts[channels["/whiskers/signals"].id] == 3
    schemas = {s.id: s for s in summary.schemas.values()}
    assert {schemas[channels[t].schema_id].encoding for t in wire - {"bellabot/sim/tool/note"}} == {
        "jsonschema"
    }
    image_schema = schemas[channels["/camera/image"].schema_id]
    assert (image_schema.name, image_schema.encoding) == ("foxglove.CompressedImage", "protobuf")
    assert channels["/camera/image"].message_encoding == "protobuf"
    assert channels["bellabot/sim/tool/note"].schema_id == 0
    observation_schema = json.loads(schemas[channels[KEYS.observation].schema_id].data)
    assert observation_schema["properties"]["jpeg"]["contentEncoding"] == "base64"
    assert all(channels[topic].message_encoding == "json" for topic in wire)

    with path.open("rb") as handle:
        messages = [(c.topic, m) for _, c, m in make_reader(handle).iter_messages()]
    raw = {(topic, m.log_time): json.loads(m.data) for topic, m in messages if topic in wire}
    image = next(m for topic, m in messages if topic == "/camera/image")
    assert jpeg in image.data and image.log_time == 1_004
    recorded_trial = raw[(KEYS.trial, 1_005)]
    assert set(observation_schema["required"]) <= set(raw[(KEYS.observation, 1_004)])
    assert recorded_trial["v"] == 1 and recorded_trial["whisker"] == 4

    back = list(entries(path))
    assert [e.key for e in back] == [KEYS.whisker_stream] * 3 + [
        KEYS.observation,
        KEYS.trial,
        KEYS.health("map"),
        "bellabot/sim/tool/note",
    ]
    assert [e.message.seq for e in back[:3]] == [0, 1, 4]
    by_key = {e.key: e for e in back}
    assert by_key[KEYS.observation].message == observation(1, jpeg)
    assert decode(by_key[KEYS.observation].payload(), ObservationMsg).jpeg == jpeg
    assert by_key[KEYS.health("map")].message == health
    assert msgpack.unpackb(by_key["bellabot/sim/tool/note"].payload()) == {"text": "hello", "n": 3}


class FullDisk(io.BytesIO):
    """A file that accepts `room` bytes, then fails as a full disk does."""

    def __init__(self, room: int) -> None:
        super().__init__()
        self.room = room

    def write(self, data) -> int:
        if len(data) > self.room:
            raise OSError(28, "No space left on device")
        self.room -= len(data)
        return super().write(data)


def test_a_write_error_is_reported_and_later_messages_counted_lost() -> None:
    sink = FullDisk(room=4096)
    recorder = Recorder(BagWriter(sink, chunk_size=1024), sink)
    recorder.start()
    for seq in range(200):
        recorder.put((KEYS.whisker_stream, encode(frame(seq)), seq * 2_000_000))
    recorder.close()
    assert "No space left on device" in recorder.error
    assert recorder.lost_after_error > 0


# ------------------------------------------------------------------ report


@dataclass
class SyntheticRun:
    folder: Path
    initial: np.ndarray
    final: np.ndarray


def synthetic_run(folder: Path, trials: int = 30) -> SyntheticRun:
    """A run folder as `bellabot demo` writes it, from a geometric closed loop: morph 3, seed 0,
    the paper's learner; trial 5 fails (the camera did not see the ball) and teaches nothing."""
    truth = WhiskerArray.from_spec(load_array_spec())
    assumed = Belief.of(truth.spec, MorphType.EXPAND_ROTATE).assumed()
    learner = AdaptiveFilter(CoarseCoder.uniform(MapParams()), 0.5)
    rng = np.random.default_rng(7)
    records = []
    for trial in range(1, trials + 1):
        whisker = (trial * 7) % truth.count
        angle = float(rng.uniform(-truth.whisk_range_deg, truth.whisk_range_deg))
        if trial == 5:
            records.append(
                TrialMsg(trial=trial, ok=False, reason="the camera did not see the ball")
            )
            continue
        estimate = assumed.assumed_tip(np.array(whisker), np.array(angle))[:2]
        features = learner.features(estimate)
        bias = learner.bias(features)
        contact = truth.shaft_point(np.array(whisker), np.array(angle), 0.95)
        error = orient_error(estimate + bias, truth.orient_depth_mm, contact)
        learner.learn(features, error)
        records.append(
            TrialMsg(
                trial=trial,
                ok=True,
                whisker=whisker + 1,
                contact_seq=trial,
                angle_deg=angle,
                estimate_mm=estimate.tolist(),
                bias_mm=bias.tolist(),
                target_mm=(estimate + bias).tolist(),
                error_mm=error.tolist(),
                learner_updates=learner.updates,
                cycle_s=1.5,
            )
        )
    evaluator = Evaluator.build(truth, assumed, learner, ExperimentConfig().world)
    final = evaluator.whisker_errors(evaluator.estimates(learner))
    initial = run_experiment(ExperimentConfig(morph=MorphType.EXPAND_ROTATE, contacts=1), truth)
    folder.mkdir()
    (folder / "records.jsonl").write_text(
        "".join(json.dumps(r.model_dump(mode="json")) + "\n" for r in records)
    )
    summary = {
        "mode": "distributed",
        "morph": 3,
        "protocol": "random",
        "seed": 0,
        "beta": 0.5,
        "learner": "paper",
        "whisker_error_mm": {"final": final.tolist()},
    }
    (folder / "summary.json").write_text(json.dumps(summary))
    return SyntheticRun(folder, initial.initial_whisker_error, final)


def test_report_from_a_run_folder_rebuilds_the_evaluation(tmp_path: Path) -> None:
    run = synthetic_run(tmp_path / "run")
    out = tmp_path / "report"
    result = CliRunner().invoke(app, ["report", str(run.folder), "--out", str(out)])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["contacts"] == 29
    assert summary["whisker_error_mm"]["initial"] == pytest.approx(run.initial.tolist(), abs=1e-9)
    assert summary["whisker_error_mm"]["final"] == pytest.approx(run.final.tolist(), abs=1e-9)
    assert summary["rms_mm"]["final"]["all"] < summary["rms_mm"]["initial"]["all"]
    for figure in ("calibration.png", "learning.png"):
        assert (out / figure).stat().st_size > 10_000
    markdown = (out / "report.md").read_text()
    assert markdown.count("| inner |") + markdown.count("| outer |") == 20
    assert "agrees with the run's summary.json" in markdown
    assert "No orient images: a run folder holds no camera observations" in markdown


def test_report_says_when_the_run_disagrees_and_refuses_contradicting_flags(
    tmp_path: Path,
) -> None:
    run = synthetic_run(tmp_path / "run", trials=8)
    summary = json.loads((run.folder / "summary.json").read_text())
    summary["whisker_error_mm"]["final"] = [0.0] * 20
    (run.folder / "summary.json").write_text(json.dumps(summary))
    runner = CliRunner()
    differs = runner.invoke(app, ["report", str(run.folder), "--out", str(tmp_path / "a")])
    assert differs.exit_code == 0, differs.output
    assert "DIFFERS from the run's summary.json" in (tmp_path / "a" / "report.md").read_text()
    conflict = runner.invoke(
        app, ["report", str(run.folder), "--out", str(tmp_path / "b"), "--morph", "2"]
    )
    assert conflict.exit_code == 2
    assert "--morph: the run's summary.json says 3" in conflict.output
    empty = tmp_path / "empty"
    empty.mkdir()
    missing = runner.invoke(app, ["report", str(empty), "--out", str(tmp_path / "c")])
    assert missing.exit_code == 2 and "no summary.json" in missing.output


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["echo", "whiskers/stream", "--once", "--count", "3"], "--once"),
        (["echo", "whiskers//stream"], "KEYEXPR"),
        (["hz", "neck/pose", "--rig", "a/b"], "--rig"),
        (["record", "-o", "out.txt"], "-o"),
        (["record", "-o", "/no/such/folder/x.mcap"], "-o"),
        (["echo", "whiskers/stream", "--count", "0"], "--count"),
    ],
)
def test_bad_flags_are_one_line_errors_naming_the_flag(args: list[str], flag: str) -> None:
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    assert flag in result.output


# ------------------------------------------------------------------ against a live demo


CONTACTS = 10


def port_open(port: int) -> bool:
    with socket.socket() as probe:
        probe.settimeout(0.5)
        return probe.connect_ex(("127.0.0.1", port)) == 0


def interrupt(child: BellabotProcess) -> None:
    """Ctrl-C, so that a demo stops its own children; SIGTERM and kill only if that fails."""
    if child.process.poll() is None:
        child.process.send_signal(signal.SIGINT)
        try:
            child.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            child.stop()


@dataclass
class RecordedDemo:
    out: Path
    bag: Path
    endpoint: str
    demo_code: int
    recorder_stdout: list[str]
    recorder_code: int
    live: dict[str, subprocess.CompletedProcess[str]]
    # What `@foxglove/ws-protocol`'s client decoded of `bellabot view` during the demo, by
    # channel (None: no Node here), and Node itself.
    foxglove: dict[str, dict] | None
    node: str | None


# What a lab looks at in Foxglove: `view` serves these and `record` writes them.
WELL_KNOWN = {
    "/camera/image": "foxglove.CompressedImage",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/map/scene": "foxglove.SceneUpdate",
    "/head": "foxglove.SceneUpdate",
    "/head/truth": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransforms",
    "/events": "foxglove.Log",
}


def serving(view: BellabotProcess) -> bool:
    return any("Foxglove: ws://" in line for line in view.stderr_lines)


@pytest.fixture(scope="module")
def recorded_demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RecordedDemo]:
    """A short demo recorded from before its start, with the live tools run while it goes on."""
    root = tmp_path_factory.mktemp("laptop")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bag, out = root / "run.mcap", root / "run"
    refusal_bag = root / "tiny.mcap"
    with refusal_bag.open("wb") as handle:
        writer = BagWriter(handle)
        writer.add(KEYS.deap_cmd, encode(DeapCmdMsg(mode=DeapMode.OFF)), 1)
        writer.finish()
    # The recorder starts first and waits for the router (as `record` does for up to 30 s), so
    # it is subscribed long before the run, which starts once all nine processes are alive.
    recorder = BellabotProcess("record", "-o", str(bag), "--connect", endpoint)
    node = js_node()
    foxglove_port = free_port()
    view = BellabotProcess(
        "view", "--connect", endpoint, "--port", str(foxglove_port), "--duration", "300"
    )
    demo = BellabotProcess(*demo_args(CONTACTS, out, port))
    watcher = None
    stack = contextlib.ExitStack()
    try:
        if node is not None:
            assert wait_until(lambda: serving(view), 90.0), view.stderr_lines[-20:]
            wanted = ("/camera/image", "/camera/annotations", "/map/scene", "/whiskers/signals")
            wanted += ("/head", "/head/truth", "/services/health")
            watcher = foxglove_watch(node, foxglove_port, 120.0, *wanted, "/tf", "/errors")
        assert wait_until(lambda: port_open(port), 90.0), demo.stderr_lines[-20:]
        # A fault the load of this machine causes (a service starved past its silence bound)
        # pauses the run, as it should; the operator goes on, as at the rig.
        stack.enter_context(StandInOperator(endpoint))
        assert wait_until(
            lambda: any(line.startswith("recording ") for line in recorder.stderr_lines), 60.0
        ), recorder.stderr_lines
        assert wait_until(lambda: any("rig up" in line for line in demo.stderr_lines), 90.0), (
            demo.stderr_lines[-20:]
        )
        commands = {
            "list": ("list",),
            "echo": ("echo", "whiskers/stream", "--count", "3"),
            "hz": ("hz", "neck/pose", "--count", "2"),
            "refuse": ("replay", str(refusal_bag), "--rig", "sim"),
        }
        with ThreadPoolExecutor(len(commands)) as pool:
            running = {
                name: pool.submit(bellabot, *args, "--connect", endpoint)
                for name, args in commands.items()
            }
            live = {name: future.result() for name, future in running.items()}
        demo_code = demo.process.wait(timeout=180)
        foxglove = client_rows(watcher, 150.0) if watcher is not None else None
    finally:
        stack.close()
        interrupt(demo)
        view.stop()
        recorder_code = recorder.stop()
        if watcher is not None and watcher.poll() is None:
            watcher.kill()
    lines = recorder.read_until("  loss: ", 10.0)
    yield RecordedDemo(out, bag, endpoint, demo_code, lines, recorder_code, live, foxglove, node)


def test_live_tools_see_the_running_rig(recorded_demo: RecordedDemo) -> None:
    listed = recorded_demo.live["list"]
    assert listed.returncode == 0, listed.stderr
    for service in ("router", "sim", "whiskers", "deap", "neck", "camera", "map", "learner"):
        assert f"│ {service} " in listed.stdout, listed.stdout
    assert "orchestrator" in listed.stdout
    echoed = recorded_demo.live["echo"]
    assert echoed.returncode == 0, echoed.stderr
    lines = echoed.stdout.splitlines()
    assert len(lines) == 3 and all("WhiskerFrameMsg seq=" in line for line in lines)
    assert all("hall=[20×2 int" in line for line in lines)
    rates = recorded_demo.live["hz"].stdout.splitlines()
    assert len(rates) == 2 and all(line.startswith(KEYS.neck_pose + "  rate ") for line in rates)
    assert float(rates[-1].split("rate ")[1].split(" Hz")[0]) > 10.0
    refused = recorded_demo.live["refuse"]
    assert refused.returncode == 2
    assert "--rig: rig 'sim' is live" in refused.stderr and "--force" in refused.stderr


def test_the_recording_has_a_channel_and_schema_per_key(recorded_demo: RecordedDemo) -> None:
    assert recorded_demo.demo_code == 0
    assert recorded_demo.recorder_code == 0, recorded_demo.recorder_stdout
    assert any(line.startswith("  loss: ") for line in recorded_demo.recorder_stdout)
    with recorded_demo.bag.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    counts = summary.statistics.channel_message_counts
    channels = {c.topic: c for c in summary.channels.values()}
    for key in (
        KEYS.whisker_stream,
        KEYS.neck_pose,
        KEYS.contact,
        KEYS.observation,
        KEYS.learner_update,
        KEYS.trial,
        KEYS.health("map"),
    ):
        assert counts[channels[key].id] > 0, key
        schema = summary.schemas[channels[key].schema_id]
        assert schema.encoding == "jsonschema"
        assert schema.name == "bellabot." + catalog.kind_of(key).model.__name__
    assert counts[channels[KEYS.learner_update].id] >= CONTACTS


def test_the_recordings_whisker_signals_are_stamped_by_their_samples_time(
    recorded_demo: RecordedDemo,
) -> None:
    """Every frame of the 500 Hz stream is on `/whiskers/signals`, its log and publish times
    and its `timestamp` the frame's `t_ns`, monotonic and 2 ms apart (not bunched by when the
    recorder or the whiskers service read them)."""
    with recorded_demo.bag.open("rb") as handle:
        records = [
            (m.log_time, m.publish_time, json.loads(m.data))
            for _, _, m in make_reader(handle).iter_messages(topics=["/whiskers/signals"])
        ]
    assert len(records) > 1000
    for log_time, publish_time, body in records:
        stamp = body["timestamp"]["sec"] * 10**9 + body["timestamp"]["nsec"]
        assert log_time == publish_time == body["t_ns"] == stamp, body
    stamps = np.array([log_time for log_time, _, _ in sorted(records, key=lambda r: r[2]["seq"])])
    steps_ms = np.diff(stamps) / 1e6
    assert (steps_ms > 0).all(), "monotonic in the frames' order"
    assert np.median(steps_ms) == pytest.approx(2.0, abs=0.01)
    # On the board's 2 ms grid: a longer step is whole samples the emulator, behind on a loaded
    # machine, skipped (it keeps 500 Hz alone; during a demo here 210-240 Hz). Off the grid:
    # only a few steps across a long stall (5 of 4557 in one run here, 0.4-0.8 ms off).
    samples = np.maximum(np.round(steps_ms / 2.0), 1.0)
    on_grid = np.abs(steps_ms - 2.0 * samples) <= 0.21
    assert on_grid.mean() >= 0.99, np.percentile(steps_ms, [0, 1, 5, 50, 95, 99, 100])


def test_report_from_the_recording_matches_the_demo(
    recorded_demo: RecordedDemo, tmp_path: Path
) -> None:
    first = next(e for e in entries(recorded_demo.bag) if e.key == KEYS.learner_update)
    assert first.message.updates == 1, "the recorder joined after the run began"
    done = bellabot("report", str(recorded_demo.bag), "--out", str(tmp_path), timeout_s=60)
    assert done.returncode == 0, done.stderr
    demo = json.loads((recorded_demo.out / "summary.json").read_text())
    rebuilt = json.loads((tmp_path / "summary.json").read_text())
    assert rebuilt["contacts"] == demo["contacts"]
    for moment in ("initial", "final"):
        assert rebuilt["whisker_error_mm"][moment] == pytest.approx(
            demo["whisker_error_mm"][moment], abs=1e-9
        )
    for name in ("orient_first.jpg", "orient_last.jpg"):
        image = cv2.imread(str(tmp_path / name))
        assert image is not None and image.shape[2] == 3
    assert "first trial recorded" in (tmp_path / "report.md").read_text()


def test_the_recording_and_the_run_folder_carry_the_maps_belief(
    recorded_demo: RecordedDemo, tmp_path: Path
) -> None:
    """`record` asks the map for its belief and writes it into the file, the demo into its
    folder, so `report` replays the map's own head; the belief carries no morph or seed, which
    the report then names from its defaults, saying so; a flag whose map is another is said
    and used."""
    expected = Belief.of(load_array_spec(), MorphType.EXPAND_ROTATE, seed=0)
    (values,) = Recording(recorded_demo.bag).metadata(BELIEF_METADATA)
    recorded = Belief.model_validate_json(values["belief"])
    assert values["rig"] == "sim"
    assert recorded == expected and set(recorded.model_dump()) == {"head", "radial"}
    assert Belief.model_validate_json((recorded_demo.out / "belief.json").read_text()) == recorded
    assert any(
        "the map's belief: " in line and f"head {expected.head.name!r}" in line
        for line in recorded_demo.recorder_stdout
    ), recorded_demo.recorder_stdout
    demo = json.loads((recorded_demo.out / "summary.json").read_text())
    assert demo["notes"] == [
        f"The replay of {CONTACTS} trial records agrees with the learner's own update counts "
        "and weights."
    ]
    told = bellabot(
        "report", str(recorded_demo.bag), "--out", str(tmp_path), "--morph", "2", timeout_s=60
    )
    assert told.returncode == 0, told.stderr
    assert (
        "note: --morph 2: the map of morph type 2, seed 0 is not the recording's belief; the "
        "flag is used" in told.stderr
    ), told.stderr
    markdown = (tmp_path / "report.md").read_text()
    assert "Map: morph type 2, seed 0" in markdown
    assert json.loads((tmp_path / "summary.json").read_text())["morph"] == 2


def test_report_from_the_run_folder_matches_the_demo(
    recorded_demo: RecordedDemo, tmp_path: Path
) -> None:
    done = bellabot("report", str(recorded_demo.out), "--out", str(tmp_path), timeout_s=60)
    assert done.returncode == 0, done.stderr
    assert "agrees with the run's summary.json" in (tmp_path / "report.md").read_text()


def test_replay_republishes_into_its_own_rig(recorded_demo: RecordedDemo) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = BellabotProcess("router", "--listen", endpoint)
    echo = BellabotProcess(
        "echo", "orchestrator/trial", "--rig", "replay", "--count", "3", "--connect", endpoint
    )
    replayer = BellabotProcess(
        "replay", str(recorded_demo.bag), "--speed", "20", "--loop", "--connect", endpoint
    )
    try:
        echo.process.wait(timeout=60)
        assert wait_until(lambda: echo.lines.qsize() >= 3, 5.0), echo.stderr_lines
        received = [echo.lines.get_nowait() for _ in range(3)]
    finally:
        replayer_code = replayer.stop()
        echo.stop()
        router.stop()
    assert all(line.startswith("bellabot/replay/orchestrator/trial TrialMsg") for line in received)
    assert replayer_code == 0, replayer.stderr_lines
    assert replayer.read_until("replayed ", 5.0)[-1].endswith("×20)")


def foxglove_run(recorded_demo: RecordedDemo) -> dict[str, dict]:
    if recorded_demo.foxglove is None:
        pytest.skip("Node.js and npm are needed for the Foxglove and MCAP clients (tests/js)")
    return recorded_demo.foxglove


def test_a_foxglove_client_decodes_the_image_scene_and_whisker_channels_of_view(
    recorded_demo: RecordedDemo,
) -> None:
    """`@foxglove/ws-protocol`'s client on `bellabot view` during the demo, decoding each
    channel by the schema it advertises."""
    seen = foxglove_run(recorded_demo)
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
    head = seen["/head"]["first"]["entities"]
    assert head["length"] >= 21 and head["first"]["id"] == "head/plate", "a plate, 20 whiskers"
    truth = seen["/head/truth"]["first"]["entities"]
    assert truth["length"] == 20 and truth["first"]["frameId"] == "head", "the emulator's shafts"
    assert seen["/services/health"]["first"]["services"]["length"] >= 1
    assert all(row["error"] is None for row in seen.values()), seen


def test_an_mcap_reader_not_bellabots_finds_the_well_known_schemas_of_record(
    recorded_demo: RecordedDemo,
) -> None:
    foxglove_run(recorded_demo)
    assert recorded_demo.node is not None
    channels = mcap_channels(recorded_demo.node, recorded_demo.bag)
    for topic, schema in WELL_KNOWN.items():
        row = channels[topic]
        assert (row["schemaName"], row["schemaEncoding"]) == (schema, "protobuf"), row
        assert row["messages"] >= 1 and row["error"] is None, row
    assert channels["/camera/image"]["messages"] >= CONTACTS
    assert channels["/camera/image"]["first"]["format"] == "jpeg"
    assert channels["/map/scene"]["first"]["entities"]["length"] >= 1
    assert channels["/whiskers/signals"]["first"]["angle_deg"]["length"] == 20
    trial = channels[KEYS.trial]
    assert (trial["schemaName"], trial["schemaEncoding"]) == ("bellabot.TrialMsg", "jsonschema")
    assert trial["messages"] >= CONTACTS


def test_replay_of_a_recording_feeds_view(recorded_demo: RecordedDemo) -> None:
    """`bellabot replay` publishes the recording into its own rig; `view --rig` on that rig
    shows the recorded camera view and whisker signals."""
    foxglove_run(recorded_demo)
    assert recorded_demo.node is not None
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
        client = foxglove_watch(
            recorded_demo.node, foxglove_port, 90.0, "/camera/image", "/whiskers/signals"
        )
        replay = BellabotProcess(
            "replay", str(recorded_demo.bag), "--rig", "replay", "--connect", endpoint,
            "--speed", "4",
        )  # fmt: skip
        seen = client_rows(client, 120.0)
    finally:
        for child in (replay, view, router):
            if child is not None:
                child.stop()
    assert seen["/camera/image"]["messages"] >= 1, seen["/camera/image"]
    assert seen["/camera/image"]["first"]["format"] == "jpeg"
    assert seen["/whiskers/signals"]["messages"] >= 1
