"""A device's own thread: started under a name the operating system knows too (`top -H`, and the
bench's CPU per thread, read it from /proc), and ended by joining it within a bound, one line
logged when it does not stop (a thread blocked in a driver call is left behind, never waited on
for ever)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys
import threading
from collections.abc import Callable
from typing import Any

_PR_SET_NAME = 15  # prctl(2): the calling thread's name, up to 15 bytes
_LIBC = (
    ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True) if sys.platform == "linux" else None
)


def _name_this_thread(name: str) -> None:
    """Give the calling OS thread this name (its first 15 bytes); nothing where it cannot."""
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)


def device_thread(target: Callable[[], Any], name: str) -> threading.Thread:
    """A daemon thread running target, named `name` in Python and in the operating system."""

    def named() -> None:
        _name_this_thread(name)
        target()

    return threading.Thread(target=named, name=name, daemon=True)


def joined(thread: threading.Thread, timeout_s: float, log: logging.Logger, what: str) -> bool:
    """Join `thread` for at most `timeout_s`: True once it has ended; else one error line naming
    `what`, and False."""
    thread.join(timeout_s)
    if thread.is_alive():
        log.error("%s did not stop within %.1f s", what, timeout_s)
        return False
    return True
