"""Serve one emulated device's byte stream over a pty and/or a loopback TCP port.

The host side opens the link exactly as it would open the real board through pyserial: the pty
via a stable symlink path (``pty_path``), the TCP port as ``socket://127.0.0.1:<tcp_port>``
(raw bytes, like ser2net). The emulator never blocks on a slow or absent host: a chunk that
cannot be written whole is dropped and counted, so packets on the wire stay intact.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import shutil
import socket
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

from bellabot.common.devices.threads import device_thread, joined

log = logging.getLogger("bellabot.sim")

READ_CHUNK_BYTES = 4096
# Bound on how long unplug() and close() wait for the I/O thread to act.
IO_THREAD_TIMEOUT_S = 2.0


def _ignore_bytes(data: bytes) -> None:
    """Receiver in place until start() installs the device's handler."""


@dataclass(eq=False)
class _Endpoint:
    """One connected end: non-blocking writes, the unwritten tail of a chunk kept for later."""

    name: str
    fd: int
    write: Callable[[bytes], int]
    read: Callable[[], bytes]
    close: Callable[[], None]
    pending: bytearray = field(default_factory=bytearray)
    broken: bool = False

    def write_some(self, data: bytes | bytearray) -> int:
        """Write what fits now; a hard error marks the end broken (the I/O thread closes it)."""
        try:
            return self.write(data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            log.info("link end %s failed on write: %s", self.name, exc)
            self.broken = True
            return len(data)

    def flush_pending(self) -> None:
        """Try to finish the pending tail (the I/O thread, once the end is writable)."""
        if self.pending and not self.broken:
            del self.pending[: self.write_some(self.pending)]


class ByteLinkServer:
    """Byte pipe between one emulated device and the host, with unplug fault injection."""

    def __init__(
        self,
        *,
        pty: bool = True,
        tcp: bool = False,
        tcp_port: int = 0,
        tcp_host: str = "127.0.0.1",
        name: str = "sim-link",
    ) -> None:
        """`name`: its I/O thread's (in the operating system too)."""
        if not (pty or tcp):
            raise ValueError("enable at least one of pty and tcp")
        self._use_pty = pty
        self._thread_name = name
        self._use_tcp = tcp
        self._requested_tcp_port = tcp_port
        self._tcp_host = tcp_host
        self._lock = threading.Lock()
        self._on_bytes: Callable[[bytes], None] = _ignore_bytes
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = -1, -1
        self._link_dir: str | None = None
        self._pty_link_path: str | None = None
        self._pty: _Endpoint | None = None
        self._client: _Endpoint | None = None
        self._listener: socket.socket | None = None
        self._closing = False
        self._plugged = True
        self._unplug_request: float | None = None
        self._unplugged = threading.Event()
        self._replug_at: float | None = None
        self._dropped_chunks = 0
        self._bytes_received = 0

    @property
    def pty_path(self) -> str | None:
        """Stable path (a symlink to the current pty slave) to open as the device; None if off."""
        return self._pty_link_path

    @property
    def tcp_port(self) -> int | None:
        return self._listener.getsockname()[1] if self._listener else None

    @property
    def url(self) -> str:
        """What to hand to serial.serial_for_url: the pty path if enabled, else socket://."""
        return self.pty_path or f"socket://127.0.0.1:{self.tcp_port}"

    @property
    def dropped_chunks(self) -> int:
        """send() chunks not delivered to an end (host not reading, unplugged, no client)."""
        with self._lock:
            return self._dropped_chunks

    @property
    def bytes_received(self) -> int:
        with self._lock:
            return self._bytes_received

    def start(self, on_bytes: Callable[[bytes], None]) -> None:
        """Open the pty/TCP ends and start the I/O thread that feeds ``on_bytes``."""
        if self._thread is not None:
            raise RuntimeError("link already started")
        self._on_bytes = on_bytes
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        if self._use_pty:
            self._link_dir = tempfile.mkdtemp(prefix="bellabot-link-")
            self._pty_link_path = os.path.join(self._link_dir, "tty")
            self._open_pty(self._pty_link_path)
        if self._use_tcp:
            self._listener = socket.create_server((self._tcp_host, self._requested_tcp_port))
            self._listener.setblocking(False)
        self._thread = device_thread(self._run, self._thread_name)
        self._thread.start()
        log.info("link up: pty=%s tcp_port=%s", self.pty_path, self.tcp_port)

    def send(self, data: bytes) -> None:
        """Queue one whole chunk (a packet) to every connected end without ever blocking."""
        wake = False
        with self._lock:
            ends = [end for end in (self._pty, self._client) if end and not end.broken]
            if not ends:
                self._dropped_chunks += 1
                return
            for end in ends:
                if end.pending:
                    # Its host is not reading: the I/O thread finishes the cut chunk once the
                    # end drains; a write here would only fail, once per chunk.
                    self._dropped_chunks += 1
                    continue
                written = end.write_some(data)
                if written < len(data):
                    end.pending += data[written:]
                wake = wake or bool(end.pending) or end.broken
        if wake:
            self._wake()

    def unplug(self, duration_s: float) -> None:
        """Cut the link now (pty closed, TCP client dropped) and restore it after duration_s."""
        with self._lock:
            self._unplug_request = duration_s
            self._unplugged.clear()
        self._wake()
        if not self._unplugged.wait(IO_THREAD_TIMEOUT_S):
            raise TimeoutError("link I/O thread did not unplug in time")

    def close(self) -> None:
        """Stop the I/O thread, close every end, remove the pty symlink."""
        with self._lock:
            self._closing = True
        if self._thread is not None:
            self._wake()
            if not joined(self._thread, IO_THREAD_TIMEOUT_S, log, "link I/O thread"):
                return
            self._thread = None
        self._close_ends()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r, self._wake_w = -1, -1
        if self._link_dir is not None:
            shutil.rmtree(self._link_dir, ignore_errors=True)
            self._link_dir = None
            self._pty_link_path = None

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._wake_w, b"\x01")

    def _open_pty(self, link_path: str) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        staging = link_path + ".new"
        os.symlink(os.ttyname(slave), staging)
        os.replace(staging, link_path)

        def close_pty() -> None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(link_path)
            os.close(master)
            os.close(slave)

        # The slave stays open here so the master never sees EIO while no host has it open.
        self._pty = _Endpoint(
            "pty",
            master,
            write=lambda data: os.write(master, data),
            read=lambda: os.read(master, READ_CHUNK_BYTES),
            close=close_pty,
        )

    def _adopt_client(self, conn: socket.socket, peer: object) -> None:
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._client is not None:
            log.info("new TCP client %s replaces the previous one", peer)
            self._client.close()
        self._client = _Endpoint(
            f"tcp {peer}",
            conn.fileno(),
            write=conn.send,
            read=lambda: conn.recv(READ_CHUNK_BYTES),
            close=conn.close,
        )

    def _close_ends(self) -> None:
        with self._lock:
            for end in (self._pty, self._client):
                if end is not None:
                    end.close()
            self._pty = None
            self._client = None

    def _drop_end(self, end: _Endpoint) -> None:
        """A TCP client hung up, or (never expected, we hold the slave) the pty master failed."""
        with self._lock:
            end.close()
            if end is self._client:
                log.info("%s gone", end.name)
                self._client = None
            elif end is self._pty:
                log.error("pty master failed; the link stays down until unplug() or close()")
                self._pty = None

    def _update_plug_state(self) -> float | None:
        """Apply unplug requests and due replugs; return the select timeout."""
        with self._lock:
            if self._unplug_request is not None:
                duration_s = self._unplug_request
                self._unplug_request = None
                for end in (self._pty, self._client):
                    if end is not None:
                        end.close()
                self._pty = None
                self._client = None
                self._plugged = False
                self._replug_at = time.monotonic() + duration_s
                log.info("link unplugged for %.3f s", duration_s)
                self._unplugged.set()
            if self._replug_at is not None:
                remaining = self._replug_at - time.monotonic()
                if remaining > 0:
                    return remaining
                self._replug_at = None
                if self._pty_link_path is not None:
                    self._open_pty(self._pty_link_path)
                self._plugged = True
                log.info("link plugged back in: pty=%s", self.pty_path)
            if self._client is not None and self._client.broken:
                self._client.close()
                self._client = None
            return None

    def _run(self) -> None:
        while True:
            timeout = self._update_plug_state()
            with self._lock:
                if self._closing:
                    return
                ends = [end for end in (self._pty, self._client) if end is not None]
                readers: list[int] = [self._wake_r] + [end.fd for end in ends]
                if self._listener is not None and self._plugged:
                    readers.append(self._listener.fileno())
                writers = [end.fd for end in ends if end.pending]
            readable, writable, _ = select.select(readers, writers, [], timeout)
            if self._wake_r in readable:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._wake_r, READ_CHUNK_BYTES)
            for end in ends:
                if end.fd in writable:
                    with self._lock:
                        end.flush_pending()
                if end.fd in readable:
                    self._read_from(end)
            if self._listener is not None and self._listener.fileno() in readable:
                self._accept(self._listener)

    def _read_from(self, end: _Endpoint) -> None:
        try:
            data = end.read()
        except BlockingIOError:
            return
        except OSError as exc:
            data = b""
            log.info("link end %s failed on read: %s", end.name, exc)
        if not data:
            self._drop_end(end)
            return
        with self._lock:
            self._bytes_received += len(data)
        try:
            self._on_bytes(data)
        except Exception:
            log.exception("device handler failed on %d bytes", len(data))

    def _accept(self, listener: socket.socket) -> None:
        try:
            conn, peer = listener.accept()
        except BlockingIOError:
            return
        with self._lock:
            self._adopt_client(conn, peer)
        log.info("TCP client %s connected", peer)
