"""The service shell every bellabot service runs in: config → session → handlers.

It opens the zenoh session (retrying, and saying so, while the router is unreachable), holds a
liveliness token, validates every received payload (a bad one is counted, logged rate-limited and
dropped), hands valid messages to the service's handlers, publishes health ten times a second,
and closes everything on SIGINT/SIGTERM.

Where a service's code runs (the one place this is stated; a thread not named here is a bug):

- **The loop**, the thread that calls `run`: by default every subscription's handler, every
  queryable's handler, liveliness changes, what other threads `post`, the tick and health. The
  service's state is the loop's: its handlers run one at a time and need no locks. None may
  block: each delays everything behind it (the inbox holds 20 s of the 500 Hz stream, then drops
  and counts what comes).
- **zenoh's threads** (its callbacks): decoding and validating each payload, the command gate
  (stale, replayed, unstamped), the clock queryable's answer, and the handlers subscribed
  `inline=True`. An inline handler holds the loop's lock (it never runs beside a loop handler or
  the tick, and may touch the service's state), must be quick, and must never wait for anything
  another message brings: zenoh hands that thread its next sample only when it returns. A put
  from it is allowed (a block topic's put waits only while the link is congested).
- **The service's own threads**, which hand results to the loop with `post` (or share a lock):
  a `Worker`'s (common/runtime/worker.py: the neck's moves, the camera's captures, one blocking
  job at a time); a device driver's reader (the whiskers service's `on_frame` runs on the sensor
  board driver's thread: it publishes the 500 Hz stream and each contact itself, so the stream
  never waits for the loop, and posts the detector's state; the neck's pose logger posts each
  pose, the camera's reader keeps the latest frame); the orchestrator's trial thread, which
  waits on its `Mailbox` and sends the trial's commands itself; the emulator's world thread
  (services/sim), which shares what the loop hears under its own lock.

Each `inline=True`, and why:

- the learner's `whiskers/contact`: the hop of the contact path (the learner works the map's
  estimate out of the map's belief itself; the map's own estimate, for the record, is made on
  its loop), where a queued message waits for the loop to wake. That wait, measured on its own,
  is 0.06 ms at p50 and 0.1-0.2 ms at p99 (up to 4 ms when both cores are busy) against 0.005 ms
  inline; the bench's budget for a service hop over a bare relay hop is 0.15 ms
  (docs/performance.md).
  `bellabot bench`'s hop figures cannot tell the two apart on a loaded machine (their p50s vary
  by 4-9 ms from run to run there).
- the orchestrator's inbound topics (all but `estop`, which sends and so runs on the loop): each
  handler only files the message in the trial thread's `Mailbox` and wakes that thread, so the
  trial hears a contact, a bias or the arm's reply after one thread wake instead of two.
- the learner's `camera/observation`: the capture's last hop (the orchestrator waits for the
  update it answers with); the learning step is microseconds, and what is slow (the
  checkpoint's fsync, an active run's next touch) is posted to the loop after the update.
- the deap's `whiskers/stream`: each frame only stamps the stream alive (the HV gate's
  input, judged by the loop at each update); through the loop the 500 Hz stream woke it 500
  times a second, 15 % of a core in the demo.
- health, where it is a heartbeat (`follow_commander`: the deap and the neck hear the
  orchestrator's; the orchestrator hears every service's): heard as it arrives, not when a loop
  busy with the 500 Hz stream gets to it, because HV and motion stop for a service unheard for
  0.5 s.
"""

from __future__ import annotations

import logging
import os
import queue
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import zenoh

from bellabot.common.backoff import Backoff
from bellabot.common.runtime.query import ask, fetch_belief
from bellabot.common.runtime.session import ZenohSettings, session_config
from bellabot.common.runtime.signals import set_on_signals
from bellabot.common.science.belief import Belief
from bellabot.common.wire import topics
from bellabot.common.wire.codec import DecodeError, Message, decode, encode, readable_fields
from bellabot.common.wire.commands import (
    COMMANDER,
    CommandGate,
    CommandStamper,
    Refusal,
    RunHolder,
    sender_id,
    session_of,
)
from bellabot.common.wire.keys import RigKeys, host_chunk, parse_token
from bellabot.common.wire.messages import ClockMsg, Command, CtlReplyMsg, HealthMsg
from bellabot.common.wire.topics import Congestion, Kind, Priority, Topic

