"""A bare zenoh relay: the floor the rig's pipeline is measured against.

Each relay stands in for one service of the contact → orient chain and does nothing but pass an
event on: it reads one fixed-size packet from a TCP socket (as the whiskers service reads the
board) or takes one sample off a key, and puts a payload of the given size (the size of that
service's real message) on the next key, straight from zenoh's callback, with the same QoS as the
rig's outlets (BLOCK, reliable). The first 8 bytes carry the event id through the chain.

With `--paced-hz` it has no source: it puts a numbered payload at that steady rate, the floor of
a service that publishes a stream (the whisker stream bench sets it beside the whiskers service).

    python -m bellabot.bench.relay --connect EP --from-tcp PORT --packet-size B --to-key K --size N
    python -m bellabot.bench.relay --connect EP --from-key K1 --to-key K2 --size N
    python -m bellabot.bench.relay --connect EP --paced-hz 500 --to-key K --size N
"""

from __future__ import annotations

import argparse
import socket
import threading
import time

import zenoh

from bellabot.bench.harness import add_zenoh_flags, zenoh_settings_of
from bellabot.common.runtime.service import declare_publisher
from bellabot.common.runtime.session import session_config
from bellabot.common.runtime.signals import set_on_signals
from bellabot.common.wire import topics

ID_BYTES = 8


def padded(event_id: bytes, size: int) -> bytes:
    return event_id + bytes(max(0, size - len(event_id)))


def publish_paced(
    publisher: zenoh.Publisher, rate_hz: float, size: int, stop: threading.Event
) -> None:
    """Put numbered payloads at rate_hz on absolute deadlines (no drift) until stopped."""
    period = 1.0 / rate_hz
    started = time.monotonic()
    sent = 0
    while not stop.is_set():
        publisher.put(padded(sent.to_bytes(ID_BYTES, "little"), size))
        sent += 1
        delay = started + sent * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    add_zenoh_flags(parser)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--from-tcp", type=int)
    source.add_argument("--from-key")
    source.add_argument("--paced-hz", type=float)
    parser.add_argument("--packet-size", type=int, default=0)
    parser.add_argument("--to-key", required=True)
    parser.add_argument("--size", type=int, required=True)
    args = parser.parse_args()
    stop = threading.Event()
    set_on_signals(stop)
    settings = zenoh_settings_of(args)
    with zenoh.open(session_config(settings)) as session:
        publisher = declare_publisher(session, topics.BENCH_FLOOR, args.to_key)
        if args.from_key is not None:
            session.declare_subscriber(
                args.from_key,
                lambda sample: publisher.put(padded(bytes(sample.payload)[:ID_BYTES], args.size)),
            )
            stop.wait()
            return
        if args.paced_hz is not None:
            publish_paced(publisher, args.paced_hz, args.size, stop)
            return
        with socket.create_connection(("127.0.0.1", args.from_tcp)) as connection:
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            connection.settimeout(0.5)
            pending = bytearray()
            while not stop.is_set():
                try:
                    chunk = connection.recv(65536)
                except TimeoutError:
                    continue
                if not chunk:
                    return
                pending += chunk
                while len(pending) >= args.packet_size:
                    packet = bytes(pending[: args.packet_size])
                    del pending[: args.packet_size]
                    publisher.put(padded(packet[:ID_BYTES], args.size))


if __name__ == "__main__":
    main()
