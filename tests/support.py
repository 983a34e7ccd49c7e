"""Test support: waiting on conditions, free ports, and `bellabot` child processes (started and
always stopped by pid by services.launch.processes, as the supervisor's are)."""

from __future__ import annotations

import atexit
import fcntl
import functools
import json
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bellabot.common.runtime.session import Mode, ZenohSettings, open_when_reachable
from bellabot.common.runtime.session import free_port as free_port  # for the tests, one chooser
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import load_array_spec
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.commands import (
    COMMANDER,
    CommandStamper,
    RunHolder,
    sender_id,
    session_of,
    tool_stamper,
)
from bellabot.common.wire.keys import RigKeys, Token, host_chunk
from bellabot.common.wire.messages import (
    Command,
    ContactMsg,
    DeapStateMsg,
    HealthMsg,
    NeckPoseMsg,
    ObservationMsg,
    OrchestratorCommand,
    OrchestratorCtlMsg,
    Phase,
    StateMsg,
    TrialMsg,
)
from bellabot.services.launch import processes
from bellabot.services.launch.demo import DemoOptions
from bellabot.services.launch.processes import CollectedLines
from bellabot.services.map.service import MapConfig
from bellabot.services.sim.rig import SimConfig
from bellabot.services.sim.rig_world import HallParams, RigWorldParams, WhiskerParams

# An emulated head built exactly to the design (the Hall gains and follicles nominal; each
# shaft's modulus still off by its tolerance): the physics and the fit, no calibration.
BUILT_TO_DESIGN = RigWorldParams(
    hall=HallParams(gain_tolerance=0.0), whisker=WhiskerParams(follicle_tolerance=0.0)
)

# Tests send commands from plain sessions, stamped as any sender's are (common.commands).
TEST_STAMPER = tool_stamper("test")


def command_payload(command: Command) -> bytes:
    """A command's payload, freshly stamped (a receiver refuses unstamped or stale ones)."""
    return encode(TEST_STAMPER.stamp(command))


def heartbeat(service: str, host: str = "test", sender: str = "") -> HealthMsg:
    """A service's health with nothing to report but that it is alive (its heartbeat)."""
    return HealthMsg(
        service=service,
        host=host,
        pid=0,
        sender=sender,
        uptime_s=0.0,
        messages_in=0,
        messages_out=0,
        rejected=0,
        seq_gaps=0,
        router_connected=True,
    )


# The orchestrator a unit test's deap or neck follows (common.commands.RunHolder).
TEST_COMMANDER = Token("fake", COMMANDER, "test", "1f.a2b3c4")


def holding(now: float, silence_s: float = 0.5) -> RunHolder:
    """A run holder with TEST_COMMANDER present and heard at `now`."""
    holder = RunHolder(silence_s)
    holder.token(TEST_COMMANDER, True, now)
    return holder


class StandInCommander:
    """A test's orchestrator on the wire, as the deap and the neck know one: its liveliness token
    names its session, its heartbeat (health) goes out at 10 Hz naming its sender, and its
    commands carry that sender. `beating` off: frozen, as a SIGSTOPped one is."""

    def __init__(self, session: Any, rig: str, host: str = "test") -> None:
        self.session = session
        self.keys = RigKeys(rig)
        self.host = host_chunk(host)
        self.stamper = CommandStamper(sender_id(COMMANDER, self.host))
        self.beating = True
        self._stop = threading.Event()
        self._token: Any = None
        self._thread = threading.Thread(target=self._beat, name="stand-in", daemon=True)

    @property
    def sender(self) -> str:
        return self.stamper.sender

    def __enter__(self) -> StandInCommander:
        key = self.keys.alive(COMMANDER, self.host, session_of(self.sender))
        self._token = self.session.liveliness().declare_token(key)
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.leave()

    def leave(self) -> None:
        """Gone, as a dead orchestrator is: no token, no heartbeat."""
        self._stop.set()
        self._thread.join(2.0)
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def payload(self, command: Command) -> bytes:
        """One stamped command to put later (a capture to replay); `send` for sending."""
        return encode(self.stamper.stamp(command))

    def send(self, key: str, command: Command) -> None:
        """Stamp and put under the stamper's lock, as the orchestrator sends: with a trial's
        thread and a renewing one both sending, a command stamped first also leaves first (one
        put after a later-stamped one is refused as replayed)."""
        self.stamper.send(command, lambda stamped: self.session.put(key, encode(stamped)))

    def _beat(self) -> None:
        key = self.keys.health(COMMANDER)
        while not self._stop.wait(0.1):
            if self.beating:
                self.session.put(key, encode(heartbeat(COMMANDER, self.host, self.sender)))


