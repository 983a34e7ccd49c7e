"""Commands say who sent them, the how-many-th and when; a receiver refuses the unstamped, the
stale and the replayed, and its memory of senders stays bounded."""

from __future__ import annotations

import threading

import pytest

from bellabot.common.wire.commands import CommandGate, CommandStamper, Refusal, sender_id
from bellabot.common.wire.messages import DeapCmdMsg, DeapMode

SECOND = 1_000_000_000


class Clock:
    def __init__(self) -> None:
        self.now = 1_800_000_000 * SECOND

    def __call__(self) -> int:
        return self.now


def test_a_fresh_command_passes_once() -> None:
    clock = Clock()
    stamper, gate = CommandStamper("orchestrator@pc#1", clock), CommandGate()
    command = stamper.stamp(DeapCmdMsg(mode=DeapMode.WHISK))
    assert (command.sender, command.sender_seq, command.sent_t_ns) == (
        "orchestrator@pc#1",
        1,
        clock.now,
    )
    assert gate.check(command, clock.now) is None
    assert gate.check(command, clock.now) is Refusal.REPLAYED


@pytest.mark.parametrize(
    ("offset_s", "refusal"), [(-1.5, Refusal.STALE), (1.5, Refusal.STALE), (-0.9, None)]
)
def test_a_command_from_too_long_ago_or_ahead_is_stale(offset_s: float, refusal) -> None:
    clock = Clock()
    command = CommandStamper("a", clock).stamp(DeapCmdMsg(mode=DeapMode.OFF))
    assert CommandGate().check(command, clock.now - int(offset_s * SECOND)) is refusal


def test_an_unstamped_command_is_refused() -> None:
    assert CommandGate().check(DeapCmdMsg(mode=DeapMode.OFF), Clock().now) is Refusal.UNSTAMPED


def test_an_older_sequence_number_is_a_replay_a_newer_one_passes() -> None:
    clock = Clock()
    stamper, gate = CommandStamper("a", clock), CommandGate()
    first, second = (stamper.stamp(DeapCmdMsg(mode=DeapMode.OFF)) for _ in range(2))
    assert gate.check(second, clock.now) is None
    assert gate.check(first, clock.now) is Refusal.REPLAYED
    assert gate.refused[Refusal.REPLAYED] == 1


def test_a_restarted_sender_is_a_new_sender() -> None:
    assert sender_id("orchestrator", "pc") != sender_id("orchestrator", "pc")


def test_the_senders_remembered_are_bounded_and_old_ones_forgotten() -> None:
    clock = Clock()
    gate = CommandGate(max_senders=4)
    for n in range(4):
        assert (
            gate.check(CommandStamper(f"s{n}", clock).stamp(DeapCmdMsg(mode="off")), clock.now)
            is None
        )
    flood = CommandStamper("flood", clock).stamp(DeapCmdMsg(mode=DeapMode.OFF))
    assert gate.check(flood, clock.now) is Refusal.TOO_MANY_SENDERS
    clock.now += 2 * SECOND
    later = CommandStamper("later", clock).stamp(DeapCmdMsg(mode=DeapMode.OFF))
    assert gate.check(later, clock.now) is None
    assert gate.senders == 1


def test_commands_sent_from_many_threads_leave_in_sequence_order() -> None:
    stamper = CommandStamper("a")
    delivered: list[int] = []
    threads = [
        threading.Thread(
            target=lambda: [
                stamper.send(
                    DeapCmdMsg(mode=DeapMode.OFF), lambda c: delivered.append(c.sender_seq)
                )
                for _ in range(200)
            ]
        )
        for _ in range(4)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert delivered == sorted(delivered) == list(range(1, 801))
