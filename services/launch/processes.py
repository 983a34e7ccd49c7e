"""Child processes, one way for the supervisor (`bellabot up`, `bellabot demo`), `bellabot
bench` and the tests: start one (its argv, extra environment, and where its output goes: a log
that rotates by size, or lines kept in memory), know whether it is alive, stop it by its own pid
(SIGTERM, wait, SIGKILL), and stop a group in waves, each wave gone before the next is told.

Restart policies and which child stops in which wave are the callers' business. This module is
launch shell code beside the supervisor, not common/runtime: the services' runtime imports no
shell code, and nothing here needs zenoh."""

from __future__ import annotations

import io
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO, Protocol

log = logging.getLogger("bellabot.processes")

# The most a log pump takes from a child's pipe at once; a log file can exceed its size limit
# by at most this much (the rest of a line, never split between two files).
PUMP_READ_BYTES = 64 * 1024
# How long a stop waits for a child after SIGTERM before it sends SIGKILL.
STOP_TIMEOUT_S = 10.0
# How long a stop waits for a child after SIGKILL (the kernel ends it; this only reaps it).
KILL_WAIT_S = 5.0
# A log rolls over to <name>.log.1 when it would grow past this size.
MAX_LOG_BYTES = 10 * 1024 * 1024
# Rolled-over logs kept per child (<name>.log.1 … .N); older output is deleted, so a child's
# logs never take more than (LOG_BACKUPS + 1) × MAX_LOG_BYTES.
LOG_BACKUPS = 5


def bellabot_argv(*args: str) -> list[str]:
    """The command line of `bellabot ARGS…` run by this very interpreter (its venv, its
    version), whatever is on PATH."""
    return [sys.executable, "-m", "bellabot.services", *args]


class RotatingLog:
    """A child's output file that rolls over by size: when a write would take `<name>.log` past
    max_bytes it becomes `<name>.log.1` (and .1 becomes .2 …, the oldest beyond `backups` is
    deleted). Lines stay whole: the current line is finished in the old file first."""

    def __init__(self, path: Path, max_bytes: int, backups: int) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self.backups = backups
        self._file: IO[bytes] | None = None
        self._size = 0
        self._line_ended = True
        self._lock = threading.Lock()

    def write(self, chunk: bytes) -> None:
        """Append chunk (rolling over first if due); OSError if the disk refuses, after which
        the next write opens the file afresh."""
        with self._lock:
            try:
                if self._file is None:
                    self._open()
                if self._size and self._size + len(chunk) > self.max_bytes:
                    cut = 0 if self._line_ended else chunk.find(b"\n") + 1
                    self._append(chunk[:cut])
                    self._roll()
                    chunk = chunk[cut:]
                self._append(chunk)
            except OSError:
                self._close()
                raise

    def close(self) -> None:
        with self._lock:
            self._close()

    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("ab")
        self._size = os.fstat(self._file.fileno()).st_size
        self._line_ended = True

    def _append(self, data: bytes) -> None:
        if not data:
            return
        assert self._file is not None
        self._file.write(data)
        self._file.flush()
        self._size += len(data)
        self._line_ended = data.endswith(b"\n")

    def _roll(self) -> None:
        self._close()
        if self.backups == 0:
            self.path.unlink(missing_ok=True)
        for index in range(self.backups, 0, -1):
            newer = self.path.with_name(f"{self.path.name}.{index - 1}") if index > 1 else self.path
            if newer.exists():
                os.replace(newer, self.path.with_name(f"{self.path.name}.{index}"))
        self._open()

    def _close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError as exc:
                log.debug("closing %s failed: %s", self.path, exc)
            self._file = None


class Output(Protocol):
    """Where a child's output goes; pump threads carry it there while the child runs."""

    # True when the child's stderr is sent down its stdout pipe (one stream, in order).
    merges_stderr: bool

    def attach(self, stdout: IO[bytes] | None, stderr: IO[bytes] | None) -> None:
        """Start carrying the given pipes of a child just started (None: not this output's)."""

    def finish(self, timeout_s: float) -> None:
        """Wait (at most timeout_s) until the pipes are drained, once their child has ended."""


