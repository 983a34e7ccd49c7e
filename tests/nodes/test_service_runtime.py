"""The service runtime on a real (in-process) zenoh session: a handler that fails on every
message writes one traceback per period, not one per message, and the loop goes on."""

from __future__ import annotations

import logging
import threading

import pytest
from support import free_port, wait_until

from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.runtime.session import Mode, ZenohSettings

FAILURES = 2000


def test_a_failing_handler_logs_one_traceback_per_period(caplog: pytest.LogCaptureFixture) -> None:
    settings = ZenohSettings(Mode.PEER, connect=(), listen=(f"tcp/127.0.0.1:{free_port()}",))
    runtime = ServiceRuntime("tester", "runtime", settings, host="here")
    assert runtime.open()
    done = threading.Event()

    def broken(n: int) -> None:
        if n == FAILURES:
            done.set()
        raise ValueError(f"bad message {n}")

    loop = threading.Thread(target=runtime.run, daemon=True)
    try:
        with caplog.at_level(logging.WARNING, logger="bellabot.tester"):
            loop.start()
            for n in range(1, FAILURES + 1):
                runtime.post(broken, n)
            assert done.wait(30.0), "the loop stopped taking work"
            assert wait_until(lambda: runtime.counters.extra.get("handler_errors") == FAILURES)
    finally:
        runtime.stop.set()
        loop.join(timeout=10.0)
        runtime.close()
    tracebacks = [record for record in caplog.records if record.exc_info]
    assert 1 <= len(tracebacks) <= 2, f"{len(tracebacks)} tracebacks for {FAILURES} failures"
