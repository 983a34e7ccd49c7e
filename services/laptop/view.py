"""`bellabot view`: the rig live in Foxglove. A Foxglove WebSocket server (foxglove-sdk) on the
laptop bridges the rig's zenoh keys into Foxglove's channels (`scene.py`): the whiskers'
signals, contacts, the map's scene, the camera's view after each orient, the frame tree, the
learner and the services' health. Watch-only: it publishes nothing on zenoh and asks only the
map's belief (information, not control)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import resources
from pathlib import Path
from typing import Annotated

import foxglove
import typer
import zenoh

from bellabot.common.runtime.query import fetch_belief
from bellabot.common.wire.codec import DecodeError
from bellabot.common.wire.keys import RigKeys
from bellabot.services.cli.common import (
    RigOption,
    ZenohFlags,
    checked_rig,
    console,
    fail,
    with_zenoh_flags,
)
from bellabot.services.laptop import scene
from bellabot.services.laptop.catalog import decode_payload
from bellabot.services.laptop.commands import (
    RECORD_CONNECT_TIMEOUT_S,
    Received,
    open_session,
    resolved_keys,
    stop_on_signals,
    subscribe_all,
    undeclare,
)

log = logging.getLogger("bellabot.view")

DEFAULT_PORT = 8765
# The whole scene and frame tree are sent again this often, for clients that joined late (a
# Foxglove client sees only what is sent after it subscribed).
REFRESH_S = 1.0
# The panels for this view (deploy/foxglove/ in the repository; installed with the package).
LAYOUT = Path(str(resources.files("bellabot.deploy") / "foxglove" / "bellabot-layout.json"))


class LiveChannels:
    """Foxglove channels on one context, made once per topic; each message logged encoded, so
    the live server and `record` send the same bytes under the same schemas."""

    def __init__(self, context: foxglove.Context) -> None:
        self._context = context
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()
        self.sent = 0
        self.unsendable = 0

    def declare(self, topic: str) -> foxglove.Channel:
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                schema = scene.channel_schema(topic)
                channel = foxglove.Channel(
                    topic,
                    schema=foxglove.Schema(
                        name=schema.name, encoding=schema.encoding, data=schema.data
                    ),
                    message_encoding=schema.message_encoding,
                    context=self._context,
                )
                self._channels[topic] = channel
            return channel

    def send(self, rendered: list[scene.Rendered]) -> None:
        for item in rendered:
            try:
                data = scene.encoded(item)
            except ValueError as exc:
                self.unsendable += 1
                log.warning("view: %s: not sent: %s", item.topic, exc)
                continue
            self.declare(item.topic).log(data, log_time=item.log_time_ns)
            self.sent += 1


class Bridge:
    """Zenoh samples in, Foxglove messages out: one renderer behind a lock (zenoh calls back
    on several threads).

    The whisker stream (500 Hz) is decimated on arrival, by its arrival time on zenoh's thread,
    before anything decodes it: a frame not picked is counted as `skipped`, never validated; a
    picked frame is validated like every other message, and counted as `rejected` if bad (a
    bad frame takes its tick: the next good one waits for the next). No other key is
    decimated here (the renderer keeps the neck pose's frame tree at its own rate)."""

    def __init__(self, channels: LiveChannels, signal_hz: float = scene.DEFAULT_SIGNAL_HZ) -> None:
        self.channels = channels
        self.renderer = scene.Renderer(signal_hz=None)
        self.lock = threading.Lock()
        self._signals = scene.Decimator(signal_hz)
        self._signals_lock = threading.Lock()
        self.received = 0
        self.rejected = 0
        self.skipped = 0

    def on_sample(self, received: Received) -> None:
        key, payload, arrival_ns = received
        if scene.is_whisker_stream(key):
            with self._signals_lock:
                if not self._signals.takes(arrival_ns):
                    self.skipped += 1
                    return
        decoded = decode_payload(key, payload)
        if decoded.message is None:
            if decoded.kind is not None:
                self.rejected += 1
            return
        now = time.time_ns()
        with self.lock:
            self.received += 1
            rendered = self.renderer.render(decoded.message, now)
            self.channels.send(rendered)

    def refresh(self) -> None:
        now = time.time_ns()
        with self.lock:
            self.channels.send([self.renderer.scene(now), self.renderer.transforms(now)])


@contextmanager
def _server(host: str, port: int, context: foxglove.Context) -> Iterator[foxglove.WebSocketServer]:
    try:
        server = foxglove.start_server(name="bellabot", host=host, port=port, context=context)
    except (RuntimeError, OSError, ValueError) as exc:
        raise fail(f"--port: cannot serve Foxglove on {host}:{port}: {exc}") from None
    try:
        yield server
    finally:
        server.stop()


def _ask_belief(session: zenoh.Session, rig: str, bridge: Bridge, stop: threading.Event) -> None:
    def ask() -> None:
        try:
            belief = fetch_belief(session, rig, stop)
        except (DecodeError, zenoh.ZError) as exc:
            log.warning("view: no map belief from %s: %s", RigKeys(rig).belief, exc)
            return
        if belief is not None:
            with bridge.lock:
                bridge.channels.send(bridge.renderer.set_belief(belief, time.time_ns()))
            log.info("view: the map's belief: %s", belief.describe())

    threading.Thread(target=ask, name="belief", daemon=True).start()


@with_zenoh_flags
def view(
    port: Annotated[
        int,
        typer.Option(
            "--port", min=0, max=65535, help="Port of the Foxglove WebSocket server (0: any)."
        ),
    ] = DEFAULT_PORT,
    bind: Annotated[
        str,
        typer.Option(
            "--bind",
            help="Address the Foxglove server listens on (0.0.0.0: reachable from other "
            "machines, with no access control).",
        ),
    ] = "127.0.0.1",
    keys: Annotated[
        list[str] | None,
        typer.Option(
            "--keys",
            help="Bridge only these key expressions (repeatable; relative to the rig, such as "
            "whiskers/stream, or absolute). Default: everything of the rig.",
        ),
    ] = None,
    signal_hz: Annotated[
        float,
        typer.Option(
            "--signal-hz", min=1.0, max=1000.0, help="The whisker signals' rate in Foxglove (Hz)."
        ),
    ] = scene.DEFAULT_SIGNAL_HZ,
    duration: Annotated[
        float | None, typer.Option("--duration", min=0.1, help="Stop after S seconds.")
    ] = None,
    rig: RigOption = "sim",
    *,
    network: ZenohFlags,
) -> None:
    """Watch the rig live in Foxglove (a Foxglove WebSocket server bridging the rig's keys)."""
    rig_keys = RigKeys(checked_rig(rig))
    expressions = resolved_keys(keys or [rig_keys.everything()], rig, "--keys")
    session = open_session(network.settings(), RECORD_CONNECT_TIMEOUT_S)
    context = foxglove.Context()
    channels = LiveChannels(context)
    for topic in (*scene.WELL_KNOWN, *scene.JSON_SCHEMAS):
        channels.declare(topic)
    bridge = Bridge(channels, signal_hz)
    with session, stop_on_signals() as stop, _server(bind, port, context) as server:
        subscribers = subscribe_all(session, expressions, bridge.on_sample)
        _ask_belief(session, rig, bridge, stop)
        console.print(
            f"Foxglove: ws://{bind}:{server.port} bridging {' '.join(expressions)}; in "
            f"Foxglove: Open connection → Foxglove WebSocket, then import the layout {LAYOUT}",
            highlight=False,
        )
        end = time.monotonic() + duration if duration else float("inf")
        try:
            while not stop.is_set() and time.monotonic() < end:
                stop.wait(min(REFRESH_S, max(end - time.monotonic(), 0.0)))
                bridge.refresh()
        finally:
            stop.set()
            undeclare(subscribers)
    console.print(
        f"view: {bridge.received} messages bridged into {channels.sent} Foxglove messages "
        f"({bridge.rejected} rejected, {channels.unsendable} unsendable; {bridge.skipped} "
        "whisker frames skipped by the decimation)",
        highlight=False,
    )
