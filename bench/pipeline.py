"""Contact → orient command latency through the real services, beside zenoh's own floor.

The chain is the rig's: an emulated sensor board (bench/board.py, real wire protocol over TCP)
→ the whiskers service (real driver, real detector) → the learner service (which works the
map's estimate out of the map's belief itself; the map service runs beside, serving that belief
and publishing its estimates for the record, off the path) → the orchestrator's reaction
(bench/reflex.py: STOP at once, the orient move on the learner's bias) → a subscriber on
`neck/cmd` here, where the neck would be. All through one zenoh router.

A contact is a whisker pressed from one frame on. The latency of a contact is measured from the
moment the board emits the frame that completes the detector's N consecutive samples (the N
samples themselves are the detector's rule, reported apart) to the orient command's arrival at
the neck's subscriber. The floor is the same chain of processes and hops made of bare relays
(bench/relay.py) carrying payloads of the real messages' sizes, measured in the same run while
the board still streams into the whiskers service, so that both see the same busy machine.
"""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from bellabot.bench.board import RATE_HZ, WHISKERS
from bellabot.bench.harness import (
    BenchError,
    Network,
    Processes,
    Topology,
    percentiles,
    wait_for,
)
from bellabot.bench.secure import FLOOR_PROCESSES, STAGES
from bellabot.common.devices.framing import encode_packet
from bellabot.common.devices.sensor_board import codec as sensor_board
from bellabot.common.runtime.service import declare_publisher
from bellabot.common.runtime.session import (
    open_when_reachable,
    session_config,
)
from bellabot.common.wire import topics
from bellabot.common.wire.codec import MessageT, encode
from bellabot.common.wire.commands import tool_stamper
from bellabot.common.wire.keys import RigKeys, parse_alive
from bellabot.common.wire.messages import (
    ContactMsg,
    NeckCommand,
    WhiskersCmdMsg,
    WhiskersCommand,
    WhiskersStatusMsg,
)
from bellabot.common.wire.topics import Topic

RIG = "bench"
# How long a measured contact's each step (the detector armed, the orient command) may take
# before the run is called broken.
EVENT_TIMEOUT_S = 3.0
# The warm-up contacts (never measured) may take longer: the first contact through fresh
# processes is the first of everything on its way (routes, validations, the estimate), and
# beside the rest of the suite on two cores the first took more than EVENT_TIMEOUT_S once.
WARMUP_TIMEOUT_S = 30.0
WARMUP_CONTACTS = 5
# Each latency figure is the median of this many runs (fresh processes and router each), so that
# one noisy run cannot pass or fail a target by luck (a --quick bench makes one).
REPEATS = 3
# The topology the shipped rig runs (deploy/rig.toml: its sensor PC's services peers over
# loopback TLS, the router's access control and each peer's): the figures of bench.json's
# latency sections are its; `topology` holds every one measured.
SHIPPED_TOPOLOGY = Topology.PEER_TLS
# Extra subscribers on every key of the floor chain, to see what the router's fan-out costs.
SUBSCRIBER_COUNTS = (1, 4, 16)

Progress = Callable[[str], None]


class BoardProcess:
    """bench/board.py as a child: press and release whiskers, and at the end when each frame
    left."""

    def __init__(self, processes: Processes, folder: Path) -> None:
        self.processes = processes
        self.times_file = folder / "frame_times.npy"
        self.child = processes.start_piped(
            "board", ["-m", "bellabot.bench.board", "--times", str(self.times_file)]
        ).process
        self.port = int(self.expect("port").split()[1])

    def expect(self, word: str) -> str:
        assert self.child.stdout is not None
        line = self.child.stdout.readline()
        if not line.startswith(word):
            raise BenchError(f"the bench board said {line!r}, expected {word!r}")
        return line

    def say(self, command: str, answer: str) -> None:
        assert self.child.stdin is not None
        self.child.stdin.write(command + "\n")
        self.child.stdin.flush()
        self.expect(answer)

    def frame_times(self) -> np.ndarray:
        """Stop the board and read back each frame's sample time (ns, wall clock)."""
        assert self.child.stdin is not None
        self.child.stdin.write("quit\n")
        self.child.stdin.flush()
        self.processes.ended("board", timeout_s=10)
        return np.load(self.times_file)


