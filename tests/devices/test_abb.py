"""ABB neck: open_abb protocol, emulated IRB120 + server, and the client driver."""

from __future__ import annotations

import re
import select
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from support import wait_until

from bellabot.common.devices.abb import codec as abb
from bellabot.common.devices.abb.arm import (
    ArmConfig,
    ArmRefused,
    EmulatedArm,
    forward_kinematics,
    inverse_kinematics,
)
from bellabot.common.devices.abb.driver import (
    AbbClient,
    AbbConnectionError,
    AbbMoveTimeout,
    AbbRefused,
    Neck,
)
from bellabot.common.devices.abb.emulator import AbbServer
from bellabot.common.science.transforms import matrix_pose, pose_matrix, quat_angle_deg

pytestmark = pytest.mark.timeout(20)

HOME_XYZ = np.array([302.0, 0.0, 558.0 - 120.0])  # flange at J5 = 90°, minus the 120 mm head
DOWN = np.array([0.0, 0.0, 1.0, 0.0])  # tool z pointing down: 180° about base y
STOP_POINT = b"09 1 0 0 0 #"  # zone fine: a move's reply comes with the arm still


def beside_home(dy_mm: float) -> np.ndarray:
    return HOME_XYZ + np.array([0.0, dy_mm, 0.0])


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def client(abb_server: AbbServer) -> Iterator[AbbClient]:
    cli = AbbClient(port=abb_server.port, timeout_s=2.0, move_timeout_s=8.0)
    yield cli
    cli.close()


@contextmanager
def restartable_server(
    arm: EmulatedArm, **client_options: float
) -> Iterator[tuple[AbbServer, AbbClient]]:
    """A RAPID server on a free port and a client of it: a test restarts the server by stopping
    it and serving `AbbServer(arm, port=first.port)` on the same port."""
    first = AbbServer(arm, port=0)
    first.start()
    client = AbbClient(port=first.port, timeout_s=2.0, **client_options)
    try:
        yield first, client
    finally:
        client.close()
        first.stop()


def raw_connect(server: AbbServer) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def read_until(sock: socket.socket, pattern: str, timeout_s: float = 5.0) -> str:
    """Read until the whole received text matches `pattern` (replies have no terminator)."""
    deadline = time.monotonic() + timeout_s
    text = ""
    while not re.fullmatch(pattern, text):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise AssertionError(f"{text!r} never matched {pattern!r}")
        sock.settimeout(remaining)
        chunk = sock.recv(4096)
        if not chunk:
            raise AssertionError(f"connection closed after {text!r}")
        text += chunk.decode()
    return text


NUM = r"-?\d+\.\d+"
CARTESIAN_REPLY = rf"3 1 {NUM} {NUM} {NUM} {NUM} {NUM} {NUM} -?\d+\.\d{{3}}"


# ---------------------------------------------------------------- protocol (pure)


def test_requests_follow_the_open_abb_grammar() -> None:
    assert abb.format_request(abb.AbbRequest(abb.PING)) == "00 #"
    move = abb.format_pose_request(abb.MOVE_LINEAR, [300, -12.5, 400], [0, 0, 1, 0])
    assert move == "01 300.000 -12.500 400.000 0.000000 0.000000 1.000000 0.000000 #"
    assert abb.parse_request(move) == abb.AbbRequest(1, (300, -12.5, 400, 0, 0, 1, 0))
    # open_abb's abb.py writes "+0300.0"-style numbers; the server must accept them.
    assert abb.parse_request("08 +0100.0 +050.00 +0100.0 +050.00 #").params == (100, 50, 100, 50)
    with pytest.raises(ValueError, match="80"):
        abb.format_request(abb.AbbRequest(1, (1e6,) * 7), [6] * 7)


