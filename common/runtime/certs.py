"""Certificates for a rig's mutual TLS: one CA, one certificate per host and one per service per
host, PEM files on disk.

A host's certificate serves both sides of a zenoh TLS link (the router listens with it, the
host's tools connect with it), so it carries both the server and the client extended key usage;
its subject alternative names (host name plus any addresses) are what a client checks against
the endpoint it dialled. A service's certificate (common name `<service>@<host>`) only connects:
client usage alone and no names to be dialled by, so it can never pass for the router. The
router's access control names each session by its certificate's common name.
"""

from __future__ import annotations

import datetime as dt
import errno
import ipaddress
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

# Certificates start this long before "now", so a host whose clock is a little behind the one
# that made them still accepts them.
CLOCK_SKEW = dt.timedelta(hours=1)
DEFAULT_VALIDITY_DAYS = 825
PRIVATE_FILE_MODE = 0o600
# Certificates and zenoh configs: anyone on the host may read them, only the owner write them.
PUBLIC_FILE_MODE = 0o644
# A host's certificate is the router's server certificate or a client's, as its role needs.
BOTH_ENDS_OF_A_LINK = (ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH)
# A service's certificate only ever connects to the router.
CLIENT_END = (ExtendedKeyUsageOID.CLIENT_AUTH,)
_DNS_LABEL = re.compile(r"^[A-Za-z0-9_]([A-Za-z0-9_-]{0,61}[A-Za-z0-9_])?$")


@dataclass(frozen=True)
class Credentials:
    """A private key and the certificate that binds its public key to a name."""

    key: ec.EllipticCurvePrivateKey
    certificate: x509.Certificate


def new_key() -> ec.EllipticCurvePrivateKey:
    """An ECDSA P-256 key: small, fast, and accepted by zenoh's TLS stack (rustls)."""
    return ec.generate_private_key(ec.SECP256R1())


def subject_alternative_name(name: str) -> x509.GeneralName:
    """An IP address as an IP SAN, a host name as a DNS SAN (TLS checks an IP only against IP
    SANs); ValueError for anything else, e.g. a URL or a name with spaces."""
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        pass
    if len(name) > 253 or not all(_DNS_LABEL.match(label) for label in name.split(".")):
        raise ValueError(f"{name!r} is neither an IP address nor a host name")
    return x509.DNSName(name)


def _validity(days: int, now: dt.datetime | None) -> tuple[dt.datetime, dt.datetime]:
    if days < 1:
        raise ValueError(f"days must be at least 1, not {days}")
    start = (now or dt.datetime.now(dt.UTC)) - CLOCK_SKEW
    return start, start + CLOCK_SKEW + dt.timedelta(days=days)


def _key_usage(**allowed: bool) -> x509.KeyUsage:
    """Key usage allowing only the uses named (every other one off)."""
    uses = dict.fromkeys(
        (
            "digital_signature",
            "content_commitment",
            "key_encipherment",
            "data_encipherment",
            "key_agreement",
            "key_cert_sign",
            "crl_sign",
            "encipher_only",
            "decipher_only",
        ),
        False,
    )
    return x509.KeyUsage(**(uses | allowed))


