"""Rig files: which host runs which services, how each joins zenoh, and each service's config.

A rig file (TOML) names the hosts of one rig (sensor-board PC, ABB PC, laptop, ...), the services
each runs, where the zenoh router lives and the endpoints everyone connects to, plus a config table
per service (the same fields as that service's --config file). `bellabot up` reads it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from bellabot.common.config import load_model
from bellabot.common.keys import SERVICES
from bellabot.services.supervisor import ServiceSpec

RUNNABLE = (*SERVICES, "sim")


# The map's belief about the head (fields of the map's config), handed to the learner as well:
# the geometry learner models the geometry the map assumes.
MAP_BELIEF = ("array", "morph", "morph_params", "seed")


class HostSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1)
    # This host runs the zenoh router, listening on these endpoints.
    router: bool = False
    router_listen: list[str] = Field(default_factory=list)
    services: list[str] = Field(default_factory=list)
    # Endpoints this host's services connect to; the rig's router endpoints if empty.
    connect: list[str] = Field(default_factory=list)
    # A zenoh config file (JSON5) for this host's sessions, e.g. with TLS and credentials.
    zenoh_config: Path | None = None
    # False for an analysis laptop: the router's access control drops its puts to command keys
    # and its control queries.
    may_command: bool = True

    @model_validator(mode="after")
    def _known(self) -> Self:
        for service in self.services:
            if service not in RUNNABLE:
                raise ValueError(f"services: unknown service {service!r} (known: {RUNNABLE})")
        if self.router and not self.router_listen:
            raise ValueError("router_listen: a router host needs at least one listen endpoint")
        return self


class RigFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    # What a service connects to unless its host says otherwise.
    router_endpoints: list[str] = Field(min_length=1)
    hosts: list[HostSpec] = Field(min_length=1)
    # Per-service config tables (the fields of that service's --config file).
    services: dict[str, dict[str, Any]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        names = [h.name for h in self.hosts]
        if len(set(names)) != len(names):
            raise ValueError("hosts: host names must be unique")
        for service in self.services:
            if service not in RUNNABLE:
                raise ValueError(f"services: no service called {service!r}")
        mapped, learner = self.services.get("map", {}), self.services.get("learner", {})
        for key in MAP_BELIEF:
            if key in mapped and key in learner and mapped[key] != learner[key]:
                raise ValueError(
                    f"services.learner.{key}: differs from services.map.{key}; the learner "
                    "is given the map's belief, so leave it out of the learner's table"
                )
        return self

    def host(self, name: str) -> HostSpec:
        for host in self.hosts:
            if host.name == name:
                return host
        raise KeyError(name)


def load_rig_file(path: Path) -> RigFile:
    return load_model(RigFile, path)


def host_specs(rig: RigFile, host_name: str, config_dir: Path) -> list[ServiceSpec]:
    """The processes of one host: its router first, then its services, each with a config file
    written to config_dir (JSON, the service's own --config format)."""
    host = rig.host(host_name)
    connect = host.connect or rig.router_endpoints
    zenoh_flags: list[str] = []
    if host.zenoh_config is not None:
        zenoh_flags += ["--zenoh-config", str(host.zenoh_config)]
    specs: list[ServiceSpec] = []
    if host.router:
        listen = [flag for endpoint in host.router_listen for flag in ("--listen", endpoint)]
        specs.append(ServiceSpec("router", ("router", *listen, "--rig", rig.rig, *zenoh_flags)))
    config_dir.mkdir(parents=True, exist_ok=True)
    for service in host.services:
        settings = {"rig": rig.rig, **rig.services.get(service, {})}
        if service == "learner":
            mapped = rig.services.get("map", {})
            settings |= {key: mapped[key] for key in MAP_BELIEF if key in mapped}
        path = config_dir / f"{service}.json"
        path.write_text(json.dumps(settings, indent=2, default=str))
        head = ("sim",) if service == "sim" else ("run", service)
        connect_flags = [flag for endpoint in connect for flag in ("--connect", endpoint)]
        specs.append(
            ServiceSpec(service, (*head, "--config", str(path), *connect_flags, *zenoh_flags))
        )
    return specs
