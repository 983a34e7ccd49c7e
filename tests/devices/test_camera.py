"""Camera: intrinsics maths and file, ball detection on rendered frames, chessboard calibration,
the capture driver over the emulator's MJPEG stream, and the camera CLI."""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
from support import bellabot, wait_until
from typer.testing import CliRunner

from bellabot.common.devices.camera.calibrate import CalibrationError, calibrate_from_images
from bellabot.common.devices.camera.capture import (
    CameraClosed,
    CameraTimeout,
    CaptureConfig,
    OpenCvCamera,
)
from bellabot.common.devices.camera.detect import BallDetector
from bellabot.common.devices.camera.emulator import MjpegServer
from bellabot.common.devices.camera.intrinsics import (
    Intrinsics,
    IntrinsicsFileError,
    default_intrinsics,
    load_intrinsics,
    pixel_offset_to_mm,
    pixel_to_normalized,
    project,
    save_intrinsics,
)
from bellabot.common.devices.camera.render import (
    ball_silhouette_bounds,
    make_background,
    render_ball_frame,
    render_chessboard_views,
)
from bellabot.services.cli.camera import app

BALL_RADIUS_MM = 15.0
DISTORTED = Intrinsics(
    width=640,
    height=480,
    fx=612.0,
    fy=596.0,
    cx=327.0,
    cy=233.0,
    dist=[-0.15, 0.05, 5e-4, -8e-4, 0.0],
)


def visible_ball_centre(
    intr: Intrinsics, u: float, v: float, depth_mm: float, margin_px: float = 1.0
) -> np.ndarray:
    """Ball centre (mm) seen near pixel (u, v), nudged inward until its image is fully inside."""
    for _ in range(50):
        x_norm, y_norm = pixel_to_normalized(np.array([[u, v]]), intr)[0]
        centre = np.array([x_norm * depth_mm, y_norm * depth_mm, depth_mm])
        bounds = ball_silhouette_bounds(intr, centre, BALL_RADIUS_MM)
        assert bounds is not None
        u_min, v_min, u_max, v_max = bounds
        step_u = max(0.0, margin_px - u_min) - max(0.0, u_max - (intr.width - 1 - margin_px))
        step_v = max(0.0, margin_px - v_min) - max(0.0, v_max - (intr.height - 1 - margin_px))
        if step_u == 0 and step_v == 0:
            return centre
        u, v = u + step_u + np.sign(step_u) * 0.05, v + step_v + np.sign(step_v) * 0.05
    raise AssertionError(f"ball at ({u}, {v}) does not fit in the image")


def test_project_matches_pinhole_by_hand() -> None:
    intr = Intrinsics(width=640, height=480, fx=600.0, fy=500.0, cx=320.0, cy=240.0)
    # x/z = 0.2 -> 320 + 600 * 0.2; y/z = -0.1 -> 240 - 500 * 0.1
    assert project([100.0, -50.0, 500.0], intr) == pytest.approx((440.0, 190.0), abs=1e-9)
    assert pixel_offset_to_mm(440.0, 190.0, 500.0, intr) == pytest.approx((100.0, -50.0), abs=1e-9)


def test_pixel_offset_and_project_round_trip_with_distortion() -> None:
    rng = np.random.default_rng(4)
    for _ in range(50):
        depth = rng.uniform(150.0, 800.0)
        point = np.array(
            [rng.uniform(-0.45, 0.45) * depth, rng.uniform(-0.35, 0.35) * depth, depth]
        )
        u, v = project(point, DISTORTED)
        x_mm, y_mm = pixel_offset_to_mm(u, v, depth, DISTORTED)
        assert (x_mm, y_mm) == pytest.approx((point[0], point[1]), abs=1e-4)
    with pytest.raises(ValueError, match="z > 0"):
        project([0.0, 0.0, -5.0], DISTORTED)


