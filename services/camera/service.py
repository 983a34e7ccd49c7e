"""The camera service: capture after the orient, find the ball, report the orient error in mm.

The error is e = image centre − ball, in mm on the plane at the depth the orchestrator asks for
(the fixed perpendicular distance of the map's estimate), from the calibrated intrinsics.
Captures run on one worker thread that never dies: whatever a capture raises, the request is
answered (ball not seen) and the next one is taken.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path

import cv2
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.devices.camera.capture import (
    Camera,
    CameraTimeout,
    CaptureConfig,
    OpenCvCamera,
)
from bellabot.common.devices.camera.detect import BallDetector
from bellabot.common.devices.camera.intrinsics import (
    default_intrinsics,
    load_intrinsics,
    pixel_offset_to_mm,
)
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.wire.messages import CaptureMsg, ObservationMsg


class CameraConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # cv2.VideoCapture source: a device index ("0") or a URL.
    source: str = "http://127.0.0.1:8554/stream.mjpg"
    # Intrinsics from `bellabot camera calibrate`; the emulator's default camera if omitted.
    intrinsics: Path | None = None
    # Settling time after the move ends before a frame counts: exposure, encoding and transport
    # latency (a frame that arrives after the move may have been exposed before it ended).
    settle_s: float = Field(default=0.1, ge=0, le=2)
    # Give up on a capture that yields no frame in this time.
    capture_timeout_s: float = Field(default=3.0, gt=0, le=60)
    # Orient images kept in observations for records and reports: JPEG quality, longest side.
    thumbnail_quality: int = Field(default=80, ge=10, le=100)
    thumbnail_px: int = Field(default=320, ge=32, le=4096)
    # Frames in which no ball was found are saved here (JPEG) for a look, if set.
    misses_dir: Path | None = None
    detector: BallDetector = BallDetector()
    capture: CaptureConfig = CaptureConfig()


# Capture requests waiting for the camera; more are answered at once as not seen.
MAX_QUEUED_CAPTURES = 8


class CameraService:
    def __init__(self, runtime: ServiceRuntime, config: CameraConfig, camera: Camera) -> None:
        self.runtime = runtime
        self.config = config
        self.intrinsics = camera.intrinsics
        self.camera = camera
        self.observations = runtime.outlet(runtime.keys.observation, block=True)
        self.requests: queue.Queue[CaptureMsg | None] = queue.Queue(maxsize=MAX_QUEUED_CAPTURES)
        self.worker = threading.Thread(target=self.capture_loop, name="camera-capture", daemon=True)

    def on_capture(self, request: CaptureMsg) -> None:
        try:
            self.requests.put_nowait(request)
        except queue.Full:
            self.runtime.limited.warning("busy", "camera: captures queued up; answering unseen")
            self.observations.put(self.unseen(request))

    @staticmethod
    def unseen(request: CaptureMsg) -> ObservationMsg:
        return ObservationMsg(
            request_id=request.request_id,
            trial=request.trial,
            contact_seq=request.contact_seq,
            detected=False,
            frame_t_ns=time.time_ns(),
        )

    def thumbnail(self, image) -> bytes:
        height, width = image.shape[:2]
        scale = self.config.thumbnail_px / max(height, width)
        small = cv2.resize(image, (round(width * scale), round(height * scale)))
        ok, jpeg = cv2.imencode(
            ".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, self.config.thumbnail_quality]
        )
        return jpeg.tobytes() if ok else b""

    def observe(self, request: CaptureMsg) -> ObservationMsg:
        wall_to_mono = time.time_ns() - time.monotonic_ns()
        after = request.after_t_ns - wall_to_mono + int(self.config.settle_s * 1e9)
        frame = self.camera.frame_after(after, self.config.capture_timeout_s)
        detection = self.config.detector.detect(frame.image, self.intrinsics)
        common = {
            "request_id": request.request_id,
            "trial": request.trial,
            "contact_seq": request.contact_seq,
            "frame_t_ns": frame.t_ns + wall_to_mono,
            "jpeg": self.thumbnail(frame.image),
        }
        if detection is None:
            if self.config.misses_dir is not None:
                self.config.misses_dir.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(self.config.misses_dir / f"trial-{request.trial}.jpg"), frame.image)
            return ObservationMsg(detected=False, **common)
        x_mm, y_mm = pixel_offset_to_mm(detection.u, detection.v, request.depth_mm, self.intrinsics)
        return ObservationMsg(
            detected=True,
            error_mm=[-x_mm, -y_mm],
            ball_px=[detection.u, detection.v],
            radius_px=detection.radius_px,
            **common,
        )

    def capture_loop(self) -> None:
        while True:
            request = self.requests.get()
            if request is None:
                return
            try:
                observation = self.observe(request)
            except CameraTimeout as exc:
                self.runtime.log.warning("camera: no frame for trial %d: %s", request.trial, exc)
                observation = self.unseen(request)
            except Exception:
                self.runtime.limited.exception("capture", "camera: a capture failed")
                observation = self.unseen(request)
            self.observations.put(observation)
            if not observation.detected:
                self.runtime.log.warning("camera: no ball in the frame of trial %d", request.trial)

    def tick(self) -> None:
        stats = self.camera.stats()
        self.runtime.counters.extra.update(frames=stats.frames, reconnects=stats.reconnects)

    def shutdown(self) -> None:
        self.requests.put(None)
        self.worker.join(timeout=self.config.capture_timeout_s + 1)
        self.camera.close()


def run(runtime: ServiceRuntime, config: CameraConfig) -> None:
    intrinsics = load_intrinsics(config.intrinsics) if config.intrinsics else default_intrinsics()
    source: int | str = int(config.source) if config.source.isdigit() else config.source
    service = CameraService(runtime, config, OpenCvCamera(source, intrinsics, config.capture))
    runtime.subscribe(runtime.keys.camera_cmd, CaptureMsg, service.on_capture)
    service.worker.start()
    try:
        runtime.run(service.tick, tick_period_s=1.0)
    finally:
        service.shutdown()
