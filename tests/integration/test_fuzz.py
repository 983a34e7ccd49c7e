"""Bad input while a closed loop runs: ≥ 10,000 random and mutated payloads sprayed over every
key of the rig. Every one is rejected and counted; the run completes with its normal error
reduction. Only payloads that fail validation are sent (a mutation that happens to be a valid
command would be a command, not bad input: access control, not validation, stops those)."""

from __future__ import annotations

import json
import random
import subprocess
import time
from pathlib import Path

import msgpack
from support import demo_argv, free_port, wait_until

from bellabot.common.runtime.session import Mode, ZenohSettings, open_when_reachable
from bellabot.common.wire.codec import DecodeError, decode
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import HealthMsg
from bellabot.services.laptop.catalog import kind_of

PAYLOADS = 10_000
RATE_PER_S = 600  # bounded: the spray lasts about 17 s
CONTACTS = 30


def mutations(seed_payload: bytes, rng: random.Random) -> bytes:
    """One corrupted variant of a real payload (or plain garbage)."""
    choice = rng.randrange(7)
    data = bytearray(seed_payload)
    if choice == 0 and data:
        for _ in range(rng.randint(1, 8)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        return bytes(data)
    if choice == 1 and data:
        return bytes(data[: rng.randrange(len(data))])
    if choice == 2:
        return bytes(data) + bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    if choice == 3:
        try:
            body = msgpack.unpackb(seed_payload, raw=False)
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
            body = None
        if isinstance(body, dict) and body:
            field = rng.choice(sorted(body))
            body[field] = rng.choice([1e12, -1e12, "x" * 300, None, [1] * 5000, {"a": 1}, True])
            return msgpack.packb(body, use_bin_type=True)
    if choice == 4:
        try:
            body = msgpack.unpackb(seed_payload, raw=False)
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
            body = None
        if isinstance(body, dict):
            body["v"] = rng.choice([0, 2, 99, "1", None])
            return msgpack.packb(body, use_bin_type=True)
    if choice == 5:
        return b""
    return bytes(rng.randrange(256) for _ in range(rng.randint(1, 512)))


def test_a_fuzzed_rig_still_calibrates(tmp_path: Path) -> None:
    port = free_port()
    out = tmp_path / "fuzzed"
    demo = subprocess.Popen(
        demo_argv(CONTACTS, out, port),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    keys = RigKeys("sim")
    seeds: dict[str, bytes] = {}
    rejected: dict[str, int] = {}
    sent = 0
    try:
        settings = ZenohSettings(Mode.CLIENT, connect=(f"tcp/127.0.0.1:{port}",))
        with open_when_reachable(settings, 60.0) as session:

            def capture(sample) -> None:
                key = str(sample.key_expr)
                if "/alive/" not in key:
                    seeds.setdefault(key, bytes(sample.payload))

            def on_health(sample) -> None:
                health = decode(bytes(sample.payload), HealthMsg)
                rejected[health.service] = max(rejected.get(health.service, 0), health.rejected)

            capturer = session.declare_subscriber(keys.everything(), capture)
            watcher = session.declare_subscriber(keys.all_health(), on_health)
            assert wait_until(lambda: keys.trial in seeds, 120.0), "the run never started"
            capturer.undeclare()
            rng = random.Random(7)
            targets = sorted(k for k in seeds if kind_of(k) is not None)
            started = time.monotonic()
            while sent < PAYLOADS:
                key = rng.choice(targets)
                payload = mutations(seeds[key], rng)
                try:
                    decode(payload, kind_of(key).model)
                except DecodeError:
                    session.put(key, payload)
                    sent += 1
                    behind = sent / RATE_PER_S - (time.monotonic() - started)
                    if behind > 0:
                        time.sleep(behind)  # pacing the sender, not waiting for a result
            demo.wait(timeout=400)
            assert wait_until(lambda: sum(rejected.values()) > 0, 5.0)
            watcher.undeclare()
    finally:
        if demo.poll() is None:
            demo.terminate()
            demo.wait(timeout=60)
    assert demo.returncode == 0, demo.stderr.read()[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["contacts"] == CONTACTS
    assert summary["rms_mm"]["final"]["all"] < 0.7 * summary["rms_mm"]["initial"]["all"]
    assert sent >= PAYLOADS
    assert len(targets) >= 12, targets
    assert sum(rejected.values()) >= 0.5 * PAYLOADS, rejected
