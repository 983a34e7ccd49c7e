"""A user-space TCP proxy that makes a link slow or stall, as Toxiproxy does: this kernel has no
netem qdisc, so the test hosts' zenoh links go through this where a test needs delay.

    python tests/tcp_proxy.py LISTEN_HOST LISTEN_PORT TARGET_HOST TARGET_PORT

Prints `ready` once it listens, then takes commands on stdin, one per line:
`delay S` (every chunk, each way, forwarded S seconds after it arrived), `stall S` (nothing
forwarded for S seconds from now; what arrives meanwhile is held and sent after, in order) and
`exit`. Each command is answered `ok`. Order is kept within each direction.
"""

from __future__ import annotations

import asyncio
import sys
import time
from dataclasses import dataclass

CHUNK_B = 65536


@dataclass
class Faults:
    delay_s: float = 0.0
    stall_until: float = 0.0


async def pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, faults: Faults) -> None:
    """One direction: chunks read as they come, each written once its time has come."""
    held: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

    async def read() -> None:
        while chunk := await reader.read(CHUNK_B):
            held.put_nowait((time.monotonic() + faults.delay_s, chunk))
        held.put_nowait((0.0, b""))

    async def write() -> None:
        while True:
            due, chunk = await held.get()
            if not chunk:
                break
            wait = max(due, faults.stall_until) - time.monotonic()
            while wait > 0:
                await asyncio.sleep(wait)
                wait = max(due, faults.stall_until) - time.monotonic()
            writer.write(chunk)
            await writer.drain()

    try:
        await asyncio.gather(read(), write())
    except (ConnectionError, OSError):
        pass
    finally:
        writer.close()


async def serve(listen: tuple[str, int], target: tuple[str, int], faults: Faults) -> None:
    async def on_client(
        client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter
    ) -> None:
        try:
            upstream_reader, upstream_writer = await asyncio.open_connection(*target)
        except OSError:
            client_writer.close()
            return
        await asyncio.gather(
            pipe(client_reader, upstream_writer, faults),
            pipe(upstream_reader, client_writer, faults),
        )

    server = await asyncio.start_server(on_client, *listen)
    print("ready", flush=True)
    loop = asyncio.get_running_loop()
    async with server:
        while line := await loop.run_in_executor(None, sys.stdin.readline):
            command, _, value = line.strip().partition(" ")
            if command == "delay":
                faults.delay_s = float(value)
            elif command == "stall":
                faults.stall_until = time.monotonic() + float(value)
            elif command == "exit":
                break
            print("ok", flush=True)


def main() -> None:
    listen_host, listen_port, target_host, target_port = sys.argv[1:5]
    asyncio.run(serve((listen_host, int(listen_port)), (target_host, int(target_port)), Faults()))


if __name__ == "__main__":
    main()