MessageT = TypeVar("MessageT", bound=Message)
# Health is every service's heartbeat: HV and motion need the services a phase waits on heard
# within 0.5 s, so it goes out five times in that time (a loaded machine may delay a few).
HEALTH_PERIOD_S = 0.1
# Work waiting for the loop: 20 s of the 500 Hz stream. A loop stalled longer drops (and
# counts) what arrives rather than growing without bound.
INBOX_LIMIT = 10_000
CONGESTION = {
    Congestion.BLOCK: zenoh.CongestionControl.BLOCK,
    Congestion.DROP: zenoh.CongestionControl.DROP,
}
PRIORITY = {priority: getattr(zenoh.Priority, priority.name) for priority in Priority}
RELIABLE, BEST_EFFORT = zenoh.Reliability.RELIABLE, zenoh.Reliability.BEST_EFFORT
# Set by services.supervisor for its children (kept here so the runtime imports no shell code).
SUPERVISOR_ENV = "BELLABOT_SUPERVISOR_PID"


def declare_publisher(session: zenoh.Session, topic: Topic | None, key: str) -> zenoh.Publisher:
    """A publisher of one of the topic's keys with the topic's congestion, priority and
    reliability (a service's, or a tool's that speaks on a rig key). No topic (a key the table
    does not name, replayed from a recording): a topic's defaults, block, data, reliable."""
    congestion = topic.congestion if topic else Congestion.BLOCK
    priority = topic.priority if topic else Priority.DATA
    return session.declare_publisher(
        key,
        congestion_control=CONGESTION[congestion],
        priority=PRIORITY[priority],
        reliability=RELIABLE if topic is None or topic.reliable else BEST_EFFORT,
    )


class Actuator(Protocol):
    """A service that moves or energises something (`ServiceRuntime.run_actuator`)."""

    def on_command(self, command: Any) -> None: ...

    def on_estop(self, estop: Any) -> None: ...

    def on_ctl(self, request: Any) -> CtlReplyMsg: ...

    def tick(self) -> None: ...

    def shutdown(self) -> None: ...


