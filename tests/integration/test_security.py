"""`bellabot certs` and what its files do on a real zenoh router (loopback TLS only).

Each zenoh setting the configs rely on is shown to matter: a refusal below is paired with a
control that succeeds (the same attempt with that one setting turned off, or a rig certificate
instead of a foreign one), so a misspelt or ignored field fails a test instead of passing.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import stat
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from support import bellabot, bellabot_process, free_port, wait_until
from typer.testing import CliRunner

from bellabot.common.devices.checks import Status
from bellabot.common.runtime import certs as tls_certs
from bellabot.common.runtime import security as zenoh_security
from bellabot.common.runtime.security import identity
from bellabot.common.runtime.session import (
    Mode,
    ZenohSettings,
    open_when_reachable,
    session_config,
)
from bellabot.common.wire.keys import RigKeys
from bellabot.services.cli import certs as rig_certs
from bellabot.services.cli.certs import host_files, make_rig_credentials, service_files
from bellabot.services.cli.main import app
from bellabot.services.launch.checks_certificates import certificate_checks
from bellabot.services.launch.deployment import load_rig_file
from bellabot.services.launch.host_plan import HostPlan

RIG_FILE = Path(__file__).resolve().parents[2] / "deploy" / "rig.toml"
RIG = load_rig_file(RIG_FILE)
KEYS = RigKeys(RIG.rig)
HOSTS = [host.name for host in RIG.hosts]
ROUTER_HOST = "sensor-pc"
# Where a host that may not command is still allowed to publish (a replay's namespace).
ELSEWHERE = RigKeys("replay")


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The rig's files, the router's certificate also naming 127.0.0.1 (what the tests dial)."""
    out = tmp_path_factory.mktemp("tls")
    make_rig_credentials(RIG, out, {ROUTER_HOST: ["127.0.0.1"]})
    return out


def config_of(rig_dir: Path, name: str) -> Path:
    """The zenoh config of an identity: a host's (its tools') or a service's, `<service>@<host>`."""
    service, at, host = name.partition("@")
    if at:
        return service_files(rig_dir, service, host).zenoh_config
    return host_files(rig_dir, name).zenoh_config


def router_config(rig_dir: Path) -> Path:
    """The router host's router config, the one with the access control."""
    return host_files(rig_dir, ROUTER_HOST).router_config


def variant(base: Path, path: Path, override: dict, drop: str | None = None) -> Path:
    """A copy of a generated config with one setting changed: the control of a refusal."""
    config = zenoh_security.merged(json.loads(_json_part(base)), override)
    if drop is not None:
        config.pop(drop)
    path.write_text(zenoh_security.render_json5(config, "test variant"))
    return path


def _json_part(path: Path) -> str:
    return "".join(line for line in path.read_text().splitlines(True) if not line.startswith("//"))


def client(endpoint: str, config_file: Path) -> zenoh.Session:
    return zenoh.open(
        session_config(ZenohSettings(Mode.CLIENT, connect=(endpoint,), config_file=config_file))
    )


