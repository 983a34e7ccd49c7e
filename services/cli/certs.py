"""`bellabot certs`: a rig's CA, one certificate per host and each host's zenoh config (mTLS and,
on the router host, access control), made from the rig file.

The access control is least privilege derived from the rig file: a host may put only on the
keys its own services publish, serve only their queryables and hold only their liveliness
tokens (common.keys.RigKeys.published_by / served_by); only a host marked `operator` may query
the control queryables; a host marked `may_command = false` only watches.

`make_rig_credentials` is the whole job as a function, for tests that build a rig in network
namespaces; the typer command only parses flags and reports.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

from bellabot.common.config import ConfigError
from bellabot.common.runtime import certs as tls_certs
from bellabot.common.runtime import security as zenoh_security
from bellabot.common.wire.keys import RigKeys, host_chunk
from bellabot.services.cli.common import console, fail
from bellabot.services.launch.deployment import HostSpec, RigFile, load_rig_file

CA_CERTIFICATE = "ca.pem"
CA_KEY = "ca.key"
# The folder of the routers' configs, beside the hosts' own.
ROUTER_CONFIGS = "router"


class CredentialsExist(FileExistsError):
    """The output folder already holds a CA (replacing it invalidates every host's files) or
    another file `certs` would write."""


@dataclass(frozen=True)
class HostFiles:
    """What one host needs: its certificate, its private key, the zenoh config of its services
    and tools, and on a router host the router's own config (the one with the access control)."""

    certificate: Path
    private_key: Path
    zenoh_config: Path
    router_config: Path


def host_files(folder: Path, host: str) -> HostFiles:
    """The files' names. The router's config is kept apart (router/<host>.json5) because zenoh
    applies a config's access control on every session that loads it: a client of the router
    host loading it would drop what the router forwards to it (the router's certificate names
    the router host, so the client would judge the router by that host's rights)."""
    return HostFiles(
        folder / f"{host}.pem",
        folder / f"{host}.key",
        folder / f"{host}.json5",
        folder / ROUTER_CONFIGS / f"{host}.json5",
    )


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


def host_rights(rig: RigFile, host: HostSpec) -> zenoh_security.HostRights:
    """What a commanding host may send into the live rig: what its own services send, and
    operator control (plus fault drills, where the rig runs the emulator) if it is the
    operator's host."""
    keys = RigKeys(rig.rig)
    operator_queries: tuple[str, ...] = ()
    if host.operator:
        emulated = any("sim" in other.services for other in rig.hosts)
        operator_queries = (*keys.control_queryables(), *((keys.sim_fault,) if emulated else ()))
    return zenoh_security.HostRights(
        host=host.name,
        publish=tuple(key for service in host.services for key in keys.published_by(service)),
        serve=tuple(key for service in host.services for key in keys.served_by(service)),
        alive=tuple(keys.alive_of(service, host_chunk(host.name)) for service in host.services),
        query=operator_queries,
    )


def rig_access_control(
    rig: RigFile, commanders: Sequence[zenoh_security.HostRights] | None = None
) -> zenoh_security.Fragment:
    """The router's access control for the rig: each commanding host's rights (host_rights
    unless given), the hosts that may not command as watchers."""
    if commanders is None:
        commanders = [host_rights(rig, host) for host in rig.hosts if host.may_command]
    watchers = [host.name for host in rig.hosts if not host.may_command]
    watcher_rigs = [name for name in zenoh_security.DEFAULT_WATCHER_RIGS if name != rig.rig]
    return zenoh_security.access_control(rig.rig, commanders, watchers, watcher_rigs)


def _config_comment(rig: RigFile, host: str) -> str:
    return "\n".join(
        [
            f"Zenoh config of host {host!r} of rig {rig.rig!r}, made by `bellabot certs`.",
            "Mutual TLS with the rig's CA; TLS links only, so every endpoint must be tls/.",
            "For this host's services and tools: --zenoh-config, or the host's zenoh_config in",
            "the rig file. Its router (if any) uses router/<host>.json5 instead.",
        ]
    )


def _router_config_comment(rig: RigFile, host: str) -> str:
    lines = [
        f"Zenoh config of the router on {host!r} of rig {rig.rig!r}, made by `bellabot certs`.",
        "For the router only (the host's router_zenoh_config in the rig file): its access",
        "control would also filter a client session that loaded it. Mutual TLS, TLS links only.",
        "Access control, each host by its certificate's common name:",
    ]
    for spec in rig.hosts:
        if not spec.may_command:
            role = "watches everything, sends nothing into the live rig"
        else:
            services = ", ".join(spec.services) or "no service"
            role = f"watches everything, sends only as {services}"
            role += "; steers runs (operator)" if spec.operator else ""
        lines.append(f"  {spec.name}: {role}.")
    return "\n".join(lines)


def _outputs(rig: RigFile, out: Path) -> list[Path]:
    """Every file make_rig_credentials writes."""
    paths = [out / CA_KEY, out / CA_CERTIFICATE]
    for spec in rig.hosts:
        files = host_files(out, spec.name)
        paths += [files.private_key, files.certificate, files.zenoh_config]
        paths += [files.router_config] if spec.router else []
    return paths


def make_rig_credentials(
    rig: RigFile,
    out: Path,
    addresses: Mapping[str, Sequence[str]],
    days: int = tls_certs.DEFAULT_VALIDITY_DAYS,
    install_dir: Path | None = None,
    force: bool = False,
) -> dict[str, HostFiles]:
    """Write the CA, every host's certificate and key, every host's zenoh config, and each
    router host's router config (router/<host>.json5, with the access control) to out.

    The configs name the files as they will be found in install_dir (out itself by default),
    absolute, since zenoh resolves a relative path against the working directory, not the
    config file. Raises CredentialsExist if out holds a CA and not force; ValueError for a
    host name or address that cannot go in a certificate. No file is written through a link
    or over an existing one (FileExistsError); with force the old ones are unlinked first."""
    if not force and ((out / CA_CERTIFICATE).exists() or (out / CA_KEY).exists()):
        raise CredentialsExist(f"{out} already holds a CA ({CA_CERTIFICATE})")
    if not force:
        for path in _outputs(rig, out):
            if os.path.lexists(path):
                raise CredentialsExist(f"{out} already holds {path.relative_to(out)}")
    hosts = [host.name for host in rig.hosts]
    for host in hosts:
        tls_certs.subject_alternative_name(host)
    installed = (install_dir or out).absolute()
    acl = rig_access_control(rig)
    authority = tls_certs.make_authority(rig.rig, days)
    credentials = {
        host: tls_certs.make_host_certificate(
            authority, rig.rig, host, addresses.get(host, ()), days
        )
        for host in hosts
    }
    out.mkdir(parents=True, exist_ok=True)
    tls_certs.write_private_key(out / CA_KEY, authority.key, replace=force)
    tls_certs.write_certificate(out / CA_CERTIFICATE, authority.certificate, replace=force)
    written: dict[str, HostFiles] = {}
    for spec in rig.hosts:
        files, there = host_files(out, spec.name), host_files(installed, spec.name)
        tls_certs.write_private_key(files.private_key, credentials[spec.name].key, replace=force)
        tls_certs.write_certificate(
            files.certificate, credentials[spec.name].certificate, replace=force
        )
        config = zenoh_security.host_config(
            installed / CA_CERTIFICATE, there.certificate, there.private_key
        )
        rendered = zenoh_security.render_json5(config, _config_comment(rig, spec.name))
        tls_certs.write_new_file(
            files.zenoh_config, rendered.encode(), tls_certs.PUBLIC_FILE_MODE, replace=force
        )
        if spec.router:
            tls_certs.real_folder(files.router_config.parent, replace=force)
            with_acl = zenoh_security.merged(config, acl)
            rendered = zenoh_security.render_json5(with_acl, _router_config_comment(rig, spec.name))
            tls_certs.write_new_file(
                files.router_config, rendered.encode(), tls_certs.PUBLIC_FILE_MODE, replace=force
            )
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
    except FileExistsError as exc:
        raise fail(f"--out: {exc.filename} already exists; pass --force to replace it") from None
    except ValueError as exc:
        raise fail(f"{rig_file}: hosts: {exc}") from None
    except OSError as exc:
        raise fail(f"--out: cannot write {exc.filename}: {exc.strerror}") from None
    routers = [spec.name for spec in rig.hosts if spec.router]
    console.print(
        f"wrote {out}/{CA_CERTIFICATE} (+ {CA_KEY}: keep it off the hosts) and, for "
        f"{', '.join(written)}: <host>.pem, <host>.key, <host>.json5; for the router on "
        f"{', '.join(routers) or 'no host'}: {ROUTER_CONFIGS}/<host>.json5",
        highlight=False,
        soft_wrap=True,
    )
