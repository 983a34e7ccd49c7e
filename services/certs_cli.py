"""`bellabot certs`: a rig's CA, one certificate per host and each host's zenoh config (mTLS and,
on the router host, access control), made from the rig file.

`make_rig_credentials` is the whole job as a function, for tests that build a rig in network
namespaces; the typer command only parses flags and reports.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

from bellabot.common import certs as tls_certs
from bellabot.common import zenoh_security
from bellabot.common.config import ConfigError
from bellabot.services.cli_common import console, fail
from bellabot.services.deployment import RigFile, load_rig_file

CA_CERTIFICATE = "ca.pem"
CA_KEY = "ca.key"


class CredentialsExist(FileExistsError):
    """The output folder already holds a CA; replacing it invalidates every host's files."""


@dataclass(frozen=True)
class HostFiles:
    """What one host needs: its certificate, its private key and its zenoh config."""

    certificate: Path
    private_key: Path
    zenoh_config: Path


def host_files(folder: Path, host: str) -> HostFiles:
    return HostFiles(folder / f"{host}.pem", folder / f"{host}.key", folder / f"{host}.json5")


def parse_addresses(flags: Sequence[str], hosts: Sequence[str]) -> dict[str, list[str]]:
    """`HOST=ADDRESS` flags as addresses per host; ValueError naming the bad flag value."""
    addresses: dict[str, list[str]] = {}
    for flag in flags:
        host, separator, address = flag.partition("=")
        if not separator or not host or not address:
            raise ValueError(f"expected HOST=ADDRESS, got {flag!r}")
        if host not in hosts:
            raise ValueError(f"no host {host!r} in the rig file (hosts: {', '.join(hosts)})")
        tls_certs.subject_alternative_name(address)
        addresses.setdefault(host, []).append(address)
    return addresses


def _config_comment(rig: RigFile, host: str, router: bool) -> str:
    lines = [
        f"Zenoh config of host {host!r} of rig {rig.rig!r}, made by `bellabot certs`.",
        "Mutual TLS with the rig's CA; TLS links only, so every endpoint must be tls/.",
        "Use it with --zenoh-config (or the host's zenoh_config in the rig file).",
    ]
    if router:
        watchers = [h.name for h in rig.hosts if not h.may_command] or ["none"]
        lines.append(f"Router access control: may watch but not command: {', '.join(watchers)}.")
    return "\n".join(lines)


def make_rig_credentials(
    rig: RigFile,
    out: Path,
    addresses: Mapping[str, Sequence[str]],
    days: int = tls_certs.DEFAULT_VALIDITY_DAYS,
    install_dir: Path | None = None,
    force: bool = False,
) -> dict[str, HostFiles]:
    """Write the CA, every host's certificate and key, and every host's zenoh config to out.

    The configs name the files as they will be found in install_dir (out itself by default),
    absolute, since zenoh resolves a relative path against the working directory, not the
    config file. Raises CredentialsExist if out holds a CA and not force; ValueError for a
    host name or address that cannot go in a certificate."""
    if not force and ((out / CA_CERTIFICATE).exists() or (out / CA_KEY).exists()):
        raise CredentialsExist(f"{out} already holds a CA ({CA_CERTIFICATE})")
    hosts = [host.name for host in rig.hosts]
    for host in hosts:
        tls_certs.subject_alternative_name(host)
    installed = (install_dir or out).absolute()
    commanders = [host.name for host in rig.hosts if host.may_command]
    watchers = [host.name for host in rig.hosts if not host.may_command]
    watcher_rigs = [name for name in zenoh_security.DEFAULT_WATCHER_RIGS if name != rig.rig]
    acl = zenoh_security.access_control(rig.rig, commanders, watchers, watcher_rigs)
    authority = tls_certs.make_authority(rig.rig, days)
    credentials = {
        host: tls_certs.make_host_certificate(
            authority, rig.rig, host, addresses.get(host, ()), days
        )
        for host in hosts
    }
    out.mkdir(parents=True, exist_ok=True)
    tls_certs.write_private_key(out / CA_KEY, authority.key)
    tls_certs.write_certificate(out / CA_CERTIFICATE, authority.certificate)
    written: dict[str, HostFiles] = {}
    for spec in rig.hosts:
        files, there = host_files(out, spec.name), host_files(installed, spec.name)
        tls_certs.write_private_key(files.private_key, credentials[spec.name].key)
        tls_certs.write_certificate(files.certificate, credentials[spec.name].certificate)
        config = zenoh_security.host_config(
            installed / CA_CERTIFICATE,
            there.certificate,
            there.private_key,
            acl if spec.router else None,
        )
        comment = _config_comment(rig, spec.name, spec.router)
        files.zenoh_config.write_text(zenoh_security.render_json5(config, comment))
        written[spec.name] = files
    return written


def certs(
    rig_file: Annotated[
        Path, typer.Option("--rig-file", exists=True, dir_okay=False, help="The rig file.")
    ],
    out: Annotated[Path, typer.Option("--out", help="Folder for the CA, certs, keys, configs.")],
    address: Annotated[
        list[str] | None,
        typer.Option(
            "--address",
            help="HOST=ADDRESS: another name or IP the host is dialled by (repeatable).",
        ),
    ] = None,
    days: Annotated[
        int, typer.Option("--days", min=1, max=3650, help="Validity of the CA and certificates.")
    ] = tls_certs.DEFAULT_VALIDITY_DAYS,
    install_dir: Annotated[
        Path | None,
        typer.Option(
            "--install-dir",
            help="Where the files will be on each host, as the configs name them (default --out).",
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Replace an existing CA (and every host's files).")
    ] = False,
) -> None:
    """Make the rig's CA, a certificate per host and each host's zenoh config for mutual TLS."""
    try:
        rig = load_rig_file(rig_file)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    if install_dir is not None and not install_dir.is_absolute():
        raise fail(f"--install-dir: {install_dir} must be absolute (as the hosts will see it)")
    try:
        addresses = parse_addresses(address or [], [host.name for host in rig.hosts])
    except ValueError as exc:
        raise fail(f"--address: {exc}") from None
    try:
        written = make_rig_credentials(rig, out, addresses, days, install_dir, force)
    except CredentialsExist as exc:
        raise fail(f"--out: {exc}; pass --force to replace it") from None
    except ValueError as exc:
        raise fail(f"{rig_file}: hosts: {exc}") from None
    except OSError as exc:
        raise fail(f"--out: cannot write {exc.filename}: {exc.strerror}") from None
    console.print(
        f"wrote {out}/{CA_CERTIFICATE} (+ {CA_KEY}: keep it off the hosts) and, for "
        f"{', '.join(written)}: <host>.pem, <host>.key, <host>.json5",
        highlight=False,
        soft_wrap=True,
    )
