"""The orchestrator's reaction to a contact, as its own process for the latency bench.

A real trial waits for the arm: the explore stops at the end of its step, the head recoils, and
only then may the orient move start. What software decides is how soon the orchestrator *knows*
where to look. This process does what the orchestrator does on the wire, the way it does it
(its subscriptions fill its Mailbox, a trial thread waits on it), with the arm's waits taken out:
on a contact it sends the neck STOP at once, and on the learner's bias for that contact it
computes the orient pose with the orchestrator's own functions and sends the move.
The request id of both is the contact's sequence number, so the bench can pair them.

    python -m bellabot.bench.reflex --connect tcp/127.0.0.1:PORT --rig bench
"""

from __future__ import annotations

import argparse
import threading
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from bellabot.bench.harness import add_zenoh_flags, zenoh_settings_of
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.geometry import load_array_spec
from bellabot.common.science.orient import forward_axis, orient_pose, target_in_world
from bellabot.common.wire import topics
from bellabot.common.wire.messages import BiasMsg, ContactMsg, NeckCmdMsg, NeckCommand
from bellabot.services.launch import runner
from bellabot.services.orchestrator.rig import Mailbox

T = TypeVar("T")

# Where the bench pretends the head was at the contact (looking straight down).
CONTACT_XYZ_MM = np.array([374.0, 0.0, 430.0])
CONTACT_QUAT = np.array([0.0, 0.0, 1.0, 0.0])
RECOIL_MM = 10.0


class Reflex:
    """The orchestrator's pattern: inbound messages go into its Mailbox; a trial thread waits
    there for the contact (→ STOP) and then for its bias (→ the orient move)."""

    def __init__(self, runtime: ServiceRuntime) -> None:
        self.runtime = runtime
        self.depth_mm = load_array_spec().orient_depth_mm
        self.neck = runtime.publisher(topics.NECK_CMD)
        self.camera_xyz = CONTACT_XYZ_MM - RECOIL_MM * forward_axis(CONTACT_QUAT)
        self.mail = Mailbox()
        self.thread = threading.Thread(target=self.react, name="trials", daemon=True)

    def on_contact(self, contact: ContactMsg) -> None:
        self.mail.put(lambda: self.mail.add_contact(contact))

    def on_bias(self, bias: BiasMsg) -> None:
        self.mail.put(lambda: self.mail.biases.put(bias.contact_seq, bias))

    def next_of(self, find: Callable[[], T | None]) -> T | None:
        with self.mail.condition:
            while not self.runtime.stop.is_set():
                found = find()
                if found is not None:
                    return found
                self.mail.condition.wait(0.5)
        return None

    def react(self) -> None:
        handled = 0
        while True:
            contact = self.next_of(lambda n=handled: self.mail.contact_after(n))
            if contact is None:
                return
            handled += 1
            self.neck.put(NeckCmdMsg(request_id=contact.seq, command=NeckCommand.STOP))
            bias = self.next_of(lambda c=contact: self.mail.biases.pop(c.seq))
            if bias is None:
                return
            aim = target_in_world(
                CONTACT_XYZ_MM, CONTACT_QUAT, np.array(bias.target_mm), self.depth_mm
            )
            xyz, quat, _ = orient_pose(self.camera_xyz, CONTACT_QUAT, aim)
            self.neck.put(
                NeckCmdMsg(
                    request_id=contact.seq,
                    command=NeckCommand.MOVE,
                    xyz_mm=tuple(xyz),
                    quat=tuple(quat),
                )
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    add_zenoh_flags(parser)
    parser.add_argument("--rig", default="bench")
    args = parser.parse_args()
    settings = zenoh_settings_of(args)

    def body(runtime: ServiceRuntime) -> None:
        reflex = Reflex(runtime)
        runtime.subscribe(topics.CONTACT, reflex.on_contact, inline=True)  # as the orchestrator
        runtime.subscribe(topics.BIAS, reflex.on_bias, inline=True)
        reflex.thread.start()
        runtime.run(tick_period_s=1.0)

    raise SystemExit(runner.serve("reflex", args.rig, settings, body))


if __name__ == "__main__":
    main()