@contextmanager
def in_process_router(config_file: Path) -> Iterator[str]:
    """A router with the config (it opens at once: session_config waits for no scouting)."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    settings = ZenohSettings(Mode.ROUTER, connect=(), listen=(endpoint,), config_file=config_file)
    with zenoh.open(session_config(settings)):
        yield endpoint


def opens(endpoint: str, config_file: Path) -> bool:
    """Whether a client session opens (client mode fails at once when no link comes up)."""
    try:
        session = client(endpoint, config_file)
    except zenoh.ZError:
        return False
    session.close()
    return True


# --- the files -------------------------------------------------------------------------------


def test_certs_writes_a_ca_and_a_certificate_per_host(tmp_path: Path) -> None:
    out = tmp_path / "tls"
    flags = ["--address", "sensor-pc=127.0.0.1", "--address", "sensor-pc=sensor-pc.lab"]
    result = CliRunner().invoke(
        app, ["certs", "--rig-file", str(RIG_FILE), "--out", str(out), "--days", "30", *flags]
    )
    assert result.exit_code == 0, result.output
    authority = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert authority.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    now = dt.datetime.now(dt.UTC)
    for host in HOSTS:
        files = host_files(out, host)
        certificate = x509.load_pem_x509_certificate(files.certificate.read_bytes())
        common_names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        assert [name.value for name in common_names] == [host]
        certificate.verify_directly_issued_by(authority)
        names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        expected_dns = [host, "sensor-pc.lab"] if host == ROUTER_HOST else [host]
        assert names.get_values_for_type(x509.DNSName) == expected_dns
        expected_ips = ["127.0.0.1"] if host == ROUTER_HOST else []
        assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == expected_ips
        assert dt.timedelta(days=29) < certificate.not_valid_after_utc - now
        assert certificate.not_valid_after_utc - now < dt.timedelta(days=31)
        key = serialization.load_pem_private_key(files.private_key.read_bytes(), password=None)
        assert isinstance(key, ec.EllipticCurvePrivateKey)
        assert isinstance(key.curve, ec.SECP256R1)
        assert key.public_key() == certificate.public_key()
        assert stat.S_IMODE(files.private_key.stat().st_mode) == 0o600
        tls = json.loads(_json_part(files.zenoh_config))["transport"]["link"]["tls"]
        assert Path(tls["connect_certificate"]) == files.certificate.absolute()
        assert Path(tls["root_ca_certificate"]) == (out / "ca.pem").absolute()
        # A client of the router has no use for the access control (the router applies it).
        assert "access_control" not in json.loads(_json_part(files.zenoh_config))
        assert files.router_config.exists() == (host == ROUTER_HOST)
        assert files.router_certificate.exists() == (host == ROUTER_HOST)
        if host == ROUTER_HOST:
            router = json.loads(_json_part(files.router_config))
            assert router["access_control"]["default_permission"] == "deny"
            router_tls = router["transport"]["link"]["tls"]
            assert Path(router_tls["listen_certificate"]) == files.router_certificate.absolute()
            assert Path(router_tls["listen_private_key"]) == files.router_key.absolute()
            assert stat.S_IMODE(files.router_key.stat().st_mode) == 0o600
            own = x509.load_pem_x509_certificate(files.router_certificate.read_bytes())
            own.verify_directly_issued_by(authority)
            cn = own.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
            assert cn == identity("router", host) != host
            own_names = own.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert own_names == names
    assert stat.S_IMODE((out / "ca.key").stat().st_mode) == 0o600


def test_certs_writes_a_certificate_per_service_per_host(tmp_path: Path) -> None:
    """Each service a host runs gets a certificate of its own (CN `<service>@<host>`), its key
    (0600) and a zenoh config naming them; a host that runs no service (the laptop) gets none.
    Off the router's host a service's certificate is a client's only, with no access control;
    on it (peer links) it also serves its peer link, named by 127.0.0.1 alone (never by the
    host's name, so it cannot pass for the router), and its config is a peer's: both ends of a
    link, and the rig's access control granting the router's own identity what it relays."""
    make_rig_credentials(RIG, tmp_path, {ROUTER_HOST: ["127.0.0.1"]})
    authority = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    identities = []
    for spec in RIG.hosts:
        for service in spec.services:
            files = service_files(tmp_path, service, spec.name)
            certificate = x509.load_pem_x509_certificate(files.certificate.read_bytes())
            certificate.verify_directly_issued_by(authority)
            common_names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
            identities += [name.value for name in common_names]
            usage = certificate.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
            key = serialization.load_pem_private_key(files.private_key.read_bytes(), None)
            assert key.public_key() == certificate.public_key()
            assert stat.S_IMODE(files.private_key.stat().st_mode) == 0o600
            config = json.loads(_json_part(files.zenoh_config))
            tls = config["transport"]["link"]["tls"]
            assert Path(tls["connect_certificate"]) == files.certificate.absolute()
            assert Path(tls["connect_private_key"]) == files.private_key.absolute()
            assert Path(tls["root_ca_certificate"]) == (tmp_path / "ca.pem").absolute()
            # topology is in the flags (deployment.peer_flags), never in the file
            assert not {"mode", "listen", "connect"} & set(config)
            if spec.name != ROUTER_HOST:
                assert list(usage) == [ExtendedKeyUsageOID.CLIENT_AUTH]
                with pytest.raises(x509.ExtensionNotFound):
                    certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName)
                assert "access_control" not in config
                assert "listen_private_key" not in tls
                continue
            assert set(usage) == {ExtendedKeyUsageOID.CLIENT_AUTH, ExtendedKeyUsageOID.SERVER_AUTH}
            san = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
            assert san.get_values_for_type(x509.DNSName) == []
            assert Path(tls["listen_private_key"]) == files.private_key.absolute()
            acl = config["access_control"]
            assert acl["default_permission"] == "deny"
            assert identity("router", ROUTER_HOST) in {one["id"] for one in acl["subjects"]}
    expected = [f"{service}@{spec.name}" for spec in RIG.hosts for service in spec.services]
    assert identities == expected and len(expected) == 7
    assert not list(tmp_path.glob("*@laptop*"))


def test_certs_makes_the_emulators_identity_where_a_host_runs_it(tmp_path: Path) -> None:
    rig = RIG.model_copy(
        update={
            "hosts": [
                *RIG.hosts,
                RIG.hosts[1].model_copy(update={"name": "world", "services": ["sim"]}),
            ]
        }
    )
    make_rig_credentials(rig, tmp_path, {})
    files = service_files(tmp_path, "sim", "world")
    certificate = x509.load_pem_x509_certificate(files.certificate.read_bytes())
    assert certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "sim@world"
    rights = {one.identity: one for one in rig_certs.rig_rights(rig)}
    assert set(rights["sim@world"].serve) == {KEYS.sim_fault, KEYS.sim_flick, KEYS.clock("sim")}
    assert KEYS.sim_fault in rights[ROUTER_HOST].query  # the operator's fault drills


def test_certs_names_the_install_dir_in_the_configs(tmp_path: Path) -> None:
    files = make_rig_credentials(RIG, tmp_path, {}, install_dir=Path("/etc/bellabot/tls"))
    tls = json.loads(_json_part(files["abb-pc"].zenoh_config))["transport"]["link"]["tls"]
    assert tls["connect_private_key"] == "/etc/bellabot/tls/abb-pc.key"
    assert tls["root_ca_certificate"] == "/etc/bellabot/tls/ca.pem"
    neck = service_files(tmp_path, "neck", "abb-pc").zenoh_config
    tls = json.loads(_json_part(neck))["transport"]["link"]["tls"]
    assert tls["connect_certificate"] == "/etc/bellabot/tls/neck@abb-pc.pem"
    assert tls["connect_private_key"] == "/etc/bellabot/tls/keys/abb-pc/neck.key"


def test_certs_refuses_to_replace_a_ca_without_force(tmp_path: Path) -> None:
    command = ["certs", "--rig-file", str(RIG_FILE), "--out", str(tmp_path)]
    assert CliRunner().invoke(app, command).exit_code == 0
    first_ca = (tmp_path / "ca.pem").read_bytes()
    refused = CliRunner().invoke(app, command)
    assert refused.exit_code == 2
    assert "--out" in refused.output and "--force" in refused.output
    assert (tmp_path / "ca.pem").read_bytes() == first_ca
    assert CliRunner().invoke(app, [*command, "--force"]).exit_code == 0
    assert (tmp_path / "ca.pem").read_bytes() != first_ca


def test_certs_force_never_writes_through_a_planted_link(tmp_path: Path) -> None:
    """Someone who can write the output folder plants links at the key paths (and the other
    files `certs` writes) pointing at files elsewhere; `--force` replaces the links, and the
    files they point at keep their content."""
    out, elsewhere = tmp_path / "tls", tmp_path / "elsewhere"
    command = ["certs", "--rig-file", str(RIG_FILE), "--out", str(out)]
    assert CliRunner().invoke(app, command).exit_code == 0
    elsewhere.mkdir()
    files = host_files(out, "abb-pc")
    neck = service_files(out, "neck", "abb-pc")
    planted = [
        out / "ca.key",
        files.private_key,
        files.certificate,
        files.zenoh_config,
        host_files(out, ROUTER_HOST).router_config,
        neck.private_key,
        neck.certificate,
        neck.zenoh_config,
    ]
    for number, path in enumerate(planted):
        target = elsewhere / f"target-{number}"
        target.write_text("precious")
        path.unlink()
        path.symlink_to(target)
    result = CliRunner().invoke(app, [*command, "--force"])
    assert result.exit_code == 0, result.output
    targets = sorted(elsewhere.iterdir())
    assert [target.read_text() for target in targets] == ["precious"] * len(planted)
    for path in planted:
        assert not path.is_symlink(), path
    for key in (out / "ca.key", files.private_key, neck.private_key):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        assert serialization.load_pem_private_key(key.read_bytes(), password=None)
    # The router's folder, a host's keys folder or the keys folder itself replaced by a link to
    # a folder elsewhere: nothing lands there.
    folder = elsewhere / "folder"
    folder.mkdir()
    for linked in (
        host_files(out, ROUTER_HOST).router_config.parent,
        neck.private_key.parent,
        neck.private_key.parent.parent,
    ):
        shutil.rmtree(linked)
        linked.symlink_to(folder)
        refused = CliRunner().invoke(app, command)
        assert refused.exit_code == 2 and list(folder.iterdir()) == []
        assert CliRunner().invoke(app, [*command, "--force"]).exit_code == 0
        assert list(folder.iterdir()) == [] and not linked.is_symlink()
    assert host_files(out, ROUTER_HOST).router_config.is_file()
    assert neck.private_key.is_file()


@pytest.mark.parametrize("planted", ["laptop.key", "router", "keys", "keys/abb-pc"])
def test_certs_without_force_writes_nothing_when_a_file_is_in_its_way(
    tmp_path: Path, planted: str
) -> None:
    """A link where a file or a folder `certs` writes would be: refused before anything is
    written (a CA written first would have to be replaced with --force)."""
    out, target = tmp_path / "tls", tmp_path / "target"
    (out / planted).parent.mkdir(parents=True)
    target.mkdir()
    (out / planted).symlink_to(target)
    before = sorted(out.rglob("*"))
    result = CliRunner().invoke(app, ["certs", "--rig-file", str(RIG_FILE), "--out", str(out)])
    assert result.exit_code == 2
    assert planted in result.output and "--force" in result.output, result.output
    assert sorted(out.rglob("*")) == before
    assert list(target.iterdir()) == []


def test_a_private_key_is_never_written_over_an_existing_file(tmp_path: Path) -> None:
    """Without --force the key file is created, never opened: a link or a file there stays."""
    target = tmp_path / "target"
    target.write_text("precious")
    link = tmp_path / "host.key"
    link.symlink_to(target)
    with pytest.raises(FileExistsError):
        tls_certs.write_private_key(link, tls_certs.new_key())
    assert target.read_text() == "precious"
    tls_certs.write_private_key(tmp_path / "fresh.key", tls_certs.new_key())
    assert stat.S_IMODE((tmp_path / "fresh.key").stat().st_mode) == 0o600


@pytest.mark.parametrize(
    "address", ["sensor-pc", "=127.0.0.1", "nobody=127.0.0.2", "laptop=not a name"]
)
def test_certs_bad_addresses_are_one_line_errors(tmp_path: Path, address: str) -> None:
    out = tmp_path / "tls"
    command = ["certs", "--rig-file", str(RIG_FILE), "--out", str(out), "--address", address]
    result = CliRunner().invoke(app, command)
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --address:"), result.output
    assert not out.exists()


def test_certs_bad_days_is_a_one_line_error_from_the_command_line(tmp_path: Path) -> None:
    out = tmp_path / "tls"
    command = ["certs", "--rig-file", str(RIG_FILE), "--out", str(out), "--days", "0"]
    result = bellabot(*command)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--days" in lines[0], result.stderr
    assert not out.exists()


def test_access_control_keeps_watchers_out_of_the_live_rig() -> None:
    laptop = zenoh_security.Rights("laptop", tools=True)
    with pytest.raises(ValueError, match="live rig"):
        zenoh_security.access_control("replay", [laptop], ["replay"])


# --- access control on a router --------------------------------------------------------------

SENSOR_PC, ABB_PC, LAPTOP = "sensor-pc", "abb-pc", "laptop"
# What the laptop hears: the live rig and the replay namespace a host's tools may publish into.
HEARD_KEYS = (KEYS.everything(), ELSEWHERE.everything())
# Which service of which host serves each queryable of the shipped rig.
SERVER = {
    key: (service, spec.name)
    for spec in RIG.hosts
    for service in spec.services
    for key in KEYS.served_by(service)
}
TRY = b"try"
BLOCK = zenoh.CongestionControl.BLOCK


def _put(session: zenoh.Session, key: str, payload: bytes) -> None:
    session.put(key, payload, congestion_control=BLOCK)


def _heard(sample: zenoh.Sample) -> bytes:
    if sample.kind == zenoh.SampleKind.DELETE:
        return f"deleted {sample.key_expr}".encode()
    return sample.payload.to_bytes()


def _answer(query: zenoh.Query, key_expr: str, payload: bytes = b"ok") -> None:
    with query:
        query.reply(key_expr, payload)


def _alive(session: zenoh.Session) -> list[str]:
    replies = session.liveliness().get(KEYS.all_alive(), timeout=1.0)
    return [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]


def _replies(session: zenoh.Session, key_expr: str, payload: bytes | None = None) -> list[str]:
    """The keys that answered a query, asked of every queryable that matches, every reply kept
    (by default zenoh keeps one per key), only those answering `payload` if given."""
    replies = session.get(
        key_expr,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=1.0,
    )
    return [
        str(reply.ok.key_expr)
        for reply in replies
        if reply.ok is not None and payload in (None, reply.ok.payload.to_bytes())
    ]


@dataclass(frozen=True)
class Attempt:
    """What one identity (a certificate's common name: a host's tools, or `<service>@<host>`)
    tries: puts (and a delete of the first), tokens, queryables it serves, queries it asks;
    `marker` is a key it may put, which proves its session delivers."""

    identity: str
    marker: str
    puts: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()


@dataclass
class Seen:
    """What came of an attempt: the payloads the laptop heard, the liveliness tokens the
    router held, the attempt's queryables that answered the operator (its answer is TRY, a real
    server's is not), and the keys that answered the attempt's own queries."""

    payloads: list[bytes]
    tokens: list[str]
    served: list[str]
    replies: list[str]


def serving(server: zenoh.Session, key: str, heard: list[bytes]) -> zenoh.Queryable:
    """The server (a service's own identity) answers `key`; returned once the router has it:
    the server's health put after the declaration has reached the laptop."""
    queryable = server.declare_queryable(key, lambda query: _answer(query, key))
    ready, health = f"serving {key}".encode(), KEYS.health(SERVER[key][0])
    assert wait_until(lambda: _put(server, health, ready) or ready in heard)
    return queryable


def try_as(endpoint: str, rig_dir: Path, attempt: Attempt) -> Seen:
    """The attempt's session puts TRY on each key, each followed by a numbered marker, deletes
    the first key, declares its tokens and queryables, then puts the last marker at background
    priority: nothing sent before it can be overtaken by it, so once the laptop has heard it,
    every put, delete, token and queryable the router let through has arrived. Then the
    operator (the sensor PC's tools) asks the attempt's queryables, and the attempt asks its
    queries of their real servers (each the rig's own service identity)."""
    heard: list[bytes] = []
    with ExitStack() as stack:
        laptop = stack.enter_context(client(endpoint, config_of(rig_dir, LAPTOP)))
        held = [  # held until the sessions close
            laptop.declare_subscriber(key_expr, lambda sample: heard.append(_heard(sample)))
            for key_expr in HEARD_KEYS
        ]
        for key in (key for key in attempt.ask if key in SERVER):
            server = stack.enter_context(
                client(endpoint, config_of(rig_dir, identity(*SERVER[key])))
            )
            held.append(serving(server, key, heard))
        session = stack.enter_context(client(endpoint, config_of(rig_dir, attempt.identity)))
        assert wait_until(lambda: _put(session, attempt.marker, b"ready") or b"ready" in heard)
        for number, key in enumerate(attempt.puts):
            _put(session, key, TRY)
            _put(session, attempt.marker, f"marker-{number}".encode())
        if attempt.puts:
            session.delete(attempt.puts[0], congestion_control=BLOCK)
        held += [session.liveliness().declare_token(token) for token in attempt.tokens]
        held += [
            session.declare_queryable(key, lambda q, key=key: _answer(q, key, TRY))
            for key in attempt.serve
        ]
        session.put(
            attempt.marker,
            b"marker-last",
            congestion_control=BLOCK,
            priority=zenoh.Priority.BACKGROUND,
        )
        assert wait_until(lambda: b"marker-last" in heard)
        markers = [payload for payload in heard if payload.startswith(b"marker")]
        expected = [f"marker-{number}".encode() for number in range(len(attempt.puts))]
        assert markers == [*expected, b"marker-last"]
        operator = stack.enter_context(client(endpoint, config_of(rig_dir, SENSOR_PC)))
        served = [key for key_expr in attempt.serve for key in _replies(operator, key_expr, TRY)]
        # Only the real servers' answers: the attempt's own queryables answer it in its session.
        replies = [key for key_expr in attempt.ask for key in _replies(session, key_expr, b"ok")]
        return Seen(list(heard), _alive(laptop), served, replies)


def refused_entirely(seen: Seen, attempt: Attempt) -> None:
    assert TRY not in seen.payloads
    assert not attempt.puts or f"deleted {attempt.puts[0]}".encode() not in seen.payloads
    assert not set(attempt.tokens) & set(seen.tokens), seen.tokens
    assert seen.served == [] and seen.replies == []


def passed_entirely(seen: Seen, attempt: Attempt) -> None:
    assert seen.payloads.count(TRY) == len(attempt.puts)
    assert not attempt.puts or f"deleted {attempt.puts[0]}".encode() in seen.payloads
    assert set(attempt.tokens) <= set(seen.tokens), seen.tokens
    assert sorted(seen.served) == sorted(attempt.serve)
    assert set(seen.replies) == {key for key in attempt.ask if key in SERVER}


CONTROL = (*KEYS.control_queryables(), f"{KEYS.prefix}/*/ctl")
# The laptop (a watcher) tries every command, the emergency stop, wildcards that would reach the
# neck, a neck token, and every control query; a watcher may publish into a replay (the marker).
LAPTOP_TRIES = Attempt(
    LAPTOP,
    ELSEWHERE.neck_cmd,
    puts=(*KEYS.command_keys(), KEYS.estop, f"{KEYS.prefix}/neck/*", f"{KEYS.prefix}/**"),
    tokens=(KEYS.alive("neck", ABB_PC, "laptop"),),
    ask=CONTROL,
)


def test_router_drops_the_laptops_commands_and_control_queries(rig_dir: Path) -> None:
    with in_process_router(router_config(rig_dir)) as endpoint:
        seen = try_as(endpoint, rig_dir, LAPTOP_TRIES)
        belief = try_as(endpoint, rig_dir, Attempt(LAPTOP, ELSEWHERE.neck_cmd, ask=(KEYS.belief,)))
    refused_entirely(seen, LAPTOP_TRIES)
    assert belief.replies == [KEYS.belief]  # `bellabot record` asks the map's belief


def test_without_access_control_the_laptop_could_command(rig_dir: Path, tmp_path: Path) -> None:
    """The control of the test above: the same router config less its access control."""
    open_router = variant(
        router_config(rig_dir), tmp_path / "open.json5", {}, drop="access_control"
    )
    with in_process_router(open_router) as endpoint:
        seen = try_as(endpoint, rig_dir, LAPTOP_TRIES)
    passed_entirely(seen, LAPTOP_TRIES)


def test_bellabot_router_runs_with_the_router_hosts_config(rig_dir: Path) -> None:
    """The deployment path: `bellabot router --zenoh-config router/<router host>.json5`. The
    router's own session (its health, its liveliness token) is inside the router process, which
    its access control does not filter, and reaches the hosts with no rule of its own."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_args = ("router", "--listen", endpoint, "--rig", RIG.rig)
    with bellabot_process(*router_args, "--zenoh-config", str(router_config(rig_dir))):
        settings = ZenohSettings(
            Mode.CLIENT, connect=(endpoint,), config_file=config_of(rig_dir, LAPTOP)
        )
        with open_when_reachable(settings, timeout_s=15.0) as laptop:
            health: list[bytes] = []
            subscriber = laptop.declare_subscriber(
                KEYS.health("router"), lambda sample: health.append(sample.payload.to_bytes())
            )
            assert wait_until(lambda: bool(health), 10.0)
            assert [key for key in _alive(laptop) if key.startswith(f"{KEYS.prefix}/alive/")]
            assert all("/alive/router/" in key for key in _alive(laptop))
            subscriber.undeclare()
        seen = try_as(endpoint, rig_dir, LAPTOP_TRIES)
    refused_entirely(seen, LAPTOP_TRIES)


# --- least privilege: one identity per service per host ---------------------------------------

# Keys the neck's identity must not put on: the commands (its own included: only the orchestrator
# commands it), the other services' data and health (the camera's too, on the same host), the
# emergency stop (the operator's), and wildcards that would reach them.
NOT_THE_NECKS = (
    KEYS.deap_cmd,
    KEYS.neck_cmd,
    KEYS.whiskers_cmd,
    KEYS.camera_cmd,
    KEYS.whisker_stream,
    KEYS.contact,
    KEYS.trial,
    KEYS.observation,
    KEYS.estop,
    KEYS.health("orchestrator"),
    KEYS.health("camera"),
    f"{KEYS.prefix}/deap/*",
    f"{KEYS.prefix}/**",
)
SESSION = "attacker"
# What a process on the sensor PC with only the host's certificate (any process there that may
# read it: the operator's tools) tries: command the board and the arm, stream as the whiskers,
# and hold the orchestrator's token (the deap and the neck follow the orchestrator holding it).
SENSOR_PC_TOOLS = Attempt(
    SENSOR_PC,
    ELSEWHERE.neck_cmd,
    puts=(
        KEYS.deap_cmd,
        KEYS.neck_cmd,
        KEYS.whiskers_cmd,
        KEYS.camera_cmd,
        KEYS.whisker_stream,
        KEYS.deap_state,
        KEYS.health("orchestrator"),
        f"{KEYS.prefix}/deap/*",
        f"{KEYS.prefix}/**",
    ),
    tokens=(
        KEYS.alive("orchestrator", SENSOR_PC, SESSION),
        KEYS.alive("deap", SENSOR_PC, SESSION),
    ),
    serve=(KEYS.orchestrator_ctl, KEYS.clock("deap")),
)
REFUSED = {
    "abb-pc's neck": Attempt(
        identity("neck", ABB_PC),
        KEYS.neck_pose,
        puts=NOT_THE_NECKS,
        tokens=(
            KEYS.alive("orchestrator", ABB_PC, SESSION),
            KEYS.alive("camera", ABB_PC, SESSION),
            KEYS.alive("neck", SENSOR_PC, SESSION),
        ),
        serve=(KEYS.orchestrator_ctl, KEYS.clock("camera")),
        ask=CONTROL,
    ),
    "abb-pc's tools": Attempt(
        ABB_PC,
        ELSEWHERE.neck_cmd,
        puts=(KEYS.neck_reply, KEYS.neck_pose, KEYS.observation, *NOT_THE_NECKS),
        tokens=(KEYS.alive("neck", ABB_PC, SESSION),),
        serve=(KEYS.neck_ctl, KEYS.clock("neck")),
        ask=CONTROL,
    ),
    "sensor-pc's tools": SENSOR_PC_TOOLS,
    "sensor-pc's deap": Attempt(
        identity("deap", SENSOR_PC),
        KEYS.deap_state,
        puts=(
            KEYS.neck_cmd,
            KEYS.deap_cmd,
            KEYS.whisker_stream,
            KEYS.contact,
            KEYS.trial,
            KEYS.estop,
            KEYS.health("orchestrator"),
        ),
        tokens=(
            KEYS.alive("orchestrator", SENSOR_PC, SESSION),
            KEYS.alive("whiskers", SENSOR_PC, SESSION),
        ),
        serve=(KEYS.orchestrator_ctl, KEYS.learner_ctl),
        ask=CONTROL,
    ),
    "sensor-pc's whiskers": Attempt(
        identity("whiskers", SENSOR_PC),
        KEYS.whisker_stream,
        puts=(KEYS.deap_state, KEYS.deap_cmd, KEYS.health("deap"), KEYS.estimate),
        tokens=(KEYS.alive("deap", SENSOR_PC, SESSION),),
        serve=(KEYS.deap_ctl, KEYS.clock("deap")),
    ),
}


@pytest.mark.parametrize("who", ["abb-pc's neck", "abb-pc's tools"])
def test_the_abb_pc_cannot_command_the_deap_board_nor_steer_the_run(
    rig_dir: Path, who: str
) -> None:
    """Neither the neck's identity nor the ABB PC's host certificate puts on anything but the
    neck's own keys (not its own commands, not the camera's data beside it), serves or holds
    a token of another service, or is answered on a control queryable."""
    with in_process_router(router_config(rig_dir)) as endpoint:
        refused_entirely(try_as(endpoint, rig_dir, REFUSED[who]), REFUSED[who])


def test_the_sensor_pcs_host_certificate_neither_commands_nor_poses_as_the_orchestrator(
    rig_dir: Path,
) -> None:
    """The issue's finding: under per-host identities any process on the sensor PC could put
    deap/cmd and declare alive/orchestrator/...; with the host certificate alone it now can
    neither, nor stream as the whiskers, nor serve as a service."""
    with in_process_router(router_config(rig_dir)) as endpoint:
        refused_entirely(try_as(endpoint, rig_dir, SENSOR_PC_TOOLS), SENSOR_PC_TOOLS)


@pytest.mark.parametrize("who", ["sensor-pc's deap", "sensor-pc's whiskers"])
def test_a_service_identity_cannot_put_another_services_keys(rig_dir: Path, who: str) -> None:
    """The deap service's identity cannot put neck/cmd, deap/cmd (the orchestrator's) or the
    whisker stream; the whiskers' cannot put the deap's state or health: each only its own,
    though they run on the same host."""
    with in_process_router(router_config(rig_dir)) as endpoint:
        seen = try_as(endpoint, rig_dir, REFUSED[who])
    refused_entirely(seen, REFUSED[who])
    if who == "sensor-pc's whiskers":  # its marker is the whisker stream: that one it may put
        assert b"marker-last" in seen.payloads


def granted(rig_dir: Path, path: Path, attempt: Attempt) -> Path:
    """The router's config with the attempt's identity granted all it tries: the control of a
    refusal (the same attempt passes once those permissions are in the rules)."""
    rights = []
    for one in rig_certs.rig_rights(RIG):
        if one.identity == attempt.identity:
            one = replace(
                one,
                publish=(*one.publish, *attempt.puts),
                alive=(*one.alive, *attempt.tokens),
                serve=(*one.serve, *attempt.serve),
                query=(*one.query, *attempt.ask),
            )
        rights.append(one)
    return variant(router_config(rig_dir), path, rig_certs.rig_access_control(RIG, rights))


@pytest.mark.parametrize("who", ["abb-pc's neck", "abb-pc's tools"])
def test_the_abb_pc_commands_the_deap_board_once_granted(
    rig_dir: Path, tmp_path: Path, who: str
) -> None:
    """Each of the refusals above passes once the rules grant that identity that key: so each
    refusal is that rule, not a session that delivers nothing."""
    with in_process_router(granted(rig_dir, tmp_path / "granted.json5", REFUSED[who])) as endpoint:
        passed_entirely(try_as(endpoint, rig_dir, REFUSED[who]), REFUSED[who])


@pytest.mark.parametrize("who", ["sensor-pc's tools", "sensor-pc's deap", "sensor-pc's whiskers"])
def test_the_abb_pc_serves_and_holds_tokens_once_granted(
    rig_dir: Path, tmp_path: Path, who: str
) -> None:
    """The same control for the sensor PC's identities (the name is the hazard table's)."""
    with in_process_router(granted(rig_dir, tmp_path / "granted.json5", REFUSED[who])) as endpoint:
        passed_entirely(try_as(endpoint, rig_dir, REFUSED[who]), REFUSED[who])


ORCHESTRATOR = Attempt(
    identity("orchestrator", SENSOR_PC),
    KEYS.trial,
    puts=KEYS.command_keys(),
    tokens=(KEYS.alive("orchestrator", SENSOR_PC, "s1"),),
    serve=(KEYS.orchestrator_ctl,),
)


def test_the_orchestrator_identity_commands_and_holds_its_token(rig_dir: Path) -> None:
    """Only the orchestrator's identity puts deap/cmd, neck/cmd, camera/cmd and whiskers/cmd and
    holds alive/orchestrator/<its host>/...: what makes "a commander is present" mean it."""
    with in_process_router(router_config(rig_dir)) as endpoint:
        seen = try_as(endpoint, rig_dir, ORCHESTRATOR)
        elsewhere = replace(
            ORCHESTRATOR, puts=(), serve=(), tokens=(KEYS.alive("orchestrator", ABB_PC, "s2"),)
        )
        refused_token = try_as(endpoint, rig_dir, elsewhere)
    passed_entirely(seen, ORCHESTRATOR)
    assert refused_token.tokens == []  # its token names its own host only


OPERATOR_ACTS = Attempt(SENSOR_PC, ELSEWHERE.neck_cmd, puts=(KEYS.estop,), ask=CONTROL)


def test_ctl_and_the_emergency_stop_pass_from_the_operators_host_only(rig_dir: Path) -> None:
    """`bellabot ctl` (every control queryable) and `bellabot ctl estop` pass with the
    operator's host certificate; with the ABB PC's they are dropped."""
    from_abb = replace(OPERATOR_ACTS, identity=ABB_PC)
    with in_process_router(router_config(rig_dir)) as endpoint:
        operator = try_as(endpoint, rig_dir, OPERATOR_ACTS)
        abb = try_as(endpoint, rig_dir, from_abb)
    passed_entirely(operator, OPERATOR_ACTS)
    refused_entirely(abb, from_abb)


def test_a_host_serves_and_is_alive_only_as_its_own_services(rig_dir: Path) -> None:
    """The neck's identity serves the orchestrator's control queryable and holds the
    orchestrator's token, another service's of its own host and a neck token of another host:
    all dropped; its own token (last) passes."""
    own = KEYS.alive("neck", ABB_PC, "s1")
    impersonation = replace(REFUSED["abb-pc's neck"], puts=(), ask=())
    attempt = replace(impersonation, tokens=(*impersonation.tokens, own))
    with in_process_router(router_config(rig_dir)) as endpoint:
        seen = try_as(endpoint, rig_dir, attempt)
    assert seen.served == []
    assert seen.tokens == [own]


def test_any_host_may_ask_the_clocks_and_each_answers_as_its_own_services(rig_dir: Path) -> None:
    """`bellabot doctor` asks every service's clock (`<service>/clock`): the laptop, a watcher,
    may ask (a query that only informs), and the neck's identity answers as the neck, not as
    the deap service nor as the camera beside it (declared first: once the neck's answer
    comes, theirs would have too)."""
    with in_process_router(router_config(rig_dir)) as endpoint, ExitStack() as stack:
        neck = stack.enter_context(client(endpoint, config_of(rig_dir, identity("neck", ABB_PC))))
        laptop = stack.enter_context(client(endpoint, config_of(rig_dir, LAPTOP)))
        declared = [  # held until the sessions close
            neck.declare_queryable(
                KEYS.clock(name), lambda q, name=name: _answer(q, KEYS.clock(name))
            )
            for name in ("deap", "camera", "neck")
        ]
        assert declared
        assert wait_until(lambda: _replies(laptop, KEYS.all_clocks()) == [KEYS.clock("neck")], 10.0)


def test_a_service_under_systemd_takes_its_key_from_its_credential(
    rig_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Under bellabot@<service> the key is root's, and the path the config names is not there
    (the keys go to /etc/bellabot/keys): the unit hands the key over as a credential, and the
    service's session opens with it and acts as its identity (the orchestrator's deap/cmd
    passes). Without the credential the same config cannot open."""
    no_key = {"transport": {"link": {"tls": {"connect_private_key": str(tmp_path / "gone.key")}}}}
    config = variant(
        config_of(rig_dir, identity("orchestrator", SENSOR_PC)), tmp_path / "unit.json5", no_key
    )
    credentials = tmp_path / "credentials"
    credentials.mkdir()
    key = service_files(rig_dir, "orchestrator", SENSOR_PC).private_key
    shutil.copy(key, credentials / zenoh_security.KEY_CREDENTIAL)
    heard: list[bytes] = []
    with in_process_router(router_config(rig_dir)) as endpoint, ExitStack() as stack:
        assert not opens(endpoint, config)
        laptop = stack.enter_context(client(endpoint, config_of(rig_dir, LAPTOP)))
        subscriber = laptop.declare_subscriber(KEYS.deap_cmd, lambda s: heard.append(_heard(s)))
        monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(credentials))
        orchestrator = stack.enter_context(client(endpoint, config))
        monkeypatch.delenv("CREDENTIALS_DIRECTORY")  # the laptop's own key stays its own
        assert wait_until(lambda: _put(orchestrator, KEYS.deap_cmd, TRY) or TRY in heard)
        subscriber.undeclare()