def unserved_sim_config(**fields: Any) -> SimConfig:
    """A sim's config that serves nothing if started by mistake (every port chosen by the OS, no
    pty): for an emulator built and stepped by hand."""
    devices = ("abb", "abb_logger", "sensor", "deap", "camera")
    return SimConfig(**{f"{device}_port": 0 for device in devices}, pty=False, **fields)


def demo_belief(options: DemoOptions) -> Belief:
    """The belief the demo's map builds: its map config as the demo's rig file states it."""
    return MapConfig(morph=options.morph, seed=options.seed, array=options.array).belief()


def wait_until(
    predicate: Callable[[], bool], timeout_s: float = 5.0, interval_s: float = 0.005
) -> bool:
    """Poll predicate until it holds or timeout_s passes; True if it held."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


class Stalls:
    """The longest time this process was kept from running while it was watched: a thread
    that naps 10 ms at a time measures how far past its nap each wake came. A bound on how
    fast the code under test reacts allows for it: a stall of the whole process (a loaded
    machine) delays that code's threads as much, and is no slowness of theirs."""

    NAP_S = 0.01

    def __init__(self) -> None:
        self.longest_s = 0.0
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="stalls", daemon=True)

    def _watch(self) -> None:
        last = time.monotonic()
        while not self._done.wait(self.NAP_S):
            now = time.monotonic()
            self.longest_s = max(self.longest_s, now - last - self.NAP_S)
            last = now

    def __enter__(self) -> Stalls:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join()


