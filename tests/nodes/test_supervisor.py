"""The supervisor of `bellabot up` and `bellabot demo`: each child's output goes to a log that
rotates by size, a child never stalls on its log, crashes are restarted, stop is SIGTERM then
SIGKILL. The children here are tiny python scripts that write a bounded amount."""

from __future__ import annotations

import logging
import os
import re
import signal
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from support import wait_until

from bellabot.common.runtime.service import SUPERVISOR_ENV
from bellabot.services.launch import processes
from bellabot.services.launch.supervisor import Supervisor

LINE_BODY = "x" * 88
# Writes `lines` numbered lines of 101 bytes, then "done", then waits to be stopped.
CHATTY = """
import sys, time
for n in range({lines}):
    sys.stdout.write(f"line {{n:06d}} {body}\\n")
sys.stdout.write("done\\n")
sys.stdout.flush()
{tail}
"""
WAIT_FOR_STOP = "time.sleep(600)"
EXIT_AT_ONCE = "sys.exit(0)"


@dataclass(frozen=True)
class Program:
    """A child that is a python snippet instead of a `bellabot` command."""

    name: str
    code: str
    args: tuple[str, ...] = ()

    def argv(self) -> list[str]:
        return [sys.executable, "-c", self.code, *self.args]


def chatty(lines: int, tail: str) -> Program:
    return Program("chatty", CHATTY.format(lines=lines, body=LINE_BODY, tail=tail))


@pytest.fixture
def supervisors() -> Iterator[list[Supervisor]]:
    """Supervisors a test starts; all stopped at the end, whatever happened."""
    started: list[Supervisor] = []
    yield started
    for supervisor in started:
        supervisor.stop()


def text_of(path: Path) -> str:
    """A log's text, or "" while it does not exist (or is mid-rotation)."""
    try:
        return path.read_text()
    except (FileNotFoundError, IsADirectoryError):
        return ""


def test_a_childs_log_rotates_by_size_and_stays_bounded(
    tmp_path: Path, supervisors: list[Supervisor]
) -> None:
    max_bytes, backups, lines = 100_000, 3, 20_000  # about 2 MB written, 20 × the limit
    supervisor = Supervisor(
        [chatty(lines, WAIT_FOR_STOP)], tmp_path, max_log_bytes=max_bytes, log_backups=backups
    )
    supervisors.append(supervisor)
    supervisor.start()
    log = tmp_path / "chatty.log"
    assert wait_until(lambda: text_of(log).endswith("done\n"), 60.0), "the child's output stalled"
    supervisor.stop()

    kept = [log.with_name(f"chatty.log.{index}") for index in range(backups, 0, -1)] + [log]
    assert sorted(tmp_path.glob("chatty.log*")) == sorted(kept)
    bound = max_bytes + processes.PUMP_READ_BYTES
    assert all(0 < path.stat().st_size <= bound for path in kept)
    assert sum(path.stat().st_size for path in kept) <= (backups + 1) * bound

    text = [path.read_text() for path in kept]
    assert all(part.endswith("\n") for part in text), "a line was split between two files"
    written = "".join(text).splitlines()
    assert written[-1] == "done"
    numbers = []
    for line in written[:-1]:
        match = re.fullmatch(rf"line (\d{{6}}) {LINE_BODY}", line)
        assert match is not None, f"damaged line {line!r}"
        numbers.append(int(match.group(1)))
    assert numbers == list(range(numbers[0], lines)), "lines lost or reordered between files"
    assert numbers[0] > 0, "the oldest output was not dropped"


