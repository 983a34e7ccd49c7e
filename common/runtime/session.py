"""Zenoh configs the rig's way: multicast scouting off, explicit endpoints only.

A user's own config file is the base when given; multicast scouting stays off unless that file
itself sets it (a deliberate choice), and endpoints given as flags override the file's. A session
listens only where a flag or the file says: zenoh's own default has a peer listen on tcp/[::]:0
and a router on tcp/[::]:7447, every interface of the host.
What zenoh would refuse of them (a malformed endpoint, a link it lacks, a config file it cannot
parse) is a ZenohConfigError whose one line names the flag and file, never a zenoh traceback.
What only opening a session can tell (a TLS key missing, a link the file's transport disallows)
stays zenoh's error on open. Under a systemd unit that loads the service's private key as a
credential (security.KEY_CREDENTIAL), that copy stands in for every key the config file names.
"""

from __future__ import annotations

import json
import os
import random
import re
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from bellabot.common.config import ConfigError, read_text
from bellabot.common.runtime.modes import DEFAULT_ROUTER_ENDPOINT, Mode
from bellabot.common.runtime.security import credential_key

ENDPOINT_FORM = "<protocol>/<address>[?<metadata>][#<config>]"
# Links whose address is <host>:<port> (an IPv6 host in brackets).
SOCKET_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
# Every link the eclipse-zenoh Python wheel (1.x) is built with; unixsock-stream's address is
# a socket path.
LINK_PROTOCOLS = (*SOCKET_PROTOCOLS, "unixsock-stream")
# Links zenoh 1.x has that the Python wheel leaves out: a session refuses them ("Unicast not
# supported"), and a service would retry one for ever.
UNBUILT_PROTOCOLS = ("serial", "unixpipe", "vsock")
# The two ends of a TLS link a config may name a certificate and key for.
TLS_SIDES = ("connect", "listen")
_PORT = re.compile(r"[0-9]{1,5}")
# What zenoh listens on when nothing says (per mode, on every interface), as its config reads it.
_ZENOH_DEFAULT_LISTEN = zenoh.Config().get_json("listen/endpoints")
# zenoh ends its messages with where in its Rust source they were raised: " at /…/x.rs:86."
_SOURCE_LOCATION = re.compile(r" at \S+\.rs:\d+\.?")
# serde's errors as zenoh wraps them: Message { msg: "…", location: Some(Location { … }) }
_SERDE_MESSAGE = re.compile(
    r'Message \{ msg: "(?P<msg>.*)", location: '
    r"(?:Some\(Location \{ line: (?P<line>\d+), column: (?P<column>\d+) \}\)|None) \}",
    re.DOTALL,
)
# json5's parse errors: " --> 1:1", the offending line, then "= expected …"
_PARSER_POSITION = re.compile(r"\s*--> (?P<line>\d+):(?P<column>\d+)")


class ZenohConfigError(ConfigError):
    """Settings zenoh would refuse; the message is one line naming the flag (and file)."""


@dataclass(frozen=True)
class ZenohSettings:
    """How a process joins the rig network (checked when session_config builds it)."""

    mode: Mode = Mode.CLIENT
    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = ()
    config_file: Path | None = None

    @classmethod
    def from_flags(
        cls,
        mode: Mode,
        connect: Sequence[str] | None,
        listen: Sequence[str] | None,
        config_file: Path | None,
        default_connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
    ) -> ZenohSettings:
        """Flags as typer hands them: no --connect means the local router (or nothing for a
        router itself, which only listens)."""
        return cls(
            mode=mode,
            connect=tuple(connect) if connect else tuple(default_connect),
            listen=tuple(listen or ()),
            config_file=config_file,
        )


# Where the kernel draws the local ports of outgoing connections and of bind(0), when the
# machine does not say (Linux's default).
DEFAULT_EPHEMERAL_PORTS = (32768, 60999)
# The lowest port free_port hands out: above the well-known and most registered services' ports.
LOWEST_CHOSEN_PORT = 20000
_PORT_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_handed_out: set[int] = set()
_port_draw = random.Random()


def ephemeral_port_range() -> tuple[int, int]:
    """The kernel's range for outgoing connections' local ports (inclusive)."""
    try:
        low, high = (int(field) for field in _PORT_RANGE_FILE.read_text().split())
    except (OSError, ValueError):
        return DEFAULT_EPHEMERAL_PORTS
    return low, high


