"""Head camera driver: a grab thread stamps each frame on arrival so callers can wait for new ones.

frame_after(t) exists because a frame that arrived before the arm stopped shows the old pose; the
caller passes the instant the move ended and gets the first frame that arrived strictly later.
Arrival is not exposure: a camera with a long pipeline should be asked for frame_after(t + its
latency).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.devices.camera.intrinsics import Intrinsics

logger = logging.getLogger("bellabot.camera")


class CameraTimeout(TimeoutError):
    """No suitable frame arrived in time."""


class CameraClosed(RuntimeError):
    """The camera was closed while (or before) waiting for a frame."""


@dataclass(frozen=True)
class Frame:
    """One image (BGR, read-only) with its arrival time (time.monotonic_ns) and sequence number."""

    image: np.ndarray
    t_ns: int
    index: int


@dataclass(frozen=True)
class CameraStats:
    frames: int
    reconnects: int
    open_failures: int


class Camera(Protocol):
    """What the rest of bellabot needs from a head camera, real or emulated."""

    @property
    def intrinsics(self) -> Intrinsics: ...

    def frame_after(self, t_ns: int, timeout_s: float) -> Frame: ...

    def latest(self) -> Frame | None: ...

    def stats(self) -> CameraStats: ...

    def close(self) -> None: ...


class CaptureConfig(BaseModel):
    """Robustness limits of the grab thread."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # One attempt to open a network stream gives up after this long.
    open_timeout_s: float = Field(default=5.0, gt=0)
    # A network stream silent for this long counts as ended and is reopened.
    read_timeout_s: float = Field(default=2.0, gt=0)
    # Pause between reopen attempts, so a missing camera does not spin a core.
    reconnect_delay_s: float = Field(default=0.5, ge=0)
    # Frames kept for frame_after; at 30 fps, 8 frames is a quarter of a second.
    buffer_frames: int = Field(default=8, ge=1)
    # A frame is decoded while a caller waits in frame_after, and otherwise at most this often
    # (latest() is then this old at most): decoding every frame of a 15-30 fps stream nobody
    # looks at took most of the camera service's CPU.
    latest_every_s: float = Field(default=1.0, gt=0)


class OpenCvCamera:
    """cv2.VideoCapture on a device index, file or URL, read continuously by a daemon thread.

    URLs (anything with "://") open through FFmpeg with the open/read timeouts of the config;
    device indices use OpenCV's default backend. A stream that ends or fails is reopened.
    """

    def __init__(
        self, source: int | str, intrinsics: Intrinsics, config: CaptureConfig | None = None
    ) -> None:
        self._source = source
        self._intrinsics = intrinsics
        self._config = config or CaptureConfig()
        self._buffer: deque[Frame] = deque(maxlen=self._config.buffer_frames)
        self._changed = threading.Condition()
        self._stopping = threading.Event()
        self._closed = False
        self._frames = 0
        self._waiting = 0
        self._opens = 0
        self._open_failures = 0
        self._thread = threading.Thread(target=self._run, name=f"camera-{source}", daemon=True)
        self._thread.start()

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def stats(self) -> CameraStats:
        with self._changed:
            return CameraStats(
                frames=self._frames,
                reconnects=max(0, self._opens - 1),
                open_failures=self._open_failures,
            )

    def latest(self) -> Frame | None:
        """The newest frame, or None before the first one arrives."""
        with self._changed:
            return self._buffer[-1] if self._buffer else None

    def frame_after(self, t_ns: int, timeout_s: float) -> Frame:
        """The earliest decoded frame that arrived strictly after t_ns, waiting up to timeout_s
        (every frame that arrives while a caller waits is decoded)."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            self._waiting += 1
            try:
                while True:
                    for frame in self._buffer:
                        if frame.t_ns > t_ns:
                            return frame
                    if self._closed:
                        raise CameraClosed(f"camera {self._source!r} is closed")
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise CameraTimeout(
                            f"no frame from {self._source!r} arrived within {timeout_s} s after "
                            f"the requested instant ({self._frames} frames so far, "
                            f"{self._open_failures} failed opens)"
                        )
                    self._changed.wait(remaining)
            finally:
                self._waiting -= 1

    def close(self) -> None:
        """Stop the grab thread, release the device and wake any waiting caller."""
        self._stopping.set()
        self._thread.join(timeout=self._config.open_timeout_s + self._config.read_timeout_s + 1.0)
        if self._thread.is_alive():
            logger.warning(
                "camera %r: grab thread still blocked in OpenCV after close", self._source
            )
        with self._changed:
            self._closed = True
            self._changed.notify_all()

    def __enter__(self) -> OpenCvCamera:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _open(self) -> cv2.VideoCapture | None:
        if isinstance(self._source, str) and "://" in self._source:
            timeouts = [
                cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
                round(self._config.open_timeout_s * 1000),
                cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                round(self._config.read_timeout_s * 1000),
            ]
            capture = cv2.VideoCapture(self._source, cv2.CAP_FFMPEG, timeouts)
        else:
            capture = cv2.VideoCapture(self._source)
        if capture.isOpened():
            with self._changed:
                self._opens += 1
            logger.info("camera %r opened (%s)", self._source, capture.getBackendName())
            return capture
        capture.release()
        with self._changed:
            self._open_failures += 1
            first_failure = self._open_failures == 1
        log = logger.warning if first_failure else logger.debug
        log(
            "camera %r: cannot open; retrying every %s s",
            self._source,
            self._config.reconnect_delay_s,
        )
        return None

    def _counted(self, arrival_ns: int) -> int | None:
        """Count the frame that arrived then; its index if it is to be decoded, else None."""
        with self._changed:
            index = self._frames
            self._frames += 1
            wanted = (
                self._waiting > 0
                or not self._buffer
                or arrival_ns - self._buffer[-1].t_ns >= self._config.latest_every_s * 1e9
            )
            return index if wanted else None

    def _publish(self, image: np.ndarray, arrival_ns: int, index: int) -> None:
        image.flags.writeable = False
        with self._changed:
            self._buffer.append(Frame(image=image, t_ns=arrival_ns, index=index))
            self._changed.notify_all()

    def _run(self) -> None:
        """Grab forever; grab() returns as the frame arrives, so it is stamped before decoding,
        and only the frames someone may look at are decoded (see `_counted`)."""
        capture: cv2.VideoCapture | None = None
        try:
            while not self._stopping.is_set():
                if capture is None:
                    capture = self._open()
                    if capture is None:
                        self._stopping.wait(self._config.reconnect_delay_s)
                    continue
                image = None
                if capture.grab():
                    arrival_ns = time.monotonic_ns()
                    index = self._counted(arrival_ns)
                    if index is None:
                        continue  # nobody waits for it and latest() is recent: not decoded
                    image = capture.retrieve()[1]
                if image is None:
                    logger.warning("camera %r: stream ended; reopening", self._source)
                    capture.release()
                    capture = None
                    self._stopping.wait(self._config.reconnect_delay_s)
                    continue
                self._publish(image, arrival_ns, index)
        finally:
            if capture is not None:
                capture.release()
