"""Doctor's x509 checks: each of the host's certificates (from `bellabot certs`) against the
rig's CA, the host, the rig, the names its clients dial, its key and the time left on it."""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID

from bellabot.common.devices.checks import Check, Status, failed, passed, unknown
from bellabot.common.runtime.security import ROUTER_SERVICE, identity
from bellabot.common.runtime.session import zenoh_reason
from bellabot.services.launch.deployment import endpoint_host

if TYPE_CHECKING:
    from bellabot.services.launch.host_plan import HostPlan

# A certificate this close to its end is a warning, closer a failure (days).
CERT_WARN_DAYS = 30
CERT_FAIL_DAYS = 7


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
    common_name: str | None = None,
) -> Check:
    """A host's certificate (from `bellabot certs`) against the rig's CA, the host, the rig,
    the names its clients dial (for the router host's), and the time left on it and the CA.
    common_name: whose it must be, the host's unless said (the router's is router@<host>)."""
    owner = common_name or host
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
    subject = _subject(certificate, NameOID.COMMON_NAME)
    if subject != owner:
        problems.append(
            (
                Status.FAIL,
                f"it is {subject or 'nobody'}'s certificate, not {owner}'s",
                f"copy {owner}'s own files ({owner}.pem and its key)",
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
            name, f"{owner} of rig {rig}, signed by the rig's CA, valid until {end:%Y-%m-%d}"
        )
    status = Status.FAIL if any(s is Status.FAIL for s, _, _ in problems) else Status.WARN
    detail = "; ".join(text for _, text, _ in problems)
    remedy = "; ".join(dict.fromkeys(remedy for _, _, remedy in problems))
    return Check(name, status, detail, remedy)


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


def certificate_checks(plan: HostPlan, now: dt.datetime) -> Iterator[Check]:
    """The host's certificates (and its router's), if its links are TLS."""
    host, rig = plan.host, plan.rig
    endpoints = [*plan.endpoints, *host.router_listen]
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
    owners = {"certificate": host.name, "router certificate": identity(ROUTER_SERVICE, host.name)}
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
        yield certificate_check(
            plan, now, name, config_file, side, dialled if side == "listen" else (), owners[name]
        )


def certificate_check(
    plan: HostPlan,
    now: dt.datetime,
    name: str,
    config_file: Path,
    side: str,
    dialled: Sequence[str],
    common_name: str,
) -> Check:
    """One zenoh config's TLS files against the rig's CA, the owner (common_name) and the
    rig."""
    host, rig = plan.host.name, plan.rig.rig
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
        name, certificate, authority, host, rig, now, matches, dialled, private, common_name
    )
