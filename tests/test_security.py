"""`bellabot certs` and what its files do on a real zenoh router (loopback TLS only).

Each zenoh setting the configs rely on is shown to matter: a refusal below is paired with a
control that succeeds (the same attempt with that one setting turned off, or a rig certificate
instead of a foreign one), so a misspelt or ignored field fails a test instead of passing.
"""

from __future__ import annotations

import datetime as dt
import json
import stat
import subprocess
import sys
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from support import bellabot_process, free_port, wait_until
from typer.testing import CliRunner

from bellabot.common import certs as tls_certs
from bellabot.common import zenoh_security
from bellabot.common.keys import RigKeys
from bellabot.common.zenoh_session import (
    Mode,
    ZenohSettings,
    open_when_reachable,
    session_config,
)
from bellabot.services.certs_cli import host_files, make_rig_credentials
from bellabot.services.cli import app
from bellabot.services.deployment import load_rig_file

RIG_FILE = Path(__file__).resolve().parent.parent / "deploy" / "rig.toml"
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


def config_of(rig_dir: Path, host: str) -> Path:
    return host_files(rig_dir, host).zenoh_config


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
        has_acl = "access_control" in json.loads(_json_part(files.zenoh_config))
        assert has_acl == (host == ROUTER_HOST)
    assert stat.S_IMODE((out / "ca.key").stat().st_mode) == 0o600