def test_the_rights_follow_the_services_in_the_rig_file() -> None:
    """What `bellabot certs` grants, read from the shipped rig file: each `<service>@<host>` its
    service's keys, queryables and tokens; each host's tools only to watch, operator control
    and the emergency stop for the sensor PC's alone; the laptop as any host's tools."""
    rights = {one.identity: one for one in rig_certs.rig_rights(RIG)}
    services = [identity(service, spec.name) for spec in RIG.hosts for service in spec.services]
    assert set(rights) == {*services, *HOSTS}
    neck = rights[identity("neck", ABB_PC)]
    assert set(neck.publish) == {KEYS.neck_reply, KEYS.neck_pose, KEYS.health("neck")}
    assert set(neck.serve) == {KEYS.neck_ctl, KEYS.clock("neck")} and neck.query == ()
    assert neck.alive == (KEYS.alive_of("neck", ABB_PC),)
    orchestrator = rights[identity("orchestrator", SENSOR_PC)]
    assert set(KEYS.command_keys()) <= set(orchestrator.publish)
    for name, one in rights.items():
        if name != orchestrator.identity:
            assert not set(KEYS.command_keys()) & set(one.publish), name
            assert KEYS.alive_of("orchestrator", SENSOR_PC) not in one.alive, name
    assert rights[SENSOR_PC].publish == (KEYS.estop,)
    assert set(rights[SENSOR_PC].query) == set(KEYS.control_queryables())
    for host in (ABB_PC, LAPTOP):
        assert rights[host].publish == rights[host].query == rights[host].serve == (), host
        assert rights[host].alive == ()
    assert all(not one.alive for one in rights.values() if one.identity in HOSTS)
    acl = rig_certs.rig_access_control(RIG)["access_control"]
    laptop = [s["id"] for s in acl["subjects"] if s["cert_common_names"] == [LAPTOP]]
    policy = [p for p in acl["policies"] if p["subjects"] == laptop]
    assert [p["rules"] for p in policy] == [["watch", "ask", "be_told", "publish_elsewhere"]]