def bellabot(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    """`bellabot ARGS…` run to its end (within timeout_s), its output captured as text."""
    return subprocess.run(
        processes.bellabot_argv(*args), capture_output=True, text=True, timeout=timeout_s
    )


@functools.cache
def smaller_head(whiskers: int) -> Path:
    """An array file of the shipped head's first `whiskers` whiskers (a head of another size;
    written once per test process, removed at its exit)."""
    folder = Path(tempfile.mkdtemp(prefix="bellabot-head-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    path = folder / f"head-{whiskers}.json"
    path.write_text(load_array_spec().resized(whiskers).model_dump_json(indent=1))
    return path


def demo_args(contacts: int, out: Path, port: int, *extra: str) -> tuple[str, ...]:
    """The arguments of `bellabot demo`: N contacts, results in OUT, the router on PORT (0: any
    free one), and any EXTRA flags; no frozen trials unless EXTRA asks for them (each costs a
    whole behaviour cycle)."""
    frozen = () if "--eval-contacts" in extra else ("--eval-contacts", "0")
    return (
        "demo", "--contacts", str(contacts), "--out", str(out), "--port", str(port), *frozen, *extra
    )  # fmt: skip


def demo_argv(contacts: int, out: Path, port: int, *extra: str) -> list[str]:
    """The command line of `bellabot demo` (`demo_args`)."""
    return processes.bellabot_argv(*demo_args(contacts, out, port, *extra))


class BellabotProcess:
    """A `bellabot ...` child whose stdout lines are queued (`lines`) and stderr lines listed
    (`stderr_lines`) as they come."""

    def __init__(self, *args: str) -> None:
        self.output = CollectedLines()
        self.child = processes.start(processes.bellabot_argv(*args), self.output)
        self.process = self.child.process
        self.lines = self.output.stdout
        self.stderr_lines = self.output.stderr

    def read_until(self, prefix: str, timeout_s: float = 20.0) -> list[str]:
        """All stdout lines up to and including the first that starts with prefix."""
        seen: list[str] = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            seen.append(line)
            if line.startswith(prefix):
                return seen
        raise AssertionError(
            f"no {prefix!r} line in {timeout_s}s; stdout {seen}; stderr {self.stderr_lines[-20:]}"
        )

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, SIGKILL after timeout_s; its exit code, once its last lines are collected."""
        code = self.child.stop(timeout_s)
        self.output.finish(timeout_s)
        return code


@contextmanager
def bellabot_process(*args: str) -> Iterator[BellabotProcess]:
    child = BellabotProcess(*args)
    try:
        yield child
    finally:
        child.stop()


def ok_trials(records: Path) -> int:
    """Successful trials in an orchestrator's records file, which may be mid-append."""
    if not records.exists():
        return 0
    complete = records.read_text().split("\n")[:-1]
    return sum(json.loads(line)["ok"] for line in complete)


def camera_saw(seq: int, error_mm: list[float], learning: str = "learn") -> ObservationMsg:
    """The camera's observation of contact `seq` (trial and request the same number)."""
    return ObservationMsg(
        request_id=seq,
        trial=seq,
        contact_seq=seq,
        detected=True,
        error_mm=error_mm,
        frame_t_ns=1,
        learning=learning,
    )


def contact_on(
    seq: int, whisker: int, angle_deg: float, radius_mm: float | None = None
) -> ContactMsg:
    """Contact `seq` on whisker (1-based) at that angle, as the whiskers service sends it."""
    return ContactMsg(
        seq=seq,
        whisker=whisker,
        angle_deg=angle_deg,
        onset_frame_seq=seq,
        onset_t_ns=1,
        detected_t_ns=1,
        magnitude=100.0,
        samples_above=5,
        radius_mm=radius_mm,
    )


def teach(
    service: Any,
    seq: int,
    whisker: int,
    angle_deg: float,
    error_mm: list[float],
    radius_mm: float | None = None,
) -> None:
    """One contact through a learner service's handlers (1-based whisker), then the camera's
    orient error, learned from, and what the update leaves to the loop (its checkpoint)."""
    service.on_contact(contact_on(seq, whisker, angle_deg, radius_mm))
    service.on_observation(camera_saw(seq, error_mm))
    service.runtime.run_pending()


# The Foxglove WebSocket protocol's own client and the MCAP project's reader (Node, tests/js):
# clients that are not bellabot's, for the tests of `view` and `record`.
JS_CLIENTS = Path(__file__).resolve().parent / "js"


@functools.cache
def js_node() -> str | None:
    """Node with tests/js's packages installed from its lock file (`npm ci`, once per test
    session: npm's own copy of the lock never matches it byte for byte), or None when this
    machine has no Node or npm (the tests that need it are then skipped)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        return None
    installed = JS_CLIENTS / "node_modules" / ".package-lock.json"
    lock = JS_CLIENTS / "package-lock.json"
    # One install at a time: two test workers (pytest -n) may both find the packages missing.
    with (JS_CLIENTS / ".install.lock").open("w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        if not installed.exists() or installed.read_bytes() != lock.read_bytes():
            done = subprocess.run(
                [npm, "ci", "--no-audit", "--no-fund", "--prefix", str(JS_CLIENTS)],
                capture_output=True,
                text=True,
                timeout=300,
            )
            assert done.returncode == 0, done.stderr[-2000:]
    return node


def foxglove_watch(node: str, port: int, timeout_s: float, *topics: str) -> subprocess.Popen[str]:
    """`@foxglove/ws-protocol`'s client on a Foxglove server on this machine: one JSON line per
    channel once every topic named has a message, or at the deadline (`client_rows`)."""
    return subprocess.Popen(
        [
            node,
            str(JS_CLIENTS / "ws_client.mjs"),
            f"ws://127.0.0.1:{port}",
            str(timeout_s),
            *topics,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def client_rows(client: subprocess.Popen[str], timeout_s: float) -> dict[str, dict]:
    """A JS client's lines, by channel topic, once it has ended by itself."""
    stdout, stderr = client.communicate(timeout=timeout_s)
    assert client.returncode == 0, stderr[-2000:]
    return {row["topic"]: row for row in map(json.loads, stdout.splitlines())}


def mcap_channels(node: str, path: Path) -> dict[str, dict]:
    """`@mcap/core`'s reading of a recording: its channels with their schemas, counts and first
    message decoded, by topic."""
    reader = subprocess.Popen(
        [node, str(JS_CLIENTS / "mcap_read.mjs"), str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return client_rows(reader, 120.0)


class RigTap:
    """What a laptop on the rig hears, each with the time it heard it (monotonic s): the deap's
    state, the neck's poses, the orchestrator's states, the trial records and the estops;
    subscribed while the block runs."""

    def __init__(self, session: Any, rig: str) -> None:
        self.session = session
        self.keys = RigKeys(rig)
        self.deap: list[tuple[float, DeapStateMsg]] = []
        self.poses: deque[tuple[float, NeckPoseMsg]] = deque(maxlen=1000)
        self.states: list[tuple[float, StateMsg]] = []
        self.trials: list[TrialMsg] = []
        self.estops: list[float] = []
        self._subscribers: list[Any] = []

    def __enter__(self) -> RigTap:
        def stamped(model: type, into: list) -> Callable[[Any], None]:
            return lambda sample: into.append(
                (time.monotonic(), decode(bytes(sample.payload), model))
            )

        keys, declare = self.keys, self.session.declare_subscriber
        self._subscribers = [
            declare(keys.deap_state, stamped(DeapStateMsg, self.deap)),
            declare(keys.neck_pose, stamped(NeckPoseMsg, self.poses)),
            declare(keys.orchestrator_state, stamped(StateMsg, self.states)),
            declare(keys.trial, lambda s: self.trials.append(decode(bytes(s.payload), TrialMsg))),
            declare(keys.estop, lambda _: self.estops.append(time.monotonic())),
        ]
        return self

    def __exit__(self, *_: object) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()

    def deap_since(self, t: float) -> list[tuple[float, DeapStateMsg]]:
        return [(at, state) for at, state in list(self.deap) if at >= t]

    def phases_since(self, t: float) -> list[StateMsg]:
        return [state for at, state in list(self.states) if at >= t]

    def ok(self) -> int:
        return sum(t.ok for t in list(self.trials))

    def whisking(self, since: float, timeout_s: float = 30.0) -> float:
        """When the deap next reported HV on (it whisks), after `since`."""
        on = lambda: [at for at, s in self.deap_since(since) if s.hv_enabled]  # noqa: E731
        assert wait_until(lambda: bool(on()), timeout_s), self.deap[-1:]
        return on()[0]

    def hv_off_after(self, t: float, timeout_s: float = 5.0) -> float:
        """When the deap first reported HV off at or after t (waited for)."""
        off = lambda: [at for at, s in self.deap_since(t) if not s.hv_enabled]  # noqa: E731
        assert wait_until(lambda: bool(off()), timeout_s), [
            (round(at - t, 2), s.hv_enabled, s.closed_because) for at, s in self.deap[-5:]
        ]
        return off()[0]

    def exploring(self, timeout_s: float = 60.0) -> None:
        """Wait until the head is advancing in an explore: the orchestrator says so, and the
        neck's latest pose says it moves (the explore command has reached the neck)."""

        def advancing() -> bool:
            states, poses = list(self.states), list(self.poses)
            return (
                bool(states and poses)
                and states[-1][1].phase is Phase.EXPLORE
                and (poses[-1][1].moving and poses[-1][0] > states[-1][0])
            )

        assert wait_until(advancing, timeout_s), (self.states[-1:], list(self.poses)[-1:])

    def wait_phase(self, phase: Phase, since: float, timeout_s: float) -> StateMsg:
        """The first state of that phase since `since` (waited for)."""

        def seen() -> StateMsg | None:
            return next((s for s in self.phases_since(since) if s.phase is phase), None)

        assert wait_until(lambda: seen() is not None, timeout_s), [
            (s.phase.value, s.message) for s in self.phases_since(since)[-5:]
        ]
        found = seen()
        assert found is not None
        return found


class StandInOperator:
    """A test's operator at the rig: whenever the run is paused in FAULT (a service fell silent,
    a record could not be written), it says `ctl resume`, again every second until the run goes
    on, as a person watching `ctl status` would once the cause is gone. Counts its resumes."""

    def __init__(self, endpoint: str, rig: str = "sim") -> None:
        self.settings = ZenohSettings(Mode.CLIENT, connect=(endpoint,))
        self.keys = RigKeys(rig)
        self.request = OrchestratorCtlMsg(command=OrchestratorCommand.RESUME)
        self.resumes = 0
        self.faulted: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="operator", daemon=True)

    def __enter__(self) -> StandInOperator:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(10.0)

    def _watch(self) -> None:
        latest: list[StateMsg] = []

        def on_state(sample: Any) -> None:
            state = decode(bytes(sample.payload), StateMsg)
            latest[:] = [state]
            if state.phase is Phase.FAULT and state.message not in self.faulted[-1:]:
                self.faulted.append(state.message)

        with open_when_reachable(self.settings, timeout_s=60.0) as session:
            subscriber = session.declare_subscriber(self.keys.orchestrator_state, on_state)
            while not self._stop.wait(1.0):
                if latest and latest[0].phase is Phase.FAULT and "ctl resume" in latest[0].message:
                    payload = command_payload(self.request)
                    list(session.get(self.keys.orchestrator_ctl, payload=payload, timeout=5.0))
                    self.resumes += 1
            subscriber.undeclare()


# /proc/net/tcp's state of a listening socket.
TCP_LISTEN = "0A"


def listening_ports() -> set[tuple[str, int]]:
    """(local address in /proc's hex, port) of every TCP socket this process listens on."""
    own = set()
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            own.add(target[len("socket:[") : -1])
    ports = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/self/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == TCP_LISTEN and inode in own:
                address, port = local.split(":")
                ports.add((address, int(port, 16)))
    return ports
