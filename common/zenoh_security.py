"""Zenoh config fragments for a rig on a real network: mutual TLS and the router's access control.

Plain dicts in zenoh 1.x's config layout, so they can be written as a JSON5 file and given to any
`bellabot` command with `--zenoh-config` (zenoh_session.session_config adds the endpoints).
Zenoh rejects unknown field names when it loads a file, so a typo fails at start, not silently.

Security rests on three settings together: only TLS links are allowed (a plain tcp listener
would let in sessions with no certificate), the router demands a client certificate signed by
the rig's CA (mTLS) whose common name is the host name, and the router's access control lets
the hosts that may not command watch everything but publish nothing into the live rig.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bellabot.common.keys import RigKeys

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
# What a host that may not command may send: interest in data and in who is alive.
WATCH_MESSAGES = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
# What it may send into the rigs it is allowed to publish into (never the live rig).
PUBLISH_MESSAGES = ("put", "delete")
# Where `bellabot replay` publishes unless told otherwise: a laptop may replay through the router.
DEFAULT_WATCHER_RIGS = ("replay",)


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
    commanders: Sequence[str],
    watchers: Sequence[str],
    watcher_rigs: Sequence[str] = DEFAULT_WATCHER_RIGS,
) -> Fragment:
    """`access_control` for the router, by certificate common name.

    Commanders may send and receive anything. Watchers receive everything and may subscribe to
    anything (data and liveliness), but may publish only into the `watcher_rigs` namespaces
    (e.g. a replay): their puts to the live rig's command keys, their queries to its control
    queryables, their queryables and liveliness tokens are all dropped on arrival. This is an
    allow-list on a default deny because zenoh applies a rule only to messages whose key
    expression the rule's includes: a deny rule on `.../neck/cmd` would not stop a watcher's put
    to `.../neck/*`, which still reaches the neck. A session named in neither list gets nothing.
    """
    if not commanders and not watchers:
        raise ValueError("access control needs at least one common name")
    if rig in watcher_rigs:
        raise ValueError(f"watchers may not publish into the live rig {rig!r}")
    rules: list[Fragment] = []
    subjects: list[Fragment] = []
    policies: list[Fragment] = []
    if commanders:
        rules.append(_allow("anything", ALL_MESSAGES, "both", ["**"]))
        subjects.append({"id": "commanders", "cert_common_names": list(commanders)})
        policies.append({"id": "commanders", "rules": ["anything"], "subjects": ["commanders"]})
    if watchers:
        rules.append(_allow("watch", WATCH_MESSAGES, "ingress", ["**"]))
        rules.append(_allow("be_told", ALL_MESSAGES, "egress", ["**"]))
        watcher_rules = ["watch", "be_told"]
        if watcher_rigs:
            namespaces = [RigKeys(name).everything() for name in watcher_rigs]
            rules.append(_allow("publish_elsewhere", PUBLISH_MESSAGES, "ingress", namespaces))
            watcher_rules.append("publish_elsewhere")
        subjects.append({"id": "watchers", "cert_common_names": list(watchers)})
        policies.append({"id": "watchers", "rules": watcher_rules, "subjects": ["watchers"]})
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