def test_a_child_keeps_running_when_its_log_cannot_be_written(
    tmp_path: Path, supervisors: list[Supervisor], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="bellabot.supervisor")
    log = tmp_path / "chatty.log"
    log.mkdir(parents=True)  # opening the log fails, as on a full or broken disk
    lines = 10_000  # about 1 MB, far more than a pipe holds: a stalled child would never exit
    supervisor = Supervisor([chatty(lines, EXIT_AT_ONCE)], tmp_path)
    supervisors.append(supervisor)
    supervisor.start()
    child = supervisor.children[0]
    assert wait_until(lambda: len(child.exits) >= 1, 60.0), "the child stalled on its log"
    assert child.exits[0] == 0
    assert child.log.write_failures > 0
    everything = lines * 101 + len("done\n")  # every byte the child wrote was lost, and counted
    assert wait_until(lambda: child.log.bytes_lost == everything, 10.0), child.log.bytes_lost
    assert any("chatty" in r.message and str(log) in r.message for r in caplog.records)

    log.rmdir()  # the disk recovers; the restarted child's output is written again
    assert wait_until(lambda: text_of(log).endswith("done\n"), 60.0)
    assert wait_until(lambda: any("written again" in r.message for r in caplog.records), 10.0)
    recovered = next(r.message for r in caplog.records if "written again" in r.message)
    assert f"{everything} bytes" in recovered, recovered


def test_a_crashed_child_is_restarted_and_its_log_continues(
    tmp_path: Path, supervisors: list[Supervisor]
) -> None:
    crashing = Program("crashing", "import os, sys; print('run', os.getpid()); sys.exit(3)")
    supervisor = Supervisor([crashing], tmp_path, max_backoff_s=1.0)
    supervisors.append(supervisor)
    supervisor.start()
    child = supervisor.children[0]
    assert wait_until(lambda: len(child.exits) >= 2, 30.0), child.exits
    assert child.exits[:2] == [3, 3]
    log = tmp_path / "crashing.log"
    assert wait_until(lambda: text_of(log).count("run ") >= 2, 10.0), text_of(log)


def test_stop_kills_a_child_that_ignores_sigterm_and_children_know_their_supervisor(
    tmp_path: Path, supervisors: list[Supervisor]
) -> None:
    stubborn = Program(
        "stubborn",
        "import os, signal, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        f"print('supervisor', os.environ[{SUPERVISOR_ENV!r}], flush=True)\n"
        "time.sleep(600)\n",
    )
    supervisor = Supervisor([stubborn], tmp_path, stop_timeout_s=1.0)
    supervisors.append(supervisor)
    supervisor.start()
    log = tmp_path / "stubborn.log"
    assert wait_until(lambda: f"supervisor {os.getpid()}\n" in text_of(log), 30.0), text_of(log)
    running = supervisor.children[0].running
    assert running is not None
    supervisor.stop()
    assert running.returncode == -signal.SIGKILL


def test_stop_stops_the_services_then_the_sim_then_the_router(
    tmp_path: Path, supervisors: list[Supervisor]
) -> None:
    record = tmp_path / "stops"
    noting = (  # notes when SIGTERM comes and, 0.2 s later, when it leaves
        "import signal, sys, time\n"
        "record, name = sys.argv[1:]\n"
        "def note(event):\n"
        "    with open(record, 'a') as notes:\n"
        "        notes.write(f'{name} {event}\\n')\n"
        "def leave(*_):\n"
        "    note('term')\n"
        "    time.sleep(0.2)\n"
        "    note('exit')\n"
        "    sys.exit(0)\n"
        "signal.signal(signal.SIGTERM, leave)\n"
        "print('ready', flush=True)\n"
        "time.sleep(600)\n"
    )
    names = ("router", "sim", "whiskers", "map")  # the order host_specs starts them in
    supervisor = Supervisor(
        [Program(name, noting, (str(record), name)) for name in names], tmp_path
    )
    supervisors.append(supervisor)
    supervisor.start()
    logs = [tmp_path / f"{name}.log" for name in names]
    assert wait_until(lambda: all(text_of(log) == "ready\n" for log in logs), 30.0)
    supervisor.stop()

    events = record.read_text().splitlines()
    assert sorted(events[:2]) == ["map term", "whiskers term"], events  # told at once
    assert sorted(events[2:4]) == ["map exit", "whiskers exit"], events
    assert events[4:] == ["sim term", "sim exit", "router term", "router exit"], events
