"""A TCP server that speaks open_abb's SERVER.mod protocol in front of an `EmulatedArm`.

Like the RAPID server it serves one client at a time, answers every request in order and sends a
MoveL/MoveJ reply only once the motion has ended; a client that connects meanwhile waits in the
listen backlog. Unlike it, requests are framed by '#' over the byte stream (coalesced or split
requests are fine) and a refused request gets a quoted reason after the ok flag.

`AbbLoggerServer` plays open_abb's LOGGER.mod next to it: the pose stream on its own port that
keeps flowing while the main connection waits for a move to end.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Self

import numpy as np

from bellabot.common.devices.abb import codec as abb
from bellabot.common.devices.abb.arm import ArmRefused, EmulatedArm
from bellabot.common.devices.abb.logger_versions import LoggerSchedule, LoggerVersion
from bellabot.common.devices.threads import device_thread, joined
from bellabot.common.science.transforms import matrix_pose, pose_matrix, quat_angle_deg

logger = logging.getLogger("bellabot.sim")

_RECV_BYTES = 4096
# A client that stops reading cannot stall the server for longer than this.
_SEND_TIMEOUT_S = 2.0
_JOIN_TIMEOUT_S = 5.0
# Slack on top of a motion's planned duration before the server gives up waiting for it.
_MOTION_SLACK_S = 1.0
# A move counts as arrived when the TCP is this close to its target (mm, deg).
_ARRIVED_MM = 0.01
_ARRIVED_DEG = 0.01
# How long before the end of a move to a fly-by point (any zone but fine) RAPID runs on to the
# instructions after it, SERVER.mod's reply among them: the controller plans the next move about
# 0.1 s ahead (RAPID Reference Manual, "Positioning during program execution"); the servo lag a
# real arm adds (up to 1 s at speed) would make its reply earlier still.
FLY_BY_LEAD_S = 0.1
# What ABB controllers report for external axes that are not installed.
_NO_EXTERNAL_AXIS = "9E+09"


def serve_one_at_a_time(
    listener: socket.socket,
    wake_reader: socket.socket,
    stopping: threading.Event,
    handle: Callable[[socket.socket], None],
    label: str,
) -> None:
    """Accept clients one after another, as the RAPID server and logger do, until woken."""
    with selectors.DefaultSelector() as selector:
        selector.register(listener, selectors.EVENT_READ)
        selector.register(wake_reader, selectors.EVENT_READ)
        while not stopping.is_set():
            ready = [key.fileobj for key, _ in selector.select()]
            if wake_reader in ready:
                return
            try:
                connection, address = listener.accept()
            except OSError as error:
                logger.warning("%s accept failed: %s", label, error)
                continue
            with connection:
                logger.info("%s %s:%d connected", label, *address)
                try:
                    handle(connection)
                except Exception:
                    logger.exception("dropping %s after an internal error", label)
                logger.info("%s %s:%d disconnected", label, *address)


@dataclass(frozen=True)
class ControllerInfo:
    """Fields of the info reply (code 98): GetSysInfo serial number, software version, type."""

    serial: str = "EMULATED-0001"
    software: str = "bellabot-emulator 0.1"
    robot_type: str = "IRB 120-3/0.6"


@dataclass(frozen=True)
class ZoneData:
    """Last zone set with code 9; SERVER.mod's Initialize sets z0, a fly-by point. At a fine
    (stop) point a move's reply comes once the arm has stopped; at a fly-by point it comes the
    server's `fly_by_lead_s` before the move's end (the arm still moving), and a move sent then
    waits for the one in progress to end (the corner path between them is not modelled)."""

    fine: bool = False
    tcp_mm: float = 0.3
    ori_mm: float = 0.3
    ori_deg: float = 0.03


class _CloseConnection(Exception):
    """Raised by a handler when the connection must end without a reply (code 99, shutdown)."""


def _tool_pose(arm: EmulatedArm, work_object: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The arm's tool position and quaternion in a work object (None: the base frame)."""
    xyz, quat, _ = arm.pose()
    if work_object is not None:
        xyz, quat = matrix_pose(np.linalg.inv(work_object) @ pose_matrix(xyz, quat))
    return xyz, quat


