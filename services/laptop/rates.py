"""`bellabot hz` statistics per key: rate, jitter and interval range over a sliding window of
arrival times, plus sequence gaps (over the whole run) for payloads that carry `seq`."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from bellabot.common.runtime.service import SequenceTracker


@dataclass(frozen=True)
class RateStats:
    key: str
    messages: int
    in_window: int
    rate_hz: float | None
    jitter_ms: float | None
    min_interval_ms: float | None
    max_interval_ms: float | None
    seq_gaps: int
    undecodable: int

    def line(self) -> str:
        def ms(value: float | None) -> str:
            return "-" if value is None else f"{value:.2f} ms"

        rate = "-" if self.rate_hz is None else f"{self.rate_hz:.1f} Hz"
        return (
            f"{self.key}  rate {rate}  jitter {ms(self.jitter_ms)}  "
            f"min {ms(self.min_interval_ms)}  max {ms(self.max_interval_ms)}  "
            f"window {self.in_window}  total {self.messages}  gaps {self.seq_gaps}  "
            f"undecodable {self.undecodable}"
        )


class KeyRate:
    """Arrival times (s, monotonic) of one key within the last `window_s`."""

    def __init__(self, key: str, window_s: float) -> None:
        if window_s <= 0:
            raise ValueError("window must be positive")
        self.key = key
        self.window_s = window_s
        self.arrivals: deque[float] = deque()
        self.messages = 0
        self.seq_gaps = 0
        self.undecodable = 0
        self._sequence = SequenceTracker()

    def add(self, arrival_s: float, seq: int | None = None) -> None:
        self.messages += 1
        self.arrivals.append(arrival_s)
        if seq is not None:
            self.seq_gaps += self._sequence.gap(seq)

    def add_undecodable(self, arrival_s: float) -> None:
        """A payload that arrived but could not be read: it counts for the rate, not for gaps."""
        self.undecodable += 1
        self.add(arrival_s)

    def stats(self, now_s: float) -> RateStats:
        while self.arrivals and self.arrivals[0] < now_s - self.window_s:
            self.arrivals.popleft()
        intervals = np.diff(np.array(self.arrivals)) * 1e3
        if len(intervals) == 0:
            rate = jitter = low = high = None
        else:
            mean = float(intervals.mean())
            rate = 1e3 / mean if mean > 0 else None
            jitter = float(intervals.std())
            low, high = float(intervals.min()), float(intervals.max())
        return RateStats(
            key=self.key,
            messages=self.messages,
            in_window=len(self.arrivals),
            rate_hz=rate,
            jitter_ms=jitter,
            min_interval_ms=low,
            max_interval_ms=high,
            seq_gaps=self.seq_gaps,
            undecodable=self.undecodable,
        )
