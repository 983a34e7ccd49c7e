"""Sensor board: COBS/CRC framing, stream messages, driver against the emulator (pty, socket)."""

from __future__ import annotations

import contextlib
import os
import random
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from cobs import cobs
from support import free_port, wait_until

from bellabot.common.devices.framing import (
    FrameError,
    PacketSplitter,
    crc16_ccitt_false,
    decode_packet,
    encode_packet,
)
from bellabot.common.devices.sensor_board import codec as sensor_board
from bellabot.common.devices.sensor_board.codec import (
    SensorCommand,
    SensorCommandError,
    SensorErrorCode,
    SensorFrame,
)
from bellabot.common.devices.sensor_board.driver import (
    LinkCounters,
    SensorBoardDriver,
    SensorLinkError,
)
from bellabot.common.devices.sensor_board.emulator import SensorBoardEmulator, flip_payload_bit
from bellabot.common.devices.transport import ByteLinkServer

pytestmark = pytest.mark.timeout(20)

N_WHISKERS = 20
RATE_HZ = 500.0


class RecordingSampler:
    """sample() for the emulator: fresh random values per call, remembered by call index.

    The emulator assigns sequence number k to its k-th sample() call, so a received frame
    can be checked against exactly the values that produced it.
    """

    def __init__(self, n: int, seed: int = 7) -> None:
        self._rng = np.random.default_rng(seed)
        self._n = n
        self._lock = threading.Lock()
        self.samples: list[tuple[np.ndarray, np.ndarray]] = []

    def __call__(self) -> tuple[np.ndarray, np.ndarray]:
        hall = self._rng.integers(-32767, 32768, size=(self._n, 2))
        angle = self._rng.uniform(-90.0, 90.0, size=self._n)
        with self._lock:
            self.samples.append((hall, angle))
        return hall, angle

    def sample(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return self.samples[index]


class FrameLog:
    """on_frame callback that keeps every frame and its host timestamp."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frames: list[tuple[SensorFrame, int]] = []

    def __call__(self, frame: SensorFrame, t_host_ns: int) -> None:
        with self._lock:
            self._frames.append((frame, t_host_ns))

    def count(self) -> int:
        with self._lock:
            return len(self._frames)

    def snapshot(self) -> list[tuple[SensorFrame, int]]:
        with self._lock:
            return list(self._frames)


@dataclass
class Rig:
    link: ByteLinkServer
    board: SensorBoardEmulator
    sampler: RecordingSampler
    frames: FrameLog
    driver: SensorBoardDriver

    def counters(self) -> LinkCounters:
        return self.driver.counters()


@pytest.fixture(params=["pty", "tcp"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    link = ByteLinkServer(pty=request.param == "pty", tcp=request.param == "tcp")
    sampler = RecordingSampler(N_WHISKERS)
    board = SensorBoardEmulator(N_WHISKERS, sampler, RATE_HZ, link=link)
    board.start()
    frames = FrameLog()
    driver = SensorBoardDriver(link.url, on_frame=frames, reconnect_backoff_s=0.05)
    driver.open()
    yield Rig(link, board, sampler, frames, driver)
    driver.close()
    board.stop()


# --- framing -------------------------------------------------------------------------------


def test_crc_is_ccitt_false() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1  # catalogue check value


def test_packet_round_trip_keeps_zero_only_as_delimiter() -> None:
    rng = random.Random(3)
    payloads = [b"\x00", b"\x00" * 300, bytes(range(256)) * 2, b"\x80"]
    payloads += [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 600))) for _ in range(50)]
    for payload in payloads:
        packet = encode_packet(payload)
        assert packet.endswith(b"\x00")
        assert b"\x00" not in packet[:-1]
        assert decode_packet(packet) == payload
        assert decode_packet(packet[:-1]) == payload


def test_crc_is_appended_big_endian() -> None:
    body = cobs.decode(encode_packet(b"123456789")[:-1])
    assert body == b"123456789\x29\xb1"


@pytest.mark.parametrize(
    ("encoded", "kind"),
    [
        (b"", "short"),
        (b"\x00", "short"),
        (cobs.encode(b"\x01\x02"), "short"),
        (b"\x05\x01\x02", "cobs"),
        (flip_payload_bit(encode_packet(b"\x80hello"), 3), "crc"),
        (flip_payload_bit(encode_packet(b"\x80hello"), 6, bit=7), "crc"),
    ],
)
def test_decode_errors_name_their_kind(encoded: bytes, kind: str) -> None:
    with pytest.raises(FrameError) as caught:
        decode_packet(encoded)
    assert caught.value.kind == kind


def test_splitter_reassembles_packets_from_arbitrary_chunks() -> None:
    rng = random.Random(5)
    payloads = [bytes([i]) * (i % 40 + 1) for i in range(60)]
    stream = b"".join(encode_packet(p) for p in payloads)
    splitter = PacketSplitter()
    decoded = []
    position = 0
    while position < len(stream):
        size = rng.choice([1, 2, 3, 17, 131, 500])
        decoded += [decode_packet(p) for p in splitter.feed(stream[position : position + size])]
        position += size
    assert decoded == payloads


def test_splitter_resyncs_at_next_delimiter_after_garbage() -> None:
    splitter = PacketSplitter()
    packets = splitter.feed(b"\x13\x37\x42" + encode_packet(b"first") + encode_packet(b"second"))
    assert len(packets) == 2
    with pytest.raises(FrameError):
        decode_packet(packets[0])
    assert decode_packet(packets[1]) == b"second"


def test_splitter_discards_runs_too_long_to_be_packets() -> None:
    splitter = PacketSplitter(max_packet_bytes=256)
    assert splitter.feed(b"\x01" * 300) == []
    assert splitter.feed(b"\x01" * 300) == []
    packets = splitter.feed(b"\x01\x00" + encode_packet(b"after noise"))
    assert splitter.overflows == 1
    assert [decode_packet(p) for p in packets] == [b"after noise"]


# --- transport -----------------------------------------------------------------------------


def test_link_drops_whole_chunks_instead_of_blocking_when_nobody_reads() -> None:
    link = ByteLinkServer(pty=True)
    link.start(lambda data: None)
    packet = encode_packet(b"\x80" + bytes(range(1, 131)))
    try:
        started = time.monotonic()
        for _ in range(2000):  # 270 kB, far beyond what the pty buffers hold
            link.send(packet)
        assert time.monotonic() - started < 2.0
        assert link.dropped_chunks > 0
    finally:
        link.close()


def test_an_end_nobody_reads_costs_the_sender_no_write_until_it_drains() -> None:
    """Once a host stops reading, the sender drops its chunks without a write to that end (a
    failing syscall per frame on the world's thread); the I/O thread finishes the cut chunk
    once the end drains, and whole chunks flow again."""
    link = ByteLinkServer(pty=True)
    link.start(lambda data: None)
    packet = encode_packet(b"\x80" + bytes(range(1, 131)))
    writes = 0
    try:
        end = link._pty
        assert end is not None and link.pty_path is not None
        write = end.write

        def counted(data: bytes) -> int:
            nonlocal writes
            writes += 1
            return write(data)

        end.write = counted
        for _ in range(2000):  # far beyond what the pty buffers hold
            link.send(packet)
        assert link.dropped_chunks > 0
        full = writes
        for _ in range(500):
            link.send(packet)
        assert writes == full, "the sender kept writing to an end nobody reads"
        host = os.open(link.pty_path, os.O_RDONLY | os.O_NONBLOCK)
        try:
            splitter = PacketSplitter()
            received: list[bytes] = []

            def drained() -> bool:
                with contextlib.suppress(BlockingIOError):
                    received.extend(splitter.feed(os.read(host, 65536)))
                return not end.pending

            assert wait_until(drained, 5.0), "the cut chunk was never finished"
            marker = encode_packet(b"\x80marker")
            link.send(marker)

            def arrived() -> bool:
                with contextlib.suppress(BlockingIOError):
                    received.extend(splitter.feed(os.read(host, 65536)))
                return bool(received) and decode_packet(received[-1]) == b"\x80marker"

            assert wait_until(arrived, 5.0), "whole chunks did not flow again"
        finally:
            os.close(host)
    finally:
        link.close()


def test_tcp_link_without_client_drops_every_chunk() -> None:
    link = ByteLinkServer(pty=False, tcp=True)
    link.start(lambda data: None)
    try:
        for _ in range(3):
            link.send(b"\x01\x00")
        assert link.dropped_chunks == 3
    finally:
        link.close()


# --- messages ------------------------------------------------------------------------------


def test_stream_frame_byte_layout() -> None:
    frame = SensorFrame(
        seq=0x01020304,
        t_device_us=0x1122334455,
        hall=np.array([[1, -2], [32767, -32767]], dtype=np.int16),
        angle_deg=np.array([12.34, -0.05]),
    )
    expected = struct.pack("<BIQB", 0x80, 0x01020304, 0x1122334455, 2)
    expected += struct.pack("<hhh", 1, -2, 1234) + struct.pack("<hhh", 32767, -32767, -5)
    assert sensor_board.pack_stream_frame(frame) == expected


def test_stream_frame_size_for_twenty_whiskers() -> None:
    assert sensor_board.stream_payload_size(20) == 14 + 20 * 6


def test_stream_frame_round_trip() -> None:
    rng = np.random.default_rng(11)
    hall = rng.integers(-32767, 32768, size=(N_WHISKERS, 2)).astype(np.int16)
    angle = rng.uniform(-300.0, 300.0, size=N_WHISKERS)
    frame = SensorFrame(seq=2**32 - 1, t_device_us=2**63, hall=hall, angle_deg=angle)
    decoded = sensor_board.unpack_stream_frame(sensor_board.pack_stream_frame(frame))
    assert (decoded.seq, decoded.t_device_us) == (2**32 - 1, 2**63)
    assert decoded.hall.dtype == np.int16
    np.testing.assert_array_equal(decoded.hall, hall)
    np.testing.assert_allclose(decoded.angle_deg, angle, rtol=0, atol=0.005)


@pytest.mark.parametrize(
    ("hall", "dtype", "angle"),
    [
        ([[32768, 0]], np.int32, [0.0]),
        ([[0, -32768]], np.int32, [0.0]),
        ([[0, -32768]], np.int16, [0.0]),
        ([[0, 0]], np.int16, [400.0]),
        ([[0, 0]], np.int16, [-400.0]),
        ([[0, 0]], np.int32, [float("nan")]),
        ([[0, 0]], np.int16, [float("-inf")]),
    ],
)
def test_stream_frame_refuses_values_the_wire_cannot_carry(
    hall: list, dtype: type, angle: list
) -> None:
    frame = SensorFrame(0, 0, np.array(hall, dtype=dtype), np.array(angle))
    with pytest.raises(ValueError):
        sensor_board.pack_stream_frame(frame)


def test_missing_frames_counts_across_wrap_and_ignores_resets() -> None:
    assert sensor_board.missing_frames(10, 10) == 0
    assert sensor_board.missing_frames(10, 13) == 3
    assert sensor_board.missing_frames(2**32 - 1, 1) == 2
    assert sensor_board.missing_frames(5000, 0) == 0


def test_board_side_command_parsing_refuses_unknown_and_bad_length() -> None:
    assert sensor_board.parse_command(bytes([0x03, 9])) == (9, SensorCommand.IDENTIFY)
    with pytest.raises(SensorCommandError) as unknown:
        sensor_board.parse_command(bytes([0x7E, 4]))
    assert (unknown.value.tag, unknown.value.code) == (4, SensorErrorCode.UNKNOWN_COMMAND)
    with pytest.raises(SensorCommandError) as long:
        sensor_board.parse_command(bytes([0x01, 5, 0]))
    assert long.value.code == SensorErrorCode.BAD_LENGTH


# --- driver against the emulator ----------------------------------------------------------


def test_identify(rig: Rig) -> None:
    identity = rig.driver.identify()
    assert identity.n_whiskers == N_WHISKERS
    assert identity.rate_hz == 500
    assert identity.firmware.startswith("bellabot-sensor-emulator")


def test_streamed_values_arrive_intact(rig: Rig) -> None:
    rig.driver.start_stream()
    assert wait_until(lambda: rig.frames.count() >= 100)
    frames = rig.frames.snapshot()
    for frame, _ in frames:
        hall, angle = rig.sampler.sample(frame.seq)
        np.testing.assert_array_equal(frame.hall, hall)
        np.testing.assert_allclose(frame.angle_deg, angle, rtol=0, atol=0.005)
    assert [f.seq for f, _ in frames] == list(
        range(frames[0][0].seq, frames[0][0].seq + len(frames))
    )
    counters = rig.counters()
    assert (counters.crc_errors, counters.framing_errors, counters.seq_gaps) == (0, 0, 0)


def test_stop_stream_is_acknowledged_by_the_board(rig: Rig) -> None:
    rig.driver.start_stream()
    assert rig.board.streaming
    rig.driver.stop_stream()
    assert not rig.board.streaming


def one_fault(
    rig: Rig,
    inject: Callable[[], None],
    counted: Callable[[LinkCounters], bool],
    frames_after: int = 50,
) -> LinkCounters:
    """Stream; once 20 frames came, inject one fault, wait until the driver counts it and
    `frames_after` more frames arrive: the counters then."""
    rig.driver.start_stream()
    assert wait_until(lambda: rig.frames.count() >= 20)
    inject()
    assert wait_until(lambda: counted(rig.counters()))
    after_fault = rig.frames.count()
    assert wait_until(lambda: rig.frames.count() >= after_fault + frames_after)
    return rig.counters()


def test_corrupt_frame_is_counted_and_stream_continues(rig: Rig) -> None:
    counters = one_fault(rig, rig.board.corrupt_next_frame, lambda c: c.crc_errors == 1)
    assert counters.crc_errors == 1
    assert counters.framing_errors == 0
    assert counters.seq_gaps == 1  # the corrupt frame is lost


def test_dropped_frame_is_one_sequence_gap(rig: Rig) -> None:
    counters = one_fault(rig, rig.board.drop_next_frame, lambda c: c.seq_gaps == 1)
    assert (counters.seq_gaps, counters.crc_errors) == (1, 0)


def test_driver_reconnects_after_unplug_and_stream_resumes(rig: Rig) -> None:
    counters = one_fault(
        rig, lambda: rig.link.unplug(0.3), lambda c: c.reconnects == 1, frames_after=100
    )
    assert counters.reconnects == 1
    assert rig.driver.identify().n_whiskers == N_WHISKERS


def _thread_cpu_s(name: str) -> float:
    thread = next(t for t in threading.enumerate() if t.name == name)
    assert thread.ident is not None
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def test_twenty_whiskers_stream_at_500_hz_without_errors() -> None:
    """Every frame of 2.2 s of the board's 500 Hz (by the board's own clock: the stamps a real
    board's timer puts on its samples), in order, none lost or corrupt, for a fraction of a core.
    The rate is read from the board's stamps, not from when frames reached the driver: on a busy
    machine a starved emulator delivers late and in bursts, which says nothing of the driver."""
    link = ByteLinkServer(pty=True)
    board = SensorBoardEmulator(N_WHISKERS, RecordingSampler(N_WHISKERS), RATE_HZ, link=link)
    board.start()
    frames = FrameLog()
    driver = SensorBoardDriver(link.url, on_frame=frames)
    try:
        driver.open()
        driver.start_stream()
        assert wait_until(lambda: frames.count() >= 10)
        cpu_start_s = _thread_cpu_s("bellabot-sensor-reader")
        wall_start_s = time.monotonic()
        first = frames.count()
        first_t_us = frames.snapshot()[-1][0].t_device_us
        assert wait_until(
            lambda: frames.snapshot()[-1][0].t_device_us - first_t_us >= 2.2e6, timeout_s=20
        )
        cpu_s = _thread_cpu_s("bellabot-sensor-reader") - cpu_start_s
        wall_s = time.monotonic() - wall_start_s
        received = [frame for frame, _ in frames.snapshot()[first - 1 :]]
        board_s = (received[-1].t_device_us - received[0].t_device_us) / 1e6
        rate_hz = (len(received) - 1) / board_s
        assert 495.0 <= rate_hz <= 505.0
        seqs = [frame.seq for frame in received]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert cpu_s / wall_s < 0.15
        counters = driver.counters()
        assert (counters.crc_errors, counters.framing_errors, counters.seq_gaps) == (0, 0, 0)
    finally:
        driver.close()
        board.stop()


def test_partial_packet_right_after_open_is_not_a_crc_error() -> None:
    link = ByteLinkServer(pty=True)
    link.start(lambda data: None)
    frames = FrameLog()
    driver = SensorBoardDriver(link.url, on_frame=frames)
    hall = np.zeros((2, 2), dtype=np.int16)
    packets = [
        encode_packet(sensor_board.pack_stream_frame(SensorFrame(seq, 0, hall, np.zeros(2))))
        for seq in range(3)
    ]
    try:
        driver.open()
        link.send(packets[0][7:])
        link.send(packets[1])
        link.send(flip_payload_bit(packets[2], 20))
        assert wait_until(lambda: driver.counters().crc_errors == 1)
        counters = driver.counters()
        assert (counters.partial_after_open, counters.frames) == (1, 1)
    finally:
        driver.close()
        link.close()


def test_failing_callback_is_counted_and_frames_keep_coming() -> None:
    link = ByteLinkServer(pty=True)
    board = SensorBoardEmulator(2, RecordingSampler(2), RATE_HZ, link=link)
    board.start()

    def broken_callback(frame: SensorFrame, t_host_ns: int) -> None:
        raise RuntimeError("consumer bug")

    driver = SensorBoardDriver(link.url, on_frame=broken_callback)
    try:
        driver.open()
        driver.start_stream()
        assert wait_until(lambda: driver.counters().callback_errors >= 20)
        counters = driver.counters()
        assert counters.frames - counters.callback_errors in (0, 1)  # one may be in flight
    finally:
        driver.close()
        board.stop()


def test_connect_closes_again_on_failure_so_the_next_connect_starts_afresh() -> None:
    port = free_port()
    frames = FrameLog()
    driver = SensorBoardDriver(f"socket://127.0.0.1:{port}", on_frame=frames)
    silent = ByteLinkServer(pty=False, tcp=True, tcp_port=port)
    silent.start(lambda data: None)
    try:
        with pytest.raises(SensorLinkError):
            driver.connect()
    finally:
        silent.close()
    link = ByteLinkServer(pty=False, tcp=True, tcp_port=port)
    board = SensorBoardEmulator(N_WHISKERS, RecordingSampler(N_WHISKERS), RATE_HZ, link=link)
    board.start()
    try:
        identity = driver.connect()
        assert identity.n_whiskers == N_WHISKERS
        assert wait_until(lambda: frames.count() >= 10), "connect starts the stream"
    finally:
        driver.close()
        board.stop()


@contextlib.contextmanager
def paced_board(
    whiskers: int = N_WHISKERS, frames_per_write: int = 1
) -> Iterator[tuple[SensorBoardEmulator, SensorBoardDriver, FrameLog, list[bytes]]]:
    """A board its owner paces (sample None) on TCP, the driver opened on it, the frames the
    driver receives, and every chunk the board writes to its link."""
    link = ByteLinkServer(tcp=True)
    writes: list[bytes] = []
    send = link.send

    def recorded(data: bytes) -> None:
        writes.append(data)
        send(data)

    link.send = recorded  # type: ignore[method-assign]
    board = SensorBoardEmulator(
        whiskers, None, RATE_HZ, link=link, frames_per_write=frames_per_write
    )
    board.start()
    frames = FrameLog()
    driver = SensorBoardDriver(link.url, on_frame=frames)
    try:
        driver.open()
        yield board, driver, frames, writes
    finally:
        driver.close()
        board.stop()


def test_a_board_paced_by_its_owner_sends_each_offered_sample_once_in_order_with_its_time() -> None:
    """The emulated rig's world thread paces the board (sample None): each sample it offers is
    one frame, in order, stamped with the time it was due, and a sample offered while the host
    has the stream off is not sent later."""
    sampler = RecordingSampler(N_WHISKERS)
    period_s = 1.0 / RATE_HZ
    with paced_board() as (board, driver, frames, _):
        start_s = time.monotonic()
        board.offer(*sampler(), start_s)
        driver.start_stream()
        assert wait_until(lambda: board.streaming)
        for index in range(1, 51):
            board.offer(*sampler(), start_s + index * period_s)
        assert wait_until(lambda: frames.count() >= 50)
        received = [frame for frame, _ in frames.snapshot()]
        assert len(received) == 50
        for index, frame in enumerate(received, start=1):
            hall, angle = sampler.sample(index)
            np.testing.assert_array_equal(frame.hall, hall)
            np.testing.assert_allclose(frame.angle_deg, angle, rtol=0, atol=0.005)
        assert [frame.seq for frame in received] == list(range(50))
        gaps_us = np.diff([frame.t_device_us for frame in received])
        assert np.all(np.abs(gaps_us - period_s * 1e6) <= 1), gaps_us


def test_a_board_paced_by_its_owner_sends_counts_as_its_adc_gives_them() -> None:
    """Whatever counts its owner offers (int16 as the sim's world makes them, or floats), the
    frame carries int16 counts within ±full scale: -32768 and beyond-scale floats are held at
    it, in-range floats rounded."""
    offered = [
        np.array([[-32768, 32767]], dtype=np.int16),
        np.array([[40000.4, -1e6]]),
        np.array([[12.6, -12.4]]),
    ]
    with paced_board(whiskers=1) as (board, driver, frames, _):
        driver.start_stream()
        assert wait_until(lambda: board.streaming)
        for index, hall in enumerate(offered):
            board.offer(hall, np.zeros(1), time.monotonic() + index / RATE_HZ)
        assert wait_until(lambda: frames.count() >= len(offered))
        received = [frame.hall.tolist() for frame, _ in frames.snapshot()]
        assert received == [[[-32767, 32767]], [[32767, -32767]], [[13, -12]]]


def test_a_board_writing_frames_in_pairs_sends_each_once_in_order_and_none_after_a_stop() -> None:
    """frames_per_write=2 (the sim's USB-bridge pairs): every two offered frames go out in one
    link write, each with its own sequence number and stamp; a frame still waiting for its pair
    when the host stops the stream is dropped, as a board not streaming drops its samples."""
    sampler = RecordingSampler(N_WHISKERS)
    period_s = 1.0 / RATE_HZ
    with paced_board(frames_per_write=2) as (board, driver, frames, writes):
        start_s = time.monotonic()
        driver.start_stream()
        assert wait_until(lambda: board.streaming)
        writes.clear()
        for index in range(7):
            board.offer(*sampler(), start_s + index * period_s)
        assert wait_until(lambda: frames.count() >= 6)
        assert [chunk.count(b"\x00") for chunk in writes] == [2, 2, 2]
        driver.stop_stream()
        assert wait_until(lambda: not board.streaming)
        board.offer(*sampler(), start_s + 7 * period_s)
        assert board.frames_sent == 6
        driver.start_stream()
        assert wait_until(lambda: board.streaming)
        for index in range(8, 10):
            board.offer(*sampler(), start_s + index * period_s)
        assert wait_until(lambda: frames.count() >= 8)
        received = [frame for frame, _ in frames.snapshot()]
        assert [frame.seq for frame in received] == [0, 1, 2, 3, 4, 5, 7, 8]
        for frame, index in zip(received, [0, 1, 2, 3, 4, 5, 8, 9], strict=True):
            np.testing.assert_array_equal(frame.hall, sampler.sample(index)[0])
        gaps_us = np.diff([frame.t_device_us for frame in received[:6]])
        assert np.all(np.abs(gaps_us - period_s * 1e6) <= 1), gaps_us