def test_certs_names_the_install_dir_in_the_configs(tmp_path: Path) -> None:
    files = make_rig_credentials(RIG, tmp_path, {}, install_dir=Path("/etc/bellabot/tls"))
    tls = json.loads(_json_part(files["abb-pc"].zenoh_config))["transport"]["link"]["tls"]
    assert tls["connect_private_key"] == "/etc/bellabot/tls/abb-pc.key"
    assert tls["root_ca_certificate"] == "/etc/bellabot/tls/ca.pem"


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
    result = subprocess.run(
        [sys.executable, "-m", "bellabot.services", *command],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--days" in lines[0], result.stderr
    assert not out.exists()


def test_access_control_keeps_watchers_out_of_the_live_rig() -> None:
    with pytest.raises(ValueError, match="live rig"):
        zenoh_security.access_control("replay", ["sensor-pc"], ["laptop"], ["replay"])


# --- access control on a router --------------------------------------------------------------


@dataclass
class Heard:
    """What the abb-pc (a commander) received, and the laptop's query replies."""

    payloads: list[bytes]
    laptop_replies: list[str]


def _put(session: zenoh.Session, key: str, payload: bytes) -> None:
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def _heard(sample: zenoh.Sample) -> bytes:
    if sample.kind == zenoh.SampleKind.DELETE:
        return f"deleted {sample.key_expr}".encode()
    return sample.payload.to_bytes()


def laptop_tries_to_command(endpoint: str, rig_dir: Path) -> Heard:
    """The laptop watches, then tries each command key and control queryable, then proves its
    session still delivers by putting to an allowed key after each attempt: those arrive in
    order, so once the last one has arrived a command that was not dropped would have too."""
    heard: list[bytes] = []
    streamed: list[bytes] = []
    with ExitStack() as stack:
        sensor = stack.enter_context(client(endpoint, config_of(rig_dir, "sensor-pc")))
        abb = stack.enter_context(client(endpoint, config_of(rig_dir, "abb-pc")))
        laptop = stack.enter_context(client(endpoint, config_of(rig_dir, "laptop")))
        declared = [  # held until the sessions close
            abb.declare_subscriber(key_expr, lambda sample: heard.append(_heard(sample)))
            for key_expr in (KEYS.everything(), ELSEWHERE.everything())
        ]
        declared.append(
            laptop.declare_subscriber(
                KEYS.whisker_stream, lambda sample: streamed.append(sample.payload.to_bytes())
            )
        )
        declared += [
            sensor.declare_queryable(key_expr, lambda query, key=key_expr: _answer(query, key))
            for key_expr in KEYS.control_queryables()
        ]

        # A commander commands, a watcher watches: each repeated until the declarations reach.
        assert wait_until(
            lambda: _put(sensor, KEYS.neck_cmd, b"sensor-cmd") or b"sensor-cmd" in heard
        )
        assert wait_until(lambda: _put(sensor, KEYS.whisker_stream, b"frame") or bool(streamed))
        assert wait_until(lambda: _replies(abb, KEYS.orchestrator_ctl) == [KEYS.orchestrator_ctl])
        alive = KEYS.alive("neck", "abb-pc")
        declared.append(abb.liveliness().declare_token(alive))
        assert wait_until(lambda: alive in _alive(laptop))  # what `bellabot list` asks

        attempts = [*KEYS.command_keys(), f"{KEYS.prefix}/neck/*", f"{KEYS.prefix}/**"]
        for number, key in enumerate(attempts):
            _put(laptop, key, b"laptop-cmd")
            _put(laptop, ELSEWHERE.neck_cmd, f"allowed-{number}".encode())
        laptop.delete(KEYS.neck_cmd, congestion_control=zenoh.CongestionControl.BLOCK)
        _put(laptop, ELSEWHERE.neck_cmd, b"allowed-last")
        assert wait_until(lambda: b"allowed-last" in heard)
        replies = [
            key
            for key_expr in (*KEYS.control_queryables(), f"{KEYS.prefix}/*/ctl")
            for key in _replies(laptop, key_expr)
        ]
        allowed = [payload for payload in heard if payload.startswith(b"allowed")]
        expected = [f"allowed-{number}".encode() for number in range(len(attempts))]
        assert allowed == [*expected, b"allowed-last"]
        return Heard(list(heard), replies)


def _answer(query: zenoh.Query, key_expr: str) -> None:
    with query:
        query.reply(key_expr, b"ok")


def _alive(session: zenoh.Session) -> list[str]:
    replies = session.liveliness().get(KEYS.all_alive(), timeout=1.0)
    return [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]


def _replies(session: zenoh.Session, key_expr: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.get(key_expr, timeout=1.0) if r.ok is not None]


def test_router_drops_the_laptops_commands_and_control_queries(rig_dir: Path) -> None:
    with in_process_router(config_of(rig_dir, ROUTER_HOST)) as endpoint:
        heard = laptop_tries_to_command(endpoint, rig_dir)
    assert b"laptop-cmd" not in heard.payloads
    assert f"deleted {KEYS.neck_cmd}".encode() not in heard.payloads
    assert heard.laptop_replies == []


def test_without_access_control_the_laptop_could_command(rig_dir: Path, tmp_path: Path) -> None:
    """The control of the test above: the same router config less its access control."""
    open_router = variant(
        config_of(rig_dir, ROUTER_HOST), tmp_path / "open.json5", {}, drop="access_control"
    )
    with in_process_router(open_router) as endpoint:
        heard = laptop_tries_to_command(endpoint, rig_dir)
    assert heard.payloads.count(b"laptop-cmd") == len(KEYS.command_keys()) + 2
    assert f"deleted {KEYS.neck_cmd}".encode() in heard.payloads
    assert KEYS.orchestrator_ctl in heard.laptop_replies
    assert KEYS.learner_ctl in heard.laptop_replies


def test_bellabot_router_runs_with_the_router_hosts_config(rig_dir: Path) -> None:
    """The deployment path: `bellabot router --zenoh-config <router host>.json5`."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_args = ("router", "--listen", endpoint, "--rig", RIG.rig)
    with bellabot_process(*router_args, "--zenoh-config", str(config_of(rig_dir, ROUTER_HOST))):
        settings = ZenohSettings(
            Mode.CLIENT, connect=(endpoint,), config_file=config_of(rig_dir, "laptop")
        )
        open_when_reachable(settings, timeout_s=15.0).close()
        heard = laptop_tries_to_command(endpoint, rig_dir)
    assert b"laptop-cmd" not in heard.payloads
    assert heard.laptop_replies == []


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
    with in_process_router(config_of(rig_dir, ROUTER_HOST)) as endpoint:
        assert not opens(endpoint, certless)
    no_mtls = {"transport": {"link": {"tls": {"enable_mtls": False}}}}
    lax = variant(config_of(rig_dir, ROUTER_HOST), tmp_path / "lax.json5", no_mtls)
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
    with in_process_router(config_of(rig_dir, ROUTER_HOST)) as endpoint:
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
        Mode.ROUTER, connect=(), listen=(tcp,), config_file=config_of(rig_dir, ROUTER_HOST)
    )
    with pytest.raises(zenoh.ZError, match=r"(?i)protocol"):
        zenoh.open(session_config(settings))
    with zenoh.open(session_config(ZenohSettings(Mode.ROUTER, connect=(), listen=(tcp,)))):
        assert not opens(tcp, config_of(rig_dir, "laptop"))
        any_link = {"transport": {"link": {"protocols": ["tcp", "tls"]}}}
        lax = variant(config_of(rig_dir, "laptop"), tmp_path / "lax.json5", any_link)
        assert opens(tcp, lax)
