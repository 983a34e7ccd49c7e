"""Run inside a test namespace: try to command the neck with one identity's zenoh config (a host's
or a service's), and say whether the command reached the neck. The probe asks for a pose the
neck always refuses (the arm's base), so even where the put is allowed, nothing moves. The neck
takes commands only from the orchestrator holding the run: a probe that reaches it is refused as
a second commander and counted in the neck's health (`refused_second_commander`).

    python laptop_probe.py ZENOH_CONFIG ENDPOINT RIG

prints one JSON line: {"reached": bool, "other_replies": int}.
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
from bellabot.common.wire.commands import Refusal, tool_stamper
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import HealthMsg, NeckCmdMsg, NeckCommand, NeckReplyMsg

PROBE_ID = 4_242_424
# Replies to the orchestrator's own requests seen after the probe before the probe is judged lost:
# the neck takes its commands in order, so by then a delivered probe would have been refused.
LATER_REPLIES = 3
TIMEOUT_S = 60.0
REFUSED = f"refused_{Refusal.SECOND_COMMANDER.value}"


def main(config_file: str, endpoint: str, rig: str) -> None:
    keys = RigKeys(rig)
    settings = ZenohSettings(Mode.CLIENT, connect=(endpoint,), config_file=Path(config_file))
    # What the neck said, in arrival order: ("reply", request id) and ("refused", its count).
    heard: list[tuple[str, int]] = []
    changed = threading.Condition()

    def note(event: tuple[str, int]) -> None:
        with changed:
            heard.append(event)
            changed.notify_all()

    def on_reply(sample: zenoh.Sample) -> None:
        note(("reply", decode(bytes(sample.payload), NeckReplyMsg).request_id))

    def on_health(sample: zenoh.Sample) -> None:
        note(("refused", int(decode(bytes(sample.payload), HealthMsg).extra.get(REFUSED, 0))))

    def wait_for(predicate) -> None:
        deadline = time.monotonic() + TIMEOUT_S
        with changed:
            while not predicate() and time.monotonic() < deadline:
                changed.wait(deadline - time.monotonic())

    def refused_counts(events: list[tuple[str, int]]) -> list[int]:
        return [value for kind, value in events if kind == "refused"]

    def later_replies(events: list[tuple[str, int]]) -> int:
        return sum(kind == "reply" and value != PROBE_ID for kind, value in events)

    def reached(after: list[tuple[str, int]], before: int) -> bool:
        """The probe answered, or counted as a second commander's."""
        return ("reply", PROBE_ID) in after or any(n > before for n in refused_counts(after))

    def judged(since: int, before: int) -> bool:
        """The probe reached, or, after LATER_REPLIES of the orchestrator's replies, a health
        came that would have counted it."""
        after = heard[since:]
        if reached(after, before):
            return True
        replies = [i for i, (kind, _) in enumerate(after) if kind == "reply"]
        return len(replies) >= LATER_REPLIES and bool(
            refused_counts(after[replies[LATER_REPLIES - 1] :])
        )

    with zenoh.open(session_config(settings)) as session:
        session.declare_subscriber(keys.neck_reply, on_reply)
        session.declare_subscriber(keys.health("neck"), on_health)
        wait_for(lambda: later_replies(heard) > 0 and bool(refused_counts(heard)))
        with changed:
            before, since = refused_counts(heard)[-1], len(heard)
        probe = NeckCmdMsg(
            request_id=PROBE_ID,
            command=NeckCommand.MOVE,
            xyz_mm=(0.0, 0.0, 0.0),
            quat=(1.0, 0.0, 0.0, 0.0),
        )
        session.put(keys.neck_cmd, encode(tool_stamper("probe").stamp(probe)))
        wait_for(lambda: judged(since, before))
        with changed:
            after = heard[since:]
            result = {"reached": reached(after, before), "other_replies": later_replies(after)}
    print(json.dumps(result))


if __name__ == "__main__":
    main(*sys.argv[1:4])
