"""Test networks: network namespaces joined by veth pairs, standing in for the rig's machines and
cables. Every namespace and link a NetLab makes is removed when it closes, whatever happened."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

# Addresses come from one private /24 per lab, 10.213.X.0/24 with X unused on this machine; each
# link takes the next /30 of it.
SUBNET_PREFIX = "10.213."
BELLABOT = Path(sys.executable).with_name("bellabot")


def ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


def checked_ip(*args: str) -> None:
    done = ip(*args)
    assert done.returncode == 0, f"ip {' '.join(args)}: {done.stderr.strip()}"


def unused_subnet() -> str:
    """'10.213.X.' such that no interface has an address in 10.213.X.0/24."""
    used = ip("-o", "addr").stdout
    for offset in range(256):
        prefix = f"{SUBNET_PREFIX}{(os.getpid() + offset) % 256}."
        if prefix not in used:
            return prefix
    raise AssertionError("every 10.213.X.0/24 is in use")


@dataclass(frozen=True)
class Link:
    """One veth pair: `a_end` in namespace a (None: the root namespace), `b_end` in b."""

    a: str | None
    b: str
    a_end: str
    b_end: str
    a_address: str
    b_address: str


class NetLab:
    """Namespaces named `bb<tag><pid>`; skips the test where `ip netns` is not permitted."""

    def __init__(self, tag: str) -> None:
        self.suffix = f"{tag}{os.getpid() % 100_000}"
        self.namespaces: list[str] = []
        self.links: list[Link] = []
        self.prefix = ""

    def namespace(self, name: str) -> str:
        namespace = f"bb{name}{self.suffix}"
        try:
            added = ip("netns", "add", namespace)
        except FileNotFoundError:
            pytest.skip("no `ip` command (iproute2) on this machine")
        if added.returncode != 0:
            pytest.skip(f"ip netns add is not permitted here: {added.stderr.strip()}")
        self.namespaces.append(namespace)
        checked_ip("-n", namespace, "link", "set", "lo", "up")
        return namespace

    def link(self, a: str | None, b: str) -> Link:
        """A veth pair from a (None: the root namespace) to b, with the next /30 of the lab."""
        if not self.prefix:
            self.prefix = unused_subnet()
        index = len(self.links)
        link = Link(
            a,
            b,
            f"bb{index}a{self.suffix}"[:15],
            f"bb{index}b{self.suffix}"[:15],
            f"{self.prefix}{4 * index + 1}",
            f"{self.prefix}{4 * index + 2}",
        )
        checked_ip("link", "add", link.a_end, "type", "veth", "peer", "name", link.b_end)
        self.links.append(link)
        checked_ip("link", "set", link.b_end, "netns", b)
        if a is not None:
            checked_ip("link", "set", link.a_end, "netns", a)
        for namespace, end, address in (
            (a, link.a_end, link.a_address),
            (b, link.b_end, link.b_address),
        ):
            where = ("-n", namespace) if namespace else ()
            checked_ip(*where, "addr", "add", f"{address}/30", "dev", end)
            checked_ip(*where, "link", "set", end, "up")
        return link

    def set_link(self, link: Link, up: bool) -> None:
        """Cut (or restore) a link at its a end, as pulling the cable would."""
        where = ("-n", link.a) if link.a else ()
        checked_ip(*where, "link", "set", link.a_end, "up" if up else "down")

    def close(self) -> None:
        for link in self.links:
            ip(*(("-n", link.a) if link.a else ()), "link", "del", link.a_end)
        for namespace in self.namespaces:
            ip("netns", "del", namespace)


def in_namespace(namespace: str, *args: str) -> list[str]:
    """The argv of `bellabot ARGS` run inside a namespace."""
    return ["ip", "netns", "exec", namespace, str(BELLABOT), *args]


def run_in(namespace: str, *args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        in_namespace(namespace, *args), capture_output=True, text=True, timeout=timeout_s
    )
