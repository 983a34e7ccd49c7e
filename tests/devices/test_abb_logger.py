"""ABB neck pose stream: LOGGER.mod format, the emulated logger and the AbbLogger client."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from support import wait_until

from bellabot.common.devices.abb import codec as abb
from bellabot.common.devices.abb.arm import EmulatedArm
from bellabot.common.devices.abb.driver import AbbClient
from bellabot.common.devices.abb.emulator import AbbLoggerServer, AbbServer
from bellabot.common.devices.abb.logger import AbbLogger
from bellabot.common.science.transforms import quat_angle_deg

pytestmark = pytest.mark.timeout(10)

HOME_XYZ = np.array([302.0, 0.0, 558.0 - 120.0])  # flange at J5 = 90°, minus the 120 mm head
DOWN = np.array([0.0, 0.0, 1.0, 0.0])  # tool z pointing down: 180° about base y
CARTESIAN = "# 0 2024-05-17 14:03:27 12.34 302.0 -5.5 438.0 0.000 0.000 1.000 0.000"
JOINTS = "# 1 2024-05-17 14:03:27 12.35 0.00 -1.25 3.50 0.00 87.75 -0.50"


class Poses:
    """Thread-safe record of (t_ns, xyz, quat) delivered by an AbbLogger."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[int, np.ndarray, np.ndarray]] = []

    def __call__(self, xyz: np.ndarray, quat: np.ndarray, t_ns: int) -> None:
        with self._lock:
            self._items.append((t_ns, xyz, quat))

    def items(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        with self._lock:
            return list(self._items)

    def count(self) -> int:
        with self._lock:
            return len(self._items)


@pytest.fixture
def logger_server(arm: EmulatedArm, abb_server: AbbServer) -> Iterator[AbbLoggerServer]:
    server = AbbLoggerServer(arm, port=0, period_s=0.01, main_server=abb_server)
    server.start()
    yield server
    server.stop()


# ---------------------------------------------------------------- format (pure)


def test_messages_have_logger_mod_fields_and_decimals() -> None:
    cartesian = abb.LoggerMessage(0, "2024-05-17", "14:03:27", 12.34, (302, -5.5, 438, 0, 0, 1, 0))
    assert abb.format_logger_message(cartesian) == CARTESIAN
    joints = abb.LoggerMessage(1, "2024-05-17", "14:03:27", 12.35, (0, -1.25, 3.5, 0, 87.75, -0.5))
    assert abb.format_logger_message(joints) == JOINTS
    assert abb.parse_logger_message(CARTESIAN) == cartesian
    assert abb.parse_logger_message(JOINTS + "\r\n") == joints
    # A real controller's NumToStr drops trailing zeros.
    short = abb.parse_logger_message("# 0 2024-5-7 9:03:27 3 302 0 438 0 0 1 0")
    assert short.values == (302, 0, 438, 0, 0, 1, 0) and short.timer_s == 3.0
    # Forks add kinds (force/torque "# 2"): well-formed, any number of values.
    assert abb.parse_logger_message("# 2 2024-05-17 14:03:27 1.00 0.1 0.2 ").values == (0.1, 0.2)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "#",
        "0 2024-05-17 14:03:27 12.34 302.0 -5.5 438.0 0.000 0.000 1.000 0.000",  # no '#'
        "# 0 12.34 302.0 -5.5 438.0 0.000 0.000 1.000 0.000",  # no date and time
        "# 0 2024-05-17 14:03:27 12.34 302.0 -5.5 438.0 0.000 0.000 1.000",  # 6 values
        "# 1 2024-05-17 14:03:27 12.35 0.00 -1.25 3.50 0.00 87.75",  # 5 joints
        "# 0 2024-05-17 14:03:27 12.34 302.0 -5.5 x 0.000 0.000 1.000 0.000",
        "# 0 2024-05-17 14:03:27 12.34 302.0 -5.5 nan 0.000 0.000 1.000 0.000",
        "# 0 2024-05-17 14:03:27 12.34 302.0 # 1 2024-05-17 14:03:27 12.35 0 0 0 0 0 0",
    ],
)
def test_malformed_messages_are_refused(text: str) -> None:
    with pytest.raises(abb.AbbProtocolError):
        abb.parse_logger_message(text)