class RateLimitedLog:
    """At most one line per topic per `period_s`; the next line says how many were suppressed.

    Topics may carry text from the network (a sender's name), so at most `max_topics` are
    remembered; the oldest is forgotten first."""

    def __init__(
        self, logger: logging.Logger, period_s: float = 5.0, max_topics: int = 1024
    ) -> None:
        self.logger = logger
        self.period_s = period_s
        self.max_topics = max_topics
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, topic: str, message: str) -> None:
        tail = self._admitted(topic)
        if tail is not None:
            self.logger.warning("%s%s", message, tail)

    def exception(self, topic: str, message: str) -> None:
        """A traceback, rate-limited like a warning: a handler failing on every 500 Hz frame
        would otherwise write megabytes a second."""
        tail = self._admitted(topic)
        if tail is not None:
            self.logger.exception("%s%s", message, tail)

    def _admitted(self, topic: str) -> str | None:
        """None if this topic spoke within the period (counted), else the line's tail."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(topic, -1e9) < self.period_s:
                self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
                return None
            suppressed = self._suppressed.pop(topic, 0)
            self._last.pop(topic, None)
            self._last[topic] = now
            while len(self._last) > self.max_topics:
                oldest = next(iter(self._last))
                del self._last[oldest]
                self._suppressed.pop(oldest, None)
        return f" ({suppressed} more suppressed)" if suppressed else ""


@dataclass
class Counters:
    messages_in: int = 0
    messages_out: int = 0
    rejected: int = 0
    seq_gaps: int = 0
    extra: dict[str, float | int | str | bool] = field(default_factory=dict)


class SequenceTracker:
    """Counts missing sequence numbers on a stream (gaps), tolerating restarts of the sender."""

    def __init__(self) -> None:
        self.expected: int | None = None

    def gap(self, seq: int) -> int:
        missing = 0
        if self.expected is not None and seq > self.expected:
            missing = seq - self.expected
        self.expected = seq + 1
        return missing


class Outlet:
    """A declared publisher that encodes messages and counts them; commands leave stamped."""

    def __init__(
        self, publisher: zenoh.Publisher, counters: Counters, stamper: CommandStamper
    ) -> None:
        self._publisher = publisher
        self._counters = counters
        self._stamper = stamper

    def put(self, message: Message) -> Message:
        """Send; returns what was sent (a command with its stamp)."""
        if isinstance(message, Command):
            message = self._stamper.send(message, self._deliver)
        else:
            self._deliver(message)
        return message

    def _deliver(self, message: Message) -> None:
        self._publisher.put(encode(message))
        self._counters.messages_out += 1

    def put_payload(self, payload: bytes) -> None:
        """An already encoded message, for the 500 Hz stream that skips building a model per
        frame (see whiskers.service.stream_payload); receivers validate it like any other."""
        self._publisher.put(payload)
        self._counters.messages_out += 1


class ServiceRuntime:
    """One service's connection to the rig network, its worker queue and its health."""

    def __init__(
        self,
        name: str,
        rig: str,
        settings: ZenohSettings,
        host: str | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.name = name
        self.keys = RigKeys(rig)
        self.settings = settings
        self.host = host_chunk(host or socket.gethostname())
        self.log = logger or logging.getLogger(f"bellabot.{name}")
        self.limited = RateLimitedLog(self.log)
        self.counters = Counters()
        self.stamper = CommandStamper(sender_id(name, self.host))
        self._gate = CommandGate()
        self._gate_lock = threading.Lock()
        # Held while a handler or the tick runs, on the loop or inline on zenoh's thread: the
        # service's state is only ever touched by one of them at a time.
        self._handling = threading.RLock()
        self.stop = threading.Event()
        self.started = time.monotonic()
        self.session: zenoh.Session | None = None
        self._inbox: queue.Queue[tuple[Callable[..., Any], tuple[Any, ...]]] = queue.Queue(
            maxsize=INBOX_LIMIT
        )
        self._declared: list[Any] = []
        self._health: Outlet | None = None
        # The orchestrator holding the run, for a service that follows one (follow_commander).
        self.commander: RunHolder | None = None

    # ------------------------------------------------------------ lifecycle

    def install_signal_handlers(self) -> None:
        set_on_signals(self.stop)

    def open(self) -> bool:
        """Open the session, retrying with backoff while the endpoints cannot be reached;
        False if asked to stop first."""
        config = session_config(self.settings)
        backoff = Backoff(0.2, 2.0)
        attempts = 0
        while not self.stop.is_set():
            if self.supervisor_gone():
                self.log.warning("%s: the supervisor is gone; not connecting", self.name)
                return False
            attempts += 1
            try:
                self.session = zenoh.open(config)
                break
            except zenoh.ZError as exc:
                self.limited.warning(
                    "connect",
                    f"{self.name}: cannot reach {list(self.settings.connect)} "
                    f"(attempt {attempts}): {str(exc).split(' at ')[0]}; retrying",
                )
                self.stop.wait(backoff.next_s())
        if self.session is None:
            return False
        self.counters.extra["connect_attempts"] = attempts
        self._health = self.publisher(topics.HEALTH, service=self.name)
        self._serve_clock()
        self.log.info(
            "%s up on rig %s as %s (pid %d), connected to %s",
            self.name,
            self.keys.rig,
            self.host,
            os.getpid(),
            list(self.settings.connect) or list(self.settings.listen),
        )
        return True

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                self.log.debug("undeclare failed: %s", exc)
        self._declared.clear()
        if self.session is not None:
            self.session.close()
            self.session = None
        self.log.info("%s stopped", self.name)

    # ------------------------------------------------------------ declarations

    def publisher(self, topic: Topic, **fields: str | int) -> Outlet:
        """A publisher of a topic, with the topic's congestion, priority and reliability."""
        assert self.session is not None and topic.kind is Kind.PUBLISH, topic.name
        publisher = declare_publisher(self.session, topic, topic.key(self.keys.rig, **fields))
        self._declared.append(publisher)
        return Outlet(publisher, self.counters, self.stamper)

    def subscribe(
        self,
        topic: Topic,
        handler: Callable[[Any], None],
        inline: bool = False,
        commanded: bool = False,
        on_malformed: Callable[[dict[str, Any]], None] | None = None,
        **fields: str,
    ) -> None:
        """Decode and validate as the topic's model on zenoh's thread; run `handler` with the
        message on the worker loop, or, `inline`, right there on zenoh's thread (never at the
        same time as the loop's handlers and tick; the module's docstring says which handlers
        are inline, and why).

        `commanded`: only the commander holding the run may command (follow_commander first);
        another sender's commands are refused and counted, on the loop. `on_malformed(fields)`
        gets, on the loop, the readable map of a payload that failed validation (to answer it
        by its request id); it is counted as rejected either way. `fields` fill the topic's
        key template (`service="orchestrator"`)."""
        assert self.session is not None and topic.kind is Kind.PUBLISH and topic.model, topic.name
        model = topic.model
        deliver = self._handle if inline else self._enqueue
        if commanded:
            assert self.commander is not None and not inline, "follow_commander first"
            handler = self._from_commander(handler)

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            payload = bytes(sample.payload)
            message = self._decoded(payload, model, key)
            if message is None:
                if on_malformed is not None and (readable := readable_fields(payload)):
                    deliver(on_malformed, readable)
                return
            if self._refused(message, key) is None:
                deliver(handler, message)

        key = topic.key(self.keys.rig, **fields)
        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def follow_commander(self, holder: RunHolder, on_change: Callable[[], None]) -> None:
        """Keep `holder` up to date, on the loop: the orchestrators present (their tokens) and
        their heartbeats (their health). `commanded` subscriptions then take the holder's
        commands only; on_change() runs on the loop when the holder changes (or goes)."""
        self.commander = holder

        def on_token(key: str, present: bool) -> None:
            token = parse_token(key)
            if token is not None and holder.token(token, present, time.monotonic()):
                self.log.info("%s: the commander is now %s", self.name, holder.holder or "nobody")
                on_change()

        def on_health(health: HealthMsg) -> None:
            holder.heard(health.sender, time.monotonic())

        self.track_liveliness(self.keys.alive_of(COMMANDER), on_token)
        # Inline: heard as it arrives, not when a loop busy with the 500 Hz stream gets to it.
        self.subscribe(topics.HEALTH, on_health, inline=True, service=COMMANDER)

    def _from_commander(self, handler: Callable[[Any], None]) -> Callable[[Any], None]:
        def commanded(message: Command) -> None:
            assert self.commander is not None
            refusal = self.commander.refusal(message.sender)
            if refusal is None:
                handler(message)
                return
            self.counters.rejected += 1
            self.counters.extra[f"refused_{refusal.value}"] = self.commander.refused[refusal]
            self.limited.warning(
                f"commander:{refusal.value}",
                f"{self.name}: refused a command from {message.sender or 'nobody'}: "
                + (
                    "no orchestrator holds the run"
                    if refusal is Refusal.NO_COMMANDER
                    else f"{self.commander.holder} holds the run"
                ),
            )

        commanded.__name__ = getattr(handler, "__name__", "handler")
        return commanded

    def queryable(self, topic: Topic, handler: Callable[[Any], Message]) -> None:
        """Requests on a query topic are validated, answered by `handler` on the worker loop."""
        assert self.session is not None and topic.kind is Kind.QUERY, topic.name
        model = topic.model

        def on_query(query: zenoh.Query) -> None:
            payload = bytes(query.payload) if query.payload is not None else b""
            if model is None:
                self._enqueue(self._answer, query, handler, None)
                return
            message = self._decoded(payload, model, str(query.key_expr))
            if message is None:
                with query:
                    query.reply(query.key_expr, encode(CtlReplyMsg(ok=False, message="rejected")))
                return
            refusal = self._refused(message, str(query.key_expr))
            if refusal is not None:
                reply = CtlReplyMsg(ok=False, message=f"refused: {refusal.value} command")
                with query:
                    query.reply(query.key_expr, encode(reply))
                return
            self._enqueue(self._answer, query, handler, message)

        key = topic.key(self.keys.rig)
        self._declared.append(self.session.declare_queryable(key, on_query))

    def track_liveliness(self, key: str, on_change: Callable[[str, bool], None]) -> None:
        """on_change(token key, present) on the worker loop for every liveliness token matching
        key: those alive when this is declared, then each arrival and departure."""
        assert self.session is not None

        def on_token(sample: zenoh.Sample) -> None:
            present = sample.kind == zenoh.SampleKind.PUT
            self._enqueue(on_change, str(sample.key_expr), present)

        subscriber = self.session.liveliness().declare_subscriber(key, on_token, history=True)
        self._declared.append(subscriber)

    def _serve_clock(self) -> None:
        """Answer `<service>/clock` with this host's wall clock, on zenoh's thread (no state
        touched, no wait for the loop: the stamp is taken as close to the reply as can be).
        The reply names this service's own key, the one the router lets it reply on."""
        assert self.session is not None
        key = self.keys.clock(self.name)

        def on_query(query: zenoh.Query) -> None:
            answer = ClockMsg(service=self.name, host=self.host, t_ns=time.time_ns())
            with query:
                query.reply(key, encode(answer))

        self._declared.append(self.session.declare_queryable(key, on_query))

    def _answer(
        self, query: zenoh.Query, handler: Callable[..., Message], message: Message | None
    ) -> None:
        answer = handler() if message is None else handler(message)
        with query:
            query.reply(query.key_expr, encode(answer))

    def _decoded(self, payload: bytes, model: type[MessageT], key: str) -> MessageT | None:
        """The valid message (a command only if its stamp passes the gate), or None, counted."""
        try:
            message = decode(payload, model)
        except DecodeError as exc:
            self.counters.rejected += 1
            self.limited.warning(f"reject:{key}", f"{self.name}: rejected payload on {key}: {exc}")
            return None
        self.counters.messages_in += 1
        return message

    def _refused(self, message: Message, key: str) -> Refusal | None:
        """Why a command may not be acted on (stale, replayed, unstamped), counted; None if it
        may, or if the message is no command."""
        if not isinstance(message, Command):
            return None
        with self._gate_lock:
            refusal = self._gate.check(message, time.time_ns())
            if refusal is None:
                return None
            self.counters.rejected += 1
            self.counters.extra.update(
                {f"refused_{reason.value}": count for reason, count in self._gate.refused.items()}
            )
        self.limited.warning(
            f"refuse:{key}",
            f"{self.name}: refused a {refusal.value} command on {key} from "
            f"{message.sender or 'nobody'} (seq {message.sender_seq})",
        )
        return refusal

    def belief(
        self, on_waiting: Callable[[int], None], deadline_s: float | None = None
    ) -> Belief | None:
        """The map's belief, asked for until the map answers (None if told to stop, or past
        the deadline); DecodeError if the answer is no belief."""
        assert self.session is not None
        return fetch_belief(self.session, self.keys.rig, self.stop, deadline_s, on_waiting)

    def ask(self, topic: Topic, timeout_s: float) -> Message | None:
        """The first answer of a queryable that only informs (it takes no request), as the
        topic's reply model; None if nobody answered in time, DecodeError if it is no such
        answer."""
        assert self.session is not None and topic.kind is Kind.QUERY and topic.reply is not None
        return ask(self.session, topic.key(self.keys.rig), topic.reply, timeout_s=timeout_s)

    def post(self, handler: Callable[..., Any], *args: Any) -> None:
        """Run handler(*args) on the worker loop (from a driver thread, say)."""
        self._enqueue(handler, *args)

    def _handle(self, handler: Callable[..., Any], *args: Any) -> None:
        """Run one handler, alone; an exception is counted and logged, never raised."""
        try:
            with self._handling:
                handler(*args)
        except Exception:
            name = getattr(handler, "__name__", "handler")
            self.counters.extra["handler_errors"] = (
                int(self.counters.extra.get("handler_errors", 0)) + 1
            )
            self.limited.exception(f"handler:{name}", f"{self.name}: handler {name} failed")

    def _enqueue(self, handler: Callable[..., Any], *args: Any) -> None:
        try:
            self._inbox.put_nowait((handler, args))
        except queue.Full:
            self.counters.extra["inbox_dropped"] = (
                int(self.counters.extra.get("inbox_dropped", 0)) + 1
            )
            self.limited.warning("inbox", f"{self.name}: the loop is behind; dropping input")

    # ------------------------------------------------------------ the loop

    def router_connected(self) -> bool:
        if self.session is None:
            return False
        info = self.session.info
        return bool(list(info.routers_zid()) or list(info.peers_zid()))

    def supervisor_gone(self) -> bool:
        """True when this process was started by a supervisor that has since died."""
        supervisor = os.environ.get(SUPERVISOR_ENV)
        return supervisor is not None and os.getppid() != int(supervisor)

    def publish_health(self) -> None:
        if self.supervisor_gone():
            self.log.warning(
                "%s: the supervisor (pid %s) is gone; stopping",
                self.name,
                os.environ[SUPERVISOR_ENV],
            )
            self.stop.set()
        if self._health is None:
            return
        connected = self.router_connected()
        if not connected and self.settings.connect:
            self.limited.warning(
                "unreachable",
                f"{self.name}: no router or peer reachable at {list(self.settings.connect)}",
            )
        self._health.put(
            HealthMsg(
                service=self.name,
                host=self.host,
                pid=os.getpid(),
                sender=self.stamper.sender,
                uptime_s=time.monotonic() - self.started,
                messages_in=self.counters.messages_in,
                messages_out=self.counters.messages_out,
                rejected=self.counters.rejected,
                seq_gaps=self.counters.seq_gaps,
                router_connected=connected,
                extra=dict(self.counters.extra),
            )
        )

    def run_actuator(
        self,
        actuator: Actuator,
        holder: RunHolder,
        on_commander: Callable[[], None],
        commands: Topic,
        ctl: Topic,
        tick_hz: float,
        on_malformed: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        """An actuator's shell (the deap, the neck), written once so that none can leave a part
        out: it follows one commander and takes commands from it alone, always hears the
        emergency stop, answers its ctl, ticks at its rate, and shuts down (its hardware made
        safe) however the loop ends."""
        self.follow_commander(holder, on_commander)
        self.subscribe(commands, actuator.on_command, commanded=True, on_malformed=on_malformed)
        self.subscribe(topics.ESTOP, actuator.on_estop)
        self.queryable(ctl, actuator.on_ctl)
        try:
            self.run(actuator.tick, tick_period_s=1.0 / tick_hz)
        finally:
            actuator.shutdown()

    def run(self, tick: Callable[[], None] | None = None, tick_period_s: float = 0.05) -> None:
        """Announce liveliness (the service's subscriptions are declared by now, so 'alive'
        means 'listening'), then dispatch inbox items and call tick() until stop is set."""
        assert self.session is not None
        token = self.session.liveliness().declare_token(
            self.keys.alive(self.name, self.host, session_of(self.stamper.sender))
        )
        self._declared.append(token)
        next_tick = time.monotonic() if tick is not None else float("inf")
        next_health = time.monotonic()
        while not self.stop.is_set():
            timeout = max(0.0, min(next_tick, next_health) - time.monotonic())
            try:
                handler, args = self._inbox.get(timeout=timeout)
            except queue.Empty:
                pass
            else:
                self._handle(handler, *args)
            now = time.monotonic()
            if tick is not None and now >= next_tick:
                next_tick = now + tick_period_s
                try:
                    with self._handling:
                        tick()
                except Exception:
                    self.limited.exception("tick", f"{self.name}: tick failed")
            if now >= next_health:
                next_health = now + HEALTH_PERIOD_S
                self.publish_health()
