"""The bench's secured network: the shipped rig's mutual TLS and access control, for the bench's
own processes, made from the same pieces `bellabot certs` makes a rig's files from.

One CA; the router's own identity (`router@bench-pc`, dialled at 127.0.0.1); an identity per
process on the router's host (the pipeline's services, the orchestrator's stand-in, the floor's
relays), each granted what it publishes, serves and holds alive and nothing else; and the bench's
own session, the neck's stand-in on another host (`bench@abb-pc`), which drives the whisker
commands. With peer links, each process's certificate also serves on loopback, its config
carries the access control (and what the router relays), and its flags link it to the processes
of its group before it, as deployment.peer_flags links a rig host's services.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from bellabot.common.runtime import certs as tls_certs
from bellabot.common.runtime import security
from bellabot.common.runtime.security import ROUTER_SERVICE, Rights, identity
from bellabot.common.runtime.session import free_port, free_ports_in_a_row
from bellabot.common.wire.keys import RigKeys
from bellabot.services.launch.deployment import peer_link_flags

# The processes of the router's host, each group linked directly within itself (in this order)
# when peers: the pipeline's services and the orchestrator's stand-in, and the floor's relays.
PIPELINE_PROCESSES = ("whiskers", "map", "learner", "reflex")
# The services a contact crosses to the orient command, each a stage of the floor's relays.
STAGES = ("whiskers", "learner", "orchestrator")
FLOOR_PROCESSES = tuple(f"relay-{stage}" for stage in STAGES)
# The service each pipeline process is, as the rig's keys know it (the reflex is the
# orchestrator's stand-in).
ROLES = {"whiskers": "whiskers", "map": "map", "learner": "learner", "reflex": "orchestrator"}
# The bench's own session: the neck's stand-in, a client of the router from another host.
BENCH_SESSION = "bench"
ROUTER_HOST = "bench-pc"
OTHER_HOST = "abb-pc"
LOOPBACK = "127.0.0.1"


@dataclass(frozen=True)
class SecuredFiles:
    """Where the router listens and its config; each process's zenoh config and, with peer
    links, its peer flags (by the bench's name for it: PIPELINE_PROCESSES, FLOOR_PROCESSES,
    BENCH_SESSION)."""

    router_endpoint: str
    router_config: Path
    configs: dict[str, Path]
    peer_flags: dict[str, list[str]] = field(default_factory=dict)


def bench_rights(rig: str) -> list[Rights]:
    """What each process may send: a pipeline process what its role's service sends (and its
    own health, clock and token), a relay its stage of the floor, the bench's session the
    whisker commands."""
    keys = RigKeys(rig)
    rights = [
        Rights(
            identity(name, ROUTER_HOST),
            publish=(*keys.published_by(role), keys.health(name)),
            serve=(*keys.served_by(role), keys.clock(name)),
            alive=(keys.alive_of(name),),
        )
        for name, role in ROLES.items()
    ]
    rights += [
        Rights(identity(relay, ROUTER_HOST), publish=(keys.bench_floor(stage),))
        for stage, relay in enumerate(FLOOR_PROCESSES, start=1)
    ]
    rights.append(Rights(identity(BENCH_SESSION, OTHER_HOST), publish=(keys.whiskers_cmd,)))
    return rights


def _write(folder: Path, name: str, made: tls_certs.Credentials) -> tuple[Path, Path]:
    certificate, key = folder / f"{name}.pem", folder / f"{name}.key"
    tls_certs.write_certificate(certificate, made.certificate)
    tls_certs.write_private_key(key, made.key)
    return certificate, key


def _config(folder: Path, name: str, config: security.Fragment) -> Path:
    path = folder / f"{name}.json5"
    path.write_text(security.render_json5(config, f"bench: {name}"))
    return path


def _linked(group: Sequence[str]) -> dict[str, list[str]]:
    first = free_ports_in_a_row(len(group))
    return {name: peer_link_flags(group, first, name) for name in group}


def secured_files(folder: Path, peers: bool, rig: str) -> SecuredFiles:
    """Write the bench rig's CA, certificates, keys and zenoh configs into folder/tls."""
    out = folder / "tls"
    out.mkdir(parents=True, exist_ok=True)
    authority = tls_certs.make_authority(rig)
    ca = out / "ca.pem"
    tls_certs.write_certificate(ca, authority.certificate)
    rights = bench_rights(rig)
    router = identity(ROUTER_SERVICE, ROUTER_HOST)
    made = tls_certs.make_host_certificate(
        authority, rig, ROUTER_HOST, [LOOPBACK], days=1, common_name=router
    )
    certificate, key = _write(out, router, made)
    acl = security.access_control(rig, rights, watcher_rigs=())
    router_config = _config(out, router, security.host_config(ca, certificate, key, acl))
    peer_acl = security.access_control(rig, rights, watcher_rigs=(), relayed_by=router)
    configs: dict[str, Path] = {}
    for name in (*PIPELINE_PROCESSES, *FLOOR_PROCESSES):
        own = identity(name, ROUTER_HOST)
        serves = (security.PEER_ADDRESS,) if peers else ()
        made = tls_certs.make_service_certificate(authority, rig, own, days=1, serves=serves)
        certificate, key = _write(out, own, made)
        if peers:
            config = security.peer_service_config(ca, certificate, key, peer_acl)
        else:
            config = security.service_config(ca, certificate, key)
        configs[name] = _config(out, own, config)
    bench = identity(BENCH_SESSION, OTHER_HOST)
    certificate, key = _write(
        out, bench, tls_certs.make_service_certificate(authority, rig, bench, days=1)
    )
    configs[BENCH_SESSION] = _config(out, bench, security.service_config(ca, certificate, key))
    links = {**_linked(PIPELINE_PROCESSES), **_linked(FLOOR_PROCESSES)} if peers else {}
    return SecuredFiles(f"tls/{LOOPBACK}:{free_port()}", router_config, configs, links)