def test_splitter_frames_on_the_leading_hash_and_stamps_the_last_byte() -> None:
    splitter = abb.LoggerSplitter()
    assert splitter.feed(
        b"junk# 0 2024-05-17 14:03:27 1.00 302.0 0.0 438.0 0.000 0.000 0.70", 1
    ) == [("junk", 1)]
    # The cartesian message ends in chunk 2 ("7"), although only chunk 3's '#' frames it.
    assert splitter.feed(b"7", 2) == []
    coalesced = splitter.feed(f"{JOINTS}{CARTESIAN}# 1 2024".encode(), 3)
    assert coalesced == [
        ("# 0 2024-05-17 14:03:27 1.00 302.0 0.0 438.0 0.000 0.000 0.707", 2),
        (JOINTS, 3),
        (CARTESIAN, 3),
    ]
    assert splitter.pending == "# 1 2024"
    flood = abb.LoggerSplitter(max_message_chars=50)
    cut = flood.feed(b"# 0 " + b"1" * 60, 4)
    assert len(cut) == 1 and len(cut[0][0]) > 50 and flood.pending == ""


# ---------------------------------------------------------------- emulator + client


def test_poses_stream_at_50_hz_while_a_slow_movel_blocks_the_main_port(
    arm: EmulatedArm, abb_server: AbbServer, logger_server: AbbLoggerServer
) -> None:
    poses = Poses()
    target = HOME_XYZ + np.array([0.0, 100.0, 0.0])
    with (
        AbbLogger("127.0.0.1", logger_server.port, on_pose=poses) as stream,
        AbbClient(port=abb_server.port, move_timeout_s=5.0) as neck,
    ):
        assert wait_until(lambda: poses.count() >= 3)
        np.testing.assert_allclose(poses.items()[-1][1], HOME_XYZ, atol=0.05)
        neck.set_speed(100.0, 50.0)  # 100 mm: 1 s
        started_ns = time.monotonic_ns()
        neck.move_linear(target, DOWN)  # returns only when the motion has ended
        ended_ns = time.monotonic_ns()
        settled_ns = ended_ns + 20_000_000  # samples taken before the reply cannot count
        assert wait_until(lambda: poses.items()[-1][0] > settled_ns)
        assert stream.stats().bad_lines == 0
    assert ended_ns - started_ns >= 0.95e9  # the main connection really was blocked
    during = [(t, xyz, quat) for t, xyz, quat in poses.items() if started_ns <= t <= ended_ns]
    rate_hz = len(during) / ((ended_ns - started_ns) * 1e-9)
    assert rate_hz >= 50.0
    times = np.array([t for t, _, _ in during])
    assert np.max(np.diff(times)) < 0.1e9  # no stall during the move
    path = np.array([xyz for _, xyz, _ in during])
    assert np.all(np.diff(path[:, 1]) >= 0.0)  # along +y, never back (0.1 mm rounding is monotone)
    assert path[0, 1] < 20.0 and path[-1, 1] > 80.0  # intermediate poses, not just the ends
    np.testing.assert_allclose(
        path[:, [0, 2]], np.tile(HOME_XYZ[[0, 2]], (len(path), 1)), atol=0.05
    )
    assert all(quat_angle_deg(quat, DOWN) < 0.2 for _, _, quat in during)
    np.testing.assert_allclose(poses.items()[-1][1], target, atol=0.05)