# --- mutual TLS ------------------------------------------------------------------------------


def test_router_refuses_a_client_without_a_certificate(rig_dir: Path, tmp_path: Path) -> None:
    certless = tmp_path / "certless.json5"
    tls = {"root_ca_certificate": str(rig_dir / "ca.pem"), "verify_name_on_connect": True}
    certless.write_text(
        zenoh_security.render_json5(
            zenoh_security.merged(
                zenoh_security.no_scouting(), {"transport": {"link": {"tls": tls}}}
            ),
            "a client with no certificate",
        )
    )
    with in_process_router(router_config(rig_dir)) as endpoint:
        assert not opens(endpoint, certless)
    no_mtls = {"transport": {"link": {"tls": {"enable_mtls": False}}}}
    lax = variant(router_config(rig_dir), tmp_path / "lax.json5", no_mtls)
    with in_process_router(lax) as endpoint:
        assert opens(endpoint, certless)


def test_router_refuses_a_certificate_from_another_ca(rig_dir: Path, tmp_path: Path) -> None:
    """An impostor with a 'sensor-pc' certificate of its own CA gets nowhere, whether it
    trusts the rig's CA (the router refuses it) or its own (it also refuses the router)."""
    other_ca = tls_certs.make_authority("impostor")
    impostor = tls_certs.make_host_certificate(other_ca, "impostor", "sensor-pc")
    tls_certs.write_certificate(tmp_path / "other-ca.pem", other_ca.certificate)
    tls_certs.write_certificate(tmp_path / "impostor.pem", impostor.certificate)
    tls_certs.write_private_key(tmp_path / "impostor.key", impostor.key)
    configs = {}
    for name, ca in (("trusts-rig", rig_dir / "ca.pem"), ("own-ca", tmp_path / "other-ca.pem")):
        config = zenoh_security.host_config(
            ca, tmp_path / "impostor.pem", tmp_path / "impostor.key"
        )
        configs[name] = tmp_path / f"{name}.json5"
        configs[name].write_text(zenoh_security.render_json5(config, name))
    with in_process_router(router_config(rig_dir)) as endpoint:
        assert opens(endpoint, config_of(rig_dir, "laptop"))
        assert not opens(endpoint, configs["trusts-rig"])
        assert not opens(endpoint, configs["own-ca"])


