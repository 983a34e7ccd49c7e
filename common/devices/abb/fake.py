"""An ABB controller in memory, for the neck service's tests: no sockets, no thread of its own.

Moves arrive at once (or wait on `hold`, for a test that needs one under way); a test injects
what a real controller would do: errors raised by the next moves, a link that is down, a pose
on the logger stream.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import numpy as np

from bellabot.common.devices.abb.driver import AbbConnectionError, NeckDevice
from bellabot.common.devices.abb.logger import LoggerStats, PoseCallback
from bellabot.common.devices.fake_hold import wait_on_hold

HOME_XYZ = (330.0, 0.0, 280.0)
HOME_QUAT = (0.0, 0.0, 1.0, 0.0)


class FakeNeck:
    """Implements `Neck` and a `PoseStream`; `device()` is what the neck service takes.

    Thread-safe where the service's worker and the test meet: the worker calls the `Neck`
    methods, the test reads `moves` and `targets` and sets the knobs."""

    def __init__(self) -> None:
        self.xyz = np.array(HOME_XYZ)
        self.quat = np.array(HOME_QUAT)
        # Raised by the next moves, in order (AbbRefused, AbbConnectionError, a bug...).
        self.failures: list[Exception] = []
        # While False, every call fails as a dropped link does.
        self.reachable = True
        # When set to an unset Event, moves wait for it (the arm still moving).
        self.hold: threading.Event | None = None
        self.moving = threading.Event()
        self.targets: list[np.ndarray] = []
        self.speeds: list[tuple[float, float]] = []
        self.pose_queries = 0  # get_cartesian calls
        self.on_pose: PoseCallback | None = None
        self.poses_streamed = 0
        self.closed = False
        self.lock = threading.Lock()

    def device(self) -> NeckDevice:
        return NeckDevice(self, self.stream_poses)

    @property
    def moves(self) -> int:
        with self.lock:
            return len(self.targets)

    # ------------------------------------------------------------ what a test does

    def emit_pose(self) -> None:
        """One pose on the logger stream, as the logger thread would hand it over."""
        assert self.on_pose is not None, "the service has not started the pose stream"
        with self.lock:
            xyz, quat = self.xyz.copy(), self.quat.copy()
            self.poses_streamed += 1
        self.on_pose(xyz, quat, time.monotonic_ns())

    # ------------------------------------------------------------ Neck

    def move_linear(self, xyz_mm: Sequence[float], quat: Sequence[float]) -> None:
        self._check()
        with self.lock:
            if self.failures:
                raise self.failures.pop(0)
        if wait_on_hold(self.hold, self.moving):
            self._check()  # the link dropped while the arm moved: the reply never came
        with self.lock:
            self.xyz = np.asarray(xyz_mm, dtype=float)
            self.quat = np.asarray(quat, dtype=float)
            self.targets.append(self.xyz.copy())

    def get_cartesian(self) -> tuple[np.ndarray, np.ndarray]:
        self._check()
        with self.lock:
            self.pose_queries += 1
            return self.xyz.copy(), self.quat.copy()

    def get_joints(self) -> np.ndarray:
        self._check()
        return np.zeros(6)

    def set_speed(self, tcp_mm_s: float, ori_deg_s: float) -> None:
        self._check()
        with self.lock:
            self.speeds.append((tcp_mm_s, ori_deg_s))

    def set_zone(
        self, fine: bool, tcp_mm: float = 0.0, ori_mm: float = 0.0, ori_deg: float = 0.0
    ) -> None:
        self._check()

    def connect(self) -> None:
        self._check()

    def ping(self) -> None:
        self._check()

    def info(self) -> str:
        return "fake*0*IRB120"

    def close(self) -> None:
        self.closed = True

    def _check(self) -> None:
        if not self.reachable:
            raise AbbConnectionError("no route to the controller")

    # ------------------------------------------------------------ PoseStream

    def stream_poses(self, on_pose: PoseCallback) -> FakeNeck:
        self.on_pose = on_pose
        return self

    def stats(self) -> LoggerStats:
        with self.lock:
            streamed = self.poses_streamed
        return LoggerStats(
            lines=streamed,
            bad_lines=0,
            poses=streamed,
            reconnects=0,
            connect_failures=0,
            callback_errors=0,
            connected=self.on_pose is not None,
        )
