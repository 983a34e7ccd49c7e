"""Run inside a test namespace: try to command the neck with this host's zenoh identity, and say
whether the neck answered. The probe asks for a pose the neck always refuses (the arm's base), so
even where the put is allowed, nothing moves; an answer proves the put reached the neck.

    python laptop_probe.py ZENOH_CONFIG ENDPOINT RIG

prints one JSON line: {"probe_answered": bool, "other_replies": int}.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import zenoh

from bellabot.common.runtime.session import Mode, ZenohSettings, session_config
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.commands import tool_stamper
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import NeckCmdMsg, NeckCommand, NeckReplyMsg

PROBE_ID = 4_242_424
# Replies to the orchestrator's own requests seen after the probe before the probe is judged lost:
# the neck answers in order, so by then a delivered probe would have been answered.
LATER_REPLIES = 3
TIMEOUT_S = 60.0


def main(config_file: str, endpoint: str, rig: str) -> None:
    keys = RigKeys(rig)
    settings = ZenohSettings(Mode.CLIENT, connect=(endpoint,), config_file=Path(config_file))
    replies: list[int] = []
    changed = threading.Condition()

    def on_reply(sample: zenoh.Sample) -> None:
        with changed:
            replies.append(decode(bytes(sample.payload), NeckReplyMsg).request_id)
            changed.notify_all()

    def wait_for(predicate) -> None:
        deadline = time.monotonic() + TIMEOUT_S
        with changed:
            while not predicate() and time.monotonic() < deadline:
                changed.wait(deadline - time.monotonic())

    with zenoh.open(session_config(settings)) as session:
        session.declare_subscriber(keys.neck_reply, on_reply)
        wait_for(lambda: bool(replies))
        seen = len(replies)
        probe = NeckCmdMsg(
            request_id=PROBE_ID,
            command=NeckCommand.MOVE,
            xyz_mm=(0.0, 0.0, 0.0),
            quat=(1.0, 0.0, 0.0, 0.0),
        )
        session.put(keys.neck_cmd, encode(tool_stamper("probe").stamp(probe)))
        wait_for(
            lambda: (
                PROBE_ID in replies or sum(r != PROBE_ID for r in replies[seen:]) >= LATER_REPLIES
            )
        )
        with changed:
            answered = PROBE_ID in replies
            others = sum(r != PROBE_ID for r in replies[seen:])
    print(json.dumps({"probe_answered": answered, "other_replies": others}))


if __name__ == "__main__":
    main(*sys.argv[1:4])