class _OneClientServer:
    """What the RAPID server and its logger share: a listener on a daemon thread serving one
    client at a time (see serve_one_at_a_time), each on a socket with a send timeout and no
    Nagle delay, until stop() wakes the thread."""

    _NAME: str  # in its log lines, and (dashed) its thread's name
    _CLIENT: str  # what its log lines call a client

    def __init__(self, host: str, port: int) -> None:
        self._host = host
        self._port = port
        self._stopping = threading.Event()
        self._listener: socket.socket | None = None
        self._wake_reader: socket.socket | None = None
        self._wake_writer: socket.socket | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The listening port (the OS-chosen one once started with port 0)."""
        return self._port

    def start(self) -> None:
        """Bind, listen and serve on a daemon thread."""
        if self._thread is not None:
            raise RuntimeError(f"{self._NAME} already started")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self._host, self._port))
            listener.listen(4)
        except OSError:
            listener.close()
            raise
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._wake_reader, self._wake_writer = socket.socketpair()
        self._on_start()
        self._stopping.clear()
        self._thread = device_thread(self._run, self._NAME.replace(" ", "-"))
        self._thread.start()
        logger.info("%s listening on %s:%d", self._NAME, self._host, self._port)

    def stop(self) -> None:
        """Stop serving: drop the client, close the listener and join the thread."""
        if self._thread is None:
            return
        self._stopping.set()
        if self._wake_writer is not None:
            self._wake_writer.send(b"x")
        self._on_stop()
        joined(self._thread, _JOIN_TIMEOUT_S, logger, f"{self._NAME} thread")
        for sock in (self._listener, self._wake_reader, self._wake_writer):
            if sock is not None:
                sock.close()
        self._listener = self._wake_reader = self._wake_writer = None
        self._thread = None
        logger.info("%s on port %d stopped", self._NAME, self._port)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _on_start(self) -> None:
        """Called as the serving thread is about to start."""

    def _on_stop(self) -> None:
        """Called once the serving thread is told to stop, before it is joined."""

    def _run(self) -> None:
        assert self._listener is not None and self._wake_reader is not None
        serve_one_at_a_time(
            self._listener, self._wake_reader, self._stopping, self._connected, self._CLIENT
        )

    def _connected(self, connection: socket.socket) -> None:
        assert self._wake_reader is not None
        connection.settimeout(_SEND_TIMEOUT_S)
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with selectors.DefaultSelector() as selector:
            selector.register(connection, selectors.EVENT_READ)
            selector.register(self._wake_reader, selectors.EVENT_READ)
            self._serve(connection, selector)

    def _serve(self, connection: socket.socket, selector: selectors.BaseSelector) -> None:
        """Serve one client until it leaves or the server stops (the wake socket is readable)."""
        raise NotImplementedError


class AbbServer(_OneClientServer):
    """Threaded open_abb protocol server for one `EmulatedArm`; port 0 picks a free port."""

    _NAME = "abb server"
    _CLIENT = "client"

    def __init__(
        self,
        arm: EmulatedArm,
        host: str = "127.0.0.1",
        port: int = 5000,
        info: ControllerInfo | None = None,
        fly_by_lead_s: float = FLY_BY_LEAD_S,
    ) -> None:
        """`fly_by_lead_s`: how long before a fly-by move's end its reply goes (a real arm's
        servo lag makes it longer)."""
        super().__init__(host, port)
        self._fly_by_lead_s = fly_by_lead_s
        self._arm = arm
        self._info = info or ControllerInfo()
        self._zone = ZoneData()
        self._work_object: np.ndarray | None = None
        self._handlers: dict[int, Callable[[tuple[float, ...]], str]] = {
            abb.PING: self._ping,
            abb.MOVE_LINEAR: self._move_linear,
            abb.MOVE_JOINTS: self._move_joints,
            abb.GET_CARTESIAN: self._get_cartesian,
            abb.GET_JOINTS: self._get_joints,
            abb.GET_EXTERNAL_AXES: self._get_external_axes,
            abb.SET_TOOL: self._set_tool,
            abb.SET_WORK_OBJECT: self._set_work_object,
            abb.SET_SPEED: self._set_speed,
            abb.SET_ZONE: self._set_zone,
            abb.GET_INFO: self._get_info,
            abb.CLOSE: self._close,
        }

    @property
    def zone(self) -> ZoneData:
        """Zone data last set by a client."""
        return self._zone

    @property
    def work_object(self) -> np.ndarray | None:
        """Work object last set by a client (4×4 in the base frame); None while it is the base."""
        frame = self._work_object
        return None if frame is None else frame.copy()

    def _on_stop(self) -> None:
        """A pending move reply is not sent: the arm's waiters are woken to give up."""
        self._arm.wake_waiters()

    # ------------------------------------------------------------ network loop

    def _serve(self, connection: socket.socket, selector: selectors.BaseSelector) -> None:
        splitter = abb.RequestSplitter()
        while True:
            ready = [key.fileobj for key, _ in selector.select()]
            if self._wake_reader in ready:
                return
            try:
                data = connection.recv(_RECV_BYTES)
            except OSError as error:
                logger.warning("receive failed: %s", error)
                return
            if not data:
                return
            try:
                for request in splitter.feed(data):
                    connection.sendall(self._handle(request).encode("ascii"))
            except _CloseConnection:
                return
            except OSError as error:
                logger.warning("reply not delivered: %s", error)
                return
            if splitter.overflowed:
                logger.warning("dropping client: %d chars without '#'", abb.MAX_REQUEST_CHARS)
                return

    # ------------------------------------------------------------ requests

    def _handle(self, text: str) -> str:
        """The reply to one request text; raises _CloseConnection when no reply must be sent."""
        try:
            request = abb.parse_request(text)
        except abb.AbbProtocolError as error:
            logger.warning("bad request %r: %s", text, error)
            return abb.format_refusal(abb.UNPARSEABLE_CODE, str(error))
        handler = self._handlers.get(request.code)
        if handler is None:
            return self._refuse(request.code, f"unsupported instruction code {request.code}")
        try:
            return handler(request.params)
        except _ParamCountError as error:
            return self._refuse(request.code, str(error))
        except ArmRefused as error:
            return self._refuse(request.code, str(error))

    def _refuse(self, code: int, reason: str) -> str:
        logger.warning("refused %02d: %s", code, reason)
        return abb.format_refusal(code, reason)

    def _ok(self, code: int, data: str = "") -> str:
        return abb.format_reply(abb.AbbReply(code, True, data))

    def _ping(self, params: tuple[float, ...]) -> str:
        _expect(params, 0)
        return self._ok(abb.PING)

    def _move_linear(self, params: tuple[float, ...]) -> str:
        _expect(params, 7)
        target = pose_matrix(params[:3], params[3:])
        if self._work_object is not None:
            target = self._work_object @ target
        xyz, quat = (
            (target[:3, 3], params[3:]) if self._work_object is None else matrix_pose(target)
        )
        self._await_turn()
        duration = self._arm.start_linear_move(xyz, quat)
        return self._await_arrival(abb.MOVE_LINEAR, duration, xyz, quat)

    def _move_joints(self, params: tuple[float, ...]) -> str:
        _expect(params, 6)
        self._await_turn()
        duration = self._arm.start_joint_move(params)
        return self._await_arrival(abb.MOVE_JOINTS, duration, None, None)

    def _await_turn(self) -> None:
        """A move sent while a fly-by point's move still runs waits for it, as RAPID holds its
        program pointer at the next motion instruction."""
        self._arm.wait_until_still(_MOTION_SLACK_S + self._arm.remaining_s(), self._stopping.is_set)
        if self._stopping.is_set():
            raise _CloseConnection

    def _await_arrival(
        self,
        code: int,
        duration: float,
        xyz: np.ndarray | None,
        quat: np.ndarray | None,
    ) -> str:
        lead_s = 0.0 if self._zone.fine else self._fly_by_lead_s
        still = self._arm.wait_until_still(
            duration + _MOTION_SLACK_S, self._stopping.is_set, lead_s
        )
        if self._stopping.is_set():
            raise _CloseConnection
        if not still:
            return self._refuse(code, f"motion not finished {_MOTION_SLACK_S} s after its plan")
        if self._zone.fine and xyz is not None and quat is not None:
            reached_xyz, reached_quat, _ = self._arm.pose()
            off_mm = float(np.linalg.norm(reached_xyz - xyz))
            off_deg = quat_angle_deg(reached_quat, quat)
            if off_mm > _ARRIVED_MM or off_deg > _ARRIVED_DEG:
                return self._refuse(code, f"halted {off_mm:.2f} mm, {off_deg:.2f} deg short")
        return self._ok(code)

    def _get_cartesian(self, params: tuple[float, ...]) -> str:
        _expect(params, 0)
        xyz, quat = _tool_pose(self._arm, self._work_object)
        decimals = [abb.MM_DECIMALS] * 3 + [abb.QUAT_DECIMALS] * 4
        return self._ok(abb.GET_CARTESIAN, abb.format_numbers([*xyz, *quat], decimals))

    def _get_joints(self, params: tuple[float, ...]) -> str:
        _expect(params, 0)
        data = abb.format_numbers(list(self._arm.joints()), [abb.DEG_DECIMALS] * 6)
        return self._ok(abb.GET_JOINTS, data)

    def _get_external_axes(self, params: tuple[float, ...]) -> str:
        _expect(params, 0)
        return self._ok(abb.GET_EXTERNAL_AXES, " ".join([_NO_EXTERNAL_AXIS] * 6))

    def _set_tool(self, params: tuple[float, ...]) -> str:
        _expect(params, 7)
        self._arm.set_tool(params[:3], params[3:])
        logger.info("tool set to %s", params)
        return self._ok(abb.SET_TOOL)

    def _set_work_object(self, params: tuple[float, ...]) -> str:
        _expect(params, 7)
        norm = float(np.linalg.norm(params[3:]))
        if abs(norm - 1.0) > self._arm.config.quat_norm_tolerance:
            raise ArmRefused(f"bad quaternion: norm {norm:.4f} is not 1")
        frame = pose_matrix(params[:3], params[3:])
        self._work_object = None if np.allclose(frame, np.eye(4), atol=1e-12) else frame
        logger.info("work object set to %s", params)
        return self._ok(abb.SET_WORK_OBJECT)

    def _set_speed(self, params: tuple[float, ...]) -> str:
        _expect(params, 4, 2)
        tcp_mm_s, ori_deg_s = self._arm.set_speed(params[0], params[1])
        logger.info("speed set to %.1f mm/s %.1f deg/s", tcp_mm_s, ori_deg_s)
        return self._ok(abb.SET_SPEED)

    def _set_zone(self, params: tuple[float, ...]) -> str:
        _expect(params, 4)
        if params[0] == 1:
            self._zone = ZoneData(fine=True, tcp_mm=0.0, ori_mm=0.0, ori_deg=0.0)
        else:
            self._zone = ZoneData(False, params[1], params[2], params[3])
        logger.info("zone set to %s", self._zone)
        return self._ok(abb.SET_ZONE)

    def _get_info(self, params: tuple[float, ...]) -> str:
        _expect(params, 0)
        fields = (self._info.serial, self._info.software, self._info.robot_type)
        return self._ok(abb.GET_INFO, abb.INFO_SEPARATOR.join(fields))

    def _close(self, params: tuple[float, ...]) -> str:
        _expect(params, 0)
        raise _CloseConnection


