"""Emulated head camera: serves frames as multipart MJPEG over HTTP for cv2.VideoCapture.

One producer thread calls the frame source at the frame rate and encodes each frame once; every
connected client gets the newest frame. A source whose scene has not changed returns the very
array it returned last time: the server then sends its JPEG again as the next frame, without
encoding it again (a still scene costs nothing, and clients still get frames at the rate).

JPEGs use 4:4:4 chroma: with the default 4:2:0 subsampling, colour edges shift and the ball
detector drifts by up to 0.9 px; with 4:4:4 at quality 95 it stays within 0.3 px, as on raw
frames.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import numpy as np

from bellabot.common.devices.threads import device_thread

STREAM_PATH = "/stream.mjpg"
BOUNDARY = "bellabotframe"
CLIENT_WRITE_TIMEOUT_S = 5.0  # a client that stops reading for this long is dropped

logger = logging.getLogger("bellabot.sim.camera")


class _StreamHttpServer(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, address: tuple[str, int], owner: MjpegServer) -> None:
        self.owner = owner
        super().__init__(address, _StreamHandler)


class _StreamHandler(BaseHTTPRequestHandler):
    server: _StreamHttpServer
    timeout = CLIENT_WRITE_TIMEOUT_S

    def do_GET(self) -> None:
        if self.path.split("?", 1)[0] != STREAM_PATH:
            self.send_error(404, f"the stream is at {STREAM_PATH}")
            return
        self.server.owner._stream_to(self)

    def log_message(self, format: str, *args: Any) -> None:
        logger.debug("http %s: " + format, self.client_address[0], *args)


class MjpegServer:
    """HTTP MJPEG stream of frame_source() at http://host:port/stream.mjpg; port 0 picks one.
    frame_source returns the same array object again for an unchanged frame (so it must not
    modify a frame it has returned)."""

    def __init__(
        self,
        frame_source: Callable[[], np.ndarray],
        host: str = "127.0.0.1",
        port: int = 0,
        fps: float = 30.0,
        jpeg_quality: int = 95,
    ) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1-100, got {jpeg_quality}")
        self._frame_source = frame_source
        self._period_s = 1.0 / fps
        self._encode_params = [
            cv2.IMWRITE_JPEG_QUALITY,
            jpeg_quality,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
        ]
        self._closing = threading.Event()
        self._newest = threading.Condition()
        self._jpeg = b""
        self._encoded_frame: np.ndarray | None = None  # the frame self._jpeg was encoded from
        self._sequence = 0
        self._clients_lock = threading.Lock()
        self._clients: dict[threading.Thread, socket.socket] = {}
        self._http = _StreamHttpServer((host, port), self)
        self._http_thread = device_thread(
            lambda: self._http.serve_forever(poll_interval=0.05), "mjpeg-http"
        )
        self._producer = device_thread(self._produce, "mjpeg-producer")
        self._http_thread.start()
        self._producer.start()
        logger.info("mjpeg stream at %s", self.url)

    @property
    def port(self) -> int:
        return int(self._http.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{self._http.server_address[0]}:{self.port}{STREAM_PATH}"

    def disconnect_clients(self) -> None:
        """Drop every open stream, as if the camera were unplugged; clients may reconnect."""
        with self._clients_lock:
            connections = list(self._clients.values())
        for connection in connections:
            try:
                connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                logger.debug("client socket already closed")

    def close(self) -> None:
        """Stop producing, drop clients, close the listening socket and join every thread."""
        self._closing.set()
        with self._newest:
            self._newest.notify_all()
        self._http.shutdown()
        self._http.server_close()
        self.disconnect_clients()
        with self._clients_lock:
            threads = list(self._clients)
        for thread in [self._producer, self._http_thread, *threads]:
            thread.join(timeout=CLIENT_WRITE_TIMEOUT_S + 1.0)
        logger.info("mjpeg stream closed")

    def __enter__(self) -> MjpegServer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _produce(self) -> None:
        """Pull, encode and publish frames on a fixed schedule; late frames are skipped."""
        due = time.monotonic()
        failing = False
        while not self._closing.is_set():
            try:
                frame = self._frame_source()
                jpeg = self._jpeg if frame is self._encoded_frame else self._encode(frame)
                self._encoded_frame = frame
            except Exception:
                if not failing:
                    logger.exception("frame source failed; retrying every frame")
                failing = True
            else:
                if failing:
                    logger.info("frame source recovered")
                failing = False
                with self._newest:
                    self._jpeg = jpeg
                    self._sequence += 1
                    self._newest.notify_all()
            due = max(due + self._period_s, time.monotonic())
            self._closing.wait(due - time.monotonic())

    def _encode(self, image: np.ndarray) -> bytes:
        ok, buffer = cv2.imencode(".jpg", image, self._encode_params)
        if not ok:
            raise ValueError(f"cannot encode a frame of shape {image.shape} as JPEG")
        return buffer.tobytes()

    def _stream_to(self, handler: _StreamHandler) -> None:
        """Send the newest frame to one client each time there is one, until either side stops."""
        with self._clients_lock:
            self._clients[threading.current_thread()] = handler.connection
        logger.info("client %s connected", handler.client_address[0])
        try:
            handler.send_response(200)
            handler.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
            handler.send_header("Cache-Control", "no-cache, no-store")
            handler.send_header("Connection", "close")
            handler.end_headers()
            sent = 0
            while True:
                with self._newest:
                    while self._sequence == sent and not self._closing.is_set():
                        self._newest.wait(timeout=1.0)
                    if self._closing.is_set():
                        return
                    sent, jpeg = self._sequence, self._jpeg
                part_header = (
                    f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                    f"Content-Length: {len(jpeg)}\r\n\r\n"
                ).encode("ascii")
                handler.wfile.write(part_header + jpeg + b"\r\n")
        except OSError as error:
            logger.info("client %s gone: %s", handler.client_address[0], error)
        finally:
            with self._clients_lock:
                self._clients.pop(threading.current_thread(), None)
