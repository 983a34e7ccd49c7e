"""Several emulated rigs on one router: 1, 2 and 4 `bellabot demo --join` runs at once (each its
own rig namespace, emulator and seven services) share one zenoh router on this machine.

Measured per rig, from a session of the bench's own on that router: contact → bias (the whiskers
service's detection stamp to the learner's bias arriving here, by contact), contact → the neck's
STOP (to the first STOP arriving after the contact), the demo's seconds per cycle and the
whisker stream's loss (the whiskers service's sequence gaps, from its health); and the router
process's CPU share while every rig makes contacts, and over the runs, start-up included.

The bench plays each rig's operator: a run that faults (the orchestrator pauses it when a
service falls silent for more than 0.5 s, as it does when the cores are overloaded) is resumed
with `ctl resume` once its services answer again, and the faults are counted and kept, with
their reasons: how often the safety gate closes under that load is one of the figures.

On this one 2-core machine every rig's processes and emulator share the cores with the router,
where a lab's rigs each run on their own PCs and share only the router and the network: what
grows here with the rigs is mostly their own load on the cores. The router's CPU per rig is the
figure that says how many rigs one router carries.

Run alone: `python -m bellabot.bench.scaling [--quick]`, one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from bellabot.bench.harness import BenchError, Processes, cpu_seconds, percentiles
from bellabot.common.runtime.session import Mode, ZenohSettings, free_port, open_when_reachable
from bellabot.common.wire import topics
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import (
    NeckCommand,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
)
from bellabot.services.launch.demo import control

RIG_COUNTS = (1, 2, 4)
QUICK_RIG_COUNTS = (1, 2)
CONTACTS = 8
QUICK_CONTACTS = 2
# Four rigs start 36 processes on two cores: generous bounds, each run still ends by itself.
ROUTER_UP_S = 30.0
SAMPLE_S = 0.25
# How often the bench, as each rig's operator, looks for a faulted run to resume (s).
OPERATOR_PERIOD_S = 1.0
REASON_CHARS = 160
RUN_TIMEOUT_S = 900.0


@dataclass
class RigWatch:
    """What the bench hears of one rig, stamped on arrival (ns, wall clock)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    # contact seq → (the whiskers service's detection stamp, arrival here)
    contacts: dict[int, tuple[int, int]] = field(default_factory=dict)
    biases: dict[int, int] = field(default_factory=dict)
    stops: list[int] = field(default_factory=list)
    seq_gaps: int = 0
    # The run's faults (each a pause the orchestrator called for), and whether it is in one.
    faults: list[str] = field(default_factory=list)
    in_fault: bool = False

    def on_contact(self, sample: zenoh.Sample) -> None:
        arrived = time.time_ns()
        contact = topics.CONTACT.decode(bytes(sample.payload))
        with self.lock:
            self.contacts[contact.seq] = (contact.detected_t_ns, arrived)

    def on_bias(self, sample: zenoh.Sample) -> None:
        arrived = time.time_ns()
        bias = topics.BIAS.decode(bytes(sample.payload))
        with self.lock:
            self.biases.setdefault(bias.contact_seq, arrived)

    def on_neck(self, sample: zenoh.Sample) -> None:
        arrived = time.time_ns()
        command = topics.NECK_CMD.decode(bytes(sample.payload))
        if command.command is NeckCommand.STOP:
            with self.lock:
                self.stops.append(arrived)

    def on_state(self, sample: zenoh.Sample) -> None:
        state = topics.ORCHESTRATOR_STATE.decode(bytes(sample.payload))
        with self.lock:
            faulted = state.phase is Phase.FAULT
            if faulted and not self.in_fault:
                self.faults.append(state.message[:REASON_CHARS])
            self.in_fault = faulted

    def on_health(self, sample: zenoh.Sample) -> None:
        health = topics.HEALTH.decode(bytes(sample.payload))
        with self.lock:
            self.seq_gaps = max(self.seq_gaps, health.seq_gaps)

    def latencies(self) -> tuple[list[float], list[float]]:
        """(contact → bias, contact → STOP) in ms, over the contacts heard. A contact's STOP is
        the first to arrive after it and before the rig's next contact: a contact the
        orchestrator did not stop for (one outside an explore) has none."""
        with self.lock:
            contacts = sorted(self.contacts.items())
            biases, stops = dict(self.biases), sorted(self.stops)
        to_bias = [
            (biases[seq] - detected) / 1e6 for seq, (detected, _) in contacts if seq in biases
        ]
        arrivals = sorted(arrived for _, (_, arrived) in contacts)
        to_stop = []
        for _, (detected, arrived) in contacts:
            later = [other for other in arrivals if other > arrived]
            until = later[0] if later else None
            after = [stop for stop in stops if stop >= arrived and (until is None or stop < until)]
            if after:
                to_stop.append((after[0] - detected) / 1e6)
        return to_bias, to_stop


