"""Running a host's share of the rig as child processes: restart on crash (with backoff), stop
cleanly on Ctrl-C (the services, then the emulator, then the router: SIGTERM each, then SIGKILL
whatever has not exited in time), and keep each child's output in a log that rotates by size
(`<name>.log`, `<name>.log.1`, …). Starting, logging and stopping a child is `processes`'."""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from bellabot.common.runtime.service import SUPERVISOR_ENV
from bellabot.services.launch import processes
from bellabot.services.launch.processes import ChildLog, ChildProcess

log = logging.getLogger("bellabot.supervisor")

# Children learn their supervisor's pid from SUPERVISOR_ENV and stop if it dies (they would
# otherwise outlive a killed `bellabot up` or `bellabot demo`).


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
        return processes.bellabot_argv(*self.args)


@dataclass
class Child:
    spec: ChildSpec
    log: ChildLog
    running: ChildProcess | None = None
    restarts: int = 0
    next_start: float = 0.0
    started_at: float = 0.0
    exits: list[int] = field(default_factory=list)

    @property
    def log_file(self) -> Path:
        return self.log.path


class Supervisor:
    """Starts children, restarts any that die (1 s, 2 s, 4 s … up to max_backoff_s; the backoff
    resets after a child has run for stable_s), and stops them all in waves (see stop). A pump
    thread per child copies its output (stdout and stderr) into its rotating log."""

    def __init__(
        self,
        specs: list[ChildSpec],
        log_dir: Path,
        max_backoff_s: float = 30.0,
        stable_s: float = 30.0,
        stop_timeout_s: float = 10.0,
        max_log_bytes: int = processes.MAX_LOG_BYTES,
        log_backups: int = processes.LOG_BACKUPS,
    ) -> None:
        self.children = [
            Child(
                spec,
                ChildLog(spec.name, log_dir / f"{spec.name}.log", max_log_bytes, log_backups, log),
            )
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
        child.running = processes.start(
            child.spec.argv(), child.log, env={SUPERVISOR_ENV: str(os.getpid())}
        )
        child.started_at = time.monotonic()
        log.info("started %s (pid %d), log %s", child.spec.name, child.running.pid, child.log_file)

    def _watch(self) -> None:
        while not self.stopping.wait(0.2):
            now = time.monotonic()
            with self._lock:
                for child in self.children:
                    self._check(child, now)

    def _check(self, child: Child, now: float) -> None:
        if child.running is None:
            if now >= child.next_start and not self.stopping.is_set():
                self._spawn(child)
            return
        code = child.running.poll()
        if code is None:
            if now - child.started_at > self.stable_s:
                child.restarts = 0
            return
        child.exits.append(code)
        backoff = min(self.max_backoff_s, 2.0**child.restarts)
        child.restarts += 1
        child.running = None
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
            running = [(c.spec.name, c.running) for c in self.children if c.running is not None]
            foundations = {"router", "sim"}
            waves = [
                [process for name, process in running if name not in foundations],
                [process for name, process in running if name == "sim"],
                [process for name, process in running if name == "router"],
            ]
            processes.stop_in_waves(waves, self.stop_timeout_s, log)
            for child in self.children:
                child.log.finish(self.stop_timeout_s)
