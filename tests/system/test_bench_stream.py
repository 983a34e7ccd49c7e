"""The whisker-stream bench (frame accounting, process hygiene) and the cheap paths it measures:
the stream payload and the contact detector must behave exactly as the validated, plain code."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from bellabot.bench import stream
from bellabot.bench.harness import cpu_seconds
from bellabot.common.devices.sensor_board import codec as sensor_board
from bellabot.common.devices.sensor_board.codec import SensorFrame
from bellabot.common.devices.sensor_board.emulator import MAX_CATCH_UP_FRAMES
from bellabot.common.science.contact import ContactDetector, Detection, DetectorParams
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.messages import WhiskerFrameMsg
from bellabot.services.whiskers.service import stream_payload

POINT_FIELDS = {"whiskers", "rate_hz", "lost", "loss", "whiskers_cpu_percent"}


def child_pids() -> set[int]:
    """Live processes whose parent is this test process."""
    children = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if int(fields[1]) == os.getpid() and fields[0] != "Z":
            children.add(int(entry.name))
    return children


@pytest.mark.timeout(90)
def test_quick_bench_accounts_for_every_frame_and_leaves_no_process() -> None:
    before = child_pids()
    section = stream.measure(quick=True)["stream"]
    assert child_pids() <= before

    assert section["rate_hz"] == 500 and section["whiskers"] == 20
    assert section["cpu_target_percent"] == 8.0  # the target at 500 Hz × 20
    assert section["frames_received"] > 0
    assert section["frames_received"] + section["lost"] == section["frames_sent"]
    assert section["loss"] == section["lost"] / section["frames_sent"]
    # The window really is `seconds` of the board's output: no more than its rate allows.
    assert section["frames_sent"] <= 500 * section["seconds"] + MAX_CATCH_UP_FRAMES + 1
    assert section["whiskers_cpu_percent"] > 0
    assert section["detector_armed"]

    points = section["points"]
    assert points[0]["whiskers"] == 20 and points[0]["rate_hz"] == 500
    for point in points:
        assert set(point) >= POINT_FIELDS
        assert point["frames_received"] + point["lost"] == point["frames_sent"]
        assert point["loss"] == point["lost"] / point["frames_sent"]
    assert section["max_whiskers_zero_loss"] in {0, 20, *stream.QUICK_WHISKER_SWEEP}
    assert section["max_rate_hz_zero_loss"] in {0, 500, *stream.QUICK_RATE_SWEEP_HZ}
    assert section["headroom"] == max(
        section["max_whiskers_zero_loss"] / 20, section["max_rate_hz_zero_loss"] / 500
    )
    # The floor beside the service: a bare publisher of the same stream, in its own process.
    bare = section["bare_publisher"]
    assert bare["rate_hz"] == 500 and bare["payload_bytes"] == stream.stream_payload_bytes(20)
    assert 0 < bare["cpu_percent"] < 100 and bare["seconds"] > 0


def test_window_accounting_counts_gaps_at_both_edges() -> None:
    # Window [4, 10): 4, 6, 7 arrive; 5, 8, 9 are lost; 3 and 10 lie outside.
    assert stream.window_accounting([3, 4, 6, 7, 10], 4, 10) == (3, 3)
    # The window's first and last frames missing.
    assert stream.window_accounting([5, 6], 4, 8) == (2, 2)
    # Nothing arrived at all.
    assert stream.window_accounting([], 0, 5) == (0, 5)
    # A duplicate is counted as received but fills no gap, so the sum exceeds what was sent.
    assert stream.window_accounting([4, 4, 5], 4, 6) == (3, 0)


def test_cpu_seconds_agrees_with_the_process_clock() -> None:
    # The bench's CPU figure for the whiskers process comes from this /proc reading.
    start_proc, start_stat = time.process_time(), cpu_seconds(os.getpid())
    deadline = time.process_time() + 0.3
    while time.process_time() < deadline:
        pass
    used_proc = time.process_time() - start_proc
    used_stat = cpu_seconds(os.getpid()) - start_stat
    assert abs(used_stat - used_proc) < 0.1


def decoded_frame(hall: np.ndarray, angle_deg: np.ndarray, seq: int = 7) -> SensorFrame:
    """A frame as the driver hands it over: through the wire format and back."""
    frame = SensorFrame(seq=seq, t_device_us=123_456, hall=hall, angle_deg=angle_deg)
    return sensor_board.unpack_stream_frame(sensor_board.pack_stream_frame(frame))


@pytest.mark.parametrize("n_whiskers", [1, 20, 255])
def test_stream_payload_is_the_validated_message_byte_for_byte(n_whiskers: int) -> None:
    rng = np.random.default_rng(n_whiskers)
    for _ in range(20):
        hall = rng.integers(-32767, 32768, size=(n_whiskers, 2)).astype(np.int16)
        angle_deg = rng.uniform(-180.0, 180.0, size=n_whiskers)
        frame = decoded_frame(hall, angle_deg, seq=int(rng.integers(0, 2**32)))
        validated = WhiskerFrameMsg(
            seq=frame.seq,
            t_device_us=frame.t_device_us,
            t_ns=1_765_000_000_000_000_000,
            hall=hall.tolist(),
            angle_deg=frame.angle_deg.tolist(),
        )
        payload = stream_payload(frame, 1_765_000_000_000_000_000)
        assert payload == encode(validated)
        assert decode(payload, WhiskerFrameMsg) == validated


def test_stream_payload_refuses_what_the_message_refuses() -> None:
    beyond = decoded_frame(np.zeros((2, 2), np.int16), np.array([10.0, 200.0]))
    with pytest.raises(ValidationError):
        stream_payload(beyond, 1)
    empty = decoded_frame(np.zeros((0, 2), np.int16), np.zeros(0))
    with pytest.raises(ValidationError):
        stream_payload(empty, 1)


class ReferenceDetector:
    """The detector as first written (every array rebuilt each frame): the behaviour to keep."""

    def __init__(self, thresholds: np.ndarray, params: DetectorParams) -> None:
        self.thresholds = np.asarray(thresholds, dtype=float)
        self.params = params
        self.run = np.zeros(len(self.thresholds), dtype=int)
        self.peak = np.zeros(len(self.thresholds))
        self.index = 0
        self.quiet_until = -1

    def feed(self, magnitudes: np.ndarray) -> Detection | None:
        index = self.index
        self.index += 1
        above = np.asarray(magnitudes) > self.thresholds
        self.run = np.where(above, self.run + 1, 0)
        self.peak = np.where(above, np.maximum(self.peak, magnitudes), 0.0)
        if index < self.quiet_until:
            return None
        ready = np.flatnonzero(self.run >= self.params.samples_above)
        if not len(ready):
            return None
        whisker = int(ready[np.argmax(self.peak[ready])])
        self.quiet_until = index + self.params.refractory_samples
        onset = index - int(self.run[whisker]) + 1
        self.run[:] = 0
        return Detection(whisker=whisker, onset_index=onset, magnitude=float(self.peak[whisker]))


def test_detector_calls_the_same_contacts_as_the_reference() -> None:
    rng = np.random.default_rng(3)
    params = DetectorParams(samples_above=3, refractory_samples=20)
    thresholds = np.full(8, 1000.0)
    fast, reference = ContactDetector(thresholds, params), ReferenceDetector(thresholds, params)
    # Mostly quiet frames with bursts above threshold on random whiskers, some shorter than N.
    magnitudes = rng.uniform(0, 900, size=(3000, 8))
    for start in rng.integers(0, 2990, size=60):
        magnitudes[start : start + rng.integers(1, 8), rng.integers(0, 8)] += 800
    detections = 0
    for frame in magnitudes:
        expected = reference.feed(frame)
        assert fast.feed(frame) == expected
        detections += expected is not None
        np.testing.assert_array_equal(fast.run, reference.run)
        np.testing.assert_array_equal(fast.peak, reference.peak)
    assert detections >= 10
