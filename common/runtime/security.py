"""Zenoh config fragments for a rig on a real network: mutual TLS and the router's access control.

Plain dicts in zenoh 1.x's config layout, so they can be written as a JSON5 file and given to any
`bellabot` command with `--zenoh-config` (zenoh_session.session_config adds the endpoints).
Zenoh rejects unknown field names when it loads a file, so a typo fails at start, not silently.

Security rests on three settings together: only TLS links are allowed (a plain tcp listener
would let in sessions with no certificate), the router demands a client certificate signed by
the rig's CA (mTLS) whose common name is the host name, and the router's access control gives
each host only what its own services need: it puts on the keys they publish, serves their
queryables and holds their liveliness tokens; only the operator's host steers a run; a host that
may not command watches everything but publishes nothing into the live rig.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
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
# What every host may send: interest in data and in who is alive.
WATCH_MESSAGES = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
# What it may send into the rigs anyone may publish into (never the live rig).
PUBLISH_MESSAGES = ("put", "delete")
# What serving a queryable takes: declaring it and replying from it.
SERVE_MESSAGES = ("declare_queryable", "reply")
# Where `bellabot replay` publishes unless told otherwise: a laptop may replay through the router.
DEFAULT_WATCHER_RIGS = ("replay",)


@dataclass(frozen=True)
class HostRights:
    """What one commanding host's sessions may send into the live rig, as key expressions;
    anything else they send is dropped by the router."""

    host: str
    # put and delete: the keys its services publish
    publish: tuple[str, ...] = ()
    # declare_queryable and reply: the queryables its services serve
    serve: tuple[str, ...] = ()
    # liveliness tokens: its services' own, alive/<service>/<host>/*
    alive: tuple[str, ...] = ()
    # query: operator control, for the operator's host only
    query: tuple[str, ...] = ()


def tls_link(ca: Path, certificate: Path, private_key: Path) -> Fragment:
    """`transport/link`: TLS only, this host's certificate on both the listening side (router)
    and the connecting side (client), the peer's certificate checked against the rig's CA in
    both directions, and the router's name checked against the endpoint a client dialled."""
    return {
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(ca),
                    "listen_certificate": str(certificate),
                    "listen_private_key": str(private_key),
                    "connect_certificate": str(certificate),
                    "connect_private_key": str(private_key),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            }
        }
    }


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
    commanders: Sequence[HostRights],
    watchers: Sequence[str],
    watcher_rigs: Sequence[str] = DEFAULT_WATCHER_RIGS,
) -> Fragment:
    """`access_control` for the router, by certificate common name.

    Every host is told everything (egress is open), may subscribe to anything (data and
    liveliness), may ask the queryables that only inform (the map's belief), and may publish
    into the `watcher_rigs` namespaces (e.g. a replay). Into the live rig a commanding host
    sends only what its HostRights name; a watcher sends nothing else: its puts, other queries,
    queryables and tokens are dropped on arrival. This is an allow-list on a
    default deny because zenoh applies a rule only to messages whose key expression the rule's
    includes: a deny rule on `.../neck/cmd` would not stop a put to `.../neck/*`, which still
    reaches the neck. A session named nowhere gets nothing. The router's own session (its
    health and liveliness token) is the router's local face, which access control does not
    filter; what it sends reaches each host through the open egress.
    """
    if not commanders and not watchers:
        raise ValueError("access control needs at least one common name")
    if rig in watcher_rigs:
        raise ValueError(f"watchers may not publish into the live rig {rig!r}")
    shared = ["watch", "ask", "be_told"]
    rules = [
        _allow("watch", WATCH_MESSAGES, "ingress", ["**"]),
        _allow("ask", ("query",), "ingress", list(RigKeys(rig).public_queryables())),
        _allow("be_told", ALL_MESSAGES, "egress", ["**"]),
    ]
    if watcher_rigs:
        namespaces = [RigKeys(name).everything() for name in watcher_rigs]
        rules.append(_allow("publish_elsewhere", PUBLISH_MESSAGES, "ingress", namespaces))
        shared.append("publish_elsewhere")
    subjects: list[Fragment] = []
    policies: list[Fragment] = []
    for rights in commanders:
        own = []
        for name, messages, keys in (
            ("publish", PUBLISH_MESSAGES, rights.publish),
            ("serve", SERVE_MESSAGES, rights.serve),
            ("alive", ("liveliness_token",), rights.alive),
            ("operate", ("query",), rights.query),
        ):
            if keys:
                rules.append(_allow(f"{rights.host}/{name}", messages, "ingress", keys))
                own.append(f"{rights.host}/{name}")
        subject = f"host/{rights.host}"
        subjects.append({"id": subject, "cert_common_names": [rights.host]})
        policies.append({"id": subject, "rules": [*shared, *own], "subjects": [subject]})
    if watchers:
        subjects.append({"id": "watchers", "cert_common_names": list(watchers)})
        policies.append({"id": "watchers", "rules": shared, "subjects": ["watchers"]})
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
    """One host's whole zenoh config; the router host's also carries the access control."""
    fragments = [no_scouting(), tls_link(ca, certificate, private_key)]
    if acl is not None:
        fragments.append(acl)
    return merged(*fragments)


def render_json5(config: Fragment, comment: str) -> str:
    """The config as a JSON5 file (JSON is JSON5) headed by `//` comment lines."""
    header = "".join(f"// {line}".rstrip() + "\n" for line in comment.splitlines())
    return header + json.dumps(config, indent=2) + "\n"
