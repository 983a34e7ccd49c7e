"""What every rig benchmark needs: its own router (on zenoh_session.free_port()), real service
processes (stopped by pid, whatever happens), waits on conditions, and percentiles."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

STOP_TIMEOUT_S = 10.0


class BenchError(RuntimeError):
    """A benchmark could not be measured (a process did not come up, an event never arrived)."""


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise BenchError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.001)


def percentiles(values: Sequence[float]) -> dict[str, float | int]:
    """p50, p99 (and mean, max) of a sample, rounded for reading; n is its size."""
    if not values:
        return {"p50": float("nan"), "p99": float("nan"), "mean": float("nan"), "n": 0}
    data = np.asarray(values, dtype=float)
    return {
        "p50": round(float(np.percentile(data, 50)), 4),
        "p99": round(float(np.percentile(data, 99)), 4),
        "mean": round(float(data.mean()), 4),
        "max": round(float(data.max()), 4),
        "n": len(values),
    }


class Processes:
    """Child processes of one benchmark; close() ends each by its pid."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.children: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: Sequence[str]) -> subprocess.Popen:
        log = (self.log_dir / f"{name}.log").open("w")
        child = subprocess.Popen([sys.executable, *argv], stdout=log, stderr=subprocess.STDOUT)
        log.close()
        self.children[name] = child
        return child

    def start_piped(self, name: str, argv: Sequence[str]) -> subprocess.Popen:
        """A child spoken to line by line on stdin/stdout (its stderr goes to its log)."""
        log = (self.log_dir / f"{name}.log").open("w")
        child = subprocess.Popen(
            [sys.executable, *argv],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            bufsize=1,
        )
        log.close()
        self.children[name] = child
        return child

    def bellabot(self, name: str, *args: str) -> subprocess.Popen:
        return self.start(name, ["-m", "bellabot.services", *args])

    def service(self, service: str, config: dict, endpoint: str) -> subprocess.Popen:
        """`bellabot run SERVICE` with a JSON config file written for it."""
        path = self.log_dir / f"{service}.json"
        path.write_text(json.dumps(config))
        return self.bellabot(service, "run", service, "--config", str(path), "--connect", endpoint)

    def router(self, endpoint: str, rig: str) -> subprocess.Popen:
        return self.bellabot("router", "router", "--listen", endpoint, "--rig", rig)

    def check_alive(self) -> None:
        for name, child in self.children.items():
            if child.poll() is not None:
                raise BenchError(f"{name} exited with {child.returncode}; see {self.log_dir}")

    def close(self) -> None:
        for child in self.children.values():
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
        for child in self.children.values():
            try:
                child.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait(timeout=STOP_TIMEOUT_S)
        self.children.clear()


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc), in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