def test_cartesian_poses_are_in_the_main_servers_work_object(
    abb_server: AbbServer, logger_server: AbbLoggerServer
) -> None:
    poses = Poses()
    with (
        AbbLogger("127.0.0.1", logger_server.port, on_pose=poses),
        AbbClient(port=abb_server.port) as neck,
    ):
        neck.set_work_object([100.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
        shifted = HOME_XYZ - np.array([100.0, 0.0, 0.0])
        assert wait_until(
            lambda: poses.count() > 0 and np.allclose(poses.items()[-1][1], shifted, atol=0.05)
        )


def test_client_reconnects_after_the_logger_server_restarts(arm: EmulatedArm) -> None:
    poses = Poses()
    first = AbbLoggerServer(arm, port=0)
    first.start()
    port = first.port
    try:
        with AbbLogger("127.0.0.1", port, on_pose=poses, backoff_min_s=0.02) as stream:
            assert wait_until(lambda: poses.count() >= 3)
            first.stop()
            assert wait_until(lambda: not stream.stats().connected)
            assert wait_until(lambda: stream.stats().connect_failures >= 1)  # refused meanwhile
            moved = HOME_XYZ + np.array([0.0, 30.0, 0.0])
            arm.set_speed(1000.0, 300.0)
            arm.move_linear(moved, DOWN)
            with AbbLoggerServer(arm, port=port):
                assert wait_until(lambda: stream.stats().reconnects == 1)
                assert wait_until(lambda: np.allclose(poses.items()[-1][1], moved, atol=0.05))
            assert stream.stats().bad_lines == 0
    finally:
        first.stop()


def test_bad_lines_are_counted_and_the_stream_goes_on() -> None:
    """A hand-made stream: split and coalesced messages among garbage of every kind."""
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    finished = threading.Event()
    good_1 = "# 0 2024-05-17 14:03:27 1.00 300.0 10.0 400.0 1.000 0.000 0.000 0.000"
    good_2 = "# 0 2024-05-17 14:03:27 1.02 301.5 -10.0 399.0 0.000 0.000 0.707 0.707"
    chunks = [
        "hello ",  # stray text before the first '#'
        good_1 + "# 0 garbage",  # coalesced good + unparseable
        JOINTS,
        "# 0 2024-05-17 14:03:27 1.01 1 2 3 0 0 1",  # 6 values
        "# 0 2024-05-17 14:03:27 1.01 1 2 3 2.000 0.000 0.000 0.000",  # quaternion norm 2
        "# 2 2024-05-17 14:03:27 1.01 0.1 0.2",  # a fork's force message: ignored
        good_2[:40],  # split mid-message and mid-number
        good_2[40:62],
        good_2[62:] + "# 1",  # the next '#' frames good_2
    ]

    def serve() -> None:
        connection, _ = listener.accept()
        with connection:
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for chunk in chunks:
                connection.sendall(chunk.encode())
            finished.wait(5.0)

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    poses = Poses()
    joints: list[np.ndarray] = []
    try:
        with AbbLogger(
            "127.0.0.1", port, on_pose=poses, on_joints=lambda j, _t: joints.append(j)
        ) as stream:
            assert wait_until(lambda: poses.count() == 2)
            stats = stream.stats()
    finally:
        finished.set()
        server.join(5.0)
        listener.close()
    assert (stats.bad_lines, stats.lines, stats.poses, stats.reconnects) == (4, 4, 2, 0)
    (_, xyz_1, quat_1), (_, xyz_2, quat_2) = poses.items()
    np.testing.assert_allclose(xyz_1, [300.0, 10.0, 400.0])
    np.testing.assert_allclose(quat_1, [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(xyz_2, [301.5, -10.0, 399.0])
    np.testing.assert_allclose(quat_2, [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    assert len(joints) == 1
    np.testing.assert_allclose(joints[0], [0.0, -1.25, 3.5, 0.0, 87.75, -0.5])


def test_a_silent_stream_is_dropped_and_stop_is_prompt() -> None:
    listener = socket.create_server(("127.0.0.1", 0), backlog=8)
    port = listener.getsockname()[1]
    accepted: list[socket.socket] = []

    def accept_and_stay_silent() -> None:
        while True:
            try:
                connection, _ = listener.accept()
            except OSError:
                return
            accepted.append(connection)

    acceptor = threading.Thread(target=accept_and_stay_silent, daemon=True)
    acceptor.start()
    stream = AbbLogger("127.0.0.1", port, on_pose=Poses(), timeout_s=0.5, backoff_min_s=0.02)
    try:
        assert wait_until(lambda: stream.stats().reconnects >= 1)  # silence dropped the first
        assert wait_until(lambda: stream.stats().connected)  # a fresh 0.5 s read has begun
        started = time.monotonic()
        stream.stop()
        assert time.monotonic() - started < 0.25  # not waiting for the read timeout
        assert not stream.stats().connected
    finally:
        stream.stop()
        listener.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept()
        listener.close()
        acceptor.join(5.0)
        for connection in accepted:
            connection.close()
