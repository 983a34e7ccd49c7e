"""Commands say who sent them, the how-many-th and when; a receiver refuses the unstamped, the
stale and the replayed, and its memory of senders stays bounded; an emergency stop's engage is
never refused; the deap and the neck follow one commander, the orchestrator holding the run."""

from __future__ import annotations

import threading

import pytest

from bellabot.common.wire.commands import (
    CommandGate,
    CommandStamper,
    Refusal,
    RunHolder,
    sender_id,
    sender_of,
    session_of,
)
from bellabot.common.wire.keys import RigKeys, Token, parse_token
from bellabot.common.wire.messages import DeapCmdMsg, DeapMode, EstopMsg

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


def test_an_estop_engage_is_never_refused_and_a_release_is_checked_like_any_command() -> None:
    clock, gate = Clock(), CommandGate()
    stamper = CommandStamper("ctl@op#1.a", clock)
    assert gate.check(EstopMsg(engage=True), clock.now) is None, "unstamped"
    old = stamper.stamp(EstopMsg(engage=True))
    clock.now += 60 * SECOND
    assert gate.check(old, clock.now) is None, "a minute old"
    assert gate.check(old, clock.now) is None, "replayed"
    assert gate.check(EstopMsg(engage=False), clock.now) is Refusal.UNSTAMPED
    stale = stamper.stamp(EstopMsg(engage=False))
    clock.now += 2 * SECOND
    assert gate.check(stale, clock.now) is Refusal.STALE
    release = stamper.stamp(EstopMsg(engage=False))
    assert gate.check(release, clock.now) is None
    assert gate.check(release, clock.now) is Refusal.REPLAYED


def orchestrator(host: str) -> Token:
    sender = sender_id("orchestrator", host)
    return Token("rig", "orchestrator", host, session_of(sender))


def test_the_token_names_the_session_its_commands_carry() -> None:
    sender = sender_id("orchestrator", "sensor-pc")
    token = parse_token(RigKeys("rig").alive("orchestrator", "sensor-pc", session_of(sender)))
    assert token is not None and sender_of(token) == sender


def test_the_first_orchestrator_holds_the_run_and_a_second_is_refused_and_counted() -> None:
    holder = RunHolder(silence_s=0.5)
    first, second = orchestrator("sensor-pc"), orchestrator("laptop")
    assert holder.refusal(sender_of(first)) is Refusal.NO_COMMANDER
    assert holder.token(first, True, 0.0) and holder.holder == sender_of(first)
    assert not holder.token(second, True, 0.1), "the first still holds the run"
    assert holder.refusal(sender_of(first)) is None
    assert holder.refusal(sender_of(second)) is Refusal.SECOND_COMMANDER
    assert holder.refusal("orchestrator@sensor-pc#99.ffffff") is Refusal.SECOND_COMMANDER
    assert holder.refused == {Refusal.NO_COMMANDER: 1, Refusal.SECOND_COMMANDER: 2}
    assert holder.token(first, False, 0.2) and holder.holder == sender_of(second), "next holds"
    assert not holder.token(Token("rig", "orchestrator", "old", ""), True, 0.3), "no session"
    assert not holder.token(Token("rig", "neck", "pc", "1.a"), True, 0.3), "no orchestrator"


def test_the_holder_must_be_heard_within_its_silence() -> None:
    holder = RunHolder(silence_s=0.5)
    token = orchestrator("sensor-pc")
    assert holder.unmet(0.0).startswith("no commander")
    holder.token(token, True, 10.0)
    assert holder.unmet(10.4) == "", "the token itself is a sign of life"
    assert "silent" in holder.unmet(10.6)
    holder.heard(sender_of(orchestrator("elsewhere")), 10.6)
    assert "silent" in holder.unmet(10.6), "another's heartbeat is not the holder's"
    holder.heard(sender_of(token), 10.6)
    assert holder.unmet(11.0) == ""
