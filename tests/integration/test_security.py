"""`bellabot certs` and what its files do on a real zenoh router (loopback TLS only).

Each zenoh setting the configs rely on is shown to matter: a refusal below is paired with a
control that succeeds (the same attempt with that one setting turned off, or a rig certificate
instead of a foreign one), so a misspelt or ignored field fails a test instead of passing.
"""

from __future__ import annotations

import datetime as dt
import json
import stat
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from support import bellabot, bellabot_process, free_port, wait_until
from typer.testing import CliRunner

from bellabot.common.runtime import certs as tls_certs
from bellabot.common.runtime import security as zenoh_security
from bellabot.common.runtime.session import (
    Mode,
    ZenohSettings,
    open_when_reachable,
    session_config,
)
from bellabot.common.wire.keys import RigKeys
from bellabot.services.cli.certs import (
    host_files,
    host_rights,
    make_rig_credentials,
    rig_access_control,
)
from bellabot.services.cli.main import app
from bellabot.services.launch.deployment import load_rig_file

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


def config_of(rig_dir: Path, host: str) -> Path:
    return host_files(rig_dir, host).zenoh_config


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
        # Only the router's own config holds the access control: zenoh would apply it to a
        # client's link as well, judging the router by the router host's rights.
        assert "access_control" not in json.loads(_json_part(files.zenoh_config))
        assert files.router_config.exists() == (host == ROUTER_HOST)
        if host == ROUTER_HOST:
            router = json.loads(_json_part(files.router_config))
            assert router["access_control"]["default_permission"] == "deny"
            assert router["transport"] == json.loads(_json_part(files.zenoh_config))["transport"]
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