def test_intrinsics_file_round_trip_and_one_line_errors(tmp_path: Path) -> None:
    path = tmp_path / "camera.json"
    save_intrinsics(path, DISTORTED)
    assert json.loads(path.read_text())["format"] == "bellabot-intrinsics"
    assert load_intrinsics(path) == DISTORTED

    document = json.loads(path.read_text())
    cases = {
        "fx": {**document, "fx": -3.0},
        "cy": {key: value for key, value in document.items() if key != "cy"},
        "dist": {**document, "dist": [0.1, 0.2]},
        "version": {**document, "version": 7},
        "format": {**document, "format": "something-else"},
    }
    for field, broken in cases.items():
        path.write_text(json.dumps(broken))
        with pytest.raises(IntrinsicsFileError) as error:
            load_intrinsics(path)
        message = str(error.value)
        assert f"'{field}'" in message and "\n" not in message
    path.write_text("{not json")
    with pytest.raises(IntrinsicsFileError, match="not JSON"):
        load_intrinsics(path)


def test_detects_ball_within_one_pixel_across_the_image() -> None:
    intr = default_intrinsics()
    detector = BallDetector()
    rng = np.random.default_rng(11)
    errors, centroid_errors, edge_gaps = [], [], []
    for seed, depth in ((1, 300.0), (2, 220.0)):
        background = make_background(intr, seed)
        for u in np.linspace(0.0, intr.width - 1, 5):
            for v in np.linspace(0.0, intr.height - 1, 5):
                centre = visible_ball_centre(intr, u, v, depth)
                u_min, v_min, u_max, v_max = ball_silhouette_bounds(intr, centre, BALL_RADIUS_MM)
                edge_gaps.append(min(u_min, v_min, intr.width - 1 - u_max, intr.height - 1 - v_max))
                frame = render_ball_frame(intr, centre, BALL_RADIUS_MM, rng, background)
                detection = detector.detect(frame, intr)
                assert detection is not None, f"missed the ball near ({u:.0f}, {v:.0f})"
                true_u, true_v = project(centre, intr)
                errors.append(np.hypot(detection.u - true_u, detection.v - true_v))
                centroid_errors.append(
                    np.hypot(detection.blob_u - true_u, detection.blob_v - true_v)
                )
    assert len(errors) >= 25
    assert max(errors) < 1.0, f"worst detection error {max(errors):.2f} px"
    # The grid really reaches the borders, where perspective moves the blob centroid off the
    # projected centre by more than a pixel: the correction is what keeps detection within 1 px.
    assert min(edge_gaps) < 2.0
    assert max(centroid_errors) > 1.0


def test_detection_returns_none_without_a_ball() -> None:
    intr = default_intrinsics()
    detector = BallDetector()
    rng = np.random.default_rng(5)
    for seed in range(10):
        frame = render_ball_frame(intr, None, BALL_RADIUS_MM, rng, make_background(intr, seed))
        assert detector.detect(frame, intr) is None
    square = make_background(intr, 3)
    cv2.rectangle(square, (200, 150), (260, 210), (40, 80, 230), thickness=-1)
    cv2.rectangle(square, (400, 100), (410, 300), (40, 80, 230), thickness=-1)
    assert detector.detect(square, intr) is None


def test_calibration_recovers_rendering_intrinsics() -> None:
    views = render_chessboard_views(DISTORTED, count=14, seed=5)
    estimate, rms_px = calibrate_from_images(views, pattern=(9, 6), square_mm=20.0)
    assert rms_px < 0.5
    for name in ("fx", "fy", "cx", "cy"):
        truth = getattr(DISTORTED, name)
        assert getattr(estimate, name) == pytest.approx(truth, rel=0.01), name
    assert (estimate.width, estimate.height) == (640, 480)


def test_calibration_refuses_too_few_usable_views() -> None:
    views = render_chessboard_views(default_intrinsics(), count=3, seed=1)
    blank = np.full((480, 640, 3), 120, dtype=np.uint8)
    with pytest.raises(CalibrationError, match=r"only 3 of 5 images.*need at least 10"):
        calibrate_from_images([*views, blank, blank])


