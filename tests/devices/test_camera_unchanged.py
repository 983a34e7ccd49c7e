"""The emulated camera renders and encodes only when the scene in view changed (issue 16), and
still streams at its frame rate: the camera service waits for a *new* frame after an orient."""

from __future__ import annotations

import threading
import time
import urllib.request
from collections.abc import Callable

import numpy as np
import pytest

from bellabot.common.devices.camera import emulator, render
from bellabot.common.devices.camera.emulator import MjpegServer
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.services.sim.rig import RigSim, SimConfig

FPS = 30.0


class Counter:
    """Wraps a function and counts its calls (thread-safe: the producer thread calls it)."""

    def __init__(self, function: Callable) -> None:
        self.function = function
        self.calls = 0
        self._lock = threading.Lock()

    def __call__(self, *args: object, **kwargs: object) -> object:
        with self._lock:
            self.calls += 1
        return self.function(*args, **kwargs)


def read_parts(url: str, count: int, timeout_s: float = 10.0) -> list[bytes]:
    """The first `count` JPEGs of a multipart MJPEG stream."""
    parts: list[bytes] = []
    with urllib.request.urlopen(url, timeout=timeout_s) as stream:
        while len(parts) < count:
            line = stream.readline()
            if not line:
                raise AssertionError(f"stream ended after {len(parts)} parts")
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":", 1)[1])
                stream.readline()
                parts.append(stream.read(length))
    return parts


def noisy_frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (120, 160, 3), dtype=np.uint8)


def test_a_static_scene_is_encoded_once_and_still_streams_at_fps(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    frame = noisy_frame(1)
    encodes = Counter(emulator.cv2.imencode)
    monkeypatch.setattr(emulator.cv2, "imencode", encodes)
    with MjpegServer(lambda: frame, fps=FPS) as server:
        started = time.monotonic()
        parts = read_parts(server.url, 12)
        elapsed = time.monotonic() - started
    # Twelve frames, each a new one of the stream (the server sends only new sequence numbers),
    # at the frame rate: not a burst, not a stall.
    assert 10 / FPS <= elapsed < 12 / FPS + 2.0
    assert len(set(parts)) == 1
    assert encodes.calls == 1, f"a static frame was encoded {encodes.calls} times"


def test_a_new_frame_object_is_encoded_and_streamed(monkeypatch: pytest.MonkeyPatch) -> None:
    frames = [noisy_frame(1)]
    encodes = Counter(emulator.cv2.imencode)
    monkeypatch.setattr(emulator.cv2, "imencode", encodes)
    with MjpegServer(lambda: frames[-1], fps=FPS) as server:
        before = read_parts(server.url, 3)
        frames.append(noisy_frame(2))
        after = read_parts(server.url, 3)
    assert len(set(before)) == 1
    assert after[-1] != before[0]
    assert encodes.calls == 2


@pytest.fixture
def sim() -> RigSim:
    """A RigSim built but not started (no socket is bound before start())."""
    config = SimConfig(abb_port=0, abb_logger_port=0, sensor_port=0, deap_port=0, pty=False)
    return RigSim(config, WhiskerArray.from_spec(load_array_spec()))


def test_the_sim_renders_a_still_ball_once(sim: RigSim, monkeypatch: pytest.MonkeyPatch) -> None:
    renders = Counter(render.render_ball_frame)
    monkeypatch.setattr(render, "render_ball_frame", renders)
    sim.world.ball_world = sim.world.to_world(np.array([10.0, -5.0, 120.0]))
    first = sim._render()
    for _ in range(5):
        assert sim._render() is first
    # A move far below a pixel (the tolerance) is no change either.
    sim.world.ball_world = sim.world.ball_world + np.array([1e-5, 0.0, 0.0])
    assert sim._render() is first
    assert renders.calls == 1, f"a still ball was rendered {renders.calls} times"


def test_the_sim_renders_a_moved_ball_or_a_moved_head(sim: RigSim) -> None:
    sim.world.ball_world = sim.world.to_world(np.array([10.0, -5.0, 120.0]))
    first = sim._render()
    sim.world.ball_world = sim.world.ball_world + np.array([2.0, 0.0, 0.0])
    moved = sim._render()
    assert moved is not first
    assert np.abs(moved.astype(int) - first.astype(int)).max() > 100  # the ball's edge moved
    sim.world.set_head_pose(np.eye(3), np.array([0.0, 0.0, 5.0]))
    assert sim._render() is not moved
    sim.world.ball_world = None
    gone = sim._render()
    assert sim._render() is gone
