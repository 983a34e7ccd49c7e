"""What the in-memory device fakes share: a call a test holds up (the arm still moving, no frame
arrived yet) until it sets the fake's `hold`."""

from __future__ import annotations

import threading

# A held call gives up after this long, so a forgotten hold cannot hang a test.
HOLD_LIMIT_S = 10.0


def wait_on_hold(hold: threading.Event | None, waiting: threading.Event) -> bool:
    """Wait until the test sets `hold` (at most HOLD_LIMIT_S), with `waiting` set meanwhile;
    False, at once, when no hold is in place."""
    if hold is None:
        return False
    waiting.set()
    try:
        hold.wait(HOLD_LIMIT_S)
    finally:
        waiting.clear()
    return True
