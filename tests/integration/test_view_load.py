"""`bellabot view` on a loaded laptop: with CPU hogs running beside it and a 500 Hz whisker
stream on loopback, the whisker signals still reach a Foxglove client at the asked rate. `view`
decimates the stream on arrival, before decoding it, and a burst of frames that arrive late
together (`view` was not scheduled) takes the ticks it missed; before, each such stall restarted
the decimation's grid, and `view` sent 58-61 Hz of the 100 asked here."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import (
    JS_CLIENTS,
    BellabotProcess,
    client_rows,
    free_port,
    js_node,
    wait_until,
)

from bellabot.bench.recorder import cpu_hogs
from bellabot.services.laptop import scene

FRAME_PUBLISHER = Path(__file__).resolve().parents[1] / "frame_publisher.py"
STREAM_HZ = 500.0
SIGNAL_HZ = 100.0
# The promise: the asked rate within 10 % with two CPU hogs running beside a rig. Here the rig is
# one small publisher, so the test runs three hogs per core instead, as loaded as two hogs beside
# a demo (with two hogs and nothing else the old decimation met the rate on a quiet machine,
# 99.5-99.8 Hz, and missed it, 77-84 Hz, while other tests ran).
TOLERANCE = 0.10
HOGS = 6
# The rate is counted over WINDOW_S of view's own log times, after WARM_UP_S from the first
# message the client receives (subscription, first-call costs).
WARM_UP_S = 1.0
WINDOW_S = 3.0
# Every process the test starts ends by itself within this (and is stopped by pid at the end).
BOUND_S = 40.0


def foxglove_timing(node: str, port: int, topic: str, seconds: float) -> subprocess.Popen[str]:
    """`@foxglove/ws-protocol`'s client noting each message's log time on one channel, for
    `seconds` of log time from its first (tests/js/ws_rate.mjs)."""
    return subprocess.Popen(
        [node, str(JS_CLIENTS / "ws_rate.mjs"), f"ws://127.0.0.1:{port}", topic, str(seconds),
         str(BOUND_S - 10.0)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip


def test_view_sends_the_whisker_signals_at_the_asked_rate_beside_cpu_hogs() -> None:
    router_port, foxglove_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    router = BellabotProcess("router", "--listen", endpoint)
    view = BellabotProcess(
        "view", "--connect", endpoint, "--port", str(foxglove_port),
        "--signal-hz", str(SIGNAL_HZ), "--duration", str(BOUND_S),
    )  # fmt: skip
    publisher = subprocess.Popen(
        [sys.executable, str(FRAME_PUBLISHER), endpoint, "sim", str(STREAM_HZ), str(BOUND_S)]
    )
    try:
        node = js_node()
        if node is None:
            pytest.skip("Node.js and npm are needed for the Foxglove client (tests/js)")
        assert wait_until(
            lambda: any("Foxglove: ws://" in line for line in view.stderr_lines), 30.0
        ), view.stderr_lines[-20:]
        with cpu_hogs(HOGS, BOUND_S) as hogs:
            client = foxglove_timing(node, foxglove_port, scene.SIGNALS, WARM_UP_S + WINDOW_S)
            timed = client_rows(client, BOUND_S)[scene.SIGNALS]
            loaded = [hog.poll() is None for hog in hogs]
    finally:
        publisher.kill()
        publisher.wait()
        view.stop()
        router.stop()
    assert all(loaded), "a hog ended before the measurement did"
    log_s = np.array([int(ns) for ns in timed["log_ns"]], dtype=np.int64) / 1e9
    assert len(log_s) and log_s[-1] - log_s[0] >= WARM_UP_S + WINDOW_S - 0.1, (
        f"the client saw {len(log_s)} signals, not {WARM_UP_S + WINDOW_S} s of them"
    )
    start = log_s[0] + WARM_UP_S
    counted = int(np.count_nonzero((log_s >= start) & (log_s < start + WINDOW_S)))
    rate_hz = counted / WINDOW_S
    gaps_ms = np.diff(log_s[log_s >= start]) * 1e3
    assert abs(rate_hz - SIGNAL_HZ) <= TOLERANCE * SIGNAL_HZ, (
        f"{rate_hz:.1f} Hz of the {SIGNAL_HZ:.0f} asked with {HOGS} CPU hogs (longest gap "
        f"{gaps_ms.max():.1f} ms)"
    )
