"""The worker runs blocking jobs in order off the loop and hands every outcome back to it."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

from bellabot.common.runtime.worker import Worker


class Loop:
    """A loop a test drives: posted handlers wait until the test runs them."""

    def __init__(self) -> None:
        self.inbox: queue.Queue[tuple[Callable[..., Any], tuple[Any, ...]]] = queue.Queue()
        self.thread_of_handlers: set[str] = set()

    def post(self, handler: Callable[..., Any], *args: Any) -> None:
        self.inbox.put((handler, args))

    def run_one(self) -> None:
        handler, args = self.inbox.get(timeout=5.0)
        self.thread_of_handlers.add(threading.current_thread().name)
        handler(*args)


def test_outcomes_come_back_in_order_on_the_loop_and_an_exception_is_an_outcome() -> None:
    loop, outcomes = Loop(), []
    worker = Worker(loop, "test-worker")
    jobs = [lambda: 1, lambda: 1 / 0, lambda: 3]
    for job in jobs:
        assert worker.submit(job, outcomes.append)
    for _ in jobs:
        loop.run_one()
    assert outcomes[0] == 1 and isinstance(outcomes[1], ZeroDivisionError) and outcomes[2] == 3
    assert loop.thread_of_handlers == {threading.current_thread().name}
    assert not worker.busy
    worker.close(5.0)


def test_a_full_queue_refuses_more_work() -> None:
    loop, release = Loop(), threading.Event()
    worker = Worker(loop, "test-worker", limit=2)
    assert worker.submit(lambda: release.wait(5.0), lambda _: None)
    accepted = [worker.submit(lambda: None, lambda _: None) for _ in range(5)]
    assert accepted.count(True) <= 2 and accepted[-1] is False
    assert worker.busy
    release.set()
    worker.close(5.0)