class Pumps:
    """The threads copying one output's pipes, those of earlier runs of its child included."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.threads: list[threading.Thread] = []

    def start(self, target: Callable[[IO[bytes]], None], stream: IO[bytes]) -> None:
        pump = threading.Thread(target=target, args=(stream,), name=f"log-{self.name}", daemon=True)
        pump.start()
        self.threads = [t for t in self.threads if t.is_alive()] + [pump]

    def join(self, timeout_s: float) -> bool:
        """True once every pump has drained its pipe; False if one is still open at the end."""
        deadline = time.monotonic() + timeout_s
        for pump in self.threads:
            pump.join(timeout=max(0.1, deadline - time.monotonic()))
        return not any(pump.is_alive() for pump in self.threads)


class ChildLog:
    """A child's output (stdout and stderr together) in its rotating log, `<name>.log`. A write
    the disk refuses loses that chunk but never stops the pump, so the child never stalls on a
    full pipe because its log cannot be written; the loss is counted and said once per outage.
    One ChildLog serves every run of a restarted child."""

    merges_stderr = True

    def __init__(
        self,
        name: str,
        path: Path,
        max_bytes: int = MAX_LOG_BYTES,
        backups: int = LOG_BACKUPS,
        logger: logging.Logger = log,
    ) -> None:
        self.name = name
        self.file = RotatingLog(path, max_bytes, backups)
        self.logger = logger
        self.pumps = Pumps(name)
        # Writes of this child's output that the disk refused, and the bytes lost with them.
        self.write_failures = 0
        self.bytes_lost = 0
        self.failing = False

    @property
    def path(self) -> Path:
        return self.file.path

    def attach(self, stdout: IO[bytes] | None, stderr: IO[bytes] | None) -> None:
        for stream in (stdout, stderr):
            if stream is not None:
                self.pumps.start(self._pump, stream)

    def _pump(self, output: IO[bytes]) -> None:
        """Copy a child's output into its log until the child closes it."""
        with output:
            while chunk := output.read1(PUMP_READ_BYTES):
                try:
                    self.file.write(chunk)
                except OSError as exc:
                    self._refused(len(chunk), exc)
                else:
                    if self.failing:
                        self._recovered()

    def _refused(self, size: int, error: OSError) -> None:
        self.write_failures += 1
        self.bytes_lost += size
        if not self.failing:
            self.failing = True
            self.logger.warning(
                "%s: cannot write its log %s (%s); its output is dropped until that works again",
                self.name,
                self.path,
                error,
            )

    def _recovered(self) -> None:
        self.failing = False
        self.logger.warning(
            "%s: its log %s is written again; %d bytes in %d writes were lost so far",
            self.name,
            self.path,
            self.bytes_lost,
            self.write_failures,
        )

    def finish(self, timeout_s: float) -> None:
        """Wait for the child's last output to be in the log, say what was lost, close it."""
        if not self.pumps.join(timeout_s):
            self.logger.warning("%s: its output is still open (a process it started?)", self.name)
        if self.bytes_lost:
            self.logger.warning(
                "%s: %d bytes of its output could not be written to %s",
                self.name,
                self.bytes_lost,
                self.path,
            )
        self.file.close()


class CollectedLines:
    """A child's output kept in memory line by line (newline stripped): stdout lines queued for
    a reader to take in order, stderr lines listed for looking through."""

    merges_stderr = False

    def __init__(self, name: str = "child") -> None:
        self.stdout: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        self.pumps = Pumps(name)

    def attach(self, stdout: IO[bytes] | None, stderr: IO[bytes] | None) -> None:
        if stdout is not None:
            self.pumps.start(lambda stream: self._pump(stream, self.stdout.put), stdout)
        if stderr is not None:
            self.pumps.start(lambda stream: self._pump(stream, self.stderr.append), stderr)

    @staticmethod
    def _pump(stream: IO[bytes], sink: Callable[[str], None]) -> None:
        with io.TextIOWrapper(stream) as lines:  # decoded as Popen(text=True) would
            for line in lines:
                sink(line.rstrip("\n"))

    def finish(self, timeout_s: float) -> None:
        self.pumps.join(timeout_s)


class ChildProcess:
    """One started child. It is only ever signalled by its own pid, and only while it has not
    been reaped (so never a later process that got the same pid)."""

    def __init__(self, process: subprocess.Popen, output: Output) -> None:
        self.process = process
        self.output = output

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def returncode(self) -> int | None:
        return self.process.returncode

    def poll(self) -> int | None:
        """Its exit code once it has exited (negative: the signal that ended it), else None."""
        return self.process.poll()

    def alive(self) -> bool:
        return self.poll() is None

    def stop(self, timeout_s: float = STOP_TIMEOUT_S, logger: logging.Logger = log) -> int:
        """SIGTERM, SIGKILL if it has not exited within timeout_s; its exit code."""
        stop_in_waves([[self]], timeout_s, logger)
        code = self.returncode
        assert code is not None
        return code


def start(
    argv: Sequence[str],
    output: Output,
    env: Mapping[str, str] | None = None,
    talk: bool = False,
) -> ChildProcess:
    """Start argv with env on top of this process's environment, its output unbuffered into
    output. With talk, its stdin and stdout are text pipes for the caller to speak to it line
    by line (child.process.stdin / .stdout) and only its stderr goes to output; otherwise its
    stdin is empty."""
    environment = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    if talk:
        process = subprocess.Popen(
            list(argv),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env=environment,
        )
        assert isinstance(process.stderr, io.TextIOWrapper)
        output.attach(None, process.stderr.buffer)
        return ChildProcess(process, output)
    process = subprocess.Popen(
        list(argv),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT if output.merges_stderr else subprocess.PIPE,
        env=environment,
    )
    output.attach(process.stdout, process.stderr)
    return ChildProcess(process, output)


def stop_in_waves(
    waves: Iterable[Iterable[ChildProcess]],
    timeout_s: float = STOP_TIMEOUT_S,
    logger: logging.Logger = log,
) -> None:
    """Stop each wave before the next is told: SIGTERM to each of its children still running,
    all at once, then SIGKILL to any that has not exited within timeout_s."""
    for wave in waves:
        children = list(wave)
        for child in children:
            if child.poll() is None:
                child.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for child in children:
            try:
                child.process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                logger.warning("pid %d did not stop in time; killing it", child.pid)
                child.process.kill()
                child.process.wait(timeout=KILL_WAIT_S)
