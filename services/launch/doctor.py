"""`bellabot doctor`: the bring-up checks of one host of a rig, one result per check.

Each check returns a `Check` (name, status, detail, remedy). The verdicts are pure functions
of what a probe found (tests/unit/test_doctor_verdicts.py); the probes talk to the devices
through the project's own drivers and to the rig network through its own zenoh settings, each
under a timeout, so a device that is missing fails in seconds instead of hanging.

Doctor never moves the arm and never raises a voltage. All it sends: IDENTIFY to the sensor
board; IDENTIFY and GET_STATUS to the DEAP board, and HV_DISABLE when it closes the link (the
driver's close always sends it, so HV is left off); PING, GET_INFO and CLOSE (RAPID codes 0, 98,
99) to the ABB controller. It only reads the RAPID logger and the camera, and on zenoh it makes
a liveliness query and `<service>/clock` queries. It does not open a device whose service is
running on this host, because that service holds it; the check says so instead.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID
from pydantic import BaseModel

from bellabot.common.config import ConfigError, validate
from bellabot.common.devices.abb.driver import AbbClient, AbbError, AbbTimeout
from bellabot.common.devices.abb.logger import AbbLogger
from bellabot.common.devices.camera.capture import CaptureConfig, make_camera
from bellabot.common.devices.camera.intrinsics import (
    Intrinsics,
    IntrinsicsFileError,
    default_intrinsics,
    load_intrinsics,
)
from bellabot.common.devices.deap_board.codec import DeapIdentity, DeapStatus
from bellabot.common.devices.deap_board.driver import (
    DeapBoardDriver,
    DeapBoardError,
    DeapLinkError,
)
from bellabot.common.devices.sensor_board.codec import BoardIdentity
from bellabot.common.devices.sensor_board.driver import (
    SensorBoardDriver,
    SensorBoardError,
    SensorLinkError,
)
from bellabot.common.runtime.session import Mode, ZenohSettings, session_config, zenoh_reason
from bellabot.common.wire.codec import DecodeError, decode
from bellabot.common.wire.keys import RigKeys, host_chunk, parse_alive
from bellabot.common.wire.messages import ClockMsg
from bellabot.services.camera.service import CameraConfig
from bellabot.services.deap.service import DeapConfig
from bellabot.services.launch.deployment import HostSpec, RigFile, endpoint_host, load_rig_file
from bellabot.services.launch.runner import HOST_ENV, load_service_config
from bellabot.services.learner.service import LearnerConfig
from bellabot.services.map.service import MapConfig
from bellabot.services.neck.service import NeckConfig
from bellabot.services.orchestrator.config import OrchestratorConfig
from bellabot.services.whiskers.service import FRAME_RATE_HZ, WhiskersConfig

# The rig's hosts must agree on the time to this (s): the trial records' stamps are compared
# across hosts, and a command stamped more than 1 s off is refused as stale.
CLOCK_TOLERANCE_S = 0.005
# A certificate this close to its end is a warning, closer a failure (days).
CERT_WARN_DAYS = 30
CERT_FAIL_DAYS = 7
# Each device and network check gives up after about this long (s); `--timeout`.
DEFAULT_TIMEOUT_S = 3.0
# Clock queries per run: the answer with the shortest round trip bounds the offset best.
CLOCK_ROUNDS = 5
# The arm the neck's limits are for, as RAPID names its type ("IRB 120-3/0.6"; not IRB 1200).
IRB_120 = re.compile(r"IRB\s*120(?!\d)", re.IGNORECASE)
# Where the systemd units read each service's --config file (deploy/systemd/bellabot@.service).
UNIT_CONFIG_DIR = Path("/etc/bellabot")
# How long the RAPID logger is listened to (s).
LOGGER_WINDOW_S = 0.5

DEVICE_CONFIGS: dict[str, type[BaseModel]] = {
    "whiskers": WhiskersConfig,
    "deap": DeapConfig,
    "neck": NeckConfig,
    "camera": CameraConfig,
}

SERVICE_MODELS: dict[str, type[BaseModel]] = {
    **DEVICE_CONFIGS,
    "map": MapConfig,
    "learner": LearnerConfig,
    "orchestrator": OrchestratorConfig,
}

SYNC_REMEDY = (
    "synchronise the hosts' clocks: chrony (or systemd-timesyncd) on every host against one "
    "time server, e.g. the sensor PC; `chronyc tracking` shows a host's offset"
)


class Status(StrEnum):
    PASS = "pass"
    WARN = "warn"
    FAIL = "fail"
    SKIPPED = "skipped"
    UNKNOWN = "could not check"


@dataclass(frozen=True)
class Check:
    """One line of the report: what was checked, how it went, what was found, what to do."""

    name: str
    status: Status
    detail: str
    remedy: str = ""


def passed(name: str, detail: str) -> Check:
    return Check(name, Status.PASS, detail)


def failed(name: str, detail: str, remedy: str) -> Check:
    return Check(name, Status.FAIL, detail, remedy)


def unknown(name: str, detail: str, remedy: str = "") -> Check:
    return Check(name, Status.UNKNOWN, detail, remedy)


def any_failed(checks: Sequence[Check], strict: bool = False) -> bool:
    """Whether the report fails: a failed check does; with strict, so do warnings and checks
    it could not make (a skipped check never does: it is not this host's)."""
    bad = {Status.FAIL, Status.WARN, Status.UNKNOWN} if strict else {Status.FAIL}
    return any(check.status in bad for check in checks)


# ------------------------------------------------------------------ the plan


@dataclass(frozen=True)
class HostPlan:
    """One host of a rig file, as doctor checks it: the rig, the host, and the validated
    config of each device service the host runs (the fields and defaults that service uses)."""

    rig: RigFile
    host: HostSpec
    configs: Mapping[str, BaseModel]

    @property
    def emulated(self) -> bool:
        return any("sim" in host.services for host in self.rig.hosts)

    @property
    def sim_host(self) -> str | None:
        return next((host.name for host in self.rig.hosts if "sim" in host.services), None)

    def runs(self, service: str) -> list[str]:
        """The rig's hosts that run a service."""
        return [host.name for host in self.rig.hosts if service in host.services]


def plan_for(rig_file: Path, host_name: str) -> HostPlan:
    """The rig file's host, its device services' configs validated. ConfigError (one line
    naming the file and field) for a bad rig file or service table; KeyError for no such
    host."""
    rig = load_rig_file(rig_file)
    host = rig.host(host_name)
    configs = {
        service: validate(
            model,
            {"rig": rig.rig, **rig.services.get(service, {})},
            f"{rig_file}: services.{service}",
        )
        for service, model in DEVICE_CONFIGS.items()
        if service in host.services
    }
    return HostPlan(rig, host, configs)


# ------------------------------------------------------------------ pure verdicts


def sensor_identity_verdict(
    name: str, url: str, identity: BoardIdentity, whiskers: int, rate_hz: int = FRAME_RATE_HZ
) -> Check:
    """The sensor board's IDENT against the whiskers the config expects and the rate the
    whiskers service assumes."""
    said = (
        f"{url}: IDENT {identity.firmware!r}, serial {identity.serial_number}, "
        f"{identity.n_whiskers} whiskers at {identity.rate_hz} Hz"
    )
    if identity.n_whiskers != whiskers:
        return failed(
            name,
            f"{said}; the config expects {whiskers} whiskers",
            "is this the head's board (its serial number)? set services.whiskers.whiskers to "
            "the head's count, or flash the board's firmware for it",
        )
    if identity.rate_hz != rate_hz:
        return failed(
            name,
            f"{said}; the whiskers service assumes {rate_hz} Hz",
            f"the board's firmware must stream at {rate_hz} Hz (contact detection and the "
            "radial estimate count samples at that rate)",
        )
    return passed(name, said)


def deap_limits_verdict(
    name: str, identity: DeapIdentity, status: DeapStatus, config: DeapConfig
) -> Check:
    """The DEAP board's own limits against the deap service's config: its channel count, its
    hardware voltage limit (vmax_v and full_scale_v must not exceed it), and a state with HV
    off while no service drives it."""
    problems: list[tuple[str, str]] = []
    if identity.n_channels != config.channels:
        problems.append(
            (
                f"the board has {identity.n_channels} channels, the config {config.channels}",
                "set services.deap.channels to the board's count (one per whisker)",
            )
        )
    if config.vmax_v > identity.vmax_v:
        problems.append(
            (
                f"vmax_v {config.vmax_v:g} V is above the board's hardware limit "
                f"{identity.vmax_v} V",
                "lower services.deap.vmax_v to at most the board's limit (and the membranes' "
                "rating)",
            )
        )
    if status.vmax_v != identity.vmax_v:
        problems.append(
            (
                f"the board's STATUS says a {status.vmax_v} V limit, its IDENT {identity.vmax_v} V",
                "the board's firmware is inconsistent: have it checked before any HV",
            )
        )
    if len(status.setpoints_v) != identity.n_channels:
        problems.append(
            (
                f"STATUS carries {len(status.setpoints_v)} channels, IDENT {identity.n_channels}",
                "the board's firmware is inconsistent: have it checked before any HV",
            )
        )
    if status.hv_enabled:
        problems.append(
            (
                "HV is on although no deap service of this host is running",
                "something else commands the board: find and stop it; HV must be off while "
                "the deap service is stopped",
            )
        )
    if problems:
        detail = "; ".join(text for text, _ in problems)
        remedy = "; ".join(dict.fromkeys(remedy for _, remedy in problems))
        return failed(name, detail, remedy)
    notes = [
        f"{identity.n_channels} channels as configured",
        f"vmax_v {config.vmax_v:g} V within the hardware limit {identity.vmax_v} V",
        f"HV off, board watchdog {status.watchdog_ms} ms "
        f"(the service sets {config.board_watchdog_ms} ms)",
    ]
    if status.watchdog_tripped:
        notes.append("its watchdog tripped since HV was last enabled (a host stopped with HV on)")
    if config.full_scale_v > identity.vmax_v:
        return Check(
            name,
            Status.WARN,
            "; ".join(notes) + f"; full_scale_v {config.full_scale_v:g} V is beyond the board",
            "full protraction is out of reach: lower services.deap.full_scale_v to the volts "
            "that drive the actuators fully",
        )
    return passed(name, "; ".join(notes))


def controller_info_verdict(name: str, info: str) -> Check:
    """The RAPID server's info reply (code 98): serial number * RobotWare version * robot type."""
    fields = info.split("*")
    if len(fields) != 3 or not all(part.strip() for part in fields):
        return Check(
            name,
            Status.WARN,
            f"info reply {info!r} is not serial*version*type",
            "an older or modified SERVER.mod: install open_abb's SERVER.mod on the controller",
        )
    serial, software, robot = (part.strip() for part in fields)
    said = f"RobotWare {software!r}, robot {robot!r}, serial {serial!r}"
    if not IRB_120.search(robot):
        return Check(
            name,
            Status.WARN,
            f"{said}: not an IRB 120",
            "the neck's workspace and speed limits assume an IRB 120: check them for this arm",
        )
    return passed(name, said)


def logger_verdict(
    name: str, where: str, poses: int, window_s: float, connected: bool, remedy: str
) -> Check:
    """The RAPID logger (LOGGER.mod) heard for window_s: poses must stream."""
    if poses >= 2:
        return passed(name, f"{where}: {poses} poses in {window_s:.1f} s")
    if connected or poses:
        return failed(
            name,
            f"{where} accepts the connection but streamed {poses} poses in {window_s:.1f} s",
            "is LOGGER.mod running in its own RAPID task (and the controller in AUTO)?",
        )
    return failed(name, f"cannot connect to {where}", remedy)


def camera_verdict(
    name: str, width: int, height: int, intrinsics: Intrinsics, intrinsics_file: Path | None
) -> Check:
    """The frames the camera delivers against the intrinsics the camera service uses."""
    source = str(intrinsics_file) if intrinsics_file else "the default camera model"
    if (width, height) != (intrinsics.width, intrinsics.height):
        return failed(
            name,
            f"frames are {width}×{height} but {source} is for "
            f"{intrinsics.width}×{intrinsics.height}",
            "calibrate at the resolution the camera delivers (`bellabot camera calibrate`) and "
            "set services.camera.intrinsics to that file",
        )
    return passed(name, f"{width}×{height} frames, as {source} says")


@dataclass(frozen=True)
class ClockSample:
    """One clock answer: the service's wall clock as it answered, and this host's wall clock
    when the query left and when the answer arrived (ns)."""

    host: str
    service: str
    remote_ns: int
    sent_ns: int
    received_ns: int

    @property
    def rtt_ns(self) -> int:
        return self.received_ns - self.sent_ns

    @property
    def bounds(self) -> tuple[int, int]:
        """Where the remote clock's offset (remote − local) lies: the answer was stamped between
        the query leaving and the answer arriving."""
        return self.remote_ns - self.received_ns, self.remote_ns - self.sent_ns


def offset_bounds(samples: Sequence[ClockSample]) -> tuple[int, int]:
    """The offset of one host's clock: the intersection of its answers' bounds (all its
    services share the clock). If they do not intersect (the clock stepped meanwhile), the
    bounds of the answer with the shortest round trip."""
    if not samples:
        raise ValueError("no clock samples")
    low = max(sample.bounds[0] for sample in samples)
    high = min(sample.bounds[1] for sample in samples)
    if low <= high:
        return low, high
    return min(samples, key=lambda sample: sample.rtt_ns).bounds


def _ms(ns: float) -> str:
    return f"{ns / 1e6:.1f} ms"


def _judge(low: int, high: int, tolerance_ns: int) -> Status:
    if -tolerance_ns <= low and high <= tolerance_ns:
        return Status.PASS
    if low > tolerance_ns or high < -tolerance_ns:
        return Status.FAIL
    return Status.UNKNOWN


def clock_verdict(
    host: str,
    samples: Sequence[ClockSample],
    here: str,
    tolerance_s: float = CLOCK_TOLERANCE_S,
    note: str = "",
) -> Check:
    """One host's clock against this host's (`here`), from its services' answers."""
    name = f"clock {host}"
    if not samples:
        return unknown(
            name,
            f"no service on {host} answered",
            f"start {host}'s services (`bellabot up`, or systemd) and run doctor again; if "
            "they run, the router's access control may be older than the clock queries: "
            "make the rig's files again (`bellabot certs --force`)",
        )
    tolerance_ns = round(tolerance_s * 1e9)
    low, high = offset_bounds(samples)
    middle, half = (low + high) / 2, (high - low) / 2
    best = min(sample.rtt_ns for sample in samples)
    services = sorted({sample.service for sample in samples})
    said = (
        f"{middle / 1e6:+.1f} ms ± {_ms(half)} from {here}'s clock "
        f"({len(samples)} answers of {', '.join(services)}; shortest round trip {_ms(best)})"
        f"{note}"
    )
    verdict = _judge(low, high, tolerance_ns)
    if verdict is Status.PASS:
        return passed(name, said)
    if verdict is Status.FAIL:
        return failed(name, f"{said}: more than {_ms(tolerance_ns)} off", SYNC_REMEDY)
    return unknown(
        name,
        f"{said}: the round trip is too long to tell it within {_ms(tolerance_ns)}",
        "run doctor again when the network is quiet, or on that host",
    )


def clock_spread_verdict(
    bounds: Mapping[str, tuple[int, int]], here: str, tolerance_s: float = CLOCK_TOLERANCE_S
) -> Check:
    """Every measured host's clock against every other's (this host's offset is 0 by
    definition): the spread of the rig's clocks."""
    every = {here: (0, 0), **bounds}
    lows = [low for low, _ in every.values()]
    highs = [high for _, high in every.values()]
    most = max(highs) - min(lows)
    least = max(0, max(lows) - min(highs))
    tolerance_ns = round(tolerance_s * 1e9)
    said = f"{len(every)} hosts ({', '.join(every)}) within {_ms(least)}-{_ms(most)} of each other"
    if most <= tolerance_ns:
        return passed("clocks", said)
    if least > tolerance_ns:
        return failed("clocks", f"{said}: more than {_ms(tolerance_ns)}", SYNC_REMEDY)
    return unknown("clocks", f"{said}: cannot tell within {_ms(tolerance_ns)}")


def _flat(fields: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in fields.items():
        if isinstance(value, Mapping):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def config_drift_verdict(service: str, path: Path, rig: BaseModel, unit: BaseModel) -> Check:
    """A service's own config file (what its systemd unit runs) against the rig file's table
    for it (what doctor checks the devices against): each field as the service sees it."""
    ours, theirs = _flat(rig.model_dump(mode="json")), _flat(unit.model_dump(mode="json"))
    differ = sorted(key for key in ours.keys() | theirs.keys() if ours.get(key) != theirs.get(key))
    name = f"config {service}"
    if not differ:
        return passed(name, f"{path} agrees with the rig file")
    shown = ", ".join(
        f"{key} ({theirs.get(key)!r} there, {ours.get(key)!r} in the rig file)"
        for key in differ[:4]
    )
    more = f" and {len(differ) - 4} more" if len(differ) > 4 else ""
    return failed(
        name,
        f"{path} differs from the rig file: {shown}{more}",
        f"make {path} the rig file's [services.{service}] table, with rig = "
        f'"{ours.get("rig")}" (so the service runs what doctor checked)',
    )


def validity_problem(
    what: str, certificate: x509.Certificate, now: dt.datetime
) -> tuple[Status, str] | None:
    """Whether a certificate is valid now and for long enough (None: it is)."""
    start, end = certificate.not_valid_before_utc, certificate.not_valid_after_utc
    if now < start:
        return Status.FAIL, f"{what} is not valid before {start:%Y-%m-%d %H:%M} UTC"
    if now >= end:
        return Status.FAIL, f"{what} expired on {end:%Y-%m-%d}"
    left = end - now
    if left < dt.timedelta(days=CERT_FAIL_DAYS):
        return Status.FAIL, f"{what} expires in {left.days} days (on {end:%Y-%m-%d})"
    if left < dt.timedelta(days=CERT_WARN_DAYS):
        return Status.WARN, f"{what} expires in {left.days} days (on {end:%Y-%m-%d})"
    return None


def _subject(certificate: x509.Certificate, oid: x509.ObjectIdentifier) -> str:
    values = certificate.subject.get_attributes_for_oid(oid)
    return str(values[0].value) if values else ""


def subject_names(certificate: x509.Certificate) -> list[str]:
    """The DNS names and IP addresses a certificate is valid for."""
    try:
        names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [
        *names.get_values_for_type(x509.DNSName),
        *map(str, names.get_values_for_type(x509.IPAddress)),
    ]


def certificate_verdict(
    name: str,
    certificate: x509.Certificate,
    authority: x509.Certificate,
    host: str,
    rig: str,
    now: dt.datetime,
    key_matches: bool = True,
    dialled: Sequence[str] = (),
    key_private: bool = True,
) -> Check:
    """A host's certificate (from `bellabot certs`) against the rig's CA, the host, the rig,
    the names its clients dial (for the router host's), and the time left on it and the CA."""
    renew = (
        "make new files on the admin machine (`bellabot certs --rig-file … --out … --force`) "
        "and copy ca.pem and each host's own files to it"
    )
    problems: list[tuple[Status, str, str]] = []
    try:
        certificate.verify_directly_issued_by(authority)
    except (ValueError, TypeError, InvalidSignature):
        problems.append(
            (
                Status.FAIL,
                "it is not signed by the rig's CA",
                "copy ca.pem and this host's files from one and the same `bellabot certs` run",
            )
        )
    common_name = _subject(certificate, NameOID.COMMON_NAME)
    if common_name != host:
        problems.append(
            (
                Status.FAIL,
                f"it is {common_name or 'nobody'}'s certificate, not {host}'s",
                f"copy {host}'s own files ({host}.pem, {host}.key)",
            )
        )
    organisation = _subject(certificate, NameOID.ORGANIZATION_NAME)
    if organisation != f"bellabot rig {rig}":
        problems.append(
            (
                Status.FAIL,
                f"it is for {organisation!r}, not rig {rig!r}",
                "make the files with this rig file (`bellabot certs --rig-file …`)",
            )
        )
    if not key_matches:
        problems.append(
            (
                Status.FAIL,
                "the private key is not the certificate's",
                f"copy {host}.key from the same `bellabot certs` run as {host}.pem",
            )
        )
    if not key_private:
        problems.append(
            (
                Status.WARN,
                "its private key may be read by other users",
                "chmod 600 the key (owned by the user the services run as)",
            )
        )
    names = subject_names(certificate)
    missing = [address for address in dialled if address not in names]
    if missing:
        flags = " ".join(f"--address {host}={address}" for address in missing)
        problems.append(
            (
                Status.FAIL,
                f"clients dial {', '.join(missing)} but it names {', '.join(names) or 'nothing'}",
                f"`bellabot certs … --force {flags}`, or dial a name it has",
            )
        )
    for what, one in (("it", certificate), ("the rig's CA", authority)):
        problem = validity_problem(what, one, now)
        if problem is not None:
            status, text = problem
            problems.append((status, text, renew))
    end = min(certificate.not_valid_after_utc, authority.not_valid_after_utc)
    if not problems:
        return passed(
            name, f"{host} of rig {rig}, signed by the rig's CA, valid until {end:%Y-%m-%d}"
        )
    status = Status.FAIL if any(s is Status.FAIL for s, _, _ in problems) else Status.WARN
    detail = "; ".join(text for _, text, _ in problems)
    remedy = "; ".join(dict.fromkeys(remedy for _, _, remedy in problems))
    return Check(name, status, detail, remedy)


# ------------------------------------------------------------------ probes


class ReadOnlyDeapBoard:
    """The DEAP board driver with only its queries reachable: identify and status. Nothing
    here can set a voltage, enable HV or change the watchdog; closing disables HV, as the
    driver's close always does."""

    def __init__(self, url: str, baudrate: int, vmax_v: float, timeout_s: float) -> None:
        self._driver = DeapBoardDriver(url, baudrate, timeout_s, vmax_v=vmax_v)

    def __enter__(self) -> ReadOnlyDeapBoard:
        self._driver.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._driver.close()

    def identify(self) -> DeapIdentity:
        return self._driver.identify()

    def status(self) -> DeapStatus:
        return self._driver.status()


def serial_port_problem(url: str) -> tuple[str, str] | None:
    """For a device path (not a pyserial URL such as socket://): (what is wrong, what to do)
    when it is missing or this user may not open it; None otherwise."""
    if "://" in url:
        return None
    path = Path(url)
    if not path.exists():
        return (
            f"{url} does not exist",
            "plug the board in; check the udev rule that names it (docs/bring-up.md) and "
            "`ls -l /dev/serial/by-id/`",
        )
    if not os.access(path, os.R_OK | os.W_OK):
        return (
            f"{url}: this user may not read and write it",
            "add the user to the dialout group (`sudo usermod -aG dialout $USER`, then log in "
            "again), or fix the udev rule's GROUP/MODE",
        )
    return None


def url_port(url: str) -> int | None:
    """The port of a URL such as socket://127.0.0.1:5100 (None: none, or a device path)."""
    try:
        return urlparse(url).port if "://" in url else None
    except ValueError:
        return None


def within(
    timeout_s: float, call: Callable[[], Any], dispose: Callable[[Any], None] | None = None
) -> Any:
    """call() on a thread of its own, or TimeoutError if it has not returned in timeout_s: for
    library calls with no timeout of their own. A result that comes after the caller gave up
    goes to dispose (a session to close, say)."""
    lock = threading.Lock()
    finished = threading.Event()
    outcome: list[tuple[bool, Any]] = []
    abandoned = False

    def run() -> None:
        try:
            result = (True, call())
        except BaseException as exc:  # handed to the caller
            result = (False, exc)
        with lock:
            if abandoned:
                if result[0] and dispose is not None:
                    dispose(result[1])
                return
            outcome.append(result)
        finished.set()

    threading.Thread(target=run, name="bellabot-doctor-call", daemon=True).start()
    if not finished.wait(timeout_s):
        with lock:
            if not outcome:
                abandoned = True
                raise TimeoutError(f"no answer within {timeout_s:g} s")
    ok, value = outcome[0]
    if not ok:
        raise value
    return value


@dataclass
class Network:
    """What the zenoh checks learned: the session (None if the router was not reached) and
    the services alive, as (service, host) pairs."""

    session: zenoh.Session | None = None
    alive: set[tuple[str, str]] = field(default_factory=set)


def _close(session: zenoh.Session) -> None:
    session.close()


def open_session(settings: ZenohSettings, timeout_s: float) -> zenoh.Session:
    """A client session with the host's settings (multicast scouting off, explicit endpoints:
    common.runtime.session), given up after timeout_s."""
    config = session_config(settings)
    session: zenoh.Session = within(timeout_s, lambda: zenoh.open(config), _close)
    return session


def alive_services(session: zenoh.Session, rig: str, timeout_s: float) -> set[tuple[str, str]]:
    """(service, host) of every liveliness token of the rig."""
    found: set[tuple[str, str]] = set()
    for reply in session.liveliness().get(RigKeys(rig).all_alive(), timeout=timeout_s):
        if reply.ok is None:
            continue
        parsed = parse_alive(str(reply.ok.key_expr))
        if parsed is not None:
            found.add((parsed[1], parsed[2]))
    return found


def sample_clocks(
    session: zenoh.Session, rig: str, rounds: int = CLOCK_ROUNDS, budget_s: float = 3.0
) -> list[ClockSample]:
    """Ask every service's clock `rounds` times (within budget_s), stamping each answer's
    arrival on this host's monotonic clock so a step of the wall clock cannot skew it."""
    key = RigKeys(rig).all_clocks()
    samples: list[ClockSample] = []
    deadline = time.monotonic() + budget_s
    for _ in range(rounds):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        sent_mono, sent_wall = time.monotonic_ns(), time.time_ns()
        for reply in session.get(key, timeout=min(remaining, 1.0)):
            received = sent_wall + (time.monotonic_ns() - sent_mono)
            if reply.ok is None:
                continue
            try:
                answer = decode(bytes(reply.ok.payload), ClockMsg)
            except DecodeError:
                continue
            samples.append(
                ClockSample(answer.host, answer.service, answer.t_ns, sent_wall, received)
            )
    return samples


def load_certificate(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def key_matches(key_file: Path, certificate: x509.Certificate) -> bool:
    key = serialization.load_pem_private_key(key_file.read_bytes(), password=None)
    public = serialization.PublicFormat.SubjectPublicKeyInfo
    encoding = serialization.Encoding.DER
    return key.public_key().public_bytes(encoding, public) == certificate.public_key().public_bytes(
        encoding, public
    )


def tls_paths(config_file: Path, side: str) -> tuple[Path | None, Path | None, Path | None]:
    """(CA, certificate, key) a zenoh config names for one side of its links ("connect" or
    "listen"); ValueError if zenoh cannot read the file."""
    try:
        config = zenoh.Config.from_file(str(config_file))
    except zenoh.ZError as exc:
        raise ValueError(zenoh_reason(exc)) from None

    def path(key: str) -> Path | None:
        value = json.loads(config.get_json(f"transport/link/tls/{key}"))
        return Path(value) if isinstance(value, str) and value else None

    return (
        path("root_ca_certificate"),
        path(f"{side}_certificate"),
        path(f"{side}_private_key"),
    )


# ------------------------------------------------------------------ the checks


class Doctor:
    """The checks of one host, in order; `run()` yields each as it is made."""

    def __init__(
        self,
        plan: HostPlan,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        now: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
        config_dir: Path = UNIT_CONFIG_DIR,
    ) -> None:
        self.plan = plan
        self.timeout_s = timeout_s
        self.config_dir = config_dir
        self.now = now
        self.here = plan.host.name
        # The names this host's services may go by: the rig file's, or (started by hand,
        # without BELLABOT_HOST) the machine's.
        self.local_names = {host_chunk(self.here), host_chunk(socket.gethostname())}
        self.network = Network()

    # -------------------------------------------------------------- order

    def run(self) -> Iterator[Check]:
        try:
            yield from self.service_configs()
            yield from self.certificates()
            yield self.router()
            yield from self.clocks()
            yield from self.whiskers()
            yield from self.deap()
            yield from self.neck()
            yield from self.camera()
        finally:
            if self.network.session is not None:
                self.network.session.close()
                self.network.session = None

    # -------------------------------------------------------------- helpers

    @property
    def endpoints(self) -> list[str]:
        return list(self.plan.host.connect or self.plan.rig.router_endpoints)

    def not_here(self, service: str) -> Check | None:
        """One line for the whole service: skipped if it is not this host's, could not check
        if it runs here now (it holds its device); None: the device is this host's to open."""
        if service not in self.plan.host.services:
            hosts = self.plan.runs(service)
            where = f"runs on {', '.join(hosts)}" if hosts else "no host of the rig file runs it"
            return Check(service, Status.SKIPPED, f"{where}, not {self.here}")
        running = any((service, host) in self.network.alive for host in self.local_names)
        if running:
            return unknown(
                service,
                f"the {service} service is running on {self.here} and holds its device",
                f"stop it (`systemctl stop bellabot@{service}`, or stop `bellabot up`) to have "
                "doctor open the device itself",
            )
        return None

    def emulator_hint(self, port_field: str, setting: str, port: int | None) -> str:
        """What to check of an emulated device that does not answer: the emulator running,
        and the service's setting naming the port the emulator serves it on."""
        from bellabot.services.sim.rig import SimConfig  # only for an emulated rig

        sim = self.plan.sim_host or "the sim host"
        served = self.plan.rig.services.get("sim", {}).get(
            port_field, SimConfig.model_fields[port_field].default
        )
        if port is not None and port != served:
            return (
                f"services.{setting} names port {port}, but the emulator serves it on "
                f"services.sim.{port_field} = {served}"
            )
        return f"is `bellabot sim` running on {sim}?"

    # -------------------------------------------------------------- files

    def service_configs(self) -> Iterator[Check]:
        """Under systemd each service reads its own config file (bellabot@.service:
        <config_dir>/<service>.toml), not the rig file doctor checks: they must agree."""
        services = [name for name in self.plan.host.services if name in SERVICE_MODELS]
        present = [name for name in services if (self.config_dir / f"{name}.toml").is_file()]
        if not present:
            yield Check(
                "service configs",
                Status.SKIPPED,
                f"no {self.config_dir}/<service>.toml here (`bellabot up` runs the rig file's)",
            )
            return
        for service in present:
            path = self.config_dir / f"{service}.toml"
            model = SERVICE_MODELS[service]
            table = {"rig": self.plan.rig.rig, **self.plan.rig.services.get(service, {})}
            name = f"config {service}"
            try:
                unit = load_service_config(model, path, {})
                rig = validate(model, table, f"services.{service}")
            except ConfigError as exc:
                yield failed(name, str(exc), f"fix {path} (the fields of the service's --config)")
                continue
            yield config_drift_verdict(service, path, rig, unit)

    # -------------------------------------------------------------- zenoh

    def certificates(self) -> Iterator[Check]:
        host, rig = self.plan.host, self.plan.rig
        endpoints = [*self.endpoints, *host.router_listen]
        if not any(endpoint.lower().startswith("tls/") for endpoint in endpoints):
            yield Check(
                "certificates",
                Status.SKIPPED,
                "no tls/ endpoint for this host (plain links on loopback)",
            )
            return
        configs = [("certificate", host.zenoh_config, "connect")]
        if host.router:
            configs.append(("router certificate", host.router_zenoh_config, "listen"))
        dialled = [endpoint_host(endpoint) for endpoint in rig.router_endpoints]
        for name, config_file, side in configs:
            if config_file is None:
                yield failed(
                    name,
                    f"{host.name} has tls/ endpoints but no zenoh config file in the rig file",
                    "set the host's zenoh_config (and router_zenoh_config) to the files from "
                    "`bellabot certs` (docs/bring-up.md)",
                )
                continue
            yield self.certificate(name, config_file, side, dialled if side == "listen" else ())

    def certificate(self, name: str, config_file: Path, side: str, dialled: Sequence[str]) -> Check:
        host, rig = self.plan.host.name, self.plan.rig.rig
        copy = f"copy {host}'s files from `bellabot certs` to where the rig file names them"
        if not config_file.is_file():
            return failed(name, f"{config_file} does not exist", copy)
        try:
            ca_file, certificate_file, key_file = tls_paths(config_file, side)
        except ValueError as exc:
            return failed(name, f"{config_file}: {exc}", copy)
        if ca_file is None or certificate_file is None or key_file is None:
            return failed(
                name,
                f"{config_file} names no TLS CA, certificate and key for {side}ing",
                f"use the {host}.json5 `bellabot certs` wrote",
            )
        for path in (ca_file, certificate_file, key_file):
            if not path.is_file():
                return failed(name, f"{path} (named in {config_file}) does not exist", copy)
        try:
            authority = load_certificate(ca_file)
            certificate = load_certificate(certificate_file)
        except (OSError, ValueError) as exc:
            return failed(name, f"cannot read a certificate: {exc}", copy)
        try:
            matches = key_matches(key_file, certificate)
        except PermissionError:
            return unknown(
                name,
                f"this user may not read {key_file}",
                "run doctor as the user the services run as (`sudo -u bellabot …`) or as root",
            )
        except (OSError, ValueError, TypeError) as exc:
            return failed(name, f"cannot read the key {key_file}: {exc}", copy)
        private = not key_file.stat().st_mode & 0o077
        return certificate_verdict(
            name, certificate, authority, host, rig, self.now(), matches, dialled, private
        )

    def router(self) -> Check:
        host, rig = self.plan.host, self.plan.rig
        settings = ZenohSettings(
            Mode.CLIENT, connect=tuple(self.endpoints), config_file=host.zenoh_config
        )
        routers = [spec.name for spec in rig.hosts if spec.router]
        where = ", ".join(routers) or "no host"
        remedy = (
            f"is the router running on {where} (`systemctl status bellabot-router`, or "
            f"`bellabot up --host {where}`)? do the endpoints reach it from here"
        )
        if any(endpoint.lower().startswith("tls/") for endpoint in self.endpoints):
            remedy += (
                "? with TLS: the router's certificate must name what you dial, this host's be "
                "signed by the rig's CA (the certificate checks above)"
            )
        else:
            remedy += "?"
        try:
            session = open_session(settings, self.timeout_s)
        except (zenoh.ZError, TimeoutError) as exc:
            reason = zenoh_reason(exc)
            if reason.startswith("Unable to connect"):
                reason = "no router answers there"
            return failed("router", f"cannot reach {', '.join(self.endpoints)}: {reason}", remedy)
        except ConfigError as exc:
            return failed(
                "router",
                str(exc),
                f"copy {host.name}'s files from `bellabot certs` to where the rig file names them",
            )
        self.network.session = session
        if not list(session.info.routers_zid()):
            return failed(
                "router",
                f"{self.endpoints} answer, but as a peer, not a router",
                "the rig's endpoints must be its router's (`bellabot router`)",
            )
        try:
            self.network.alive = alive_services(session, rig.rig, self.timeout_s)
        except zenoh.ZError as exc:
            return unknown("router", f"reached, but the liveliness query failed: {exc}")
        by_host: dict[str, list[str]] = {}
        for service, name in sorted(self.network.alive):
            by_host.setdefault(name, []).append(service)
        running = "; ".join(f"{name}: {', '.join(names)}" for name, names in by_host.items())
        detail = f"reached over {', '.join(self.endpoints)}; alive: {running or 'nothing yet'}"
        tokens = {host_chunk(name) for name in routers}
        if routers and not any(("router", name) in self.network.alive for name in tokens):
            return Check(
                "router",
                Status.WARN,
                f"{detail}; no router of rig {rig.rig!r} on {where} says it is alive",
                f"start the rig's router with --rig {rig.rig} (`bellabot up` does)",
            )
        return passed("router", detail)

    def clocks(self) -> Iterator[Check]:
        session = self.network.session
        hosts = [spec.name for spec in self.plan.rig.hosts if spec.services or spec.router]
        if session is None:
            yield unknown("clocks", "no router reached: no host's clock can be asked")
            return
        try:
            samples = sample_clocks(session, self.plan.rig.rig, budget_s=self.timeout_s)
        except zenoh.ZError as exc:
            yield unknown("clocks", f"the clock query failed: {exc}")
            return
        by_host: dict[str, list[ClockSample]] = {}
        for sample in samples:
            by_host.setdefault(sample.host, []).append(sample)
        known = {host_chunk(name): name for name in hosts}
        bounds: dict[str, tuple[int, int]] = {}
        for chunk, name in known.items():
            answers = by_host.get(chunk, [])
            if not answers and name == self.here:
                continue  # nothing runs here yet: this host's own clock needs no comparing
            check = clock_verdict(name, answers, self.here)
            yield check
            if answers and name != self.here:
                bounds[name] = offset_bounds(answers)
        for chunk, answers in sorted(by_host.items()):
            if chunk in known:
                continue
            note = " (a host the rig file does not name: started without `bellabot up`?)"
            if chunk in self.local_names:
                note = " (this machine, by its own name: started without `bellabot up`)"
            yield clock_verdict(chunk, answers, self.here, note=note)
        if len(bounds) >= 2:
            yield clock_spread_verdict(bounds, self.here)

    # -------------------------------------------------------------- devices

    def whiskers(self) -> Iterator[Check]:
        name = "whiskers: sensor board"
        skip = self.not_here("whiskers")
        if skip is not None:
            yield skip
            return
        config = self.plan.configs["whiskers"]
        assert isinstance(config, WhiskersConfig)
        problem = serial_port_problem(config.url)
        if problem is not None:
            yield failed(name, *problem)
            return
        remedy = (
            self.emulator_hint("sensor_port", "whiskers.url", url_port(config.url))
            if self.plan.emulated
            else "is the sensor board plugged in and powered, at services.whiskers.baudrate? "
            "is another program holding the port (ModemManager: see docs/bring-up.md)?"
        )
        request_s = max(0.1, self.timeout_s / 4)
        driver = SensorBoardDriver(config.url, config.baudrate, read_timeout_s=request_s)
        try:
            driver.open()
        except SensorLinkError as exc:
            yield failed(name, str(exc), remedy)
            return
        try:
            identity = driver.identify()
        except (SensorLinkError, SensorBoardError) as exc:
            yield failed(name, f"{config.url} opens but: {exc}", remedy)
            return
        finally:
            driver.close()
        yield sensor_identity_verdict(name, config.url, identity, config.whiskers)

    def deap(self) -> Iterator[Check]:
        name = "deap: DEAP board"
        skip = self.not_here("deap")
        if skip is not None:
            yield skip
            return
        config = self.plan.configs["deap"]
        assert isinstance(config, DeapConfig)
        problem = serial_port_problem(config.url)
        if problem is not None:
            yield failed(name, *problem)
            yield unknown("deap: limits", "no board to ask")
            return
        remedy = (
            self.emulator_hint("deap_port", "deap.url", url_port(config.url))
            if self.plan.emulated
            else "is the DEAP board powered and plugged in, at services.deap.baudrate?"
        )
        request_s = max(0.1, self.timeout_s / 4)
        try:
            with ReadOnlyDeapBoard(config.url, config.baudrate, config.vmax_v, request_s) as board:
                identity = board.identify()
                status = board.status()
        except (DeapLinkError, DeapBoardError) as exc:
            yield failed(name, str(exc), remedy)
            yield unknown("deap: limits", "no board to ask")
            return
        yield passed(
            name,
            f"{config.url}: IDENT {identity.firmware!r}, serial {identity.serial_number}, "
            f"{identity.n_channels} channels, hardware limit {identity.vmax_v} V",
        )
        yield deap_limits_verdict("deap: limits", identity, status, config)

    def neck(self) -> Iterator[Check]:
        names = ("neck: controller", "neck: RAPID server", "neck: logger")
        skip = self.not_here("neck")
        if skip is not None:
            yield skip
            return
        config = self.plan.configs["neck"]
        assert isinstance(config, NeckConfig)
        where = f"{config.host}:{config.port}"
        remedy = (
            self.emulator_hint("abb_port", "neck.port", config.port)
            if self.plan.emulated
            else "is the controller on, in AUTO, with SERVER.mod's task running? check the "
            "cable to its service port and services.neck.host/port"
        )
        client = AbbClient(config.host, config.port, timeout_s=self.timeout_s)
        try:
            started = time.monotonic()
            client.ping()
            round_trip = time.monotonic() - started
            info = client.info()
        except AbbTimeout as exc:
            yield failed(
                names[0],
                f"{where}: {exc}",
                "SERVER.mod serves one client at a time: is another one connected (a neck "
                "service elsewhere, RobotStudio)?",
            )
            yield unknown(names[1], "the controller did not answer")
            info = None
        except AbbError as exc:
            yield failed(names[0], str(exc), remedy)
            yield unknown(names[1], "the controller did not answer")
            info = None
        else:
            yield passed(names[0], f"{where} answers a ping in {round_trip * 1e3:.1f} ms")
            yield controller_info_verdict(names[1], info)
        finally:
            client.close()
        yield self.logger(names[2], config)

    def logger(self, name: str, config: NeckConfig) -> Check:
        where = f"{config.host}:{config.logger_port}"
        remedy = (
            self.emulator_hint("abb_logger_port", "neck.logger_port", config.logger_port)
            if self.plan.emulated
            else "is LOGGER.mod running in its own RAPID task? check services.neck.logger_port"
        )
        poses = 0
        lock = threading.Lock()
        first = threading.Event()

        def on_pose(*_: object) -> None:
            nonlocal poses
            with lock:
                poses += 1
            first.set()

        stream = AbbLogger(
            config.host, config.logger_port, on_pose=on_pose, timeout_s=self.timeout_s
        )
        try:
            if first.wait(self.timeout_s):
                with lock:
                    before = poses
                time.sleep(LOGGER_WINDOW_S)  # counting the stream's poses over a window
                with lock:
                    counted = poses - before
            else:
                counted = 0
            connected = stream.stats().connected
        finally:
            stream.stop()
        window = LOGGER_WINDOW_S if counted else self.timeout_s
        return logger_verdict(name, where, counted, window, connected, remedy)

    def camera(self) -> Iterator[Check]:
        names = ("camera: device", "camera: intrinsics")
        skip = self.not_here("camera")
        if skip is not None:
            yield skip
            return
        config = self.plan.configs["camera"]
        assert isinstance(config, CameraConfig)
        calibrate = (
            "calibrate the camera (`bellabot camera calibrate`) and set "
            "services.camera.intrinsics to the file it writes"
        )
        intrinsics_check: Check | None = None
        if config.intrinsics is None:
            intrinsics = default_intrinsics()
            intrinsics_check = Check(
                names[1],
                Status.WARN,
                "no intrinsics file: the camera service uses a default model (600 px focal "
                "length), so its orient errors in mm are off",
                calibrate,
            )
        else:
            try:
                intrinsics = load_intrinsics(config.intrinsics)
            except IntrinsicsFileError as exc:
                yield Check(names[0], Status.UNKNOWN, "no usable intrinsics to open it with")
                yield failed(
                    names[1],
                    f"{exc} (relative paths are from where the services run: {Path.cwd()})",
                    calibrate,
                )
                return
        source = config.source
        device = f"/dev/video{source}" if source.isdigit() else source
        if device.startswith("/dev/") and not Path(device).exists():
            yield failed(
                names[0],
                f"camera {source}: {device} does not exist",
                "plug the camera in (`v4l2-ctl --list-devices` lists them) and set "
                "services.camera.source to its index",
            )
            yield intrinsics_check or unknown(names[1], "no frame to compare it with")
            return
        remedy = (
            self.emulator_hint("camera_port", "camera.source", url_port(source))
            if self.plan.emulated
            else "is the camera plugged in and not used by another program? "
            "(`v4l2-ctl --list-devices`)"
        )
        frame = self.first_frame(source, config)
        if isinstance(frame, str):
            yield failed(names[0], frame, remedy)
            yield intrinsics_check or unknown(names[1], "no frame to compare it with")
            return
        height, width = frame
        yield passed(names[0], f"{source}: {width}×{height} frames")
        verdict = camera_verdict(names[1], width, height, intrinsics, config.intrinsics)
        if intrinsics_check is not None and verdict.status is Status.PASS:
            verdict = intrinsics_check
        yield verdict

    def first_frame(self, source: str, config: CameraConfig) -> tuple[int, int] | str:
        """The first frame's (height, width), or why there is none: the camera service's own
        capture, given up after two failed opens or the timeout."""
        capture = CaptureConfig(
            open_timeout_s=min(config.capture.open_timeout_s, self.timeout_s),
            read_timeout_s=min(config.capture.read_timeout_s, self.timeout_s),
            reconnect_delay_s=0.2,
            buffer_frames=2,
        )
        camera = make_camera(source, None, capture)
        deadline = time.monotonic() + self.timeout_s + capture.open_timeout_s
        try:
            while time.monotonic() < deadline:
                frame = camera.latest()
                if frame is not None:
                    return int(frame.image.shape[0]), int(frame.image.shape[1])
                stats = camera.stats()
                if stats.open_failures >= 2:
                    return f"cannot open {source} ({stats.open_failures} attempts)"
                time.sleep(0.02)
            return f"{source} gave no frame within {self.timeout_s + capture.open_timeout_s:g} s"
        finally:
            camera.close()


def default_host() -> str:
    """The host doctor checks unless told: the name the services go by here."""
    return os.environ.get(HOST_ENV) or socket.gethostname()


def summary(checks: Sequence[Check]) -> str:
    counts = {status: sum(check.status is status for check in checks) for status in Status}
    parts = [f"{counts[status]} {status.value}" for status in Status if counts[status]]
    return ", ".join(parts)
