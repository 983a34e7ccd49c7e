"""Rig files: which host runs which services, how each joins zenoh, and each service's config.

A rig file (TOML) names the hosts of one rig (sensor-board PC, ABB PC, laptop, ...), the services
each runs, where the zenoh router lives and the endpoints everyone connects to, plus a config table
per service (the same fields as that service's --config file). `bellabot up` reads it, and
`bellabot certs` derives the rights of each host and of each service of each host from it.

On a secured rig each service joins with its own identity: the zenoh config `bellabot certs`
writes for it, `<service>@<host>.json5` beside the host's `zenoh_config`. Where that file is
missing (certificates made before identities per service), the service uses the host's config.

The router's host may link its services directly to each other (`peer_ports_from`): each is then
a zenoh peer listening with its own certificate on its own loopback TLS port and dialling the
router and the host's services before it, and judges every link by the rig's access control
(security.peer_service_config). Their path skips the router's hop; nothing else changes.

A plain (unencrypted, unauthenticated) link off loopback is refused: on a lab network any host
could join it and command the HV board or the arm. Off loopback, endpoints are tls/.
"""

from __future__ import annotations

import ipaddress
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from bellabot.common.config import load_model
from bellabot.common.runtime.security import identity, peer_endpoint
from bellabot.common.wire.topics import SERVICES
from bellabot.services.launch.supervisor import ServiceSpec
from bellabot.services.learner.service import RETIRED, RETIRED_FIELDS

RUNNABLE = (*SERVICES, "sim")
# The processes whose config takes the head's facts from its array file (`array`): the rig
# file's top-level `array` is theirs unless their own table names one.
HEAD_SERVICES = ("sim", "whiskers", "deap", "map")


# Link protocols that neither encrypt nor authenticate: loopback only, unless insecure_tcp.
PLAIN_PROTOCOLS = ("tcp", "udp", "ws")


def _endpoint_address(endpoint: str) -> str:
    """`tcp/[::1]:7447#iface=lo` → `[::1]:7447`: the address, without protocol or options."""
    return re.split(r"[?#]", endpoint.partition("/")[2], maxsplit=1)[0]


def endpoint_host(endpoint: str) -> str:
    """The host part of a zenoh endpoint: `tcp/[::1]:7447#iface=lo` → `::1`."""
    address = _endpoint_address(endpoint)
    if address.startswith("["):
        return address[1:].partition("]")[0]
    return address.rpartition(":")[0] or address


def endpoint_port(endpoint: str) -> int | None:
    """The port of a zenoh endpoint, or None where it names none."""
    port = _endpoint_address(endpoint).rpartition(":")[2]
    return int(port) if port.isdigit() else None


def on_loopback(host: str) -> bool:
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def refuse_plain_off_loopback(endpoints: Sequence[str], where: str = "") -> None:
    """ValueError (prefixed by where, e.g. a host's field) for the first plain endpoint that
    is not on loopback."""
    for endpoint in endpoints:
        protocol = endpoint.partition("/")[0].lower()
        if protocol in PLAIN_PROTOCOLS and not on_loopback(endpoint_host(endpoint)):
            raise ValueError(
                f"{where}{endpoint} is plain {protocol} off loopback, so any host on that "
                "network could command the rig; use tls/ (files from `bellabot certs`)"
            )


class HostSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1)
    # This host runs the zenoh router, listening on these endpoints.
    router: bool = False
    router_listen: list[str] = Field(default_factory=list)
    services: list[str] = Field(default_factory=list)
    # Endpoints this host's services connect to; the rig's router endpoints if empty.
    connect: list[str] = Field(default_factory=list)
    # A zenoh config file (JSON5) for this host's tools, e.g. <host>.json5 from `bellabot
    # certs` (mutual TLS with this host's certificate). Each service uses its own identity's,
    # <service>@<host>.json5 beside it, where there is one (service_zenoh_config).
    zenoh_config: Path | None = None
    # The router's own config, e.g. router/<host>.json5 from `bellabot certs`: it also holds the
    # router's access control, which must stay out of the services' sessions (zenoh would apply
    # it to their link to the router too). Required on a router host that has a zenoh_config.
    router_zenoh_config: Path | None = None
    # False for an analysis laptop: the router's access control lets it watch everything and
    # drops everything it sends into the live rig. True: it may send what its own services send.
    may_command: bool = True
    # True for the operator's PC: only from here may `bellabot ctl` steer a run (the router
    # drops queries to orchestrator/ctl, learner/ctl and deap/ctl from every other host).
    operator: bool = False
    # On the router's host, with its TLS files: its services link directly to each other (zenoh
    # peers), each listening on 127.0.0.1 at this port plus its place in `services`, TLS with
    # its own certificate and the rig's access control on every link. None: every link goes
    # through the router. Safety: loopback only, so these ports are never open to the network.
    peer_ports_from: int | None = Field(default=None, ge=1024, le=65535)

    @model_validator(mode="after")
    def _known(self) -> Self:
        for service in self.services:
            if service not in RUNNABLE:
                raise ValueError(f"services: unknown service {service!r} (known: {RUNNABLE})")
        if self.router and not self.router_listen:
            raise ValueError("router_listen: a router host needs at least one listen endpoint")
        if self.router and self.zenoh_config is not None and self.router_zenoh_config is None:
            raise ValueError(
                "router_zenoh_config: a router host with a zenoh_config needs the router's own "
                "(router/<host>.json5 from `bellabot certs`, with the access control)"
            )
        if not self.router and self.router_zenoh_config is not None:
            raise ValueError("router_zenoh_config: only for a host with router = true")
        if not self.may_command and self.services:
            raise ValueError(
                "services: a host with may_command = false runs none (the router would drop "
                "everything they send)"
            )
        if not self.may_command and self.operator:
            raise ValueError("operator: a host with may_command = false cannot be the operator's")
        if self.peer_ports_from is not None:
            self._check_peer_ports(self.peer_ports_from)
        return self

    def _check_peer_ports(self, first: int) -> None:
        if not self.router:
            raise ValueError(
                "peer_ports_from: only the router's host links its services directly (the "
                "router relays the rest to them under its own identity)"
            )
        if self.zenoh_config is None:
            raise ValueError(
                "peer_ports_from: direct links need the host's TLS files (zenoh_config from "
                "`bellabot certs`): a plain one would bypass the access control"
            )
        last = first + len(self.services) - 1
        if last > 65535:
            raise ValueError(f"peer_ports_from: {len(self.services)} services need ports to {last}")
        taken = {endpoint_port(endpoint) for endpoint in self.router_listen}
        clash = sorted(taken & set(range(first, last + 1)))
        if clash:
            raise ValueError(f"peer_ports_from: port {clash[0]} is the router's (router_listen)")

    def peer_port(self, service: str) -> int | None:
        """Where the service listens for its host's other services, or None (no peer links)."""
        if self.peer_ports_from is None:
            return None
        return self.peer_ports_from + self.services.index(service)


class RigFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    # Safety: True lets plain tcp/ (udp/, ws/) endpoints off loopback through, so any host on
    # that network may join and command. Only for an emulated rig (a host must run `sim`), as
    # `bellabot demo --listen` does to let a laptop join; a rig with hardware uses tls/.
    insecure_tcp: bool = False
    # What a service connects to unless its host says otherwise.
    router_endpoints: list[str] = Field(min_length=1)
    hosts: list[HostSpec] = Field(min_length=1)
    # The head's array file (its whisker count, lengths and channels), for every service in
    # HEAD_SERVICES that does not name its own; None: the shipped head.
    array: Path | None = None
    # Per-service config tables (the fields of that service's --config file).
    services: dict[str, dict[str, Any]] = Field(default_factory=dict)

    @field_validator("router_endpoints")
    @classmethod
    def _secure_endpoints(cls, endpoints: list[str], info: ValidationInfo) -> list[str]:
        if not info.data.get("insecure_tcp"):
            refuse_plain_off_loopback(endpoints)
        return endpoints

    @field_validator("hosts")
    @classmethod
    def _secure_hosts(cls, hosts: list[HostSpec], info: ValidationInfo) -> list[HostSpec]:
        if not info.data.get("insecure_tcp"):
            for host in hosts:
                refuse_plain_off_loopback(host.router_listen, f"{host.name}.router_listen: ")
                refuse_plain_off_loopback(host.connect, f"{host.name}.connect: ")
        return hosts

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        names = [h.name for h in self.hosts]
        if len(set(names)) != len(names):
            raise ValueError("hosts: host names must be unique")
        if self.insecure_tcp and not any("sim" in host.services for host in self.hosts):
            raise ValueError("insecure_tcp: only for an emulated rig (no host runs sim); use tls/")
        for service in self.services:
            if service not in RUNNABLE:
                raise ValueError(f"services: no service called {service!r}")
        learner = self.services.get("learner", {})
        for key in RETIRED_FIELDS:
            if key in learner:
                raise ValueError(f"services.learner.{key}: {RETIRED}")
        return self

    def service_settings(self, service: str) -> dict[str, Any]:
        """A service's config as the rig file states it: its table, the rig's name and (for
        the services in HEAD_SERVICES that name none of their own) the rig's array file."""
        settings = {"rig": self.rig, **self.services.get(service, {})}
        if self.array is not None and service in HEAD_SERVICES:
            settings.setdefault("array", str(self.array))
        return settings

    def host(self, name: str) -> HostSpec:
        for host in self.hosts:
            if host.name == name:
                return host
        raise KeyError(name)