def test_replies_parse_like_server_mod_composes_them() -> None:
    assert abb.format_reply(abb.AbbReply(0, True)) == "0 1 "
    reply = abb.parse_reply("3 1 302.00 0.00 438.00 0.000 0.000 1.000 0.000")
    assert reply.ok and reply.numbers() == (302, 0, 438, 0, 0, 1, 0)
    refusal = abb.parse_reply(abb.format_refusal(1, 'unreachable: "far"'))
    assert not refusal.ok and refusal.reason() == "unreachable: 'far'"
    assert abb.parse_reply("1 0 ").reason() == ""


def test_request_splitter_handles_coalesced_and_partial_reads() -> None:
    splitter = abb.RequestSplitter()
    assert splitter.feed(b"00 #03 #01 300 0 4") == ["00 #", "03 #"]
    assert splitter.feed(b"00 1 0 0 1") == []
    assert splitter.feed(b" 0 #04") == ["01 300 0 400 1 0 0 1 0 #"]
    assert splitter.pending == "04"
    assert not splitter.overflowed
    assert splitter.feed(b"x" * 100) == []
    assert splitter.overflowed


def test_reply_framing_knows_where_replies_end() -> None:
    framing = abb.ReplyFraming
    assert abb.reply_framing("", abb.PING) is framing.INCOMPLETE
    assert abb.reply_framing("1 1", abb.MOVE_LINEAR) is framing.INCOMPLETE
    assert abb.reply_framing("1 1 ", abb.MOVE_LINEAR) is framing.COMPLETE
    assert abb.reply_framing('1 0 "unreach', abb.MOVE_LINEAR) is framing.INCOMPLETE
    assert abb.reply_framing('1 0 "unreachable"', abb.MOVE_LINEAR) is framing.COMPLETE
    six = "3 1 1.00 2.00 3.00 1.000 0.000 0.000"
    assert abb.reply_framing(six, abb.GET_CARTESIAN) is framing.INCOMPLETE
    assert abb.reply_framing(six + " 0.0", abb.GET_CARTESIAN) is framing.MAYBE_COMPLETE
    assert abb.reply_framing("98 1 a*b*", abb.GET_INFO) is framing.INCOMPLETE
    with pytest.raises(abb.AbbProtocolError):
        abb.reply_framing("4 1 ", abb.GET_CARTESIAN)


# ---------------------------------------------------------------- kinematics


