"""The tests' TCP proxy (tests/tcp_proxy.py) does what the network fault tests rely on: it
forwards both ways in order, delays each chunk each way, and holds everything through a stall."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from support import free_port

PROXY = Path(__file__).resolve().parents[1] / "tcp_proxy.py"


@contextmanager
def echo_server() -> Iterator[int]:
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def serve() -> None:
        connection, _ = listener.accept()
        with connection:
            while data := connection.recv(4096):
                connection.sendall(data)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield port
    finally:
        listener.close()


class Proxy:
    def __init__(self, target_port: int) -> None:
        self.port = free_port()
        self.process = subprocess.Popen(
            [
                sys.executable,
                str(PROXY),
                "127.0.0.1",
                str(self.port),
                "127.0.0.1",
                str(target_port),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.process.stdout is not None and self.process.stdout.readline() == "ready\n"

    def say(self, command: str) -> None:
        assert self.process.stdin is not None and self.process.stdout is not None
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()
        assert self.process.stdout.readline() == "ok\n"

    def close(self) -> None:
        self.process.kill()
        self.process.wait(5.0)


def round_trip(client: socket.socket, data: bytes) -> float:
    started = time.monotonic()
    client.sendall(data)
    received = b""
    while len(received) < len(data):
        received += client.recv(4096)
    assert received == data
    return time.monotonic() - started


def test_the_proxy_forwards_in_order_delays_and_holds_through_a_stall() -> None:
    with echo_server() as port:
        proxy = Proxy(port)
        try:
            client = socket.create_connection(("127.0.0.1", proxy.port), timeout=10.0)
            with client:
                assert round_trip(client, b"plain") < 0.5
                proxy.say("delay 0.05")
                assert round_trip(client, b"slow") >= 0.1, "50 ms each way"
                proxy.say("delay 0")
                proxy.say("stall 1.0")
                assert round_trip(client, bytes(range(256)) * 40) >= 0.9, "held through the stall"
                assert round_trip(client, b"after") < 0.5
        finally:
            proxy.close()
