"""The one process layer under the supervisor, the bench and the tests: a child's output reaches
its log or memory, alive means alive, stop is SIGTERM then SIGKILL by the child's own pid, and a
group stops in waves, each gone before the next is told. The children are tiny python scripts."""

from __future__ import annotations

import logging
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import wait_until

from bellabot.services.launch import processes
from bellabot.services.launch.processes import ChildLog, ChildProcess, CollectedLines

# Notes "NAME ready", and on SIGTERM "NAME term", lingers, notes "NAME exit" and exits 0.
NOTING = """
import signal, sys, time
name, record, linger = sys.argv[1], sys.argv[2], float(sys.argv[3])
def note(event):
    with open(record, "a") as notes:
        notes.write(f"{name} {event}\\n")
def on_term(*_):
    note("term")
    time.sleep(linger)
    note("exit")
    sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
note("ready")
while True:
    time.sleep(1)
"""
STUBBORN = """
import signal, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("ignoring SIGTERM", flush=True)
time.sleep(600)
"""


@pytest.fixture
def started() -> Iterator[list[ChildProcess]]:
    """Children a test starts; all stopped at the end, whatever happened."""
    children: list[ChildProcess] = []
    yield children
    processes.stop_in_waves([children], timeout_s=1.0)
    for child in children:
        child.output.finish(5.0)


def python(code: str, *args: str) -> list[str]:
    return [sys.executable, "-c", code, *args]


def lines_of(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def test_output_is_collected_line_by_line_and_the_env_reaches_the_child(
    started: list[ChildProcess],
) -> None:
    code = (
        "import os, sys, time\n"
        "print('out', os.environ['PROBE'])\n"
        "print('err one', file=sys.stderr)\n"
        "print('err two', file=sys.stderr)\n"
        "print('more out')\n"
        "time.sleep(600)\n"
    )
    output = CollectedLines()
    child = processes.start(python(code), output, env={"PROBE": "42"})
    started.append(child)
    # Unbuffered: the lines arrive while the child still runs, not when it exits.
    assert wait_until(lambda: output.stdout.qsize() == 2 and len(output.stderr) == 2, 20.0)
    assert child.alive()
    assert [output.stdout.get_nowait() for _ in range(2)] == ["out 42", "more out"]
    assert output.stderr == ["err one", "err two"]
    assert child.stop(timeout_s=5.0) == -signal.SIGTERM
    assert not child.alive()


def test_stop_waits_for_a_childs_last_words(started: list[ChildProcess]) -> None:
    code = (
        "import signal, sys, time\n"
        "def bye(*_):\n"
        "    time.sleep(0.2)\n"
        "    print('stopping cleanly', file=sys.stderr)\n"
        "    sys.exit(0)\n"
        "signal.signal(signal.SIGTERM, bye)\n"
        "print('ready', flush=True)\n"
        "time.sleep(600)\n"
    )
    output = CollectedLines()
    child = processes.start(python(code), output)
    started.append(child)
    assert output.stdout.get(timeout=20.0) == "ready"
    assert child.stop(timeout_s=5.0) == 0
    output.finish(5.0)
    assert output.stderr == ["stopping cleanly"]


def test_a_childs_stdout_and_stderr_go_to_its_log_in_order(
    tmp_path: Path, started: list[ChildProcess]
) -> None:
    code = (
        "import sys\n"
        "for n in range(3):\n"
        "    print('out', n)\n"
        "    print('err', n, file=sys.stderr)\n"
    )
    log = ChildLog("chatty", tmp_path / "logs" / "chatty.log")
    child = processes.start(python(code), log)
    started.append(child)
    assert child.process.wait(timeout=20.0) == 0
    log.finish(5.0)
    assert lines_of(tmp_path / "logs" / "chatty.log") == [
        "out 0", "err 0", "out 1", "err 1", "out 2", "err 2",
    ]  # fmt: skip


def test_a_talking_child_is_spoken_to_on_stdin_and_stdout_and_logs_its_stderr(
    tmp_path: Path, started: list[ChildProcess]
) -> None:
    code = (
        "import sys\n"
        "for line in sys.stdin:\n"
        "    print('heard', line.strip(), file=sys.stderr)\n"
        "    sys.stdout.write(line.upper())\n"
        "    sys.stdout.flush()\n"
    )
    log = ChildLog("echo", tmp_path / "echo.log")
    child = processes.start(python(code), log, talk=True)
    started.append(child)
    assert child.process.stdin is not None and child.process.stdout is not None
    child.process.stdin.write("hello\n")
    assert child.process.stdout.readline() == "HELLO\n"
    child.process.stdin.close()
    assert child.process.wait(timeout=20.0) == 0
    log.finish(5.0)
    assert lines_of(tmp_path / "echo.log") == ["heard hello"]


def test_a_child_that_ignores_sigterm_is_killed(
    started: list[ChildProcess], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="bellabot.processes")
    output = CollectedLines()
    child = processes.start(python(STUBBORN), output)
    started.append(child)
    assert output.stdout.get(timeout=20.0) == "ignoring SIGTERM"
    assert child.stop(timeout_s=0.5) == -signal.SIGKILL
    assert f"pid {child.pid} did not stop in time; killing it" in caplog.messages


def test_a_child_that_has_exited_is_not_signalled_again(started: list[ChildProcess]) -> None:
    child = processes.start(python("import sys; sys.exit(3)"), CollectedLines())
    started.append(child)
    assert wait_until(lambda: not child.alive(), 20.0)
    assert child.stop(timeout_s=1.0) == 3  # SIGTERM would have made it -15


def test_stop_signals_the_child_only_not_what_it_started(
    tmp_path: Path, started: list[ChildProcess]
) -> None:
    record = tmp_path / "notes"
    code = (
        "import subprocess, sys, time\n"
        f"grandchild = [sys.executable, '-c', {NOTING!r}, 'grandchild', sys.argv[1], '0']\n"
        "print(subprocess.Popen(grandchild).pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    output = CollectedLines()
    child = processes.start(python(code, str(record)), output)
    started.append(child)
    grandchild = int(output.stdout.get(timeout=20.0))
    try:
        assert wait_until(lambda: "grandchild ready" in lines_of(record), 20.0), lines_of(record)
        assert child.stop(timeout_s=5.0) == -signal.SIGTERM
        assert "grandchild term" not in lines_of(record)
        os.kill(grandchild, 0)  # still there: a stop is by pid, never by process group
    finally:
        os.kill(grandchild, signal.SIGKILL)


def test_a_group_stops_in_waves_each_gone_before_the_next_is_told(
    tmp_path: Path, started: list[ChildProcess]
) -> None:
    record = tmp_path / "notes"
    names = {"service-a": "0.3", "service-b": "0.1", "sim": "0.3", "router": "0"}
    children = {
        name: processes.start(python(NOTING, name, str(record), linger), CollectedLines(name))
        for name, linger in names.items()
    }
    started.extend(children.values())
    ready = {f"{name} ready" for name in names}
    assert wait_until(lambda: ready <= set(lines_of(record)), 20.0), lines_of(record)
    waves = [
        [children["service-a"], children["service-b"]],
        [children["sim"]],
        [children["router"]],
    ]
    processes.stop_in_waves(waves, timeout_s=5.0)

    events = [line for line in lines_of(record) if not line.endswith(" ready")]
    assert sorted(events[:2]) == ["service-a term", "service-b term"], events  # told at once
    assert sorted(events[2:4]) == ["service-a exit", "service-b exit"], events
    assert events[4:] == ["sim term", "sim exit", "router term", "router exit"], events
    assert all(child.returncode == 0 for child in children.values())
