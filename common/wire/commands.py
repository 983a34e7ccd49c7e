"""Commands that say who sent them, the how-many-th and when; receivers that refuse the rest.

A command (messages.Command) is stamped by its sender's `CommandStamper` as it is sent, and the
receiver's `CommandGate` accepts it only if it is stamped, fresh (sent within `max_age_s` of the
receiver's clock, either way: the rig's hosts keep their clocks in step) and newer than the last
command accepted from that sender. A recorded command played back later is stale; one played
back at once repeats a sequence number. Senders are unique per process start, so a restarted
controller begins a sequence of its own. Pure: no zenoh, no clocks of its own.
"""

from __future__ import annotations

import os
import secrets
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import TypeVar

from bellabot.common.wire.keys import Token, host_chunk
from bellabot.common.wire.messages import Command

CommandT = TypeVar("CommandT", bound=Command)

# Safety: a command older (or further ahead) than this on the receiver's clock is refused (s).
MAX_COMMAND_AGE_S = 1.0
# A receiver remembers at most this many senders (only those heard within MAX_COMMAND_AGE_S
# matter: an older sender's commands are stale anyway); beyond it, new senders are refused.
MAX_SENDERS = 256


def sender_id(service: str, host: str) -> str:
    """`service@host#session`: the session is unique per process start, so sequences never
    collide across runs; the process's liveliness token names the same session."""
    return f"{service}@{host}#{os.getpid():x}.{secrets.token_hex(3)}"


def session_of(sender: str) -> str:
    """The session part of a sender id (what its liveliness token's last chunk is)."""
    return sender.partition("#")[2]


def sender_of(token: Token) -> str:
    """The sender id whose commands a liveliness token's process sends."""
    return f"{token.service}@{token.host}#{token.session}"


def tool_stamper(role: str) -> CommandStamper:
    """A stamper for a tool or test that sends commands from a plain zenoh session."""
    return CommandStamper(sender_id(role, host_chunk(socket.gethostname())))