def test_cli_calibrates_rendered_pngs_and_rejects_bad_pattern(tmp_path: Path) -> None:
    runner = CliRunner()
    boards, out = tmp_path / "boards", tmp_path / "camera.json"
    rendered = runner.invoke(
        app, ["render-chessboards", "--out", str(boards), "--count", "12", "--seed", "3"]
    )
    assert rendered.exit_code == 0, rendered.output
    assert len(list(boards.glob("*.png"))) == 12
    calibrated = runner.invoke(app, ["calibrate", "--images", str(boards), "--out", str(out)])
    assert calibrated.exit_code == 0, calibrated.output
    written = load_intrinsics(out)
    # render-chessboards emulates the default camera: 600 px focal length, centre (319.5, 239.5).
    assert (written.fx, written.fy) == pytest.approx((600.0, 600.0), rel=0.01)
    assert (written.cx, written.cy) == pytest.approx((319.5, 239.5), rel=0.01)

    bad = bellabot(
        "camera", "calibrate", "--images", str(boards), "--out", str(out), "--pattern", "9by6"
    )
    assert bad.returncode == 2
    lines = [line for line in bad.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "--pattern" in lines[0]


class GatedScene:
    """Frame source for the MJPEG server: a ball at a settable position and a frame counter in
    the top-left 8x8 blocks; hold() makes the server's producer block before its next frame."""

    def __init__(self, intr: Intrinsics, centre: np.ndarray) -> None:
        self._intr = intr
        self._background = make_background(intr, 7)
        self._rng = np.random.default_rng(3)
        self._lock = threading.Lock()
        self._centre = centre
        self._produced = 0
        self._open = threading.Event()
        self._open.set()
        self.blocked = threading.Event()

    def __call__(self) -> np.ndarray:
        if not self._open.is_set():
            self.blocked.set()
            self._open.wait(timeout=10.0)
            self.blocked.clear()
        with self._lock:
            self._produced += 1
            counter, centre = self._produced, self._centre
        frame = render_ball_frame(self._intr, centre, BALL_RADIUS_MM, self._rng, self._background)
        frame[:8, : 16 * 8] = 0
        for bit in range(16):
            if counter >> bit & 1:
                frame[:8, bit * 8 : (bit + 1) * 8] = 255
        return frame

    @property
    def produced(self) -> int:
        with self._lock:
            return self._produced

    def hold(self) -> None:
        self._open.clear()

    def release_with(self, centre: np.ndarray) -> None:
        with self._lock:
            self._centre = centre
        self._open.set()


def frame_counter(image: np.ndarray) -> int:
    return sum(1 << bit for bit in range(16) if image[4, bit * 8 + 4].mean() > 127)


def test_frame_after_skips_frames_that_arrived_before_the_instant() -> None:
    intr = default_intrinsics()
    old_centre = visible_ball_centre(intr, 160.0, 120.0, 300.0)
    new_centre = visible_ball_centre(intr, 600.0, 420.0, 300.0)
    scene = GatedScene(intr, old_centre)
    detector = BallDetector()
    with MjpegServer(scene, fps=30) as server, OpenCvCamera(server.url, intr) as camera:
        assert camera.frame_after(time.monotonic_ns(), timeout_s=10.0).image.shape == (480, 640, 3)
        scene.hold()
        assert wait_until(scene.blocked.is_set, timeout_s=5.0)
        # Nothing is being produced now; wait until the last old frame has been received.
        assert wait_until(
            lambda: (
                (frame := camera.latest()) is not None
                and frame_counter(frame.image) == scene.produced
            ),
            timeout_s=5.0,
        )
        stale = camera.latest()
        assert stale is not None
        instant_ns = time.monotonic_ns()
        scene.release_with(new_centre)
        fresh = camera.frame_after(instant_ns, timeout_s=5.0)

    assert fresh.t_ns > instant_ns and fresh.index > stale.index
    assert frame_counter(fresh.image) > frame_counter(stale.image)
    detection = detector.detect(fresh.image, intr)
    assert detection is not None
    new_u, new_v = project(new_centre, intr)
    # Through the JPEG stream the ball is still found within a pixel, at its new position.
    assert np.hypot(detection.u - new_u, detection.v - new_v) < 1.0
    old_detection = detector.detect(stale.image, intr)
    assert old_detection is not None
    old_u, old_v = project(old_centre, intr)
    assert np.hypot(old_detection.u - old_u, old_detection.v - old_v) < 1.0


def test_frames_nobody_waits_for_are_counted_and_decoded_only_now_and_then() -> None:
    """Decoding every frame of a stream nobody looks at took most of the camera service's CPU:
    with no caller waiting, a frame is decoded at most every `latest_every_s` (latest() stays
    that recent), though every frame is grabbed and counted; a caller's frame is decoded."""
    intr = default_intrinsics()
    scene = GatedScene(intr, visible_ball_centre(intr, 320.0, 240.0, 300.0))
    config = CaptureConfig(latest_every_s=0.5)
    with MjpegServer(scene, fps=30) as server, OpenCvCamera(server.url, intr, config) as camera:
        camera.frame_after(time.monotonic_ns(), timeout_s=10.0)
        grabbed_before = camera.stats().frames
        started = time.monotonic()
        decoded: set[int] = set()

        def watched_for(seconds: float) -> bool:
            latest = camera.latest()
            if latest is not None:
                decoded.add(latest.index)
            return time.monotonic() - started >= seconds

        assert wait_until(lambda: watched_for(1.5), timeout_s=5.0)
        watched_s = time.monotonic() - started
        grabbed = camera.stats().frames - grabbed_before
        assert grabbed >= 15, f"only {grabbed} frames in {watched_s:.1f} s of a 30 fps stream"
        assert len(decoded) <= 2 + watched_s / config.latest_every_s, (len(decoded), grabbed)
        instant_ns = time.monotonic_ns()
        assert camera.frame_after(instant_ns, timeout_s=5.0).t_ns > instant_ns


def test_camera_reconnects_when_the_stream_drops() -> None:
    intr = default_intrinsics()
    scene = GatedScene(intr, visible_ball_centre(intr, 320.0, 240.0, 300.0))
    config = CaptureConfig(reconnect_delay_s=0.05)
    with MjpegServer(scene, fps=30) as server, OpenCvCamera(server.url, intr, config) as camera:
        camera.frame_after(time.monotonic_ns(), timeout_s=10.0)
        assert camera.stats().reconnects == 0
        server.disconnect_clients()
        assert wait_until(lambda: camera.stats().reconnects == 1, timeout_s=10.0)
        after = camera.frame_after(time.monotonic_ns(), timeout_s=10.0)
        assert after.index > 0


def test_camera_times_out_without_a_stream_and_refuses_after_close() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = CaptureConfig(open_timeout_s=1.0, read_timeout_s=1.0, reconnect_delay_s=0.05)
    camera = OpenCvCamera(f"http://127.0.0.1:{port}/stream.mjpg", default_intrinsics(), config)
    try:
        with pytest.raises(CameraTimeout):
            camera.frame_after(time.monotonic_ns(), timeout_s=0.3)
        assert wait_until(lambda: camera.stats().open_failures >= 1, timeout_s=5.0)
        assert camera.latest() is None
    finally:
        camera.close()
    with pytest.raises(CameraClosed):
        camera.frame_after(time.monotonic_ns(), timeout_s=1.0)


def test_server_answers_404_off_the_stream_path() -> None:
    intr = default_intrinsics()
    with MjpegServer(GatedScene(intr, np.array([0.0, 0.0, 300.0]))) as server:
        with pytest.raises(urllib.error.HTTPError) as error:
            urllib.request.urlopen(f"http://127.0.0.1:{server.port}/other", timeout=5.0)
        assert error.value.code == 404
        error.value.close()