def test_certs_force_never_writes_through_a_planted_link(tmp_path: Path) -> None:
    """Someone who can write the output folder plants links at the key paths (and the other
    files `certs` writes) pointing at files elsewhere; `--force` replaces the links, and the
    files they point at keep their content."""
    out, elsewhere = tmp_path / "tls", tmp_path / "elsewhere"
    command = ["certs", "--rig-file", str(RIG_FILE), "--out", str(out)]
    assert CliRunner().invoke(app, command).exit_code == 0
    elsewhere.mkdir()
    files = host_files(out, "abb-pc")
    planted = [
        out / "ca.key",
        files.private_key,
        files.certificate,
        files.zenoh_config,
        host_files(out, ROUTER_HOST).router_config,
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
    for key in (out / "ca.key", files.private_key):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        assert serialization.load_pem_private_key(key.read_bytes(), password=None)
    # The router's folder replaced by a link to a folder elsewhere: nothing lands there.
    folder = elsewhere / "folder"
    folder.mkdir()
    routers = host_files(out, ROUTER_HOST).router_config.parent
    for config in routers.iterdir():
        config.unlink()
    routers.rmdir()
    routers.symlink_to(folder)
    refused = CliRunner().invoke(app, command)
    assert refused.exit_code == 2 and list(folder.iterdir()) == []
    assert CliRunner().invoke(app, [*command, "--force"]).exit_code == 0
    assert list(folder.iterdir()) == [] and not routers.is_symlink()
    assert host_files(out, ROUTER_HOST).router_config.is_file()


def test_certs_without_force_writes_nothing_when_a_file_is_in_its_way(tmp_path: Path) -> None:
    out, target = tmp_path / "tls", tmp_path / "target"
    out.mkdir()
    target.write_text("precious")
    (out / "laptop.key").symlink_to(target)
    result = CliRunner().invoke(app, ["certs", "--rig-file", str(RIG_FILE), "--out", str(out)])
    assert result.exit_code == 2
    assert "laptop.key" in result.output and "--force" in result.output, result.output
    assert [path.name for path in out.iterdir()] == ["laptop.key"]
    assert target.read_text() == "precious"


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
    sensor = zenoh_security.HostRights("sensor-pc")
    with pytest.raises(ValueError, match="live rig"):
        zenoh_security.access_control("replay", [sensor], ["laptop"], ["replay"])


# --- access control on a router --------------------------------------------------------------


@dataclass
class Heard:
    """What the abb-pc (a commander) received, the laptop's control query replies, and its
    replies from the map's belief (a query that only informs)."""

    payloads: list[bytes]
    laptop_replies: list[str]
    laptop_belief: list[str]


def _put(session: zenoh.Session, key: str, payload: bytes) -> None:
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def _put_between_markers(
    session: zenoh.Session,
    keys: Sequence[str],
    payload: bytes,
    deleted: str,
    marker_key: str,
    marker: str,
    heard: list[bytes],
) -> None:
    """Put `payload` on each key, each put followed by a numbered marker on `marker_key` (a key
    the session may put), then delete `deleted` and put the last marker, and wait until that is
    heard: every put that was not dropped has then arrived too."""
    for number, key in enumerate(keys):
        _put(session, key, payload)
        _put(session, marker_key, f"{marker}-{number}".encode())
    session.delete(deleted, congestion_control=zenoh.CongestionControl.BLOCK)
    _put(session, marker_key, f"{marker}-last".encode())
    assert wait_until(lambda: f"{marker}-last".encode() in heard)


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
            for key_expr in (*KEYS.control_queryables(), KEYS.belief)
        ]

        # A commander commands, a watcher watches: each repeated until the declarations reach.
        assert wait_until(
            lambda: _put(sensor, KEYS.neck_cmd, b"sensor-cmd") or b"sensor-cmd" in heard
        )
        assert wait_until(lambda: _put(sensor, KEYS.whisker_stream, b"frame") or bool(streamed))
        operator = stack.enter_context(client(endpoint, config_of(rig_dir, "sensor-pc")))
        assert wait_until(
            lambda: _replies(operator, KEYS.orchestrator_ctl) == [KEYS.orchestrator_ctl]
        )
        alive = KEYS.alive("neck", "abb-pc")
        declared.append(abb.liveliness().declare_token(alive))
        assert wait_until(lambda: alive in _alive(laptop))  # what `bellabot list` asks

        attempts = [*KEYS.command_keys(), f"{KEYS.prefix}/neck/*", f"{KEYS.prefix}/**"]
        _put_between_markers(
            laptop, attempts, b"laptop-cmd", KEYS.neck_cmd, ELSEWHERE.neck_cmd, "allowed", heard
        )
        replies = [
            key
            for key_expr in (*KEYS.control_queryables(), f"{KEYS.prefix}/*/ctl")
            for key in _replies(laptop, key_expr)
        ]
        allowed = [payload for payload in heard if payload.startswith(b"allowed")]
        expected = [f"allowed-{number}".encode() for number in range(len(attempts))]
        assert allowed == [*expected, b"allowed-last"]
        return Heard(list(heard), replies, _replies(laptop, KEYS.belief))


def _answer(query: zenoh.Query, key_expr: str) -> None:
    with query:
        query.reply(key_expr, b"ok")


def _alive(session: zenoh.Session) -> list[str]:
    replies = session.liveliness().get(KEYS.all_alive(), timeout=1.0)
    return [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]


def _replies(session: zenoh.Session, key_expr: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.get(key_expr, timeout=1.0) if r.ok is not None]


def test_router_drops_the_laptops_commands_and_control_queries(rig_dir: Path) -> None:
    with in_process_router(router_config(rig_dir)) as endpoint:
        heard = laptop_tries_to_command(endpoint, rig_dir)
    assert b"laptop-cmd" not in heard.payloads
    assert f"deleted {KEYS.neck_cmd}".encode() not in heard.payloads
    assert heard.laptop_replies == []
    assert heard.laptop_belief == [KEYS.belief]  # `bellabot record` asks the map's belief


