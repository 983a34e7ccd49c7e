"""The tests' stand-in orchestrator sends as the real one does: a command stamped before another
never leaves after it, though two threads send (a trial's arm and a renewing thread). CI once
failed on it: an arm stamped before a renewal but put after it was refused as replayed, and HV
never came back after an estop's release."""

from __future__ import annotations

import threading

from support import StandInCommander

from bellabot.common.wire.codec import decode
from bellabot.common.wire.commands import CommandGate
from bellabot.common.wire.messages import DeapCmdMsg, DeapMode

KEY = "bellabot/test/deap/cmd"


class SlowFirstPut:
    """A session whose first put waits for a second put to arrive (at most 0.3 s): a sender
    that holds its stamping lock through the put makes the second wait instead."""

    def __init__(self) -> None:
        self.first_put_began = threading.Event()
        self.second_put_came = threading.Event()
        self.sent: list[DeapCmdMsg] = []

    def put(self, key: str, payload: bytes) -> None:
        if not self.first_put_began.is_set():
            self.first_put_began.set()
            self.second_put_came.wait(0.3)
        else:
            self.second_put_came.set()
        self.sent.append(decode(payload, DeapCmdMsg))


def test_commands_from_two_threads_leave_in_sequence_order() -> None:
    session = SlowFirstPut()
    boss = StandInCommander(session, "test")
    arm = threading.Thread(
        target=boss.send, args=(KEY, DeapCmdMsg(mode=DeapMode.WHISK, arm=True, lease_s=1.0))
    )
    arm.start()
    assert session.first_put_began.wait(2.0)
    boss.send(KEY, DeapCmdMsg(mode=DeapMode.WHISK, lease_s=1.0))
    arm.join(2.0)
    assert [command.sender_seq for command in session.sent] == [1, 2]
    gate = CommandGate()
    refusals = [gate.check(command, command.sent_t_ns) for command in session.sent]
    assert refusals == [None, None], refusals
