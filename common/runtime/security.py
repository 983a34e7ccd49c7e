"""Zenoh config fragments for a rig on a real network: mutual TLS and the router's access control.

Plain dicts in zenoh 1.x's config layout, so they can be written as a JSON5 file and given to any
`bellabot` command with `--zenoh-config` (zenoh_session.session_config adds the endpoints).
Zenoh rejects unknown field names when it loads a file, so a typo fails at start, not silently.

Security rests on three settings together: only TLS links are allowed (a plain tcp listener
would let in sessions with no certificate), the router demands a client certificate signed by
the rig's CA (mTLS), and the router's access control grants each certificate's common name only
what it needs. Each service of each host has an identity of its own, `<service>@<host>`: it puts
on the keys that service publishes, serves its queryables and holds its own liveliness token,
so only the orchestrator commands the deap, the neck and the camera and holds the token they
follow. A host's own certificate (its router and its tools, e.g. `bellabot ctl`, `list`,
`record`) watches everything; only the operator's host's steers a run and puts the emergency
stop. Anything not granted is dropped, whoever sends it: any other process of a host that can
read only the host's key can command nothing.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bellabot.common.wire.keys import RigKeys

Fragment = dict[str, Any]

ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
# What every identity may send: interest in data and in who is alive.
WATCH_MESSAGES = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
# Publishing: a host's tools into the rigs any host may publish into (never the live rig), an
# identity into the live rig on the keys its Rights name.
PUBLISH_MESSAGES = ("put", "delete")
# What serving a queryable takes: declaring it and replying from it.
SERVE_MESSAGES = ("declare_queryable", "reply")
# Where `bellabot replay` publishes unless told otherwise: any host's tools (a laptop's too) may
# replay through the router.
DEFAULT_WATCHER_RIGS = ("replay",)


# The systemd credential a unit loads its service's private key as (LoadCredential=): the key
# file stays root's, and only that unit's processes can read the copy under
# $CREDENTIALS_DIRECTORY, which then stands in for the key a config names.
KEY_CREDENTIAL = "zenoh.key"


# The router's identity on its host is `router@<host>`, as if it were a service: its own
# certificate, not the host's, since its host's peers grant it what it relays.
ROUTER_SERVICE = "router"


def identity(service: str, host: str) -> str:
    """The common name of one service's certificate on one host, as the router knows it."""
    return f"{service}@{host}"


@dataclass(frozen=True)
class Rights:
    """What one identity's sessions may send into the live rig besides watching, as key
    expressions; anything else they send is dropped by the router."""

    # the certificate's common name: a host (its router and tools) or `<service>@<host>`
    identity: str
    # put and delete: the keys its service publishes (the operator's host: the emergency stop)
    publish: tuple[str, ...] = ()
    # declare_queryable and reply: the queryables its service serves
    serve: tuple[str, ...] = ()
    # liveliness tokens: its service's own, alive/<service>/<host>/*
    alive: tuple[str, ...] = ()
    # query: operator control, for the operator's host only
    query: tuple[str, ...] = ()
    # a host's tools may also publish into the watcher rigs (e.g. `bellabot replay`); a
    # service publishes only into the live rig
    tools: bool = False


def tls_link(
    ca: Path, certificate: Path, private_key: Path, sides: Sequence[str] = ("listen", "connect")
) -> Fragment:
    """`transport/link`: TLS only, this certificate on the listening side (a router) and the
    connecting side (a client) as `sides` name, the peer's certificate checked against the
    rig's CA in both directions, and the router's name checked against the endpoint a client
    dialled."""
    tls: Fragment = {"root_ca_certificate": str(ca)}
    for side in sides:
        tls |= {f"{side}_certificate": str(certificate), f"{side}_private_key": str(private_key)}
    tls |= {"enable_mtls": True, "verify_name_on_connect": True}
    return {"transport": {"link": {"protocols": ["tls"], "tls": tls}}}


def no_scouting() -> Fragment:
    """Explicit endpoints only: no multicast discovery on the lab network, no gossip."""
    return {"scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}


def _allow(rule_id: str, messages: Sequence[str], flow: str, key_exprs: Sequence[str]) -> Fragment:
    flows = ["ingress", "egress"] if flow == "both" else [flow]
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": flows,
        "permission": "allow",
        "key_exprs": list(key_exprs),
    }