def test_without_access_control_the_laptop_could_command(rig_dir: Path, tmp_path: Path) -> None:
    """The control of the test above: the same router config less its access control."""
    open_router = variant(
        router_config(rig_dir), tmp_path / "open.json5", {}, drop="access_control"
    )
    with in_process_router(open_router) as endpoint:
        heard = laptop_tries_to_command(endpoint, rig_dir)
    assert heard.payloads.count(b"laptop-cmd") == len(KEYS.command_keys()) + 2
    assert f"deleted {KEYS.neck_cmd}".encode() in heard.payloads
    assert KEYS.orchestrator_ctl in heard.laptop_replies
    assert KEYS.learner_ctl in heard.laptop_replies


def test_bellabot_router_runs_with_the_router_hosts_config(rig_dir: Path) -> None:
    """The deployment path: `bellabot router --zenoh-config router/<router host>.json5`. The
    router's own session (its health, its liveliness token) is inside the router process, which
    its access control does not filter, and reaches the hosts with no rule of its own."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_args = ("router", "--listen", endpoint, "--rig", RIG.rig)
    with bellabot_process(*router_args, "--zenoh-config", str(router_config(rig_dir))):
        settings = ZenohSettings(
            Mode.CLIENT, connect=(endpoint,), config_file=config_of(rig_dir, "laptop")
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
        heard = laptop_tries_to_command(endpoint, rig_dir)
    assert b"laptop-cmd" not in heard.payloads
    assert heard.laptop_replies == []


# --- least privilege among the rig's own hosts ------------------------------------------------


@dataclass
class Attempts:
    """What the laptop (watching everything) heard, and which control queries were answered."""

    payloads: list[bytes]
    abb_replies: list[str]
    operator_replies: list[str]


# Keys the abb-pc (neck, camera) must not put on: other services' commands, data and health,
# and wildcards that would reach them.
NOT_THE_ABB_PCS = (
    KEYS.deap_cmd,
    KEYS.neck_cmd,
    KEYS.whiskers_cmd,
    KEYS.camera_cmd,
    KEYS.whisker_stream,
    KEYS.contact,
    KEYS.trial,
    KEYS.health("orchestrator"),
    f"{KEYS.prefix}/deap/*",
    f"{KEYS.prefix}/**",
)


def abb_pc_tries_to_command(endpoint: str, rig_dir: Path) -> Attempts:
    """The abb-pc puts on each key it does not own, each followed by a marker on a key it does
    own (neck/pose); the markers arrive in order, so once the last has arrived at the laptop a
    put that was not dropped would have too. Then it and the operator (a second sensor-pc
    session, as `bellabot ctl` on the sensor PC) query the control queryables."""
    heard: list[bytes] = []
    with ExitStack() as stack:
        sensor = stack.enter_context(client(endpoint, config_of(rig_dir, "sensor-pc")))
        operator = stack.enter_context(client(endpoint, config_of(rig_dir, "sensor-pc")))
        abb = stack.enter_context(client(endpoint, config_of(rig_dir, "abb-pc")))
        laptop = stack.enter_context(client(endpoint, config_of(rig_dir, "laptop")))
        declared = [  # held until the sessions close
            laptop.declare_subscriber(
                KEYS.everything(), lambda sample: heard.append(_heard(sample))
            ),
            *(
                sensor.declare_queryable(key_expr, lambda q, key=key_expr: _answer(q, key))
                for key_expr in KEYS.control_queryables()
            ),
        ]
        assert declared
        # The sensor PC runs the orchestrator: its deap command goes through.
        assert wait_until(
            lambda: _put(sensor, KEYS.deap_cmd, b"sensor-deap") or b"sensor-deap" in heard
        )
        assert wait_until(lambda: _put(abb, KEYS.neck_pose, b"abb-ready") or b"abb-ready" in heard)
        _put_between_markers(
            abb, NOT_THE_ABB_PCS, b"abb-cmd", KEYS.deap_cmd, KEYS.neck_pose, "marker", heard
        )
        markers = [payload for payload in heard if payload.startswith(b"marker")]
        expected = [f"marker-{number}".encode() for number in range(len(NOT_THE_ABB_PCS))]
        assert markers == [*expected, b"marker-last"]
        asked = (*KEYS.control_queryables(), f"{KEYS.prefix}/*/ctl")
        abb_replies = [key for key_expr in asked for key in _replies(abb, key_expr)]
        operator_replies = [
            key for key_expr in KEYS.control_queryables() for key in _replies(operator, key_expr)
        ]
        return Attempts(list(heard), abb_replies, operator_replies)


def test_the_abb_pc_cannot_command_the_deap_board_nor_steer_the_run(rig_dir: Path) -> None:
    with in_process_router(router_config(rig_dir)) as endpoint:
        attempts = abb_pc_tries_to_command(endpoint, rig_dir)
    assert b"abb-cmd" not in attempts.payloads
    assert f"deleted {KEYS.deap_cmd}".encode() not in attempts.payloads
    assert attempts.abb_replies == []
    assert attempts.operator_replies == list(KEYS.control_queryables())


def abb_pc_impersonates(endpoint: str, rig_dir: Path) -> tuple[list[str], list[str]]:
    """The abb-pc serves the orchestrator's control queryable and holds the orchestrator's
    liveliness token (the neck keeps exploring while one is held) and a neck token of another
    host, then its own neck token: declarations arrive in order, so once the laptop sees the
    last, the others would be seen too. Returns (the operator's replies, the tokens seen)."""
    with ExitStack() as stack:
        operator = stack.enter_context(client(endpoint, config_of(rig_dir, "sensor-pc")))
        abb = stack.enter_context(client(endpoint, config_of(rig_dir, "abb-pc")))
        laptop = stack.enter_context(client(endpoint, config_of(rig_dir, "laptop")))
        own = KEYS.alive("neck", "abb-pc")
        declared = [  # held until the sessions close
            abb.declare_queryable(
                KEYS.orchestrator_ctl, lambda q: _answer(q, KEYS.orchestrator_ctl)
            ),
            abb.liveliness().declare_token(KEYS.alive("orchestrator", "abb-pc")),
            abb.liveliness().declare_token(KEYS.alive("neck", "sensor-pc")),
            abb.liveliness().declare_token(own),
        ]
        assert declared and wait_until(lambda: own in _alive(laptop))
        return _replies(operator, KEYS.orchestrator_ctl), _alive(laptop)


def test_a_host_serves_and_is_alive_only_as_its_own_services(rig_dir: Path) -> None:
    with in_process_router(router_config(rig_dir)) as endpoint:
        replies, alive = abb_pc_impersonates(endpoint, rig_dir)
    assert replies == []
    assert alive == [KEYS.alive("neck", "abb-pc")]


def test_any_host_may_ask_the_clocks_and_each_answers_as_its_own_services(rig_dir: Path) -> None:
    """`bellabot doctor` asks every service's clock (`<service>/clock`): the laptop, a watcher,
    may ask (a query that only informs), and the abb-pc answers as the neck, not as the deap
    service (declared first: once the neck's answer comes, the deap one would have too)."""
    with in_process_router(router_config(rig_dir)) as endpoint, ExitStack() as stack:
        abb = stack.enter_context(client(endpoint, config_of(rig_dir, "abb-pc")))
        laptop = stack.enter_context(client(endpoint, config_of(rig_dir, "laptop")))
        declared = [  # held until the sessions close
            abb.declare_queryable(
                KEYS.clock(name), lambda q, name=name: _answer(q, KEYS.clock(name))
            )
            for name in ("deap", "neck")
        ]
        assert declared
        assert wait_until(lambda: _replies(laptop, KEYS.all_clocks()) == [KEYS.clock("neck")], 10.0)


def granted(rig_dir: Path, path: Path, host: str, **more: tuple[str, ...]) -> Path:
    """The router's config with one host granted more than its services need: the control
    of a refusal (the same attempt passes once that one permission is in the rules)."""
    rights = []
    for one in [host_rights(RIG, spec) for spec in RIG.hosts if spec.may_command]:
        if one.host == host:
            one = replace(
                one, **{field: (*getattr(one, field), *keys) for field, keys in more.items()}
            )
        rights.append(one)
    return variant(router_config(rig_dir), path, rig_access_control(RIG, rights))


def test_the_abb_pc_commands_the_deap_board_once_granted(rig_dir: Path, tmp_path: Path) -> None:
    """Each of the abb-pc's puts goes through once the rules let it publish on that key, and
    its control queries are answered once it may query: so each refusal above is that rule."""
    config = granted(
        rig_dir,
        tmp_path / "granted.json5",
        "abb-pc",
        publish=(*NOT_THE_ABB_PCS, KEYS.deap_cmd),
        query=(*KEYS.control_queryables(), f"{KEYS.prefix}/*/ctl"),
    )
    with in_process_router(config) as endpoint:
        attempts = abb_pc_tries_to_command(endpoint, rig_dir)
    assert attempts.payloads.count(b"abb-cmd") == len(NOT_THE_ABB_PCS)
    assert f"deleted {KEYS.deap_cmd}".encode() in attempts.payloads
    assert sorted(attempts.abb_replies) == sorted([*KEYS.control_queryables()] * 2)


def test_the_abb_pc_serves_and_holds_tokens_once_granted(rig_dir: Path, tmp_path: Path) -> None:
    config = granted(
        rig_dir,
        tmp_path / "granted.json5",
        "abb-pc",
        serve=(KEYS.orchestrator_ctl,),
        alive=(KEYS.alive("orchestrator", "abb-pc"), KEYS.alive("neck", "sensor-pc")),
    )
    with in_process_router(config) as endpoint:
        replies, alive = abb_pc_impersonates(endpoint, rig_dir)
    assert replies == [KEYS.orchestrator_ctl]
    assert sorted(alive) == sorted(
        [
            KEYS.alive("neck", "abb-pc"),
            KEYS.alive("orchestrator", "abb-pc"),
            KEYS.alive("neck", "sensor-pc"),
        ]
    )


def test_the_rights_follow_the_services_in_the_rig_file() -> None:
    """What `bellabot certs` grants, read from the shipped rig file: each host its services'
    keys, queryables and tokens; operator control for the sensor PC only; nothing for the
    laptop (a watcher)."""
    rights = {spec.name: host_rights(RIG, spec) for spec in RIG.hosts if spec.may_command}
    assert set(rights) == {"sensor-pc", "abb-pc"}
    abb = rights["abb-pc"]
    assert set(abb.publish) == {
        KEYS.neck_reply,
        KEYS.neck_pose,
        KEYS.observation,
        KEYS.health("neck"),
        KEYS.health("camera"),
    }
    assert set(abb.serve) == {KEYS.clock("neck"), KEYS.clock("camera")} and abb.query == ()
    assert set(abb.alive) == {KEYS.alive("neck", "abb-pc"), KEYS.alive("camera", "abb-pc")}
    sensor = rights["sensor-pc"]
    assert set(KEYS.command_keys()) <= set(sensor.publish)
    clocks = {KEYS.clock(service) for service in RIG.host("sensor-pc").services}
    answers = {KEYS.belief, KEYS.learner_placement}
    assert set(sensor.serve) == {*KEYS.control_queryables(), *answers, *clocks}
    assert set(sensor.query) == set(KEYS.control_queryables())
    assert KEYS.alive("router", "sensor-pc") not in sensor.alive  # the router needs no rule
    acl = rig_access_control(RIG)["access_control"]
    laptop = [s["id"] for s in acl["subjects"] if "laptop" in s["cert_common_names"]]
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