def _arrival(sample: zenoh.Sample, topic: Topic[MessageT, Any]) -> tuple[int, bytes, MessageT]:
    """A sample's arrival time (taken before anything else), its payload and its message."""
    arrived = time.time_ns()
    payload = bytes(sample.payload)
    return arrived, payload, topic.decode(payload)


class Arrivals:
    """What this process hears, time-stamped on arrival."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.contacts: dict[int, ContactMsg] = {}
        self.commands: dict[tuple[NeckCommand, int], int] = {}
        self.sizes: dict[str, int] = {}
        self.status: WhiskersStatusMsg | None = None
        self.alive: set[str] = set()
        self.floor: dict[int, int] = {}
        # Arrival here of each message of the chain, by contact sequence number.
        self.heard: dict[str, dict[int, int]] = {"contact": {}, "bias": {}}

    def _chain(self, name: str, seq: int, arrived: int, payload: bytes) -> None:
        """(Under the lock.) A message of the chain heard: its arrival, and its size."""
        self.heard[name][seq] = arrived
        self.sizes.setdefault(name, len(payload))

    def on_contact(self, sample: zenoh.Sample) -> None:
        arrived, payload, contact = _arrival(sample, topics.CONTACT)
        with self.lock:
            self.contacts[contact.seq] = contact
            self._chain("contact", contact.seq, arrived, payload)

    def on_command(self, sample: zenoh.Sample) -> None:
        arrived, payload, command = _arrival(sample, topics.NECK_CMD)
        with self.lock:
            self.commands[(command.command, command.request_id)] = arrived
            if command.command is NeckCommand.MOVE:
                self.sizes.setdefault("neck_cmd", len(payload))

    def on_bias(self, sample: zenoh.Sample) -> None:
        arrived, payload, bias = _arrival(sample, topics.BIAS)
        with self.lock:
            self._chain("bias", bias.contact_seq, arrived, payload)

    def on_status(self, sample: zenoh.Sample) -> None:
        status = topics.WHISKERS_STATUS.decode(bytes(sample.payload))
        with self.lock:
            self.status = status

    def on_token(self, sample: zenoh.Sample) -> None:
        parsed = parse_alive(str(sample.key_expr))
        if parsed is not None and sample.kind == zenoh.SampleKind.PUT:
            with self.lock:
                self.alive.add(parsed[1])

    def on_floor(self, sample: zenoh.Sample) -> None:
        arrived = time.time_ns()
        event_id = int.from_bytes(bytes(sample.payload)[:8], "little")
        with self.lock:
            self.floor[event_id] = arrived


def frame_packet_size() -> int:
    frame = sensor_board.SensorFrame(
        seq=0,
        t_device_us=0,
        hall=np.zeros((WHISKERS, 2), np.int16),
        angle_deg=np.zeros(WHISKERS),
    )
    return len(encode_packet(sensor_board.pack_stream_frame(frame)))


def contact_timeout_s(index: int) -> float:
    """How long contact `index` (0-based, the warm-up first) may take at each step."""
    return WARMUP_TIMEOUT_S if index < WARMUP_CONTACTS else EVENT_TIMEOUT_S


def measure_pipeline(
    session: zenoh.Session,
    processes: Processes,
    network: Network,
    contacts: int,
    arrivals: Arrivals,
    progress: Progress,
    while_streaming: Callable[[], dict],
) -> dict:
    """The contacts, then `while_streaming()` (the floor) with the board and the whiskers
    service still streaming at 500 Hz, so that both run on an equally busy machine."""
    keys = RigKeys(RIG)
    board = BoardProcess(processes, processes.log_dir)
    try:
        whiskers = {
            "rig": RIG,
            "board": {"type": "socket", "host": "127.0.0.1", "port": board.port},
        }
        processes.service("whiskers", whiskers, network.flags("whiskers"))
        processes.service("map", {"rig": RIG}, network.flags("map"))
        processes.service("learner", {"rig": RIG}, network.flags("learner"))
        reflex = ["-m", "bellabot.bench.reflex", "--rig", RIG, *network.flags("reflex")]
        processes.start("reflex", reflex)
        wanted = {"whiskers", "map", "learner", "reflex"}
        wait_for(lambda: wanted <= arrivals.alive, 60.0, f"the services {sorted(wanted)}")
        wait_for(lambda: arrivals.status is not None and arrivals.status.link_up, 30.0, "stream")
        commands = declare_publisher(session, topics.WHISKERS_CMD, keys.whiskers_cmd)

        stamper = tool_stamper("bench")

        def ask(command: WhiskersCommand, request_id: int, **fields: object) -> None:
            message = WhiskersCmdMsg(command=command, request_id=request_id, **fields)
            commands.put(encode(stamper.stamp(message)))

        ask(WhiskersCommand.BASELINE, 1, duration_s=0.5)
        wait_for(
            lambda: arrivals.status.request_id == 1 and arrivals.status.baseline_ready,
            10.0,
            "the whisker baseline",
        )
        progress(f"pipeline: {contacts} contacts")
        warmup = WARMUP_CONTACTS
        rng = np.random.default_rng(1)
        for index in range(warmup + contacts):
            processes.check_alive()
            request_id, seq = index + 2, index + 1
            timeout_s = contact_timeout_s(index)
            ask(WhiskersCommand.ARM, request_id)
            wait_for(
                lambda r=request_id: arrivals.status.request_id == r and arrivals.status.armed,
                timeout_s,
                "the detector to arm",
            )
            board.say(f"press {rng.integers(WHISKERS)}", "pressed")
            wait_for(
                lambda s=seq: (NeckCommand.MOVE, s) in arrivals.commands,
                timeout_s,
                f"the orient command of contact {seq}",
            )
            board.say("release", "released")
        alongside = while_streaming()
    finally:
        emitted = board.frame_times()
    orient, stop, detection, detector_wait = [], [], [], []
    hops: dict[str, list[float]] = {
        "detection → contact here": [],
        "contact → bias": [],
        "bias → orient command": [],
    }
    for seq in range(warmup + 1, warmup + contacts + 1):
        contact = arrivals.contacts[seq]
        heard = [
            contact.detected_t_ns,
            arrivals.heard["contact"][seq],
            arrivals.heard["bias"][seq],
            arrivals.commands[(NeckCommand.MOVE, seq)],
        ]
        for values, earlier, later in zip(hops.values(), heard, heard[1:], strict=False):
            values.append((later - earlier) / 1e6)
        decided = int(emitted[contact.onset_frame_seq + contact.samples_above - 1])
        orient.append((arrivals.commands[(NeckCommand.MOVE, seq)] - decided) / 1e6)
        stop.append((arrivals.commands[(NeckCommand.STOP, seq)] - decided) / 1e6)
        detection.append((contact.detected_t_ns - decided) / 1e6)
        detector_wait.append((decided - int(emitted[contact.onset_frame_seq])) / 1e6)
    samples_above = arrivals.contacts[warmup + 1].samples_above
    return {
        "contact_to_command_ms": percentiles(orient),
        "contact_to_stop_ms": percentiles(stop),
        "board_to_detection_ms": percentiles(detection),
        "hops_ms": {hop: percentiles(values) for hop, values in hops.items()},
        "detector_samples": {
            "n": samples_above,
            "rate_hz": RATE_HZ,
            "wait_ms": percentiles(detector_wait),
        },
        **alongside,
    }


def measure_floor(
    session: zenoh.Session,
    processes: Processes,
    network: Network,
    events: int,
    sizes: dict[str, int],
    arrivals: Arrivals,
    progress: Progress,
) -> dict:
    keys = RigKeys(RIG)
    packet_size = frame_packet_size()
    stage_sizes = [sizes["contact"], sizes["bias"], sizes["neck_cmd"]]
    session.declare_subscriber(keys.bench_floor(len(STAGES)), arrivals.on_floor)
    with socket.create_server(("127.0.0.1", 0)) as server:
        processes.start(
            "relay-whiskers",
            [
                "-m", "bellabot.bench.relay", *network.flags(FLOOR_PROCESSES[0]),
                "--from-tcp", str(server.getsockname()[1]), "--packet-size", str(packet_size),
                "--to-key", keys.bench_floor(1), "--size", str(stage_sizes[0]),
            ],
        )  # fmt: skip
        for stage in range(2, len(STAGES) + 1):
            processes.start(
                FLOOR_PROCESSES[stage - 1],
                [
                    "-m", "bellabot.bench.relay", *network.flags(FLOOR_PROCESSES[stage - 1]),
                    "--from-key", keys.bench_floor(stage - 1),
                    "--to-key", keys.bench_floor(stage), "--size", str(stage_sizes[stage - 1]),
                ],
            )  # fmt: skip
        server.settimeout(30.0)
        connection, _ = server.accept()
        with connection:
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

            def send(event_id: int) -> int:
                packet = event_id.to_bytes(8, "little") + bytes(packet_size - 8)
                sent = time.time_ns()
                connection.sendall(packet)
                return sent

            # Until the whole chain is subscribed, an event may fall through: probe until one
            # arrives.
            probe = 10**9
            deadline = time.monotonic() + 30.0
            while probe not in arrivals.floor:
                if time.monotonic() > deadline:
                    raise BenchError("the relay chain never passed an event")
                probe += 1
                send(probe)
                time.sleep(0.05)
            next_id = 0

            def run_events(count: int) -> list[float]:
                nonlocal next_id
                latencies = []
                for event_id in range(next_id, next_id + count):
                    processes.check_alive()
                    sent = send(event_id)
                    wait_for(lambda e=event_id: e in arrivals.floor, EVENT_TIMEOUT_S, "an event")
                    latencies.append((arrivals.floor[event_id] - sent) / 1e6)
                    time.sleep(0.002)  # events a frame apart, as contacts never come faster
                next_id += count
                return latencies

            progress(f"zenoh floor: {events} events")
            floor = run_events(events)
            fan_out = []
            for extra in SUBSCRIBER_COUNTS:
                progress(f"zenoh floor with {extra} more subscribers on every key")
                watchers = [zenoh.open(session_config(network.settings())) for _ in range(extra)]
                try:
                    for watcher in watchers:
                        watcher.declare_subscriber(keys.bench_floor_all(), lambda _: None)
                    run_events(20)  # the router learns of the new subscribers meanwhile
                    fan_out.append(
                        {"extra_subscribers": extra, **percentiles(run_events(events // 2))}
                    )
                finally:
                    for watcher in watchers:
                        watcher.close()
    return {
        "zenoh_floor_ms": percentiles(floor),
        "floor_payload_bytes": {
            "frame": packet_size,
            **dict(zip(STAGES, stage_sizes, strict=True)),
        },
        "floor_with_subscribers_ms": fan_out,
    }


def measure_once(topology: Topology, contacts: int, say: Progress) -> dict:
    """One run of the pipeline and its floor, every process (and the bench's own session) in
    `topology`, on a router of its own."""
    keys = RigKeys(RIG)
    with tempfile.TemporaryDirectory(prefix="bellabot-bench-") as folder:
        processes = Processes(Path(folder))
        network = Network.make(topology, Path(folder), RIG)
        try:
            processes.router_of(network, RIG)
            arrivals = Arrivals()
            with open_when_reachable(network.settings(), timeout_s=30.0) as session:
                session.declare_subscriber(keys.contact, arrivals.on_contact)
                session.declare_subscriber(keys.neck_cmd, arrivals.on_command)
                session.declare_subscriber(keys.bias, arrivals.on_bias)
                session.declare_subscriber(keys.whiskers_status, arrivals.on_status)
                session.liveliness().declare_subscriber(
                    keys.all_alive(), arrivals.on_token, history=True
                )
                return measure_pipeline(
                    session,
                    processes,
                    network,
                    contacts,
                    arrivals,
                    say,
                    lambda: measure_floor(
                        session, processes, network, contacts, arrivals.sizes, arrivals, say
                    ),
                )
        finally:
            processes.close()


def measure(progress: Progress | None = None, quick: bool = False) -> dict:
    """The `contact_to_command_ms` and `zenoh_floor_ms` sections of bench.json (the shipped
    topology's, each figure the median of REPEATS runs with the runs and their spread), their
    ratio, and `topology`: the same path in each Topology."""
    say = progress or (lambda _: None)
    contacts, repeats = (50, 1) if quick else (100, REPEATS)
    runs: dict[Topology, list[dict]] = {topology: [] for topology in Topology}
    # Round by round, every topology once in each, so that a machine slowing or quickening
    # during the run weighs on all of them alike rather than on whichever came last.
    for repeat in range(1, repeats + 1):
        for topology in Topology:
            say(f"{topology.value}, run {repeat} of {repeats}")
            runs[topology].append(measure_once(topology, contacts, say))
    by_topology = {topology: combine_runs(results) for topology, results in runs.items()}
    result = by_topology[SHIPPED_TOPOLOGY]
    pipeline, floor = result["contact_to_command_ms"], result["zenoh_floor_ms"]
    result["pipeline_over_floor"] = {
        "p50": round(pipeline["p50"] / floor["p50"], 2),
        "p99": round(pipeline["p99"] / floor["p99"], 2),
    }
    result["hops"] = {"processes": len(STAGES), "zenoh_legs": 2 * len(STAGES)}
    # What each service hop costs beyond a bare relay hop of the same shape.
    result["hop_overhead_ms"] = {
        key: round((pipeline[key] - floor[key]) / len(STAGES), 4) for key in ("p50", "p99")
    }
    result["topology"] = {
        "default": SHIPPED_TOPOLOGY.value,
        "contact_to_command_ms": {
            topology.value: _p50_p99(combined["contact_to_command_ms"])
            for topology, combined in by_topology.items()
        },
        "zenoh_floor_ms": {
            topology.value: _p50_p99(combined["zenoh_floor_ms"])
            for topology, combined in by_topology.items()
        },
        "hops_ms": {
            topology.value: {hop: _p50_p99(figure) for hop, figure in combined["hops_ms"].items()}
            for topology, combined in by_topology.items()
        },
        "runs_each": repeats,
        "contacts_per_run": contacts,
    }
    return result


def _p50_p99(figure: dict) -> dict[str, float]:
    return {"p50": figure["p50"], "p99": figure["p99"]}


# The statistics of a latency figure that are combined over runs (the others, such as a count
# of extra subscribers or the samples per run, are the same in every run).
LATENCY_STATISTICS = ("p50", "p90", "p99", "mean", "min", "max")


def combine_runs(results: list[dict]) -> dict:
    """One figure from several runs: a latency figure (a dict with p50 and p99) becomes the
    median of each of its statistics over the runs, with each run's p50 and p99 and their
    spread (min, max); dicts and lists of them are combined entry by entry; anything else (a
    payload size, a count, the samples per run) is the first run's."""
    first = results[0]
    if isinstance(first, dict) and "p50" in first and "p99" in first:
        combined = {
            key: round(float(np.median([r[key] for r in results])), 4)
            if key in LATENCY_STATISTICS
            else value
            for key, value in first.items()
        }
        combined["runs"] = [_p50_p99(r) for r in results]
        combined["spread"] = {
            key: [min(r[key] for r in results), max(r[key] for r in results)]
            for key in ("p50", "p99")
        }
        return combined
    if isinstance(first, dict):
        return {key: combine_runs([r[key] for r in results]) for key in first}
    if isinstance(first, list):
        return [combine_runs(list(items)) for items in zip(*results, strict=True)]
    return first
