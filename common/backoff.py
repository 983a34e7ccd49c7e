"""Doubling waits between retries, shared by every link that reconnects (the zenoh session, the
sensor board's port, the ABB logger's socket), so each retries the same way."""

from __future__ import annotations


class Backoff:
    """Waits that start at `first_s` and double on each call up to `most_s`; `reset` after a
    retry that worked starts them again at `first_s`."""

    def __init__(self, first_s: float, most_s: float) -> None:
        if first_s <= 0.0 or most_s < first_s:
            raise ValueError("backoff must be positive, its most at least its first wait")
        self.first_s = first_s
        self.most_s = most_s
        self._wait_s = first_s

    def next_s(self) -> float:
        """The wait before this retry; the one after it is twice as long, up to `most_s`."""
        wait_s = self._wait_s
        self._wait_s = min(2.0 * wait_s, self.most_s)
        return wait_s

    def reset(self) -> None:
        self._wait_s = self.first_s