def watch(session: zenoh.Session, rig: str) -> tuple[RigWatch, list[zenoh.Subscriber]]:
    keys, rig_watch = RigKeys(rig), RigWatch()
    subscribers = [
        session.declare_subscriber(keys.contact, rig_watch.on_contact),
        session.declare_subscriber(keys.bias, rig_watch.on_bias),
        session.declare_subscriber(keys.neck_cmd, rig_watch.on_neck),
        session.declare_subscriber(keys.health("whiskers"), rig_watch.on_health),
        session.declare_subscriber(keys.orchestrator_state, rig_watch.on_state),
    ]
    return rig_watch, subscribers


class CpuSampler:
    """A process's CPU seconds, sampled on a thread of its own every SAMPLE_S (wall clock ns)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.samples: list[tuple[int, float]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="cpu-sampler", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(SAMPLE_S):
            self.samples.append((time.time_ns(), cpu_seconds(self.pid)))

    def __enter__(self) -> CpuSampler:
        return self

    def __exit__(self, *_: object) -> None:
        """Stop sampling however the block ends (a failed demo raises BenchError mid-run)."""
        self.stop.set()
        self.thread.join(timeout=5.0)

    def percent(self, start_ns: int, end_ns: int) -> float | None:
        """Its CPU share of one core between two instants (None: too few samples there)."""
        within = [(t, cpu) for t, cpu in self.samples if start_ns <= t <= end_ns]
        if len(within) < 2 or within[-1][0] == within[0][0]:
            return None
        (t0, cpu0), (t1, cpu1) = within[0], within[-1]
        return round(100.0 * (cpu1 - cpu0) / ((t1 - t0) / 1e9), 1)


def _all_running(watches: list[RigWatch]) -> tuple[int, int]:
    """The instants between which every rig was making contacts: from the last rig's first
    contact to the first rig's last."""
    firsts, lasts = [], []
    for rig_watch in watches:
        with rig_watch.lock:
            arrivals = [arrived for _, arrived in rig_watch.contacts.values()]
        if arrivals:
            firsts.append(min(arrivals))
            lasts.append(max(arrivals))
    if len(firsts) < len(watches):
        return 0, 0
    return max(firsts), min(lasts)


def operate(session: zenoh.Session, processes: Processes, watches: dict[str, RigWatch]) -> None:
    """Wait for every rig's demo to end, resuming a faulted run meanwhile (the orchestrator
    takes the resume only once every service answers again); BenchError if a demo fails or
    outlasts RUN_TIMEOUT_S."""
    deadline = time.monotonic() + RUN_TIMEOUT_S
    running = dict(watches)
    resume = OrchestratorCtlMsg(command=OrchestratorCommand.RESUME)
    while running:
        if time.monotonic() > deadline:
            raise BenchError(f"the demos of {sorted(running)} did not end")
        for rig in list(running):
            code = processes.children[f"demo-{rig}"].process.poll()
            if code is not None:
                processes.ended(f"demo-{rig}")
                del running[rig]
                if code != 0:
                    raise BenchError(f"the demo of {rig} exited {code}")
            elif running[rig].in_fault:
                control(session, RigKeys(rig), resume)
        time.sleep(OPERATOR_PERIOD_S)


