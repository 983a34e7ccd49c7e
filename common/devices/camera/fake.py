"""A head camera in memory, for the camera service's tests: no stream and no grab thread.

Every capture gets a frame at once (or once `hold` is set, for a test that needs captures
waiting), stamped after the instant asked for: the image the test shows (a rendered ball, say),
blank otherwise. A test injects what a real camera does wrong: the errors the next captures
raise (a timeout, a driver bug), in order.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from bellabot.common.devices.camera.capture import CameraClosed, CameraStats, Frame
from bellabot.common.devices.camera.intrinsics import Intrinsics, default_intrinsics
from bellabot.common.devices.fake_hold import wait_on_hold


class FakeCamera:
    """Implements `Camera`; thread-safe where the service's worker and the test meet."""

    def __init__(self, intrinsics: Intrinsics | None = None) -> None:
        self._intrinsics = intrinsics or default_intrinsics()
        self.failures: list[Exception] = []
        # When set to an unset Event, captures wait for it (no frame has arrived yet).
        self.hold: threading.Event | None = None
        self.waiting = threading.Event()  # set while a capture waits on `hold`
        self.image = np.zeros((self._intrinsics.height, self._intrinsics.width, 3), np.uint8)
        self.frames = 0
        self.closed = False
        self.lock = threading.Lock()

    # ------------------------------------------------------------ what a test does

    def show(self, image: np.ndarray) -> None:
        """What the next captures see (BGR, the intrinsics' size)."""
        with self.lock:
            self.image = image

    # ------------------------------------------------------------ Camera

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def frame_after(self, t_ns: int, timeout_s: float) -> Frame:
        wait_on_hold(self.hold, self.waiting)
        with self.lock:
            if self.closed:
                raise CameraClosed("the fake camera is closed")
            if self.failures:
                raise self.failures.pop(0)
            self.frames += 1
            image = self.image.copy()
            index = self.frames
        image.flags.writeable = False
        return Frame(image, max(time.monotonic_ns(), t_ns + 1), index)

    def latest(self) -> Frame | None:
        with self.lock:
            if not self.frames:
                return None
            image = self.image.copy()
            index = self.frames
        return Frame(image, time.monotonic_ns(), index)

    def stats(self) -> CameraStats:
        with self.lock:
            return CameraStats(frames=self.frames, reconnects=0, open_failures=0)

    def close(self) -> None:
        with self.lock:
            self.closed = True
