"""`bellabot certs`: a rig's CA, one certificate per host and one per service per host, and each
one's zenoh config (mTLS and, in the router's, access control), made from the rig file.

The access control is least privilege derived from the rig file, per identity: a service's
(`<service>@<host>`) may put only on the keys that service publishes, serve only its queryables
and hold only its own liveliness token (common.keys.RigKeys.published_by / served_by); a host's
own certificate (its tools) only watches, and on the host marked `operator` also queries the
control queryables and puts the emergency stop. So any process of a host that can read only the
host's key commands nothing. The router has its own identity (`router@<host>`): on a host whose
services link directly (`peer_ports_from`), those peers grant it what it relays to them.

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
from bellabot.common.runtime.security import KEY_CREDENTIAL, ROUTER_SERVICE
from bellabot.common.wire.keys import RigKeys, host_chunk
from bellabot.common.wire.topics import OPERATOR
from bellabot.services.cli.common import console, fail
from bellabot.services.launch.deployment import HostSpec, RigFile, load_rig_file, peer_flags

CA_CERTIFICATE = "ca.pem"
CA_KEY = "ca.key"
# The folder of the routers' configs, beside the hosts' own.
ROUTER_CONFIGS = "router"
# The folder of the services' private keys, one folder per host: what a host's units load.
SERVICE_KEYS = "keys"
# Where a host's files go for the systemd units (deploy/systemd/bellabot@.service): the certs
# folder's files (its --install-dir), and apart, root's alone, its keys/<host>/ folder, from
# which each unit loads its own service's key.
UNIT_TLS = Path("/etc/bellabot/tls")
UNIT_KEYS = Path("/etc/bellabot/keys")
# A peer service's zenoh flags (deployment.peer_flags) for its unit: the variable
# bellabot@.service appends to the command line, from /etc/bellabot/<service>.env, which is the
# `<service>@<host>.env` `bellabot certs` writes.
UNIT_FLAGS_VARIABLE = "BELLABOT_ZENOH_FLAGS"
UNIT_ZENOH_FLAGS = f"{UNIT_FLAGS_VARIABLE} in /etc/bellabot/<service>.env"


class CredentialsExist(FileExistsError):
    """The output folder already holds a CA (replacing it invalidates every host's files) or
    another file `certs` would write."""


@dataclass(frozen=True)
class HostFiles:
    """What one host needs: its certificate, its private key, the zenoh config of its tools,
    and on a router host the router's own: config (the one with the access control),
    certificate (`router@<host>`) and private key."""

    certificate: Path
    private_key: Path
    zenoh_config: Path
    router_config: Path
    router_certificate: Path
    router_key: Path


def host_files(folder: Path, host: str) -> HostFiles:
    """The files' names. The router's config is kept apart (router/<host>.json5) because zenoh
    applies a config's access control on every session that loads it, and a client of the
    router has no use for it. The router's key is kept with the services' (keys/<host>/
    router.key), for its unit alone. The router has an identity of its own, not the host's,
    because peers judge what it relays to them by its certificate: the host's tools must not
    pass for it."""
    router = zenoh_security.identity(ROUTER_SERVICE, host)
    return HostFiles(
        folder / f"{host}.pem",
        folder / f"{host}.key",
        folder / f"{host}.json5",
        folder / ROUTER_CONFIGS / f"{host}.json5",
        folder / f"{router}.pem",
        folder / SERVICE_KEYS / host / f"{ROUTER_SERVICE}.key",
    )


@dataclass(frozen=True)
class ServiceFiles:
    """One service's identity on one host: its certificate, its private key, its zenoh config,
    and for a peer its unit's environment file (its zenoh flags)."""

    certificate: Path
    private_key: Path
    zenoh_config: Path
    unit_environment: Path


def service_files(folder: Path, service: str, host: str) -> ServiceFiles:
    """The files' names: `<service>@<host>.pem` and `.json5` beside the host's, the key apart in
    keys/<host>/<service>.key, so that a host's keys folder is what its units load as it is
    (/etc/bellabot/keys/<service>.key, root's alone; see deploy/systemd/bellabot@.service)."""
    name = zenoh_security.identity(service, host)
    return ServiceFiles(
        folder / f"{name}.pem",
        folder / SERVICE_KEYS / host / f"{service}.key",
        folder / f"{name}.json5",
        folder / f"{name}.env",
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


def service_rights(rig: RigFile, host: HostSpec, service: str) -> zenoh_security.Rights:
    """What one service of one host may send into the live rig: what that service sends."""
    keys = RigKeys(rig.rig)
    return zenoh_security.Rights(
        identity=zenoh_security.identity(service, host.name),
        publish=keys.published_by(service),
        serve=keys.served_by(service),
        alive=(keys.alive_of(service, host_chunk(host.name)),),
    )


def tools_rights(rig: RigFile, host: HostSpec) -> zenoh_security.Rights:
    """What a host's own certificate (its tools) may send besides watching: on the
    operator's host, operator control and the emergency stop (plus fault drills, where the rig
    runs the emulator); elsewhere nothing."""
    if not host.operator:
        return zenoh_security.Rights(identity=host.name, tools=True)
    keys = RigKeys(rig.rig)
    emulated = any("sim" in other.services for other in rig.hosts)
    return zenoh_security.Rights(
        identity=host.name,
        publish=keys.published_by(OPERATOR),
        query=(*keys.control_queryables(), *((keys.sim_fault,) if emulated else ())),
        tools=True,
    )


def rig_rights(rig: RigFile) -> list[zenoh_security.Rights]:
    """Every identity of the rig: each host's tools, then each service of each host."""
    return [
        *(tools_rights(rig, host) for host in rig.hosts),
        *(service_rights(rig, host, service) for host in rig.hosts for service in host.services),
    ]


def rig_access_control(
    rig: RigFile,
    identities: Sequence[zenoh_security.Rights] | None = None,
    relayed_by: str | None = None,
) -> zenoh_security.Fragment:
    """The router's access control for the rig: every identity's rights (rig_rights unless
    given). A peer's (relayed_by: its host's router's identity) also grants that router what
    it relays."""
    watcher_rigs = [name for name in zenoh_security.DEFAULT_WATCHER_RIGS if name != rig.rig]
    rights = rig_rights(rig) if identities is None else identities
    return zenoh_security.access_control(rig.rig, rights, watcher_rigs, relayed_by)


def _config_comment(rig: RigFile, host: str) -> str:
    return "\n".join(
        [
            f"Zenoh config of host {host!r} of rig {rig.rig!r}, made by `bellabot certs`.",
            "Mutual TLS with the rig's CA; TLS links only, so every endpoint must be tls/.",
            "For this host's tools (--zenoh-config, the host's zenoh_config in the rig file);",
            "its services use their own <service>@<host>.json5, its router router/<host>.json5",
            "(with its own certificate, router@<host>).",
        ]
    )


def _service_config_comment(rig: RigFile, host: HostSpec, service: str) -> str:
    name = zenoh_security.identity(service, host.name)
    port = host.peer_port(service)
    if port is None:
        role = ["(a client's only); TLS links only."]
    else:
        role = [
            "(it also serves: a peer of its host's services, listening on",
            f"{zenoh_security.peer_endpoint(port)}); TLS links only, each judged by the rig's",
            "access control as the router judges them (router@<host> relays the rest). Its",
            "mode and endpoints are flags: `bellabot up` gives them, under systemd",
            f"{UNIT_ZENOH_FLAGS} (deployment.peer_flags).",
        ]
    return "\n".join(
        [
            f"Zenoh config of service {service!r} on host {host.name!r} of rig {rig.rig!r}: the",
            f"identity {name}, made by `bellabot certs`. Mutual TLS with its own certificate",
            *role,
            "For that service alone: `bellabot up` gives it this file (beside the host's), the",
            "unit bellabot@<service> names it. Under systemd the key named here is not read: the",
            f"unit loads it as the credential {KEY_CREDENTIAL} (LoadCredential=, from",
            f"{UNIT_KEYS}/{service}.key, root's alone) and the runtime takes",
            f"$CREDENTIALS_DIRECTORY/{KEY_CREDENTIAL} in its place.",
        ]
    )


def _router_config_comment(rig: RigFile, host: str) -> str:
    lines = [
        f"Zenoh config of the router on {host!r} of rig {rig.rig!r}, made by `bellabot certs`.",
        "For the router only (the host's router_zenoh_config in the rig file): its access",
        "control would also filter a client session that loaded it. Mutual TLS with the",
        f"router's own certificate ({zenoh_security.identity(ROUTER_SERVICE, host)}; under",
        f"systemd its key is the credential {KEY_CREDENTIAL}, from {UNIT_KEYS}/",
        f"{ROUTER_SERVICE}.key), TLS links only.",
        "Access control, each identity by its certificate's common name; every one watches",
        "everything, and sends into the live rig only:",
    ]
    for spec in rig.hosts:
        role = "operator control and the emergency stop" if spec.operator else "nothing"
        lines.append(f"  {spec.name} (its tools): {role}.")
        for service in spec.services:
            name = zenoh_security.identity(service, spec.name)
            lines.append(f"  {name}: what {service} publishes and serves, its own token.")
    return "\n".join(lines)


def _outputs(rig: RigFile, out: Path) -> list[Path]:
    """Every file make_rig_credentials writes."""
    paths = [out / CA_KEY, out / CA_CERTIFICATE]
    for spec in rig.hosts:
        files = host_files(out, spec.name)
        paths += [files.private_key, files.certificate, files.zenoh_config]
        if spec.router:
            paths += [files.router_config, files.router_certificate, files.router_key]
        for service in spec.services:
            own = service_files(out, service, spec.name)
            paths += [own.private_key, own.certificate, own.zenoh_config]
            paths += [own.unit_environment] if spec.peer_port(service) is not None else []
    return paths


def _in_the_way(out: Path, path: Path) -> Path | None:
    """What stops a file being written at path without --force (as relative to out): anything
    already there, or a link in place of a folder on the way to it (router/, keys/<host>/)."""
    relative = path.relative_to(out)
    if os.path.lexists(path):
        return relative
    return next((f for f in list(relative.parents)[:-1] if (out / f).is_symlink()), None)


def make_rig_credentials(
    rig: RigFile,
    out: Path,
    addresses: Mapping[str, Sequence[str]],
    days: int = tls_certs.DEFAULT_VALIDITY_DAYS,
    install_dir: Path | None = None,
    force: bool = False,
) -> dict[str, HostFiles]:
    """Write the CA, every host's certificate, key and zenoh config, each router host's router
    config (router/<host>.json5, with the access control), and every service's of every host
    (service_files) to out.

    The configs name the files as they will be found in install_dir (out itself by default),
    absolute, since zenoh resolves a relative path against the working directory, not the
    config file. Raises CredentialsExist if out holds a CA and not force; ValueError for a
    host name or address that cannot go in a certificate. No file is written through a link
    or over an existing one (FileExistsError); with force the old ones are unlinked first."""
    if not force and ((out / CA_CERTIFICATE).exists() or (out / CA_KEY).exists()):
        raise CredentialsExist(f"{out} already holds a CA ({CA_CERTIFICATE})")
    if not force:
        for path in _outputs(rig, out):
            in_the_way = _in_the_way(out, path)
            if in_the_way is not None:
                raise CredentialsExist(f"{out} already holds {in_the_way}")
    hosts = [host.name for host in rig.hosts]
    for host in hosts:
        for name in (host, *addresses.get(host, ())):
            tls_certs.subject_alternative_name(name)
    installed = (install_dir or out).absolute()
    authority = tls_certs.make_authority(rig.rig, days)
    out.mkdir(parents=True, exist_ok=True)
    tls_certs.write_private_key(out / CA_KEY, authority.key, replace=force)
    tls_certs.write_certificate(out / CA_CERTIFICATE, authority.certificate, replace=force)
    written: dict[str, HostFiles] = {}
    for spec in rig.hosts:
        files, there = host_files(out, spec.name), host_files(installed, spec.name)
        own = addresses.get(spec.name, ())
        made = tls_certs.make_host_certificate(authority, rig.rig, spec.name, own, days)
        _write_credentials(files.private_key, files.certificate, made, force)
        config = zenoh_security.host_config(
            installed / CA_CERTIFICATE, there.certificate, there.private_key
        )
        rendered = zenoh_security.render_json5(config, _config_comment(rig, spec.name))
        tls_certs.write_new_file(
            files.zenoh_config, rendered.encode(), tls_certs.PUBLIC_FILE_MODE, replace=force
        )
        if spec.router:
            _write_router(rig, authority, spec, (files, there), installed, own, days, force)
        for service in spec.services:
            _write_service(rig, authority, spec, service, (out, installed), days, force)
        written[spec.name] = files
    return written


def _keys_folder(out: Path, key: Path, force: bool) -> None:
    for folder in (out / SERVICE_KEYS, key.parent):
        tls_certs.real_folder(folder, replace=force)


def _write_router(
    rig: RigFile,
    authority: tls_certs.Credentials,
    spec: HostSpec,
    files: tuple[HostFiles, HostFiles],
    installed: Path,
    addresses: Sequence[str],
    days: int,
    force: bool,
) -> None:
    """The router's certificate (router@<host>, dialled by the host's names), its key and its
    config with the access control; files: (in out, where installed)."""
    here, there = files
    name = zenoh_security.identity(ROUTER_SERVICE, spec.name)
    made = tls_certs.make_host_certificate(
        authority, rig.rig, spec.name, addresses, days, common_name=name
    )
    _keys_folder(here.router_certificate.parent, here.router_key, force)
    _write_credentials(here.router_key, here.router_certificate, made, force)
    acl = rig_access_control(rig)
    ca = installed / CA_CERTIFICATE
    config = zenoh_security.host_config(ca, there.router_certificate, there.router_key, acl)
    tls_certs.real_folder(here.router_config.parent, replace=force)
    rendered = zenoh_security.render_json5(config, _router_config_comment(rig, spec.name))
    tls_certs.write_new_file(
        here.router_config, rendered.encode(), tls_certs.PUBLIC_FILE_MODE, replace=force
    )


def _write_credentials(
    key: Path, certificate: Path, credentials: tls_certs.Credentials, force: bool
) -> None:
    tls_certs.write_private_key(key, credentials.key, replace=force)
    tls_certs.write_certificate(certificate, credentials.certificate, replace=force)


def _write_service(
    rig: RigFile,
    authority: tls_certs.Credentials,
    host: HostSpec,
    service: str,
    folders: tuple[Path, Path],
    days: int,
    force: bool,
) -> None:
    """One service's certificate, key and zenoh config; folders: (out, where installed). On a
    host with peer links the certificate also serves on loopback and the config is a peer's."""
    out, installed = folders
    files = service_files(out, service, host.name)
    there = service_files(installed, service, host.name)
    _keys_folder(out, files.private_key, force)
    name = zenoh_security.identity(service, host.name)
    port = host.peer_port(service)
    serves = () if port is None else (zenoh_security.PEER_ADDRESS,)
    made = tls_certs.make_service_certificate(authority, rig.rig, name, days, serves=serves)
    _write_credentials(files.private_key, files.certificate, made, force)
    ca = installed / CA_CERTIFICATE
    if port is None:
        config = zenoh_security.service_config(ca, there.certificate, there.private_key)
    else:
        router = zenoh_security.identity(ROUTER_SERVICE, host.name)
        acl = rig_access_control(rig, relayed_by=router)
        config = zenoh_security.peer_service_config(ca, there.certificate, there.private_key, acl)
    rendered = zenoh_security.render_json5(config, _service_config_comment(rig, host, service))
    tls_certs.write_new_file(
        files.zenoh_config, rendered.encode(), tls_certs.PUBLIC_FILE_MODE, replace=force
    )
    if port is not None:
        flags = " ".join(peer_flags(host, service))
        unit = (
            f"# The zenoh flags of {name}, a peer of its host's services (`bellabot certs`):\n"
            f"# for its unit, as /etc/bellabot/{service}.env (bellabot@.service).\n"
            f"{UNIT_FLAGS_VARIABLE}={flags}\n"
        )
        tls_certs.write_new_file(
            files.unit_environment, unit.encode(), tls_certs.PUBLIC_FILE_MODE, replace=force
        )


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
    """Make the rig's CA, a certificate per host and per service per host, and each one's zenoh
    config for mutual TLS (the router's with the access control)."""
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
        f"{', '.join(written)}: <host>.pem, <host>.key, <host>.json5; for each service of a "
        f"host: <service>@<host>.pem, <service>@<host>.json5 and {SERVICE_KEYS}/<host>/"
        f"<service>.key; for the router on {', '.join(routers) or 'no host'}: "
        f"{ROUTER_CONFIGS}/<host>.json5, {ROUTER_SERVICE}@<host>.pem and {SERVICE_KEYS}/<host>/"
        f"{ROUTER_SERVICE}.key",
        highlight=False,
        soft_wrap=True,
    )