def _name(common_name: str, rig: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"bellabot rig {rig}"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def make_authority(
    rig: str, days: int = DEFAULT_VALIDITY_DAYS, now: dt.datetime | None = None
) -> Credentials:
    """A self-signed CA that may sign host certificates only (path length 0)."""
    key = new_key()
    start, end = _validity(days, now)
    name = _name(f"bellabot {rig} CA", rig)
    public = key.public_key()
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(key_cert_sign=True, crl_sign=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Credentials(key, certificate)


def make_host_certificate(
    authority: Credentials,
    rig: str,
    host: str,
    addresses: Sequence[str] = (),
    days: int = DEFAULT_VALIDITY_DAYS,
    now: dt.datetime | None = None,
    common_name: str | None = None,
) -> Credentials:
    """A host's certificate signed by the authority: CN = host, SANs = host and its addresses.
    The router's is made so too, dialled by the same names, with its own common name
    (`router@<host>`): the host's peers grant what the router relays to that name, which the
    host's tools must not carry."""
    alternative_names = [subject_alternative_name(n) for n in dict.fromkeys((host, *addresses))]
    name = common_name or host
    return _signed(authority, rig, name, BOTH_ENDS_OF_A_LINK, alternative_names, days, now)


def make_service_certificate(
    authority: Credentials,
    rig: str,
    identity: str,
    days: int = DEFAULT_VALIDITY_DAYS,
    now: dt.datetime | None = None,
    serves: Sequence[str] = (),
) -> Credentials:
    """One service's certificate on one host: CN = identity (`<service>@<host>`), a client's
    only, with no subject alternative name (nobody dials a service). With `serves` (a peer's
    own loopback addresses, e.g. 127.0.0.1) it also serves the direct links the host's other
    services dial there, named by those addresses alone: never by the host's name, which is
    what the router is dialled by."""
    if not serves:
        return _signed(authority, rig, identity, CLIENT_END, [], days, now)
    names = [subject_alternative_name(address) for address in dict.fromkeys(serves)]
    return _signed(authority, rig, identity, BOTH_ENDS_OF_A_LINK, names, days, now)


def _signed(
    authority: Credentials,
    rig: str,
    common_name: str,
    usages: Sequence[x509.ObjectIdentifier],
    alternative_names: Sequence[x509.GeneralName],
    days: int,
    now: dt.datetime | None,
) -> Credentials:
    key = new_key()
    start, end = _validity(days, now)
    public = key.public_key()
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name, rig))
        .issuer_name(authority.certificate.subject)
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(min(end, authority.certificate.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(digital_signature=True), critical=True)
        .add_extension(x509.ExtendedKeyUsage(list(usages)), critical=False)
    )
    if alternative_names:
        builder = builder.add_extension(
            x509.SubjectAlternativeName(list(alternative_names)), critical=False
        )
    certificate = (
        builder.add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(authority.key.public_key()),
            critical=False,
        )
        .sign(authority.key, hashes.SHA256())
    )
    return Credentials(key, certificate)


def write_new_file(path: Path, data: bytes, mode: int, replace: bool = False) -> None:
    """Create path with mode before any byte is written, never through a link: O_EXCL|O_NOFOLLOW
    refuse whatever is already there (FileExistsError), so a link planted at the path cannot
    point the write at another file. With replace, the old entry is unlinked first (a link is
    removed, not its target); one planted again in between is refused, not followed."""
    if replace:
        path.unlink(missing_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW
    descriptor = os.open(path, flags, mode)
    with os.fdopen(descriptor, "wb") as file:
        os.fchmod(file.fileno(), mode)  # exactly mode, whatever the umask took off
        file.write(data)


def real_folder(path: Path, replace: bool = False) -> None:
    """path as a folder of its own, made if missing: a link there (which would send the files
    elsewhere) is refused with FileExistsError or, with replace, removed first."""
    if path.is_symlink():
        if not replace:
            raise FileExistsError(errno.EEXIST, "a link where a folder should be", str(path))
        path.unlink()
    path.mkdir(exist_ok=True)


def write_certificate(path: Path, certificate: x509.Certificate, replace: bool = False) -> None:
    pem = certificate.public_bytes(serialization.Encoding.PEM)
    write_new_file(path, pem, PUBLIC_FILE_MODE, replace)


def write_private_key(path: Path, key: ec.EllipticCurvePrivateKey, replace: bool = False) -> None:
    """PKCS#8 PEM, unencrypted (services start unattended), readable by its owner only, written
    as write_new_file does: created 0600, never through a link or over an existing file."""
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    write_new_file(path, pem, PRIVATE_FILE_MODE, replace)