def _seconds_per_cycle(out: Path) -> float | None:
    summary = out / "summary.json"
    if not summary.exists():
        return None
    return json.loads(summary.read_text()).get("seconds_per_cycle")


def measure_rigs(count: int, contacts: int, folder: Path) -> dict:
    """`count` demos joined to one router at once; each rig's figures and the router's CPU."""
    processes = Processes(folder)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rigs = [f"scale{index + 1}" for index in range(count)]
    try:
        router = processes.router(endpoint, "scaling")
        settings = ZenohSettings(Mode.CLIENT, connect=(endpoint,))
        with open_when_reachable(settings, timeout_s=ROUTER_UP_S) as session:
            watched = {rig: watch(session, rig) for rig in rigs}
            cpu_start, wall_start = cpu_seconds(router.process.pid), time.monotonic()
            with CpuSampler(router.process.pid) as sampler:
                for rig in rigs:
                    processes.bellabot(
                        f"demo-{rig}",
                        *("demo", "--contacts", str(contacts), "--eval-contacts", "0"),
                        *("--out", str(folder / rig), "--rig", rig, "--join", endpoint),
                    )
                operate(session, processes, {rig: watched[rig][0] for rig in rigs})
                cpu_end, wall_end = cpu_seconds(router.process.pid), time.monotonic()
            for _, subscribers in watched.values():
                for subscriber in subscribers:
                    subscriber.undeclare()
    finally:
        processes.close()
    per_rig = {}
    to_bias_all: list[float] = []
    to_stop_all: list[float] = []
    for rig in rigs:
        to_bias, to_stop = watched[rig][0].latencies()
        to_bias_all += to_bias
        to_stop_all += to_stop
        per_rig[rig] = {
            "contact_to_bias_ms": percentiles(to_bias),
            "contact_to_stop_ms": percentiles(to_stop),
            "seconds_per_cycle": _seconds_per_cycle(folder / rig),
            "stream_seq_gaps": watched[rig][0].seq_gaps,
            "faults": list(watched[rig][0].faults),
        }
    cycles = [r["seconds_per_cycle"] for r in per_rig.values() if r["seconds_per_cycle"]]
    together = _all_running([watched[rig][0] for rig in rigs])
    return {
        "rigs": count,
        # While every rig made contacts (None: no such stretch had two samples), and over the
        # whole runs, start-up included.
        "router_cpu_percent": sampler.percent(*together),
        "router_cpu_percent_whole": round(
            100.0 * (cpu_end - cpu_start) / (wall_end - wall_start), 1
        ),
        "together_s": round((together[1] - together[0]) / 1e9, 1),
        "wall_s": round(wall_end - wall_start, 1),
        "contact_to_bias_ms": percentiles(to_bias_all),
        "contact_to_stop_ms": percentiles(to_stop_all),
        "seconds_per_cycle": round(float(np.median(cycles)), 3) if cycles else None,
        "stream_seq_gaps": sum(r["stream_seq_gaps"] for r in per_rig.values()),
        "faults": sum(len(r["faults"]) for r in per_rig.values()),
        "per_rig": per_rig,
    }


def measure(say: Callable[[str], None] | None = None, quick: bool = False) -> dict:
    """bench.json's `scaling`: one point per rig count, each its own router and demos."""
    counts, contacts = (QUICK_RIG_COUNTS, QUICK_CONTACTS) if quick else (RIG_COUNTS, CONTACTS)
    points = []
    for count in counts:
        if say is not None:
            say(f"{count} rig{'s' if count > 1 else ''} on one router")
        with tempfile.TemporaryDirectory(prefix="bench-scaling-") as folder:
            points.append(measure_rigs(count, contacts, Path(folder)))
    return {"scaling": {"contacts_per_rig": contacts, "points": points}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="1 and 2 rigs, 2 contacts each")
    args = parser.parse_args()
    sys.stdout.write(json.dumps(measure(quick=args.quick)) + "\n")


if __name__ == "__main__":
    main()
