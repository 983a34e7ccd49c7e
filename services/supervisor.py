"""Running a host's share of the rig as child processes: restart on crash (with backoff), stop
cleanly on Ctrl-C (SIGTERM each child, then SIGKILL whatever has not exited in time)."""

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

from bellabot.common.service import SUPERVISOR_ENV

log = logging.getLogger("bellabot.supervisor")

# Children learn their supervisor's pid from SUPERVISOR_ENV and stop if it dies (they would
# otherwise outlive a killed `bellabot up` or `bellabot demo`).


@dataclass(frozen=True)
class ServiceSpec:
    """One child: a name and the `bellabot` arguments that start it."""

    name: str
    args: tuple[str, ...]

    def argv(self) -> list[str]:
        return [sys.executable, "-m", "bellabot.services", *self.args]


@dataclass
class Child:
    spec: ServiceSpec
    process: subprocess.Popen | None = None
    restarts: int = 0
    next_start: float = 0.0
    started_at: float = 0.0
    log_file: Path | None = None
    exits: list[int] = field(default_factory=list)


class Supervisor:
    """Starts children, restarts any that die (1 s, 2 s, 4 s … up to max_backoff_s; the backoff
    resets after a child has run for stable_s), and stops them all in reverse order."""

    def __init__(
        self,
        specs: list[ServiceSpec],
        log_dir: Path,
        max_backoff_s: float = 30.0,
        stable_s: float = 30.0,
        stop_timeout_s: float = 10.0,
    ) -> None:
        self.children = [Child(spec) for spec in specs]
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
        child.log_file = self.log_dir / f"{child.spec.name}.log"
        with child.log_file.open("ab") as sink:
            child.process = subprocess.Popen(
                child.spec.argv(),
                stdout=sink,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env={**os.environ, "PYTHONUNBUFFERED": "1", SUPERVISOR_ENV: str(os.getpid())},
            )
        child.started_at = time.monotonic()
        log.info("started %s (pid %d), log %s", child.spec.name, child.process.pid, child.log_file)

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
        then the router); SIGKILL whatever has not exited within stop_timeout_s."""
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
