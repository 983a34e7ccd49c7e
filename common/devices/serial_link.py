"""What both serial-board drivers share: non-blocking reads that wait in select, and the error a
board's NAK becomes."""

from __future__ import annotations

import select
from enum import IntEnum

import serial

READ_CHUNK_BYTES = 4096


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