def test_client_refuses_a_router_not_named_as_dialled(rig_dir: Path, tmp_path: Path) -> None:
    """The abb-pc certificate names only 'abb-pc', so a router using it at 127.0.0.1 is refused."""
    with in_process_router(config_of(rig_dir, "abb-pc")) as endpoint:
        assert not opens(endpoint, config_of(rig_dir, "laptop"))
        trusting = {"transport": {"link": {"tls": {"verify_name_on_connect": False}}}}
        lax = variant(config_of(rig_dir, "laptop"), tmp_path / "lax.json5", trusting)
        assert opens(endpoint, lax)


def test_configs_allow_tls_links_only(rig_dir: Path, tmp_path: Path) -> None:
    tcp = f"tcp/127.0.0.1:{free_port()}"
    settings = ZenohSettings(
        Mode.ROUTER, connect=(), listen=(tcp,), config_file=router_config(rig_dir)
    )
    with pytest.raises(zenoh.ZError, match=r"(?i)protocol"):
        zenoh.open(session_config(settings))
    with zenoh.open(session_config(ZenohSettings(Mode.ROUTER, connect=(), listen=(tcp,)))):
        assert not opens(tcp, config_of(rig_dir, "laptop"))
        any_link = {"transport": {"link": {"protocols": ["tcp", "tls"]}}}
        lax = variant(config_of(rig_dir, "laptop"), tmp_path / "lax.json5", any_link)
        assert opens(tcp, lax)


@pytest.mark.parametrize("host", HOSTS)
def test_doctor_passes_the_certificates_certs_wrote_for_each_host(
    tmp_path: Path, host: str
) -> None:
    """doctor's certificate checks on the files `bellabot certs` wrote, installed where the rig
    file names them: the host's own, and on the router's host the router's (router@<host>)."""
    make_rig_credentials(RIG, tmp_path, {ROUTER_HOST: ["sensor-pc"]})
    hosts = []
    for spec in RIG.hosts:
        files = host_files(tmp_path, spec.name)
        update = {"zenoh_config": files.zenoh_config}
        if spec.router:
            update["router_zenoh_config"] = files.router_config
        hosts.append(spec.model_copy(update=update))
    rig = RIG.model_copy(update={"hosts": hosts})
    plan = HostPlan(rig, rig.host(host), {})
    checks = list(certificate_checks(plan, dt.datetime.now(dt.UTC)))
    expected = ["certificate", "router certificate"] if host == ROUTER_HOST else ["certificate"]
    assert [check.name for check in checks] == expected
    assert all(check.status is Status.PASS for check in checks), checks