def test_forward_kinematics_matches_the_irb120_calibration_pose() -> None:
    xyz, quat = matrix_pose(forward_kinematics([0, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(xyz, [374.0, 0.0, 630.0], atol=1e-9)
    assert quat_angle_deg(quat, [0.70711, 0.0, 0.70711, 0.0]) < 1e-3
    xyz, quat = matrix_pose(forward_kinematics([0, 0, 0, 0, 90, 0]))
    np.testing.assert_allclose(xyz, [302.0, 0.0, 558.0], atol=1e-9)
    assert quat_angle_deg(quat, DOWN) < 1e-6
    xyz, _ = matrix_pose(forward_kinematics([90, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(xyz, [0.0, 374.0, 630.0], atol=1e-9)


def test_inverse_kinematics_round_trips_reachable_poses() -> None:
    config = ArmConfig()
    rng = np.random.default_rng(7)
    lo, hi = np.array(config.joint_min_deg), np.array(config.joint_max_deg)
    for joints in rng.uniform(lo, hi, size=(200, 6)):
        flange = forward_kinematics(joints)
        solutions = inverse_kinematics(flange, lo, hi)
        assert any(np.allclose(s, joints, atol=1e-6) for s in solutions)
        for solution in solutions:
            assert np.all(solution >= lo - 1e-9) and np.all(solution <= hi + 1e-9)
            np.testing.assert_allclose(forward_kinematics(solution), flange, atol=1e-6)


def test_home_pose_is_reachable(arm: EmulatedArm) -> None:
    xyz, quat, moving = arm.pose()
    np.testing.assert_allclose(xyz, HOME_XYZ, atol=1e-9)
    assert quat_angle_deg(quat, DOWN) < 1e-6 and not moving
    np.testing.assert_allclose(arm.joints(), ArmConfig().home_joints_deg, atol=1e-9)
    tool_xyz, tool_quat = arm.tool()
    np.testing.assert_allclose(tool_xyz, [0.0, 0.0, 120.0])
    flange = pose_matrix(xyz, quat) @ np.linalg.inv(pose_matrix(tool_xyz, tool_quat))
    config = arm.config
    assert inverse_kinematics(flange, config.joint_min_deg, config.joint_max_deg)
    assert arm.start_linear_move(xyz, quat) == 0.0
    arm.set_speed(1000.0, 300.0)
    arm.move_linear(beside_home(10.0), DOWN, timeout_s=2.0)  # 10 ms in real time
    np.testing.assert_allclose(arm.pose()[0], beside_home(10.0), atol=1e-9)


def test_linear_motion_is_interpolated_on_the_arm_clock() -> None:
    clock = FakeClock()
    arm = EmulatedArm(ArmConfig(), clock=clock)
    target = beside_home(50.0)
    assert arm.start_linear_move(target, DOWN) == pytest.approx(0.5)  # 50 mm at 100 mm/s
    clock.now += 0.25
    xyz, quat, moving = arm.pose()
    np.testing.assert_allclose(xyz, beside_home(25.0), atol=1e-9)
    assert moving and quat_angle_deg(quat, DOWN) < 1e-9
    flange = forward_kinematics(arm.joints())
    np.testing.assert_allclose(flange[:3, 3] + 120.0 * flange[:3, 2], xyz, atol=1e-6)
    with pytest.raises(ArmRefused, match="busy"):
        arm.start_linear_move(HOME_XYZ, DOWN)
    clock.now += 0.25
    xyz, _, moving = arm.pose()
    np.testing.assert_allclose(xyz, target, atol=1e-9)
    assert not moving
    # Arrived, and later: the joints are the target's (their forward kinematics put the TCP
    # there), taken from the checked path rather than solved again for every logger message.
    for _ in range(2):
        flange = forward_kinematics(arm.joints())
        np.testing.assert_allclose(flange[:3, 3] + 120.0 * flange[:3, 2], target, atol=1e-6)
        clock.now += 1.0


def test_the_joints_mid_line_are_those_of_the_tool_set_last() -> None:
    """A new tool (a longer head) moves the TCP; the joints reported halfway along a line
    solve for the tool now set, not the one before."""
    clock = FakeClock()
    arm = EmulatedArm(ArmConfig(), clock=clock)
    arm.set_tool([0.0, 0.0, 150.0], [1.0, 0.0, 0.0, 0.0])
    start, _, _ = arm.pose()
    target = start + np.array([0.0, 40.0, 0.0])
    duration = arm.start_linear_move(target, DOWN)
    clock.now += duration / 2.0
    xyz, _, moving = arm.pose()
    assert moving
    flange = forward_kinematics(arm.joints())
    np.testing.assert_allclose(flange[:3, 3] + 150.0 * flange[:3, 2], xyz, atol=1e-6)


def test_orientation_speed_limits_a_pure_rotation() -> None:
    clock = FakeClock()
    arm = EmulatedArm(ArmConfig(), clock=clock)
    about_tool_x = [np.cos(np.pi / 8), np.sin(np.pi / 8), 0.0, 0.0]  # 45°
    tilted = matrix_pose(pose_matrix(HOME_XYZ, DOWN) @ pose_matrix([0, 0, 0], about_tool_x))[1]
    assert arm.start_linear_move(HOME_XYZ, tilted) == pytest.approx(45.0 / 50.0)
    clock.now += 0.45
    _, quat, _ = arm.pose()
    assert quat_angle_deg(quat, DOWN) == pytest.approx(22.5, abs=1e-6)


def test_speed_is_clamped_to_the_configured_maximum(arm: EmulatedArm) -> None:
    assert arm.set_speed(5000.0, 20.0) == (1000.0, 20.0)


def test_path_through_the_base_cylinder_is_refused(arm: EmulatedArm) -> None:
    with pytest.raises(ArmRefused, match=r"too close to the base.*path at \d+%"):
        arm.start_linear_move([-302.0, 0.0, 438.0], DOWN)
    np.testing.assert_allclose(arm.pose()[0], HOME_XYZ, atol=1e-9)


def test_target_without_ik_inside_the_joint_limits_is_refused(arm: EmulatedArm) -> None:
    # Head looking back at the base from in front of it: the wrist would have to bend beyond J5's
    # ±120° (or J2 lean back beyond -110°).
    target, facing_base = [300.0, 0.0, 500.0], [np.sqrt(0.5), 0.0, -np.sqrt(0.5), 0.0]
    flange = pose_matrix(target, facing_base) @ np.linalg.inv(
        pose_matrix([0, 0, 120], [1, 0, 0, 0])
    )
    config = arm.config
    assert inverse_kinematics(flange, config.joint_min_deg, config.joint_max_deg) == []
    with pytest.raises(ArmRefused, match="joint limits"):
        arm.start_linear_move(target, facing_base)
    with pytest.raises(ArmRefused, match=r"joint limits: axis \[4\]"):
        arm.start_joint_move([0, 0, 0, 170, 90, 0])
    assert not arm.pose()[2]


# ---------------------------------------------------------------- server over a plain socket


def test_plain_socket_ping_get_and_move(abb_server: AbbServer) -> None:
    with raw_connect(abb_server) as sock:
        sock.sendall(b"00 #")
        assert read_until(sock, r"0 1 ") == "0 1 "
        sock.sendall(STOP_POINT)
        read_until(sock, r"9 1 ")
        sock.sendall(b"03 #")
        reply = read_until(sock, CARTESIAN_REPLY)
        np.testing.assert_allclose(abb.parse_reply(reply).numbers()[:3], HOME_XYZ, atol=0.005)
        sock.sendall(b"01 310.25 20.5 420.75 0 0 1 0 #")
        assert read_until(sock, r"1 1 ") == "1 1 "
        sock.sendall(b"03 #")
        values = abb.parse_reply(read_until(sock, CARTESIAN_REPLY)).numbers()
        np.testing.assert_allclose(values[:3], [310.25, 20.5, 420.75], atol=0.01)
        np.testing.assert_allclose(values[3:], [0, 0, 1, 0], atol=1e-3)
        sock.sendall(b"04 #")
        joints = abb.parse_reply(read_until(sock, rf"4 1 ({NUM} ){{5}}{NUM}")).numbers()
        assert len(joints) == 6
        sock.sendall(b"05 #")
        assert read_until(sock, r"5 1 (9E\+09 ){5}9E\+09") == "5 1 " + " ".join(["9E+09"] * 6)
        sock.sendall(b"42 #")
        assert read_until(sock, r'42 0 "[^"]*"').startswith('42 0 "unsupported')
        sock.sendall(b"00 7 #")
        assert read_until(sock, r'0 0 "[^"]*"') == '0 0 "expects 0 parameters, got 1"'
        sock.sendall(b"99 #")
        sock.settimeout(5.0)
        assert sock.recv(64) == b""  # SERVER.mod closes without replying


def test_move_reply_arrives_when_the_motion_has_ended(
    abb_server: AbbServer, arm: EmulatedArm
) -> None:
    with raw_connect(abb_server) as sock:
        sock.sendall(STOP_POINT + b"08 200 50 200 50 #")
        read_until(sock, r"9 1 8 1 ")
        target = beside_home(100.0)  # 100 mm at 200 mm/s: 0.5 s
        request = abb.format_pose_request(abb.MOVE_LINEAR, target, DOWN)
        started = time.monotonic()
        sock.sendall(request.encode())
        assert wait_until(lambda: arm.pose()[2], 2.0)
        read_until(sock, r"1 1 ")
        elapsed = time.monotonic() - started
    assert 0.49 <= elapsed < 1.5
    xyz, _, moving = arm.pose()
    np.testing.assert_allclose(xyz, target, atol=1e-9)
    assert not moving


def test_coalesced_and_partial_requests(abb_server: AbbServer) -> None:
    with raw_connect(abb_server) as sock:
        sock.sendall(b"00 #" + STOP_POINT + b"08 300 60 #01 302 30 438 0 0 1 0 #03 #")
        text = read_until(sock, r"0 1 9 1 8 1 1 1 " + CARTESIAN_REPLY)
        values = abb.parse_reply(text[len("0 1 9 1 8 1 1 1 ") :]).numbers()
        np.testing.assert_allclose(values[:3], [302, 30, 438], atol=0.01)
        for part in (b"01 302 0 4", b"38 0 0 1", b" 0 #"):
            readable, _, _ = select.select([sock], [], [], 0.1)
            assert not readable  # nothing may be answered before the '#'
            sock.sendall(part)
        assert read_until(sock, r"1 1 ") == "1 1 "


# ---------------------------------------------------------------- driver


def test_driver_moves_and_reads_back(client: AbbClient, abb_server: AbbServer) -> None:
    neck: Neck = client
    neck.ping()
    neck.set_speed(400.0, 100.0)
    neck.set_zone(fine=False, tcp_mm=5.0, ori_mm=8.0, ori_deg=0.8)
    assert (abb_server.zone.fine, abb_server.zone.tcp_mm, abb_server.zone.ori_deg) == (
        False,
        5.0,
        0.8,
    )
    neck.set_zone(fine=True)
    assert abb_server.zone.fine
    target = [320.0, -40.5, 400.25]
    neck.move_linear(target, DOWN)
    xyz, quat = neck.get_cartesian()
    np.testing.assert_allclose(xyz, target, atol=0.01)
    assert quat_angle_deg(quat, DOWN) < 0.2
    joints = neck.get_joints()
    assert joints.shape == (6,)
    flange_xyz = matrix_pose(forward_kinematics(joints))[0]
    np.testing.assert_allclose(flange_xyz, [320.0, -40.5, 520.25], atol=0.5)  # joints: 0.01°
    serial, software, robot_type = neck.info().split("*")
    assert serial and software and robot_type.startswith("IRB 120")


def test_driver_joint_move_tool_and_work_object(client: AbbClient, arm: EmulatedArm) -> None:
    client.set_speed(1000.0, 300.0)
    client.move_joints([10.0, 5.0, -5.0, 0.0, 90.0, 0.0])
    np.testing.assert_allclose(client.get_joints(), [10.0, 5.0, -5.0, 0.0, 90.0, 0.0], atol=0.01)
    client.move_joints([0.0, 0.0, 0.0, 0.0, 90.0, 0.0])
    client.set_tool([0.0, 0.0, 200.0], [1.0, 0.0, 0.0, 0.0])  # 80 mm longer head, pointing down
    np.testing.assert_allclose(client.get_cartesian()[0], HOME_XYZ - [0.0, 0.0, 80.0], atol=0.01)
    client.set_work_object([100.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(client.get_cartesian()[0], [202.0, 0.0, 358.0], atol=0.01)
    client.move_linear([220.0, 10.0, 350.0], DOWN)  # in the work object
    np.testing.assert_allclose(arm.pose()[0], [320.0, 10.0, 350.0], atol=1e-6)  # in the base


def test_move_outside_the_workspace_is_refused_and_the_arm_stays(
    client: AbbClient, arm: EmulatedArm
) -> None:
    before, _ = client.get_cartesian()
    with pytest.raises(AbbRefused) as refused:
        client.move_linear([800.0, 0.0, 300.0], DOWN)
    assert refused.value.reason.startswith("unreachable")
    with pytest.raises(AbbRefused, match="below floor"):
        client.move_linear([302.0, 0.0, -20.0], DOWN)
    xyz, _, moving = arm.pose()
    assert not moving
    np.testing.assert_allclose(xyz, HOME_XYZ, atol=1e-9)
    np.testing.assert_allclose(client.get_cartesian()[0], before, atol=1e-9)


def test_move_timeout_then_recovery(abb_server: AbbServer, arm: EmulatedArm) -> None:
    with AbbClient(port=abb_server.port, timeout_s=2.0, move_timeout_s=0.3) as client:
        client.set_speed(5.0, 5.0)  # 50 mm takes 10 s
        started = time.monotonic()
        with pytest.raises(AbbMoveTimeout):
            client.move_linear(beside_home(50.0), DOWN)
        assert 0.3 <= time.monotonic() - started < 1.5
        assert arm.pose()[2]
        arm.halt()  # the server gives up the abandoned move and serves the next connection
        xyz, _ = client.get_cartesian()
        np.testing.assert_allclose(xyz, arm.pose()[0], atol=0.01)
        assert 0.0 < xyz[1] < 50.0


def test_server_stop_interrupts_a_move_in_progress(abb_server: AbbServer, arm: EmulatedArm) -> None:
    client = AbbClient(port=abb_server.port, move_timeout_s=10.0)
    client.set_speed(5.0, 5.0)
    errors: list[Exception] = []

    def move() -> None:
        try:
            client.move_linear(beside_home(50.0), DOWN)
        except Exception as error:
            errors.append(error)

    mover = threading.Thread(target=move, daemon=True)
    mover.start()
    assert wait_until(lambda: arm.pose()[2], 2.0)
    started = time.monotonic()
    abb_server.stop()
    assert time.monotonic() - started < 2.0
    mover.join(5.0)
    assert not mover.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], AbbConnectionError)
    client.close()


def test_driver_reconnects_after_a_server_restart(arm: EmulatedArm) -> None:
    with restartable_server(arm) as (first, client):
        client.ping()
        first.stop()
        with pytest.raises(AbbConnectionError):
            client.ping()
        with AbbServer(arm, port=first.port):
            client.ping()
        with AbbServer(arm, port=first.port):
            np.testing.assert_allclose(client.get_cartesian()[0], HOME_XYZ, atol=0.01)


def test_driver_is_thread_safe(client: AbbClient) -> None:
    results: list[int] = []
    failures: list[Exception] = []

    def worker() -> None:
        try:
            for _ in range(25):
                xyz, _ = client.get_cartesian()
                assert np.allclose(xyz, HOME_XYZ, atol=0.01)
                results.append(len(client.get_joints()))
        except Exception as error:
            failures.append(error)

    workers = [threading.Thread(target=worker, daemon=True) for _ in range(3)]
    for thread in workers:
        thread.start()
    for thread in workers:
        thread.join(10.0)
    assert not failures and results == [6] * 75


def next_request(connection: socket.socket) -> bytes:
    """One whole request as a scripted server reads it: up to its '#'."""
    request = b""
    while not request.endswith(b"#"):
        request += connection.recv(64)
    return request


def test_driver_reassembles_a_reply_split_mid_number() -> None:
    """A standard server's numeric reply has no terminator; a split one must still parse whole."""
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def serve() -> None:
        connection, _ = listener.accept()
        with connection:
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            request = next_request(connection)
            assert request.startswith(b"09 1 "), request  # the client's stop point comes first
            connection.sendall(b"9 1 ")
            next_request(connection)
            connection.sendall(b"3 1 1.00 2.00 3.00 0.000 0.000 0.707 0.70")
            connection.sendall(b"7")
            connection.recv(64)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        with AbbClient(port=port, reply_settle_s=0.5) as client:
            xyz, quat = client.get_cartesian()
        np.testing.assert_allclose(xyz, [1, 2, 3])
        np.testing.assert_allclose(quat, [0, 0, 0.707, 0.707])
    finally:
        thread.join(5.0)
        listener.close()


# ---------------------------------------------------------------- zones: stop points, fly-by points


def test_a_fly_by_zone_replies_before_the_motion_ends(arm: EmulatedArm) -> None:
    """SERVER.mod's Initialize sets z0, a fly-by point: RAPID runs on to the reply while the arm
    still moves (its planning time and the servo lag before the zone), and a move sent then
    waits its turn. Played with a lead of 0.4 s (a servo lag's worth) so that a test thread kept
    from the CPU for a while after the reply still finds the arm moving."""
    abb_server = AbbServer(arm, port=0, fly_by_lead_s=0.4)
    assert not abb_server.zone.fine  # as SERVER.mod starts
    with abb_server, raw_connect(abb_server) as sock:
        sock.sendall(b"08 200 50 200 50 #")
        read_until(sock, r"8 1 ")
        first = beside_home(100.0)  # 100 mm at 200 mm/s: 0.5 s
        sock.sendall(abb.format_pose_request(abb.MOVE_LINEAR, first, DOWN).encode())
        read_until(sock, r"1 1 ")
        xyz, _, moving = arm.pose()
        assert moving, "a fly-by point's reply came after the arm stopped"
        assert float(np.linalg.norm(xyz - first)) > 1.0
        sock.sendall(abb.format_pose_request(abb.MOVE_LINEAR, HOME_XYZ, DOWN).encode())
        read_until(sock, r"1 1 ")  # not refused busy: it waited for the first move's end
        assert wait_until(lambda: not arm.pose()[2], 2.0)
    np.testing.assert_allclose(arm.pose()[0], HOME_XYZ, atol=1e-9)


def test_a_stop_point_replies_with_the_arm_still(abb_server: AbbServer, arm: EmulatedArm) -> None:
    with raw_connect(abb_server) as sock:
        sock.sendall(STOP_POINT + b"08 200 50 200 50 #")
        read_until(sock, r"9 1 8 1 ")
        target = beside_home(100.0)
        sock.sendall(abb.format_pose_request(abb.MOVE_LINEAR, target, DOWN).encode())
        read_until(sock, r"1 1 ")
        xyz, _, moving = arm.pose()
    assert not moving
    np.testing.assert_allclose(xyz, target, atol=1e-9)


def test_the_client_moves_end_with_the_arm_still_on_a_server_started_at_z0(
    arm: EmulatedArm,
) -> None:
    """The client's move returns when the arm has stopped, as its callers take it (the orient's
    end stamps the camera's frame; the explore's stop reply means stopped), on a SERVER.mod as it
    starts (z0) and again after the program restarts (Initialize puts z0 back)."""
    with restartable_server(arm, move_timeout_s=8.0) as (first, client):
        client.set_speed(200.0, 50.0)
        client.move_linear(beside_home(100.0), DOWN)
        assert not arm.pose()[2], "the move returned while the arm was still moving"
        first.stop()
        with AbbServer(arm, port=first.port) as restarted:
            assert not restarted.zone.fine
            client.move_linear(HOME_XYZ, DOWN)  # on a new connection: the old one is gone
            assert not arm.pose()[2], "after the restart the move returned with the arm moving"
            assert restarted.zone.fine


def test_a_zone_the_caller_sets_is_sent_again_on_a_new_connection(arm: EmulatedArm) -> None:
    with restartable_server(arm) as (first, client):
        client.set_zone(fine=False, tcp_mm=5.0, ori_mm=8.0, ori_deg=0.8)
        first.stop()
        with AbbServer(arm, port=first.port) as restarted:
            client.ping()  # a new connection, to a server back at z0
            zone = restarted.zone
            assert (zone.fine, zone.tcp_mm, zone.ori_mm, zone.ori_deg) == (False, 5.0, 8.0, 0.8)
