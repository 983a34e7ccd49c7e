"""What every rig benchmark needs: its own router (on zenoh_session.free_port()), real service
processes (started, logged and stopped by pid, whatever happens, by services.launch.processes),
waits on conditions, and percentiles."""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from enum import StrEnum
from pathlib import Path

import numpy as np

from bellabot.common.runtime.session import Mode, ZenohSettings
from bellabot.services.launch import processes
from bellabot.services.launch.processes import (
    STOP_TIMEOUT_S,
    ChildLog,
    ChildProcess,
    bellabot_argv,
)


class Topology(StrEnum):
    """How the measured processes join zenoh: as clients of the router (every hop through it),
    or as peers that also open direct links to each other on this host (the router's gossip
    tells them where; multicast scouting stays off), the router still there for everyone else."""

    CLIENT = "client"
    PEER = "peer"


# A peer listens on loopback only: its direct links never leave this host.
PEER_LISTEN = "tcp/127.0.0.1:0"


def topology_flags(topology: Topology) -> list[str]:
    """The command-line flags that put a bellabot process in `topology`."""
    if topology is Topology.PEER:
        return ["--mode", "peer", "--listen", PEER_LISTEN]
    return []


def topology_settings(topology: Topology, endpoint: str) -> ZenohSettings:
    if topology is Topology.PEER:
        return ZenohSettings(Mode.PEER, connect=(endpoint,), listen=(PEER_LISTEN,))
    return ZenohSettings(Mode.CLIENT, connect=(endpoint,))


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
    """Child processes of one benchmark, each with its log `<name>.log` in log_dir; close()
    ends each by its pid."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.children: dict[str, ChildProcess] = {}

    def start(self, name: str, argv: Sequence[str]) -> ChildProcess:
        """`python ARGV…`, its output in its log."""
        return self._launch(name, [sys.executable, *argv])

    def start_piped(self, name: str, argv: Sequence[str]) -> ChildProcess:
        """A child spoken to line by line on stdin/stdout (its stderr goes to its log)."""
        return self._launch(name, [sys.executable, *argv], talk=True)

    def _launch(self, name: str, argv: list[str], talk: bool = False) -> ChildProcess:
        output = ChildLog(name, self.log_dir / f"{name}.log")
        child = processes.start(argv, output, talk=talk)
        self.children[name] = child
        return child

    def ended(self, name: str, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """Wait for a child that is ending by itself, then forget it; its exit code."""
        child = self.children[name]
        code = child.process.wait(timeout=timeout_s)  # still close()'s to stop if it hangs
        child.output.finish(timeout_s)
        del self.children[name]
        return code

    def bellabot(self, name: str, *args: str) -> ChildProcess:
        return self._launch(name, bellabot_argv(*args))

    def service(
        self, service: str, config: dict, endpoint: str, topology: Topology = Topology.CLIENT
    ) -> ChildProcess:
        """`bellabot run SERVICE` with a JSON config file written for it."""
        path = self.log_dir / f"{service}.json"
        path.write_text(json.dumps(config))
        flags = topology_flags(topology)
        return self.bellabot(
            service, "run", service, "--config", str(path), "--connect", endpoint, *flags
        )

    def router(self, endpoint: str, rig: str) -> ChildProcess:
        return self.bellabot("router", "router", "--listen", endpoint, "--rig", rig)

    def check_alive(self) -> None:
        for name, child in self.children.items():
            if not child.alive():
                raise BenchError(f"{name} exited with {child.returncode}; see {self.log_dir}")

    def close(self) -> None:
        processes.stop_in_waves([self.children.values()], STOP_TIMEOUT_S)
        for child in self.children.values():
            child.output.finish(STOP_TIMEOUT_S)
        self.children.clear()


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc), in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