class CommandStamper:
    """Stamps a process's commands with its sender id, a sequence number and the send time.

    `send` stamps and hands over under one lock, so commands leave in sequence order even when
    several threads send on the same key."""

    def __init__(self, sender: str, clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.sender = sender
        self._clock_ns = clock_ns
        self._seq = 0
        self._lock = threading.Lock()

    def stamp(self, command: CommandT) -> CommandT:
        with self._lock:
            return self._stamped(command)

    def send(self, command: CommandT, deliver: Callable[[CommandT], None]) -> CommandT:
        with self._lock:
            stamped = self._stamped(command)
            deliver(stamped)
        return stamped

    def _stamped(self, command: CommandT) -> CommandT:
        self._seq += 1
        return command.model_copy(
            update={"sender": self.sender, "sender_seq": self._seq, "sent_t_ns": self._clock_ns()}
        )


class Refusal(StrEnum):
    UNSTAMPED = "unstamped"
    STALE = "stale"
    REPLAYED = "replayed"
    TOO_MANY_SENDERS = "too_many_senders"
    # The deap's and the neck's: no orchestrator holds the run, or the sender is not the one
    # that does.
    NO_COMMANDER = "no_commander"
    SECOND_COMMANDER = "second_commander"


@dataclass
class _Heard:
    seq: int
    sent_t_ns: int


class CommandGate:
    """Accepts a command only if it is stamped, fresh and newer than its sender's last one."""

    def __init__(
        self, max_age_s: float = MAX_COMMAND_AGE_S, max_senders: int = MAX_SENDERS
    ) -> None:
        self.max_age_ns = int(max_age_s * 1e9)
        self.max_senders = max_senders
        self._senders: OrderedDict[str, _Heard] = OrderedDict()
        self.refused: dict[Refusal, int] = dict.fromkeys(Refusal, 0)

    def check(self, command: Command, now_ns: int) -> Refusal | None:
        """None (and the command remembered) if it may be acted on, else why not. A command
        that only makes the rig safer (an emergency stop's engage) is never refused."""
        if command.safe_unstamped:
            return None
        refusal = self._refusal(command, now_ns)
        if refusal is not None:
            self.refused[refusal] += 1
            return refusal
        self._senders[command.sender] = _Heard(command.sender_seq, command.sent_t_ns)
        self._senders.move_to_end(command.sender)
        return None

    def _refusal(self, command: Command, now_ns: int) -> Refusal | None:
        if not command.sender or command.sender_seq == 0 or command.sent_t_ns == 0:
            return Refusal.UNSTAMPED
        if abs(now_ns - command.sent_t_ns) > self.max_age_ns:
            return Refusal.STALE
        heard = self._senders.get(command.sender)
        if heard is not None:
            return Refusal.REPLAYED if command.sender_seq <= heard.seq else None
        self._forget_stale(now_ns)
        if len(self._senders) >= self.max_senders:
            return Refusal.TOO_MANY_SENDERS
        return None

    def _forget_stale(self, now_ns: int) -> None:
        """Drop senders whose last command is older than the age limit: whatever of theirs could
        be replayed now is stale, so their sequence numbers no longer protect anything."""
        horizon = now_ns - self.max_age_ns
        for sender in [s for s, heard in self._senders.items() if heard.sent_t_ns < horizon]:
            del self._senders[sender]

    @property
    def senders(self) -> int:
        return len(self._senders)


# The service whose commands move the arm and raise HV.
COMMANDER = "orchestrator"


class RunHolder:
    """The one commander the deap and the neck gates follow: the orchestrator that holds the run.

    The holder is the orchestrator whose liveliness token arrived first among those present now
    (its token names its session, `alive/orchestrator/<host>/<session>`, and every command it
    sends carries the same session in its sender, `orchestrator@host#session`). A command counts
    only if its sender is the holder; another orchestrator (a stray second copy, a tool speaking
    as one) is refused, and the refusals are counted. The holder's heartbeat (its health, which
    names its sender) must have been heard within `silence_s` for HV or motion: a frozen holder
    keeps the run but moves nothing. When the holder's token goes, the next present one holds.
    Pure: the caller passes the monotonic time. Tokens and refusals come on one thread (the
    service's loop); heartbeats may come on another (zenoh's, so that a busy loop cannot make
    a live commander look silent): `heard` only ever sets one dict entry."""

    def __init__(self, silence_s: float) -> None:
        if silence_s <= 0:
            raise ValueError("silence_s must be positive")
        self.silence_s = silence_s
        # Present orchestrators' senders, oldest token first, with when each token came.
        self._present: OrderedDict[str, float] = OrderedDict()
        # When each present orchestrator's heartbeat was last heard.
        self._heard: dict[str, float] = {}
        self.refused: dict[Refusal, int] = {Refusal.NO_COMMANDER: 0, Refusal.SECOND_COMMANDER: 0}

    @property
    def holder(self) -> str | None:
        return next(iter(self._present), None)

    def token(self, token: Token, present: bool, now: float) -> bool:
        """An orchestrator's token came or went; True if the holder changed. A token from a
        process that names no session cannot be matched with its commands and is ignored."""
        if token.service != COMMANDER or not token.session:
            return False
        before = self.holder
        sender = sender_of(token)
        if present:
            self._present.setdefault(sender, now)  # the token itself is a sign of life
        else:
            self._present.pop(sender, None)
            self._heard.pop(sender, None)
        return self.holder != before

    def heard(self, sender: str, now: float) -> None:
        """A heartbeat from an orchestrator (its health); only present ones are remembered."""
        if sender in self._present:
            self._heard[sender] = now

    def silent_for(self, now: float) -> float | None:
        """How long since the holder was last heard (None: no holder)."""
        holder = self.holder
        if holder is None:
            return None
        return now - max(self._present.get(holder, now), self._heard.get(holder, -float("inf")))

    def unmet(self, now: float) -> str:
        """Why the commander does not let HV be on or the arm move now ("" if it does)."""
        silent = self.silent_for(now)
        if silent is None:
            return "no commander: no orchestrator holds the run"
        if silent > self.silence_s:
            return f"the commander ({self.holder}) silent for more than {self.silence_s:g} s"
        return ""

    def refusal(self, sender: str) -> Refusal | None:
        """None if the sender holds the run, else why its command is refused (counted)."""
        holder = self.holder
        if holder is not None and sender == holder:
            return None
        reason = Refusal.NO_COMMANDER if holder is None else Refusal.SECOND_COMMANDER
        self.refused[reason] += 1
        return reason
