"""Client of open_abb's LOGGER.mod pose stream (port 5001), for the pose while a move blocks.

SERVER.mod answers a MoveL only when the motion has ended, so the main connection cannot report
the pose meanwhile; LOGGER.mod runs in its own RAPID task and streams it continuously. Its messages
have no terminator: each is complete only when the next one's '#' arrives, and is stamped with the
local arrival time of its last byte. The stream never stops while connected, so silence for
`timeout_s` means a dead link: the client drops it and reconnects with exponential backoff.
"""

from __future__ import annotations

import errno
import logging
import math
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from bellabot.common.backoff import Backoff
from bellabot.common.devices.abb import codec as abb
from bellabot.common.devices.abb.kinematics import Frames, tcp_pose
from bellabot.common.devices.abb.pose_source import PoseChooser
from bellabot.common.devices.threads import joined

logger = logging.getLogger("bellabot.neck")

PoseCallback = Callable[[np.ndarray, np.ndarray, int], None]
JointsCallback = Callable[[np.ndarray, int], None]

_RECV_BYTES = 4096
_JOIN_TIMEOUT_S = 5.0
# 3-decimal quaternions are off unit norm by at most ~0.002; further off is a corrupt message.
_QUAT_NORM_TOLERANCE = 0.01


@dataclass(frozen=True)
class LoggerStats:
    """Counters since the client started."""

    lines: int  # well-formed messages of any kind
    bad_lines: int  # messages that did not parse, and stray text between them
    poses: int  # cartesian messages handed to on_pose
    reconnects: int  # successful connections after the first
    connect_failures: int
    callback_errors: int  # exceptions raised by on_pose / on_joints (logged, then ignored)
    connected: bool
    # Where the poses come from (pose_source.PoseSource: cartesian or joints), "" before any.
    pose_source: str = ""


class PoseStream(Protocol):
    """What the neck service needs of the pose stream: poses go to the callback it was started
    with (on the stream's own thread); the stream says how it is doing and stops on close."""

    def stats(self) -> LoggerStats: ...

    def close(self) -> None: ...


class AbbLogger:
    """A daemon thread that keeps a LOGGER.mod stream open and calls back for every message.

    `on_pose(xyz_mm, quat, t_ns)` gets the TCP position (mm) and unit quaternion (q0 qx qy qz) of
    SERVER.mod's current tool in its current work object, and the time.monotonic_ns() at which the
    message's last byte arrived. `on_joints(joints_deg, t_ns)` likewise for joint messages.
    Callbacks run on the client thread and must return quickly.
    """

    def __init__(
        self,
        host: str,
        port: int = abb.LOGGER_PORT,
        *,
        on_pose: PoseCallback,
        on_joints: JointsCallback | None = None,
        timeout_s: float = 2.0,
        backoff_min_s: float = 0.05,
        backoff_max_s: float = 2.0,
    ) -> None:
        """`timeout_s` bounds a connection attempt and the silence tolerated on an open stream;
        reconnection waits start at `backoff_min_s` and double up to `backoff_max_s`."""
        if timeout_s <= 0.0:
            raise ValueError("timeout_s must be positive")
        self._backoff = Backoff(backoff_min_s, backoff_max_s)
        self.host = host
        self.port = port
        self.timeout_s = timeout_s
        self._on_pose = on_pose
        self._on_joints = on_joints
        self._lock = threading.Lock()
        self._lines = 0
        self._bad_lines = 0
        self._poses = 0
        self._connections = 0
        self._connect_failures = 0
        self._callback_errors = 0
        self._connected = False
        self._bad_logged = False
        self._stopping = threading.Event()
        self._wake_reader, self._wake_writer = socket.socketpair()
        self._thread = threading.Thread(target=self._run, name="abb-logger-client", daemon=True)
        self._thread.start()

    def stats(self) -> LoggerStats:
        """A consistent snapshot of the counters."""
        with self._lock:
            return LoggerStats(
                lines=self._lines,
                bad_lines=self._bad_lines,
                poses=self._poses,
                reconnects=max(0, self._connections - 1),
                connect_failures=self._connect_failures,
                callback_errors=self._callback_errors,
                connected=self._connected,
            )

    def stop(self) -> None:
        """Stop the thread (interrupting a connect, a read or a backoff wait) and close sockets.

        From a callback (the client thread itself) it only signals; the thread ends after the
        callback returns and a later stop() from elsewhere releases the sockets.
        """
        with self._lock:
            first = not self._stopping.is_set()
            self._stopping.set()
        if first:
            self._wake_writer.send(b"x")
        if threading.current_thread() is self._thread:
            return
        if not joined(self._thread, _JOIN_TIMEOUT_S, logger, "logger client thread"):
            return
        self._wake_reader.close()
        self._wake_writer.close()

    def close(self) -> None:
        """Same as stop(): the client holds nothing else."""
        self.stop()

    def __enter__(self) -> AbbLogger:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # ------------------------------------------------------------ thread

    def _run(self) -> None:
        while not self._stopping.is_set():
            sock = self._connect()
            if sock is not None:
                with self._lock:
                    self._connections += 1
                    self._connected = True
                logger.info("logger connected to %s:%d", self.host, self.port)
                try:
                    delivered = self._stream(sock)
                finally:
                    sock.close()
                    with self._lock:
                        self._connected = False
                if delivered:
                    self._backoff.reset()
            if self._stopping.wait(self._backoff.next_s()):
                return

    def _connect(self) -> socket.socket | None:
        """A connected socket, or None after a failure, a timeout or stop()."""
        try:
            family, kind, proto, _, address = socket.getaddrinfo(
                self.host, self.port, type=socket.SOCK_STREAM
            )[0]
            sock = socket.socket(family, kind, proto)
        except OSError as error:
            self._connect_failed(f"cannot resolve or create a socket: {error}")
            return None
        sock.setblocking(False)
        code = sock.connect_ex(address)
        if code not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            sock.close()
            self._connect_failed(errno.errorcode.get(code, str(code)))
            return None
        with selectors.DefaultSelector() as selector:
            selector.register(sock, selectors.EVENT_WRITE)
            selector.register(self._wake_reader, selectors.EVENT_READ)
            ready = [key.fileobj for key, _ in selector.select(self.timeout_s)]
        if self._wake_reader in ready or sock not in ready:
            sock.close()
            if sock not in ready and not self._stopping.is_set():
                self._connect_failed(f"no connection within {self.timeout_s:.1f} s")
            return None
        code = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if code:
            sock.close()
            self._connect_failed(errno.errorcode.get(code, str(code)))
            return None
        sock.setblocking(True)
        return sock

    def _connect_failed(self, reason: str) -> None:
        with self._lock:
            self._connect_failures += 1
        logger.debug("logger connection to %s:%d failed: %s", self.host, self.port, reason)

    def _stream(self, sock: socket.socket) -> bool:
        """Read and dispatch until the link drops, goes silent or stop(); True if any message
        parsed (so the connection was a real logger and the backoff may reset)."""
        splitter = abb.LoggerSplitter()
        lines_before = self._lines
        self._bad_logged = False
        with selectors.DefaultSelector() as selector:
            selector.register(sock, selectors.EVENT_READ)
            selector.register(self._wake_reader, selectors.EVENT_READ)
            while True:
                ready = [key.fileobj for key, _ in selector.select(self.timeout_s)]
                if self._wake_reader in ready:
                    break
                if not ready:
                    logger.warning("logger silent for %.1f s; reconnecting", self.timeout_s)
                    break
                try:
                    data = sock.recv(_RECV_BYTES)
                except OSError as error:
                    logger.warning("logger connection lost: %s", error)
                    break
                if not data:
                    logger.info("logger connection closed by %s:%d", self.host, self.port)
                    break
                for text, t_ns in splitter.feed(data, time.monotonic_ns()):
                    self._dispatch(text, t_ns)
        return self._lines > lines_before

    def _dispatch(self, text: str, t_ns: int) -> None:
        try:
            message = abb.parse_logger_message(text)
            pose = _pose(message) if message.kind == abb.LOGGER_CARTESIAN else None
        except abb.AbbProtocolError as error:
            self._count_bad(error)
            return
        with self._lock:
            self._lines += 1
            if pose is not None:
                self._poses += 1
        try:
            if pose is not None:
                self._on_pose(pose[0], pose[1], t_ns)
            elif message.kind == abb.LOGGER_JOINTS and self._on_joints is not None:
                self._on_joints(np.array(message.values), t_ns)
        except Exception:
            with self._lock:
                self._callback_errors += 1
                first = self._callback_errors == 1
            if first:
                logger.exception("logger callback failed (further failures only counted)")

    def _count_bad(self, error: abb.AbbProtocolError) -> None:
        with self._lock:
            self._bad_lines += 1
        if self._bad_logged:
            logger.debug("bad logger message: %s", error)
        else:
            self._bad_logged = True
            logger.warning("bad logger message (more on this connection only counted): %s", error)