class _ParamCountError(Exception):
    """A request with the wrong number of parameters (SERVER_BAD_MSG in SERVER.mod)."""


def _expect(params: tuple[float, ...], *counts: int) -> None:
    if len(params) not in counts:
        wanted = " or ".join(str(c) for c in counts)
        raise _ParamCountError(f"expects {wanted} parameters, got {len(params)}")


class AbbLoggerServer(_OneClientServer):
    """open_abb LOGGER.mod for one `EmulatedArm`: streams poses and joints to one client at a time.

    It plays the `schedule` of one LOGGER.mod version (logger_versions). Without one, the split
    version (1-ABBController's) with loggerWaitTime `period_s` / 2: every `period_s` a cartesian
    message and, half a period later, a joints message. Cartesian poses are those of the arm's
    tool in the work object of `main_server` (LOGGER.mod reads SERVER.mod's currentWobj); without
    one, in the base frame. Numbers carry LOGGER.mod's decimals. Port 0 picks a free port.
    """

    _NAME = "abb logger"
    _CLIENT = "logger client"

    def __init__(
        self,
        arm: EmulatedArm,
        host: str = "127.0.0.1",
        port: int = abb.LOGGER_PORT,
        period_s: float = 0.01,
        main_server: AbbServer | None = None,
        schedule: LoggerSchedule | None = None,
    ) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        super().__init__(host, port)
        self._arm = arm
        self._schedule = schedule or LoggerSchedule(LoggerVersion.SPLIT, period_s / 2.0)
        self._main_server = main_server
        self._started_at = 0.0
        self._date = ""
        self._time = ""

    @property
    def schedule(self) -> LoggerSchedule:
        """The LOGGER.mod loop it plays."""
        return self._schedule

    def _on_start(self) -> None:
        """The timer and date/time of the messages start now."""
        self._started_at = time.monotonic()
        self._date, self._time = time.strftime("%Y-%m-%d"), time.strftime("%H:%M:%S")

    def _message(self, kind: int) -> str:
        """The logger message of `kind` (cartesian or joints) for the arm at this instant."""
        if kind == abb.LOGGER_CARTESIAN:
            work_object = None if self._main_server is None else self._main_server.work_object
            xyz, quat = _tool_pose(self._arm, work_object)
            values = (*xyz, *quat)
        else:
            values = tuple(self._arm.joints())
        timer_s = time.monotonic() - self._started_at
        return abb.format_logger_message(
            abb.LoggerMessage(
                kind, self._date, self._time, timer_s, tuple(float(v) for v in values)
            )
        )

    def _serve(self, connection: socket.socket, selector: selectors.BaseSelector) -> None:
        """Send messages on a fixed schedule until the client leaves or the server stops.

        The client never sends; readability means it closed (or sent bytes, which are ignored).
        A schedule that fell behind restarts from now instead of sending a burst.
        """
        steps = self._schedule.steps()
        cycle_s = self._schedule.cycle_s
        step = 0
        next_send = time.monotonic()
        while True:
            wait_s = max(0.0, next_send - time.monotonic())
            ready = [key.fileobj for key, _ in selector.select(wait_s)]
            if self._wake_reader in ready:
                return
            if connection in ready:
                try:
                    if not connection.recv(_RECV_BYTES):
                        return
                except OSError as error:
                    logger.warning("logger client lost: %s", error)
                    return
            now = time.monotonic()
            if now < next_send:
                continue
            kind, wait_s = steps[step]
            try:
                connection.sendall(self._message(kind).encode("ascii"))
            except OSError as error:
                logger.warning("logger message not delivered: %s", error)
                return
            step = (step + 1) % len(steps)
            next_send += wait_s
            if next_send < now - cycle_s:
                next_send = now
