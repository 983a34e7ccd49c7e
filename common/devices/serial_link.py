"""What both serial-board drivers share: a port opened non-blocking, reads that wait in select,
and the error a board's NAK becomes."""

from __future__ import annotations

import logging
import select
from enum import IntEnum

import serial

READ_CHUNK_BYTES = 4096
REQUEST_ATTEMPTS = 2  # a command is sent, then retried once if no reply arrives in time


def open_port(url: str, baudrate: int, write_timeout_s: float) -> serial.SerialBase:
    """The port at a pyserial URL, opened with timeout=0 (reads never block, see
    read_available) and the input it had before dropped; raises SerialException or OSError."""
    port = serial.serial_for_url(url, baudrate=baudrate, timeout=0, write_timeout=write_timeout_s)
    port.reset_input_buffer()
    return port


def close_port(port: serial.SerialBase | None, url: str, log: logging.Logger) -> None:
    """Close the port, if any; a port that fails to close is gone already (logged only)."""
    if port is not None:
        try:
            port.close()
        except (serial.SerialException, OSError) as exc:
            log.debug("closing %s: %s", url, exc)


def read_available(port: serial.SerialBase, timeout_s: float) -> bytes:
    """Wait up to timeout_s for input, then return everything already received (maybe b"").

    The port is opened with timeout=0, so the read never blocks; waiting happens in select on
    the port's descriptor, which works for device files, ptys and socket:// alike.
    """
    ready, _, _ = select.select([port.fileno()], [], [], timeout_s)
    return port.read(READ_CHUNK_BYTES) if ready else b""


class BoardRefusedError(RuntimeError):
    """A board refused a command (NAK); ``code`` says why, named by the board's reason enum."""

    def __init__(self, board: str, command: IntEnum, code: int, reasons: type[IntEnum]) -> None:
        try:
            reason = reasons(code).name
        except ValueError:
            reason = f"code {code}"
        super().__init__(f"{board} refused {command.name}: {reason}")
        self.command = command
        self.code = code