def _pose(message: abb.LoggerMessage) -> tuple[np.ndarray, np.ndarray]:
    """Position and normalised quaternion of a cartesian message; corrupt quaternions raise."""
    xyz = np.array(message.values[:3])
    quat = np.array(message.values[3:])
    norm = math.sqrt(float(quat @ quat))
    if abs(norm - 1.0) > _QUAT_NORM_TOLERANCE:
        raise abb.AbbProtocolError(f"quaternion norm {norm:.3f} is not 1")
    return xyz, quat / norm


class NeckPoseStream:
    """The neck's poses from LOGGER.mod, whichever version runs: the cartesian messages while
    they keep up with the joints, else the joints through the IRB120's forward kinematics in
    the tool and work object `frames()` says the driver gave SERVER.mod (PoseChooser decides).
    `on_pose` is called as AbbLogger's is, once per pose, on the stream's thread."""

    def __init__(
        self,
        host: str,
        port: int,
        on_pose: PoseCallback,
        frames: Callable[[], Frames],
    ) -> None:
        self._on_pose = on_pose
        self._frames = frames
        self._chooser = PoseChooser()
        self._lock = threading.Lock()
        self._poses = 0
        self._stream = AbbLogger(host, port, on_pose=self._cartesian, on_joints=self._joints)

    def stats(self) -> LoggerStats:
        """The logger's counters, with the poses handed on and their source."""
        with self._lock:
            poses, source = self._poses, self._chooser.source
        return replace(self._stream.stats(), poses=poses, pose_source=source or "")

    def close(self) -> None:
        self._stream.close()

    def _cartesian(self, xyz: np.ndarray, quat: np.ndarray, t_ns: int) -> None:
        if self._heard(abb.LOGGER_CARTESIAN, t_ns):
            self._on_pose(xyz, quat, t_ns)

    def _joints(self, joints_deg: np.ndarray, t_ns: int) -> None:
        if self._heard(abb.LOGGER_JOINTS, t_ns):
            xyz, quat = tcp_pose(joints_deg, self._frames())
            self._on_pose(xyz, quat, t_ns)

    def _heard(self, kind: int, t_ns: int) -> bool:
        with self._lock:
            chosen = self._chooser.heard(kind, t_ns)
            self._poses += chosen
        return chosen
