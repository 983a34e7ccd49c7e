"""The service runtime on a real (in-process) zenoh session: a handler that fails on every
message writes one traceback per period, not one per message, and the loop goes on."""

from __future__ import annotations

import logging
import threading
import time

import pytest
import zenoh
from support import free_port, wait_until

from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.runtime.session import Mode, ZenohSettings, session_config
from bellabot.common.wire import topics
from bellabot.common.wire.codec import decode
from bellabot.common.wire.messages import ClockMsg, ContactMsg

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


def test_an_inline_handler_runs_on_zenohs_thread_and_never_beside_the_loops() -> None:
    """`subscribe(..., inline=True)`: the contact path's hops skip the hand-off to the loop,
    and still never touch the service's state at the same time as a loop handler."""
    settings = ZenohSettings(Mode.PEER, connect=(), listen=(f"tcp/127.0.0.1:{free_port()}",))
    runtime = ServiceRuntime("tester", "runtime", settings, host="here")
    assert runtime.open()
    busy = threading.Event()
    seen: list[tuple[str, bool]] = []
    slow_started = threading.Event()

    def slow(_: int) -> None:
        busy.set()
        slow_started.set()
        time.sleep(0.2)
        busy.clear()

    def on_contact(contact: ContactMsg) -> None:
        seen.append((threading.current_thread().name, busy.is_set()))

    runtime.subscribe(topics.CONTACT, on_contact, inline=True)
    loop = threading.Thread(target=runtime.run, daemon=True, name="the-loop")
    try:
        loop.start()
        runtime.post(slow, 1)
        assert slow_started.wait(5.0)
        publisher = runtime.publisher(topics.CONTACT)
        publisher.put(
            ContactMsg(
                seq=1, whisker=1, angle_deg=0.0, onset_frame_seq=1, onset_t_ns=1,
                detected_t_ns=1, magnitude=1.0, samples_above=5,
            )
        )  # fmt: skip
        assert wait_until(lambda: seen, 5.0)
    finally:
        runtime.stop.set()
        loop.join(timeout=10.0)
        runtime.close()
    (thread, overlapped), *_ = seen
    assert thread != "the-loop"
    assert not overlapped, "the inline handler ran while a loop handler was running"


def test_the_runtime_answers_its_clock_on_its_own_key() -> None:
    """`<service>/clock` (what `bellabot doctor` compares the rig's clocks with): the service,
    its host and its wall clock as it answered, on the service's own key (the one the router
    lets its host reply on), while the loop is not even running."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    runtime = ServiceRuntime(
        "tester", "runtime", ZenohSettings(Mode.PEER, connect=(), listen=(endpoint,)), host="here"
    )
    assert runtime.open()
    try:
        asker = zenoh.open(session_config(ZenohSettings(Mode.PEER, connect=(endpoint,))))
        try:
            replies: list[tuple[zenoh.Sample, int, int]] = []

            def ask() -> bool:
                before = time.time_ns()
                found = [r.ok for r in asker.get(runtime.keys.all_clocks(), timeout=1.0) if r.ok]
                replies[:] = [(sample, before, time.time_ns()) for sample in found]
                return bool(found)

            assert wait_until(ask, 10.0)
        finally:
            asker.close()
    finally:
        runtime.close()
    [(sample, before, after)] = replies
    assert str(sample.key_expr) == runtime.keys.clock("tester")
    answer = decode(bytes(sample.payload), ClockMsg)
    assert (answer.service, answer.host) == ("tester", "here")
    assert before <= answer.t_ns <= after
