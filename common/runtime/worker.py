"""Blocking work off the service's loop, its results back on the loop.

A service's state belongs to its one loop (`ServiceRuntime.run`): handlers and ticks run there and
need no locks. A job that blocks (a MoveL that returns when the arm stops, a camera capture) runs
on a `Worker`'s thread, one at a time and in order; its result — or the exception it raised — is
posted back to the loop, where `done` sees it. The thread never dies of a job's exception, and
the queue is bounded: a flood is refused at `submit`, not kept for later.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

T = TypeVar("T")
log = logging.getLogger("bellabot.worker")


class Loop(Protocol):
    """Where results go: the runtime's loop (ServiceRuntime.post), or a test's."""

    def post(self, handler: Callable[..., Any], *args: Any) -> None: ...


class Worker:
    """One thread running submitted jobs in order; each outcome is posted to the loop."""

    def __init__(self, loop: Loop, name: str, limit: int = 8) -> None:
        self.loop = loop
        self.name = name
        self._jobs: queue.Queue[tuple[Callable[[], Any], Callable[[Any], None]] | None] = (
            queue.Queue(maxsize=limit)
        )
        self._pending = 0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: Callable[[], T], done: Callable[[T | Exception], None]) -> bool:
        """Queue a job; False (and nothing queued) if `limit` jobs are already waiting."""
        with self._lock:
            try:
                self._jobs.put_nowait((job, done))
            except queue.Full:
                return False
            self._pending += 1
        return True

    @property
    def busy(self) -> bool:
        """A job is queued or running (its outcome not yet handed to the loop)."""
        with self._lock:
            return self._pending > 0

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            job, done = item
            try:
                outcome: Any = job()
            except Exception as exc:
                outcome = exc
            with self._lock:
                self._pending -= 1
            self.loop.post(done, outcome)

    def close(self, timeout_s: float) -> None:
        """Let the queued jobs finish (within timeout_s), then end the thread."""
        try:
            self._jobs.put(None, timeout=timeout_s)
        except queue.Full:
            log.warning("%s: its queue stayed full for %.0f s", self.name, timeout_s)
            return
        self._thread.join(timeout=timeout_s)
        if self._thread.is_alive():
            log.warning("%s: a job was still running after %.0f s", self.name, timeout_s)