def access_control(
    rig: str,
    identities: Sequence[Rights],
    watcher_rigs: Sequence[str] = DEFAULT_WATCHER_RIGS,
    relayed_by: str | None = None,
) -> Fragment:
    """`access_control` for the router, by certificate common name; for a peer of the router's
    host, `relayed_by` (that router's identity) is also granted what it relays (relay_rights).

    Every identity is told everything (egress is open), may subscribe to anything (data and
    liveliness) and may ask the queryables that only inform (the map's belief, the clocks); a
    host's tools may also publish into the `watcher_rigs` namespaces (e.g. a replay). Into the
    live rig an identity sends only what its Rights name: a host with no rights (the laptop)
    only watches. This is an allow-list on a default deny because zenoh applies a rule only to
    messages whose key expression the rule's includes: a deny rule on `.../neck/cmd` would not
    stop a put to `.../neck/*`, which still reaches the neck. A session named nowhere gets
    nothing. The router's own session (its health and liveliness token) is the router's local
    face, which access control does not filter; what it sends reaches each host through the
    open egress.
    """
    if not identities:
        raise ValueError("access control needs at least one common name")
    if relayed_by is not None:
        identities = [*identities, relay_rights(relayed_by, identities)]
    if rig in watcher_rigs:
        raise ValueError(f"watchers may not publish into the live rig {rig!r}")
    shared = ["watch", "ask", "be_told"]
    rules = [
        _allow("watch", WATCH_MESSAGES, "ingress", ["**"]),
        _allow("ask", ("query",), "ingress", list(RigKeys(rig).public_queryables())),
        _allow("be_told", ALL_MESSAGES, "egress", ["**"]),
    ]
    tools = list(shared)
    if watcher_rigs:
        namespaces = [RigKeys(name).everything() for name in watcher_rigs]
        rules.append(_allow("publish_elsewhere", PUBLISH_MESSAGES, "ingress", namespaces))
        tools.append("publish_elsewhere")
    subjects: list[Fragment] = []
    policies: list[Fragment] = []
    for rights in identities:
        own = []
        for name, messages, keys in (
            ("publish", PUBLISH_MESSAGES, rights.publish),
            ("serve", SERVE_MESSAGES, rights.serve),
            ("alive", ("liveliness_token",), rights.alive),
            ("operate", ("query",), rights.query),
        ):
            if keys:
                rules.append(_allow(f"{rights.identity}/{name}", messages, "ingress", keys))
                own.append(f"{rights.identity}/{name}")
        subjects.append({"id": rights.identity, "cert_common_names": [rights.identity]})
        policies.append(
            {
                "id": rights.identity,
                "rules": [*(tools if rights.tools else shared), *own],
                "subjects": [rights.identity],
            }
        )
    return {
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }
    }


def merged(*fragments: Fragment) -> Fragment:
    """Fragments deep-merged left to right (a later value wins where both set a leaf)."""
    result: Fragment = {}
    for fragment in fragments:
        for key, value in fragment.items():
            if isinstance(value, dict) and isinstance(result.get(key), dict):
                result[key] = merged(result[key], value)
            else:
                result[key] = value
    return result


def host_config(
    ca: Path,
    certificate: Path,
    private_key: Path,
    acl: Fragment | None = None,
) -> Fragment:
    """One host's whole zenoh config (its router's and its tools'); the router's also carries
    the access control."""
    fragments = [no_scouting(), tls_link(ca, certificate, private_key)]
    if acl is not None:
        fragments.append(acl)
    return merged(*fragments)


def service_config(ca: Path, certificate: Path, private_key: Path) -> Fragment:
    """One service's zenoh config on its host: its own certificate, a client's only."""
    return merged(no_scouting(), tls_link(ca, certificate, private_key, sides=("connect",)))


# The loopback address a service that links directly to its host's others listens on.
PEER_ADDRESS = "127.0.0.1"


def relay_rights(router_identity: str, identities: Sequence[Rights]) -> Rights:
    """What a router passes on to the peers of its host: whatever any identity may send (the
    router's own ingress has already judged each sender by its own rights). A peer applies its
    access control to the link the router's traffic comes in on, named by the router's
    certificate, so without these the peers would drop every other host's messages."""
    union: dict[str, dict[str, None]] = {"publish": {}, "serve": {}, "alive": {}, "query": {}}
    for rights in identities:
        for field in union:
            union[field] |= dict.fromkeys(getattr(rights, field))
    return Rights(
        identity=router_identity,
        publish=tuple(union["publish"]),
        serve=tuple(union["serve"]),
        alive=tuple(union["alive"]),
        query=tuple(union["query"]),
    )


def peer_endpoint(port: int) -> str:
    """Where a peer service listens: TLS on its host's loopback, never another interface."""
    return f"tls/{PEER_ADDRESS}:{port}"


def peer_service_config(ca: Path, certificate: Path, private_key: Path, acl: Fragment) -> Fragment:
    """One service's config on a host whose services link directly to each other (peers): its
    own certificate on both sides of a link (it listens for the host's later peers and dials
    the earlier ones and the router), and the rig's access control, which zenoh applies on any
    node: each peer judges every link as the router does, the router's own by the router's
    identity (relay_rights). Mode and endpoints are not here but in the flags the service is
    started with (deployment.peer_flags), the one place the host's peer ports are worked out.
    Gossip stays off, so no session learns a loopback locator to hand to another host; a peer
    links only where told."""
    return merged(no_scouting(), tls_link(ca, certificate, private_key), acl)


def credential_key(environ: Mapping[str, str]) -> Path | None:
    """The private key systemd handed this process (KEY_CREDENTIAL under
    $CREDENTIALS_DIRECTORY), or None outside such a unit."""
    folder = environ.get("CREDENTIALS_DIRECTORY")
    if not folder:
        return None
    key = Path(folder) / KEY_CREDENTIAL
    return key if key.is_file() else None


def render_json5(config: Fragment, comment: str) -> str:
    """The config as a JSON5 file (JSON is JSON5) headed by `//` comment lines."""
    header = "".join(f"// {line}".rstrip() + "\n" for line in comment.splitlines())
    return header + json.dumps(config, indent=2) + "\n"
