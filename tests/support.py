"""Test support: waiting on conditions, free ports, and `bellabot` child processes that are
always stopped by pid."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from bellabot.common.wire.codec import encode
from bellabot.common.wire.commands import tool_stamper
from bellabot.common.wire.messages import Command

# Tests send commands from plain sessions, stamped as any sender's are (common.commands).
TEST_STAMPER = tool_stamper("test")


def command_payload(command: Command) -> bytes:
    """A command's payload, freshly stamped (a receiver refuses unstamped or stale ones)."""
    return encode(TEST_STAMPER.stamp(command))


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_until(
    predicate: Callable[[], bool], timeout_s: float = 5.0, interval_s: float = 0.005
) -> bool:
    """Poll predicate until it holds or timeout_s passes; True if it held."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


class BellabotProcess:
    """A `bellabot ...` child whose stdout lines are collected on a thread."""

    def __init__(self, *args: str) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "bellabot.services", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr_lines: list[str] = []
        threading.Thread(
            target=self._pump, args=(self.process.stdout, self.lines.put), daemon=True
        ).start()
        threading.Thread(
            target=self._pump, args=(self.process.stderr, self.stderr_lines.append), daemon=True
        ).start()

    @staticmethod
    def _pump(stream, sink) -> None:
        for line in stream:
            sink(line.rstrip("\n"))

    def read_until(self, prefix: str, timeout_s: float = 20.0) -> list[str]:
        """All stdout lines up to and including the first that starts with prefix."""
        seen: list[str] = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            seen.append(line)
            if line.startswith(prefix):
                return seen
        raise AssertionError(
            f"no {prefix!r} line in {timeout_s}s; stdout {seen}; stderr {self.stderr_lines[-20:]}"
        )

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=timeout_s)
        return self.process.returncode


@contextmanager
def bellabot_process(*args: str) -> Iterator[BellabotProcess]:
    child = BellabotProcess(*args)
    try:
        yield child
    finally:
        child.stop()


def ok_trials(records: Path) -> int:
    """Successful trials in an orchestrator's records file, which may be mid-append."""
    if not records.exists():
        return 0
    complete = records.read_text().split("\n")[:-1]
    return sum(json.loads(line)["ok"] for line in complete)
