"""What every rig benchmark needs: its own router (on zenoh_session.free_port()), real service
processes (started, logged and stopped by pid, whatever happens, by services.launch.processes),
waits on conditions, and percentiles."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from bellabot.bench.secure import BENCH_SESSION, SecuredFiles, secured_files
from bellabot.common.runtime.session import Mode, ZenohSettings, free_port
from bellabot.services.launch import processes
from bellabot.services.launch.processes import (
    STOP_TIMEOUT_S,
    ChildLog,
    ChildProcess,
    bellabot_argv,
)


class Topology(StrEnum):
    """How the measured processes join zenoh. Plain (the demo's way, tcp on loopback): clients
    of the router (every hop through it), or peers that also open direct links to each other on
    this host (the router's gossip tells them where; multicast scouting stays off). Secured (the
    shipped rig's way, deploy/rig.toml): mutual TLS with an identity per process and the access
    control, as clients of the router, or, as on the rig's sensor PC, the processes of the
    router's host linked directly to each other over loopback TLS (explicit endpoints, gossip
    off), each applying the access control, and the neck's stand-in (the bench's own session,
    another host's service) a client of the router."""

    CLIENT = "client"
    PEER = "peer"
    CLIENT_TLS = "client-tls"
    PEER_TLS = "peer-tls"

    @property
    def secured(self) -> bool:
        return self in (Topology.CLIENT_TLS, Topology.PEER_TLS)


# A plain peer listens on loopback only: its direct links never leave this host.
PEER_LISTEN = "tcp/127.0.0.1:0"


def add_zenoh_flags(parser: argparse.ArgumentParser) -> None:
    """The zenoh flags of a bench helper process (bench/relay.py, bench/reflex.py), as a
    `bellabot run` service takes them."""
    parser.add_argument("--connect", action="append", required=True)
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--mode", choices=[Mode.CLIENT.value, Mode.PEER.value], default="client")
    parser.add_argument("--zenoh-config", type=Path)


def zenoh_settings_of(args: argparse.Namespace) -> ZenohSettings:
    return ZenohSettings(
        Mode(args.mode),
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        config_file=args.zenoh_config,
    )


@dataclass(frozen=True)
class Network:
    """One run's zenoh network in its topology: the router's endpoint and flags, and each
    process's flags (by the name the bench gives it), with, when secured, the files of an
    identity per process (bench/secure.py) in `files`."""

    topology: Topology
    endpoint: str
    files: SecuredFiles | None = None

    @classmethod
    def make(cls, topology: Topology, folder: Path, rig: str) -> Network:
        if not topology.secured:
            return cls(topology, f"tcp/127.0.0.1:{free_port()}")
        files = secured_files(folder, topology is Topology.PEER_TLS, rig)
        return cls(topology, files.router_endpoint, files)

    def router_args(self, rig: str) -> list[str]:
        config = [] if self.files is None else ["--zenoh-config", str(self.files.router_config)]
        return ["router", "--listen", self.endpoint, "--rig", rig, *config]

    def flags(self, name: str) -> list[str]:
        """The zenoh flags of the process `name` (secure.PIPELINE_PROCESSES, FLOOR_PROCESSES)."""
        if self.files is None:
            plain_peer = self.topology is Topology.PEER
            peer = ["--mode", "peer", "--listen", PEER_LISTEN] if plain_peer else []
            return ["--connect", self.endpoint, *peer]
        base = ["--connect", self.endpoint, "--zenoh-config", str(self.files.configs[name])]
        return [*base, *self.files.peer_flags.get(name, [])]

    def settings(self) -> ZenohSettings:
        """The bench's own sessions (the neck's stand-in, and the floor's extra watchers)."""
        if self.files is None:
            mode = Mode.PEER if self.topology is Topology.PEER else Mode.CLIENT
            listen = (PEER_LISTEN,) if mode is Mode.PEER else ()
            return ZenohSettings(mode, connect=(self.endpoint,), listen=listen)
        config = self.files.configs[BENCH_SESSION]
        return ZenohSettings(Mode.CLIENT, connect=(self.endpoint,), config_file=config)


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

    def service(self, service: str, config: dict, zenoh_flags: Sequence[str]) -> ChildProcess:
        """`bellabot run SERVICE` with a JSON config file written for it."""
        path = self.log_dir / f"{service}.json"
        path.write_text(json.dumps(config))
        return self.bellabot(service, "run", service, "--config", str(path), *zenoh_flags)

    def router(self, endpoint: str, rig: str) -> ChildProcess:
        return self.bellabot("router", "router", "--listen", endpoint, "--rig", rig)

    def router_of(self, network: Network, rig: str) -> ChildProcess:
        return self.bellabot("router", *network.router_args(rig))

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
    return _stat_seconds(Path(f"/proc/{pid}/stat"))


def _stat_seconds(stat: Path) -> float:
    fields = stat.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_seconds(pid: int) -> dict[int, tuple[str, float]]:
    """Each live thread of a process: its name as the operating system knows it, and its user
    + system CPU time so far (s); a thread that ends while it is read is left out."""
    threads = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            threads[int(task.name)] = (name, _stat_seconds(task / "stat"))
        except (FileNotFoundError, ProcessLookupError):
            continue
    return threads


def cpu_by_thread_name(
    before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]], wall_s: float
) -> dict[str, float]:
    """% of a core each thread name took between two readings (threads of one name summed, a
    thread born between them counted from zero), largest first."""
    shares: dict[str, float] = {}
    for tid, (name, seconds) in after.items():
        spent = seconds - before.get(tid, (name, 0.0))[1]
        shares[name] = shares.get(name, 0.0) + 100.0 * spent / wall_s
    return dict(sorted(shares.items(), key=lambda item: -item[1]))
