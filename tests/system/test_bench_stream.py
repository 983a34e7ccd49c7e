"""The whisker-stream bench's accounting and the cheap paths it measures: the stream payload and
the contact detector must behave exactly as the validated, plain code. (The quick bench's own
stream section, and that it leaves no process, are checked on `bellabot bench --quick` in
test_bench.py.)"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from pydantic import ValidationError

from bellabot.bench import stream
from bellabot.bench.harness import cpu_seconds
from bellabot.common.devices.sensor_board import codec as sensor_board
from bellabot.common.devices.sensor_board.codec import SensorFrame
from bellabot.common.science.contact import ContactDetector, Detection, DetectorParams
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.messages import WhiskerFrameMsg
from bellabot.services.whiskers.service import stream_payload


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
