"""Whisker-stream throughput: the real whiskers service between an emulated board and zenoh.

Run: `python -m bellabot.bench.stream [--quick]`; prints the bench.json section as one JSON line.

Setup per point: a zenoh router (its own process), a SensorBoardEmulator in this process on a
raw TCP link, the whiskers service as its own process (`bellabot run whiskers`, which opens the
board and starts the stream by itself), and a subscriber here on `whiskers/stream`. Once frames
flow, the bench records a baseline and arms the detector, so every frame also goes through contact
detection as during a trial (the constant test signal stays below its thresholds: no contact).

The window is defined by the board's sequence numbers, so the accounting is exact: it covers the
frames with seq in [s0, s1), where s0 and s1 are the board's frames-sent count at the window's
start and end (the board numbers frames 0, 1, 2, ... and no fault drops any here). After the window
we wait until a frame with seq >= s1 arrives (the stream is ordered, so everything of the window
that will ever arrive has arrived); then `received` counts the window's frames seen on zenoh and
`lost` adds up the sequence gaps inside the window, both edges included. Any duplicate or
reordering would break `received + lost == sent`.

CPU % is the whiskers process's utime+stime over the window from /proc/PID/stat, in % of one core.
A sweep point counts as sustained when nothing was lost and the board really ran at >= 95 % of its
nominal rate (the emulator shares this process with the subscriber). Sweeps stop at the first
point that is not sustained. headroom = max(max_whiskers_zero_loss / 20, max_rate_hz_zero_loss /
500): how far one dimension of the load can grow beyond the rig's 500 Hz × 20 whiskers.
The machine has two cores shared by the router, this process and the service, so other load on
it shows up as loss or CPU here; take figures on a quiet machine.

Beside the service, the same window is measured on a bare zenoh publisher of payloads of the
stream message's size at 500 Hz (`bare_publisher`): zenoh's own cost of the stream, the floor the
service's CPU is set against.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from bellabot.bench.board import WHISKERS
from bellabot.bench.harness import BenchError, Processes, cpu_seconds, wait_for
from bellabot.common.devices.sensor_board.emulator import SensorBoardEmulator
from bellabot.common.devices.transport import ByteLinkServer
from bellabot.common.runtime.service import declare_publisher
from bellabot.common.runtime.session import Mode, ZenohSettings, free_port, open_when_reachable
from bellabot.common.science.geometry import load_array_spec
from bellabot.common.wire import topics
from bellabot.common.wire.codec import DecodeError, encode
from bellabot.common.wire.commands import CommandStamper, tool_stamper
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import (
    WhiskerFrameMsg,
    WhiskersCmdMsg,
    WhiskersCommand,
    WhiskersStatusMsg,
)

RIG = "bench"
BASE_RATE_HZ = 500
BASE_WHISKERS = WHISKERS
CPU_TARGET_PERCENT = 8.0
# The stage key of the bare paced publisher (the stream's floor), beside the relay chain's 1-4.
BARE_STREAM_STAGE = "stream"
WHISKER_SWEEP = (40, 80, 160, 255)
RATE_SWEEP_HZ = (1000, 2000, 5000, 10000)
QUICK_WHISKER_SWEEP = (255,)
QUICK_RATE_SWEEP_HZ = (5000,)
BASE_WINDOW_S = 10.0
SWEEP_WINDOW_S = 3.0
QUICK_BASE_WINDOW_S = 3.0
QUICK_SWEEP_WINDOW_S = 1.5
# Frames right after the first one are left out: connection set-up, first-call costs.
WARM_UP_S = 0.5
# A point whose board ran slower than this fraction of its nominal rate did not test that rate.
MIN_RATE_FRACTION = 0.95
STARTUP_TIMEOUT_S = 30.0
# Baseline length before arming; the constant test signal stays below its thresholds.
BASELINE_S = 0.2
COMMAND_TIMEOUT_S = 10.0
# A command is sent again if its status has not come back in this long (a put may precede routing).
COMMAND_RETRY_S = 1.0
DRAIN_TIMEOUT_S = 3.0

Progress = Callable[[str], None]
now = time.monotonic


@dataclass(frozen=True)
class Point:
    whiskers: int
    rate_hz: int
    seconds: float
    sent: int
    received: int
    lost: int
    achieved_rate_hz: float
    cpu_percent: float
    link_dropped_chunks: int
    detector_armed: bool  # still armed at the end: no contact was called on the test signal

    @property
    def loss(self) -> float:
        return self.lost / self.sent if self.sent else 0.0

    @property
    def sustained(self) -> bool:
        return self.lost == 0 and self.achieved_rate_hz >= MIN_RATE_FRACTION * self.rate_hz

    def summary(self) -> dict:
        return {
            "whiskers": self.whiskers,
            "rate_hz": self.rate_hz,
            "lost": self.lost,
            "loss": self.loss,
            "whiskers_cpu_percent": round(self.cpu_percent, 2),
            "frames_sent": self.sent,
            "frames_received": self.received,
            "achieved_rate_hz": round(self.achieved_rate_hz, 1),
            "link_dropped_chunks": self.link_dropped_chunks,
            "detector_armed": self.detector_armed,
        }


def window_accounting(seqs: list[int], start: int, end: int) -> tuple[int, int]:
    """(received, lost) for the frames with seq in [start, end), from seqs in arrival order.

    Lost frames are summed from the gaps (before the first, between, after the last), so the
    two numbers are independent counts that add up to end - start only for a clean stream.
    """
    received = 0
    lost = 0
    expected = start
    for seq in seqs:
        if not start <= seq < end:
            continue
        received += 1
        if seq > expected:
            lost += seq - expected
        expected = max(expected, seq + 1)
    return received, lost + (end - expected)


class StreamCounter:
    """Subscriber callback: the seq of every frame, read with msgpack alone so that counting
    10 kHz costs this process little; the first frame of each point is fully validated."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seqs: list[int] = []
        self._first: bytes | None = None

    def __call__(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            seq = msgpack.unpackb(payload)["seq"]
        except (ValueError, KeyError, TypeError):
            return  # not a frame: it counts as lost
        with self._lock:
            self._seqs.append(seq)
            if self._first is None:
                self._first = payload

    def reset(self) -> None:
        with self._lock:
            self._seqs = []
            self._first = None

    def seqs(self) -> list[int]:
        with self._lock:
            return list(self._seqs)

    def first_frame(self) -> WhiskerFrameMsg | None:
        with self._lock:
            first = self._first
        return None if first is None else topics.WHISKER_STREAM.decode(first)

    def seen_at_least(self, seq: int) -> bool:
        with self._lock:
            return bool(self._seqs) and max(self._seqs[-64:]) >= seq


class StatusWatch:
    """Subscriber callback keeping the whiskers service's latest status."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: WhiskersStatusMsg | None = None

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            status = topics.WHISKERS_STATUS.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with self._lock:
            self._latest = status

    def latest(self) -> WhiskersStatusMsg | None:
        with self._lock:
            return self._latest

    def reset(self) -> None:
        with self._lock:
            self._latest = None


def constant_sample(n_whiskers: int) -> Callable[[], tuple[np.ndarray, np.ndarray]]:
    """A cheap sample(): fixed, plausible Hall counts and angles, so the board costs little."""
    rng = np.random.default_rng(0)
    hall = rng.integers(-400, 400, size=(n_whiskers, 2)).astype(np.int16)
    angle_deg = rng.uniform(-30.0, 30.0, size=n_whiskers)
    return lambda: (hall, angle_deg)


@contextmanager
def board(n_whiskers: int, rate_hz: int) -> Iterator[tuple[SensorBoardEmulator, ByteLinkServer]]:
    """An emulated board on a raw TCP loopback link (no pty), stopped whatever happens."""
    link = ByteLinkServer(pty=False, tcp=True)
    emulator = SensorBoardEmulator(n_whiskers, constant_sample(n_whiskers), rate_hz, link=link)
    emulator.start()
    try:
        yield emulator, link
    finally:
        emulator.stop()


@dataclass
class BenchNet:
    """The bench's side of the rig network: its session, stream counter and status watch."""

    workdir: Path
    endpoint: str
    session: zenoh.Session
    counter: StreamCounter
    status: StatusWatch
    keys: RigKeys
    # `whiskers/cmd` with the table's QoS (block: a command must arrive), as the orchestrator's.
    commands: zenoh.Publisher
    stamper: CommandStamper = field(default_factory=lambda: tool_stamper("bench"))

    def command(
        self, command: WhiskersCommand, request_id: int, done: Callable[[WhiskersStatusMsg], bool]
    ) -> None:
        """Send a whiskers command until a status with its request id satisfies done()."""
        message = WhiskersCmdMsg(command=command, request_id=request_id, duration_s=BASELINE_S)
        deadline = time.monotonic() + COMMAND_TIMEOUT_S
        while time.monotonic() < deadline:
            self.commands.put(encode(self.stamper.stamp(message)))
            retry_at = min(deadline, time.monotonic() + COMMAND_RETRY_S)
            while time.monotonic() < retry_at:
                status = self.status.latest()
                if status is not None and status.request_id == request_id and done(status):
                    return
                time.sleep(0.01)
        raise BenchError(f"whiskers did not confirm {command.value} in {COMMAND_TIMEOUT_S} s")

    def arm(self) -> None:
        """Baseline, then arm: the detector then runs on every frame, as during a trial."""
        self.command(WhiskersCommand.BASELINE, 1, lambda status: status.baseline_ready)
        self.command(WhiskersCommand.ARM, 2, lambda status: status.armed)


def measure_point(net: BenchNet, n_whiskers: int, rate_hz: int, seconds: float) -> Point:
    """One (whiskers, rate) point with a fresh board and a fresh, armed whiskers process."""
    net.counter.reset()
    net.status.reset()
    folder = net.workdir / f"whiskers-{n_whiskers}-{rate_hz}"
    folder.mkdir()
    processes = Processes(folder)
    with board(n_whiskers, rate_hz) as (emulator, link):
        try:
            head = folder / "head.json"
            head.write_text(load_array_spec().resized(n_whiskers).model_dump_json())
            board_link = {"type": "socket", "host": "127.0.0.1", "port": link.tcp_port}
            config = {"rig": RIG, "board": board_link, "array": str(head)}
            pid = processes.service("whiskers", config, ["--connect", net.endpoint]).pid

            def first_frame_seen() -> bool:
                processes.check_alive()
                return net.counter.seen_at_least(0)

            wait_for(first_frame_seen, STARTUP_TIMEOUT_S, "the first frame")
            first = net.counter.first_frame()
            if first is None or len(first.hall) != n_whiskers:
                raise BenchError(f"first frame is not a {n_whiskers}-whisker frame: {first}")
            net.arm()
            time.sleep(WARM_UP_S)
            start_seq, cpu_start, t_start = emulator.frames_sent, cpu_seconds(pid), now()
            time.sleep(seconds)
            end_seq, cpu_end, t_end = emulator.frames_sent, cpu_seconds(pid), now()
            dropped = link.dropped_chunks
            deadline = now() + DRAIN_TIMEOUT_S
            while not net.counter.seen_at_least(end_seq) and now() < deadline:
                time.sleep(0.01)
            status = net.status.latest()
        finally:
            processes.close()
    received, lost = window_accounting(net.counter.seqs(), start_seq, end_seq)
    wall = t_end - t_start
    return Point(
        whiskers=n_whiskers,
        rate_hz=rate_hz,
        seconds=wall,
        sent=end_seq - start_seq,
        received=received,
        lost=lost,
        achieved_rate_hz=(end_seq - start_seq) / wall,
        cpu_percent=100.0 * (cpu_end - cpu_start) / wall,
        link_dropped_chunks=dropped,
        detector_armed=status is not None and status.armed,
    )


@contextmanager
def bench_net(workdir: Path) -> Iterator[BenchNet]:
    """A router process and this process's session with its two subscribers, all closed after."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = RigKeys(RIG)
    processes = Processes(workdir)
    processes.router(endpoint, RIG)
    try:
        settings = ZenohSettings(Mode.CLIENT, connect=(endpoint,))
        with open_when_reachable(settings, STARTUP_TIMEOUT_S) as session:
            commands = declare_publisher(session, topics.WHISKERS_CMD, keys.whiskers_cmd)
            net = BenchNet(
                workdir, endpoint, session, StreamCounter(), StatusWatch(), keys, commands
            )
            stream = session.declare_subscriber(keys.whisker_stream, net.counter)
            status = session.declare_subscriber(keys.whiskers_status, net.status)
            try:
                yield net
            finally:
                status.undeclare()
                stream.undeclare()
                commands.undeclare()
    finally:
        processes.close()


def sweep(run: Callable[[int], Point], values: tuple[int, ...], points: list[Point]) -> int | None:
    """Run points in increasing load until one is not sustained; the last sustained value."""
    best = None
    for value in values:
        point = run(value)
        points.append(point)
        if not point.sustained:
            break
        best = value
    return best


def stream_payload_bytes(n_whiskers: int) -> int:
    """The size of one encoded stream message of n whiskers, as the whiskers service sends it."""
    frame = WhiskerFrameMsg(
        seq=2**31,
        t_device_us=2**40,
        t_ns=time.time_ns(),
        hall=[[-1234, 1234]] * n_whiskers,
        angle_deg=[12.345678] * n_whiskers,
    )
    return len(encode(frame))


def measure_bare_publisher(net: BenchNet, rate_hz: int, size: int, seconds: float) -> dict:
    """The floor of the whiskers service's CPU: a bare process (bench/relay.py --paced-hz) that
    only puts payloads of the stream's size at the stream's rate on the same router, no serial
    link, decoding or detection; its CPU share over the same kind of window."""
    folder = net.workdir / "bare-publisher"
    folder.mkdir()
    processes = Processes(folder)
    arrived = threading.Event()
    watch = net.session.declare_subscriber(
        net.keys.bench_floor(BARE_STREAM_STAGE), lambda _sample: arrived.set()
    )
    try:
        pid = processes.start(
            "bare-publisher",
            [
                "-m", "bellabot.bench.relay", "--connect", net.endpoint,
                "--paced-hz", str(rate_hz), "--to-key", net.keys.bench_floor(BARE_STREAM_STAGE),
                "--size", str(size),
            ],
        ).pid  # fmt: skip

        def publishing() -> bool:
            processes.check_alive()
            return arrived.is_set()

        wait_for(publishing, STARTUP_TIMEOUT_S, "the bare publisher's first payload")
        time.sleep(WARM_UP_S)
        cpu_start, t_start = cpu_seconds(pid), now()
        time.sleep(seconds)
        cpu_end, t_end = cpu_seconds(pid), now()
        processes.check_alive()
    finally:
        watch.undeclare()
        processes.close()
    return {
        "cpu_percent": round(100.0 * (cpu_end - cpu_start) / (t_end - t_start), 2),
        "rate_hz": rate_hz,
        "payload_bytes": size,
        "seconds": round(t_end - t_start, 3),
        "what": (
            "a bare zenoh client putting payloads of the stream message's size at the stream's "
            "rate, BLOCK and reliable as the rig's outlets (bench/relay.py --paced-hz): zenoh's "
            "own cost of the stream, which the whiskers service cannot go below"
        ),
    }


def measure(progress: Progress | None = None, quick: bool = False) -> dict:
    """Base point (500 Hz × 20), then the whisker-count and rate sweeps; the bench.json section."""
    say = progress or (lambda line: None)
    base_s = QUICK_BASE_WINDOW_S if quick else BASE_WINDOW_S
    sweep_s = QUICK_SWEEP_WINDOW_S if quick else SWEEP_WINDOW_S
    with (
        tempfile.TemporaryDirectory(prefix="bellabot-bench-stream-") as tmp,
        bench_net(Path(tmp)) as net,
    ):

        def run(n_whiskers: int, rate_hz: int, seconds: float) -> Point:
            point = measure_point(net, n_whiskers, rate_hz, seconds)
            say(
                f"stream {n_whiskers} whiskers @ {rate_hz} Hz: {point.received}/{point.sent} "
                f"frames, lost {point.lost}, whiskers CPU {point.cpu_percent:.1f} %"
            )
            return point

        base = run(BASE_WHISKERS, BASE_RATE_HZ, base_s)
        points = [base]
        max_whiskers = max_rate = 0
        if base.sustained:
            whiskers = sweep(
                lambda n: run(n, BASE_RATE_HZ, sweep_s),
                QUICK_WHISKER_SWEEP if quick else WHISKER_SWEEP,
                points,
            )
            rates = sweep(
                lambda rate: run(BASE_WHISKERS, rate, sweep_s),
                QUICK_RATE_SWEEP_HZ if quick else RATE_SWEEP_HZ,
                points,
            )
            max_whiskers = whiskers or BASE_WHISKERS
            max_rate = rates or BASE_RATE_HZ
        bare = measure_bare_publisher(
            net, BASE_RATE_HZ, stream_payload_bytes(BASE_WHISKERS), base_s
        )
        say(f"bare publisher @ {BASE_RATE_HZ} Hz: CPU {bare['cpu_percent']:.1f} %")
    return {
        "stream": {
            "rate_hz": BASE_RATE_HZ,
            "whiskers": BASE_WHISKERS,
            "seconds": round(base.seconds, 3),
            "frames_sent": base.sent,
            "frames_received": base.received,
            "lost": base.lost,
            "loss": base.loss,
            "whiskers_cpu_percent": round(base.cpu_percent, 2),
            "cpu_target_percent": CPU_TARGET_PERCENT,
            "detector_armed": base.detector_armed,
            "max_whiskers_zero_loss": max_whiskers,
            "max_rate_hz_zero_loss": max_rate,
            "headroom": max(max_whiskers / BASE_WHISKERS, max_rate / BASE_RATE_HZ),
            "points": [point.summary() for point in points],
            "bare_publisher": bare,
        }
    }


def main() -> None:
    parser = argparse.ArgumentParser(description="Whisker-stream throughput bench.")
    parser.add_argument("--quick", action="store_true", help="Short windows, fewer points.")
    args = parser.parse_args()
    result = measure(lambda line: sys.stderr.write(line + "\n"), quick=args.quick)
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