def load_rig_file(path: Path) -> RigFile:
    return load_model(RigFile, path)


def service_zenoh_config(host: HostSpec, service: str) -> Path | None:
    """The zenoh config of the service's own identity on the host, beside the host's and named
    after the identity (`<service>@<host>.json5`, as `bellabot certs` writes it), if there is
    one; None where the host has no zenoh config."""
    if host.zenoh_config is None:
        return None
    own = host.zenoh_config.with_name(identity(service, host.name) + host.zenoh_config.suffix)
    return own if own.is_file() else None


def services_without_identity(rig: RigFile, host_name: str) -> list[str]:
    """The host's services that will join with the host's config for want of their own."""
    host = rig.host(host_name)
    if host.zenoh_config is None:
        return []
    return [s for s in host.services if service_zenoh_config(host, s) is None]


def host_specs(rig: RigFile, host_name: str, config_dir: Path) -> list[ServiceSpec]:
    """The processes of one host: its router first, then its services, each with a config file
    written to config_dir (JSON, the service's own --config format) and its own identity's
    zenoh config (the host's where it has none)."""
    host = rig.host(host_name)
    connect = host.connect or rig.router_endpoints
    specs: list[ServiceSpec] = []
    if host.router:
        listen = [flag for endpoint in host.router_listen for flag in ("--listen", endpoint)]
        router_flags = []
        if host.router_zenoh_config is not None:
            router_flags = ["--zenoh-config", str(host.router_zenoh_config)]
        specs.append(ServiceSpec("router", ("router", *listen, "--rig", rig.rig, *router_flags)))
    config_dir.mkdir(parents=True, exist_ok=True)
    for service in host.services:
        settings = rig.service_settings(service)
        path = config_dir / f"{service}.json"
        path.write_text(json.dumps(settings, indent=2, default=str))
        head = ("sim",) if service == "sim" else ("run", service)
        connect_flags = [flag for endpoint in connect for flag in ("--connect", endpoint)]
        connect_flags += peer_flags(host, service)
        zenoh_config = service_zenoh_config(host, service) or host.zenoh_config
        zenoh_flags = [] if zenoh_config is None else ["--zenoh-config", str(zenoh_config)]
        specs.append(
            ServiceSpec(service, (*head, "--config", str(path), *connect_flags, *zenoh_flags))
        )
    return specs


def peer_flags(host: HostSpec, service: str) -> list[str]:
    """The zenoh flags that make a service of a host with peer links a peer (none elsewhere);
    the router's endpoints are its --connect as for any service."""
    if host.peer_ports_from is None:
        return []
    return peer_link_flags(host.services, host.peer_ports_from, service)


def peer_link_flags(services: Sequence[str], first_port: int, service: str) -> list[str]:
    """The zenoh flags that make `service`, one of `services` linked directly to each other
    from `first_port` up (one port each, in order), a peer: its loopback TLS listener and the
    services before it, which it dials (so each pair of peers has one link)."""
    place = services.index(service)
    dials = [flag for n in range(place) for flag in ("--connect", peer_endpoint(first_port + n))]
    return ["--mode", "peer", "--listen", peer_endpoint(first_port + place), *dials]
