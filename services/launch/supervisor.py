"""Running a host's share of the rig as child processes: restart on crash (with backoff), stop
cleanly on Ctrl-C (SIGTERM each child, then SIGKILL whatever has not exited in time), and keep
each child's output in a log that rotates by size (`<name>.log`, `<name>.log.1`, …)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Protocol

from bellabot.common.runtime.service import SUPERVISOR_ENV

log = logging.getLogger("bellabot.supervisor")

# Children learn their supervisor's pid from SUPERVISOR_ENV and stop if it dies (they would
# otherwise outlive a killed `bellabot up` or `bellabot demo`).

# The most a log pump takes from a child's pipe at once; a log file can exceed its size limit
# by at most this much (the rest of a line, never split between two files).
PUMP_READ_BYTES = 64 * 1024


class ChildSpec(Protocol):
    """What the supervisor needs of a child: a name (its log's) and the command to run."""

    @property
    def name(self) -> str: ...

    def argv(self) -> list[str]: ...


@dataclass(frozen=True)
class ServiceSpec:
    """One child: a name and the `bellabot` arguments that start it."""

    name: str
    args: tuple[str, ...]

    def argv(self) -> list[str]:
        return [sys.executable, "-m", "bellabot.services", *self.args]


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


@dataclass
class Child:
    spec: ChildSpec
    log: RotatingLog
    process: subprocess.Popen | None = None
    restarts: int = 0
    next_start: float = 0.0
    started_at: float = 0.0
    exits: list[int] = field(default_factory=list)
    pumps: list[threading.Thread] = field(default_factory=list)
    # Writes of this child's output that the disk refused, and the bytes lost with them.
    log_write_failures: int = 0
    log_bytes_lost: int = 0
    log_failing: bool = False

    @property
    def log_file(self) -> Path:
        return self.log.path


class Supervisor:
    """Starts children, restarts any that die (1 s, 2 s, 4 s … up to max_backoff_s; the backoff
    resets after a child has run for stable_s), and stops them all in reverse order. A pump
    thread per child copies its output (stdout and stderr) into its rotating log."""

    def __init__(
        self,
        specs: list[ChildSpec],
        log_dir: Path,
        max_backoff_s: float = 30.0,
        stable_s: float = 30.0,
        stop_timeout_s: float = 10.0,
        # A child's log rolls over to <name>.log.1 when it would grow past this size.
        max_log_bytes: int = 10 * 1024 * 1024,
        # Rolled-over logs kept per child (<name>.log.1 … .N); older output is deleted, so a
        # child's logs never take more than (log_backups + 1) × max_log_bytes.
        log_backups: int = 5,
    ) -> None:
        self.children = [
            Child(spec, RotatingLog(log_dir / f"{spec.name}.log", max_log_bytes, log_backups))
            for spec in specs
        ]
        self.log_dir = log_dir
        self.max_backoff_s = max_backoff_s
        self.stable_s = stable_s
        self.stop_timeout_s = stop_timeout_s
        self.stopping = threading.Event()
        self._lock = threading.Lock()
        self._monitor = threading.Thread(target=self._watch, name="supervisor", daemon=True)

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for child in self.children:
            self._spawn(child)
        self._monitor.start()

    def _spawn(self, child: Child) -> None:
        child.process = subprocess.Popen(
            child.spec.argv(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1", SUPERVISOR_ENV: str(os.getpid())},
        )
        assert child.process.stdout is not None
        pump = threading.Thread(
            target=self._pump,
            args=(child, child.process.stdout),
            name=f"log-{child.spec.name}",
            daemon=True,
        )
        pump.start()
        child.pumps = [p for p in child.pumps if p.is_alive()] + [pump]
        child.started_at = time.monotonic()
        log.info("started %s (pid %d), log %s", child.spec.name, child.process.pid, child.log_file)

    def _pump(self, child: Child, output: IO[bytes]) -> None:
        """Copy a child's output into its log until the child closes it. A write the disk
        refuses loses that chunk but never stops the pump, so the child never stalls on a full
        pipe because its log cannot be written."""
        with output:
            while chunk := output.read1(PUMP_READ_BYTES):
                try:
                    child.log.write(chunk)
                except OSError as exc:
                    self._log_refused(child, len(chunk), exc)
                else:
                    if child.log_failing:
                        self._log_recovered(child)

    def _log_refused(self, child: Child, size: int, error: OSError) -> None:
        child.log_write_failures += 1
        child.log_bytes_lost += size
        if not child.log_failing:
            child.log_failing = True
            log.warning(
                "%s: cannot write its log %s (%s); its output is dropped until that works again",
                child.spec.name,
                child.log_file,
                error,
            )

    def _log_recovered(self, child: Child) -> None:
        child.log_failing = False
        log.warning(
            "%s: its log %s is written again; %d bytes in %d writes were lost so far",
            child.spec.name,
            child.log_file,
            child.log_bytes_lost,
            child.log_write_failures,
        )

    def _watch(self) -> None:
        while not self.stopping.wait(0.2):
            now = time.monotonic()
            with self._lock:
                for child in self.children:
                    self._check(child, now)

    def _check(self, child: Child, now: float) -> None:
        if child.process is None:
            if now >= child.next_start and not self.stopping.is_set():
                self._spawn(child)
            return
        code = child.process.poll()
        if code is None:
            if now - child.started_at > self.stable_s:
                child.restarts = 0
            return
        child.exits.append(code)
        backoff = min(self.max_backoff_s, 2.0**child.restarts)
        child.restarts += 1
        child.process = None
        child.next_start = now + backoff
        log.warning(
            "%s exited with code %d; restarting in %.0f s (see %s)",
            child.spec.name,
            code,
            backoff,
            child.log_file,
        )

    def stop(self) -> None:
        """Stop the services first (SIGTERM, all at once), then what they stand on (the emulator,
        then the router); SIGKILL whatever has not exited within stop_timeout_s. Returns once
        the children's last output is in their logs."""
        self.stopping.set()
        if self._monitor.is_alive():
            self._monitor.join(timeout=2.0)
        with self._lock:
            running = [c for c in self.children if c.process is not None]
            foundations = {"router", "sim"}
            waves = [
                [c.process for c in running if c.spec.name not in foundations],
                [c.process for c in running if c.spec.name == "sim"],
                [c.process for c in running if c.spec.name == "router"],
            ]
            for wave in waves:
                self._terminate(wave)
            for child in self.children:
                self._finish_log(child)

    def _finish_log(self, child: Child) -> None:
        deadline = time.monotonic() + self.stop_timeout_s
        for pump in child.pumps:
            pump.join(timeout=max(0.1, deadline - time.monotonic()))
            if pump.is_alive():
                log.warning("%s: its output is still open (a process it started?)", child.spec.name)
        if child.log_bytes_lost:
            log.warning(
                "%s: %d bytes of its output could not be written to %s",
                child.spec.name,
                child.log_bytes_lost,
                child.log_file,
            )
        child.log.close()

    def _terminate(self, processes: list[subprocess.Popen]) -> None:
        for process in processes:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.stop_timeout_s
        for process in processes:
            try:
                process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("pid %d did not stop in time; killing it", process.pid)
                process.kill()
                process.wait(timeout=5.0)