# LOW-HIGH: the ports free_port draws from, for several rigs (or test workers) on one machine,
# each given its own slice; unset, LOWEST_CHOSEN_PORT up to the ephemeral range.
PORTS_ENV = "BELLABOT_PORTS"


def chosen_port_range() -> tuple[int, int]:
    """The inclusive range free_port draws from: BELLABOT_PORTS, or the default below the
    kernel's ephemeral range."""
    value = os.environ.get(PORTS_ENV)
    if value is None:
        low = max(LOWEST_CHOSEN_PORT, 1024)
        high = ephemeral_port_range()[0] - 1
        return (low, high) if high > low else (1024, 65535)
    try:
        low, high = (int(part) for part in value.split("-"))
    except ValueError:
        raise ConfigError(f"{PORTS_ENV}={value!r}: expected LOW-HIGH, e.g. 24000-24999") from None
    if not 1024 <= low <= high <= 65535:
        raise ConfigError(f"{PORTS_ENV}={value!r}: expected 1024 <= LOW <= HIGH <= 65535")
    return low, high


def _bindable(port: int) -> bool:
    with socket.socket() as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A TCP port free on loopback now, for a router or emulated device of this machine.

    Drawn below the ephemeral range: a port from bind(0) is one the kernel may give the very next
    outgoing connection (a zenoh session's, say) before the server that was meant to have it
    binds, and then the server cannot serve. Never the same port twice in one process."""
    low, high = chosen_port_range()
    for _ in range(1000):
        port = _port_draw.randint(low, high)
        if port in _handed_out or not _bindable(port):
            continue
        _handed_out.add(port)
        return port
    raise OSError(f"no free loopback port in {low}-{high}")


def free_ports_in_a_row(count: int) -> int:
    """The first of `count` loopback ports in a row, free now and within chosen_port_range: for
    a host's peer links (`peer_ports_from`), one port per service from the first. Never the
    same ports twice in one process."""
    low, high = chosen_port_range()
    for _ in range(1000):
        first = free_port()
        ports = range(first + 1, first + count)
        if (
            first + count - 1 <= high
            and not _handed_out & set(ports)
            and all(map(_bindable, ports))
        ):
            _handed_out.update(ports)
            return first
    raise OSError(f"no {count} free loopback ports in a row in {low}-{high}")


def endpoint_problem(endpoint: str) -> str | None:
    """Why zenoh would refuse `endpoint`, or None: the syntax its EndPoint parser accepts, a
    link this zenoh has, and <host>:<port> for a socket link (checked, not resolved: a rig
    host's name may not resolve yet)."""
    split = _split_endpoint(endpoint)
    if split is None:
        return f"not of the form {ENDPOINT_FORM}, e.g. {DEFAULT_ROUTER_ENDPOINT}"
    protocol, address = split
    links = ", ".join(LINK_PROTOCOLS)
    if protocol in UNBUILT_PROTOCOLS:
        return f"zenoh-python is built without the {protocol} link (it has {links})"
    if protocol not in LINK_PROTOCOLS:
        return f"unknown protocol {protocol!r} (zenoh has {links})"
    if not address:
        return f"no address after {protocol}/"
    if protocol in SOCKET_PROTOCOLS:
        return _socket_address_problem(address)
    return None


def _split_endpoint(endpoint: str) -> tuple[str, str] | None:
    """(protocol, address) as zenoh's EndPoint parser splits them; None where it refuses: a
    protocol and something after the first "/", and no empty or misplaced "?" or "#" part."""
    protocol, slash, rest = endpoint.partition("/")
    if not slash or not protocol or not rest:
        return None
    after_protocol, end = len(protocol), len(endpoint)
    metadata, config = endpoint.find("?"), endpoint.find("#")
    if metadata >= 0 and config >= 0:
        ordered = after_protocol < metadata and metadata + 1 < config
        well_formed = ordered and config + 1 < end
    elif metadata >= 0:
        well_formed = after_protocol < metadata and metadata + 1 < end
    elif config >= 0:
        well_formed = after_protocol < config and config + 1 < end
    else:
        well_formed = True
    if not well_formed:
        return None
    address_end = min((i for i in (metadata, config) if i >= 0), default=end)
    return protocol, endpoint[after_protocol + 1 : address_end]


def _socket_address_problem(address: str) -> str | None:
    if address.startswith("["):
        host, separator, port = address[1:].partition("]:")
        if not separator:
            return "an IPv6 address is written [address]:port"
    else:
        host, separator, port = address.rpartition(":")
        if not separator:
            return f"no port in {address!r}: the address is <host>:<port>"
        if ":" in host:
            return "an IPv6 address goes in brackets: [address]:port"
    if not host or "/" in host or any(character.isspace() for character in host):
        return f"bad host {host!r}: the address is <host>:<port>"
    if not _PORT.fullmatch(port) or int(port) > 65535:
        return f"bad port {port!r}: a number 0-65535"
    return None


def check_endpoints(flag: str, endpoints: Sequence[str]) -> None:
    """ZenohConfigError naming the flag and the first endpoint zenoh would refuse."""
    for endpoint in endpoints:
        problem = endpoint_problem(endpoint)
        if problem is not None:
            raise ZenohConfigError(f"{flag}: {endpoint!r}: {problem}")


def zenoh_reason(error: Exception | str) -> str:
    """zenoh's reason for refusing a config, on one line: without the Rust source locations and
    serde's wrapping, with the line and column in the file where zenoh gives them."""
    text = _SOURCE_LOCATION.sub("", str(error)).strip()
    serde = _SERDE_MESSAGE.search(text)
    if serde is not None:
        reason = " ".join(serde["msg"].replace('\\"', '"').split())
        if serde["line"] is None:
            return reason
        return f"{reason} (line {serde['line']}, column {serde['column']})"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines:
        return "refused"
    position = _PARSER_POSITION.match(lines[0])
    if position is None:
        return lines[0]
    expected = next((line[2:] for line in lines if line.startswith("= ")), "not JSON5")
    return f"{expected} (line {position['line']}, column {position['column']})"


def _base_config(path: Path | None) -> tuple[zenoh.Config, bool]:
    """The user's config file (or zenoh's defaults), and whether the file mentions multicast."""
    if path is None:
        return zenoh.Config(), False
    try:
        text = read_text(path)
    except ConfigError as exc:
        raise ZenohConfigError(f"--zenoh-config: {exc}") from None
    try:
        config = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"--zenoh-config: {path}: {zenoh_reason(exc)}") from None
    return config, "multicast" in text


def _insert(config: zenoh.Config, key: str, value: object, flag: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ZenohConfigError(
            f"{flag}: zenoh refuses {key} = {json.dumps(value)}: {zenoh_reason(exc)}"
        ) from None


def session_config(settings: ZenohSettings) -> zenoh.Config:
    """The zenoh config of `settings`; ZenohConfigError for an endpoint zenoh would refuse or
    a value it refuses while the config is built."""
    check_endpoints("--connect", settings.connect)
    check_endpoints("--listen", settings.listen)
    config, user_chose_multicast = _base_config(settings.config_file)
    credential = credential_key(os.environ)
    if credential is not None:
        for side in TLS_SIDES:
            field = f"transport/link/tls/{side}_private_key"
            if json.loads(config.get_json(field)) is not None:
                _insert(config, field, str(credential), "--zenoh-config")
    if not user_chose_multicast:
        _insert(config, "scouting/multicast/enabled", False, "--zenoh-config")
    multicast_off = json.loads(config.get_json("scouting/multicast/enabled")) is False
    if multicast_off and json.loads(config.get_json("scouting/delay")) is None:
        # Nothing is scouted, so nothing to wait for: a session opens at once (0.5 s otherwise).
        _insert(config, "scouting/delay", 0, "--zenoh-config")
    _insert(config, "mode", settings.mode.value, "--mode")
    if settings.connect:
        _insert(config, "connect/endpoints", list(settings.connect), "--connect")
    if settings.listen:
        _insert(config, "listen/endpoints", list(settings.listen), "--listen")
    elif config.get_json("listen/endpoints") == _ZENOH_DEFAULT_LISTEN:
        _insert(config, "listen/endpoints", [], "--listen")
    return config


def open_when_reachable(settings: ZenohSettings, timeout_s: float) -> zenoh.Session:
    """Open a session, retrying while its endpoints are not up yet (e.g. a router starting);
    ZenohConfigError at once for settings zenoh refuses (retrying cannot fix those)."""
    config = session_config(settings)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
