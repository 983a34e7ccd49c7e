"""What ships in deploy/: a rig profile that is closed by default (TLS endpoints, each host's
`bellabot certs` config, an operator named), a rig-file gate that refuses plain tcp off loopback,
profiles that keep their records and run state, and systemd units that run unprivileged."""

from __future__ import annotations

import ast
import os
import shutil
import signal
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest
from support import bellabot_process, free_port, wait_until

from bellabot.common.config import ConfigError
from bellabot.common.runtime.security import KEY_CREDENTIAL
from bellabot.common.runtime.session import Mode, ZenohSettings, open_when_reachable
from bellabot.common.wire import topics
from bellabot.common.wire.keys import RigKeys, parse_token
from bellabot.common.wire.topics import SERVICES
from bellabot.services.cli.certs import (
    UNIT_FLAGS_VARIABLE,
    UNIT_KEYS,
    UNIT_TLS,
    host_files,
    make_rig_credentials,
    service_files,
)
from bellabot.services.launch.demo import DemoOptions, sim_rig_file
from bellabot.services.launch.deployment import (
    RigFile,
    host_specs,
    load_rig_file,
    peer_flags,
    services_without_identity,
)

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
RIG_TOML = DEPLOY / "rig.toml"
RIG = load_rig_file(RIG_TOML)
SIM_TOML = DEPLOY / "sim.toml"
STATE_DIR = Path("/var/lib/bellabot")
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))


# --- the shipped rig profile ----------------------------------------------------------------


def test_the_shipped_rig_is_tls_only_with_each_hosts_certs_config() -> None:
    rig = load_rig_file(RIG_TOML)
    endpoints = [*rig.router_endpoints]
    for host in rig.hosts:
        endpoints += [*host.router_listen, *host.connect]
        assert host.zenoh_config == Path(f"/etc/bellabot/tls/{host.name}.json5"), host.name
    assert endpoints and all(endpoint.startswith("tls/") for endpoint in endpoints), endpoints
    assert [host.name for host in rig.hosts if host.operator] == ["sensor-pc"]
    assert [host.name for host in rig.hosts if not host.may_command] == ["laptop"]


def test_the_shipped_rigs_sensor_pc_links_its_services_as_peers_on_loopback(
    tmp_path: Path,
) -> None:
    """`bellabot up` starts each service of the router's host as a peer listening on its own
    127.0.0.1 port and dialling the router and the host's services before it; the ABB PC's are
    clients of the router."""
    sensor_pc = RIG.host("sensor-pc")
    config_dir = tmp_path / "config"
    specs = {spec.name: spec.args for spec in host_specs(RIG, "sensor-pc", config_dir)}
    ports = []
    for number, name in enumerate(sensor_pc.services):
        args = list(specs[name])
        assert args[args.index("--mode") + 1] == "peer"
        listen = args[args.index("--listen") + 1]
        assert listen.startswith("tls/127.0.0.1:")
        ports.append(int(listen.rpartition(":")[2]))
        dialled = [args[i + 1] for i, flag in enumerate(args) if flag == "--connect"]
        earlier = [f"tls/127.0.0.1:{port}" for port in ports[:number]]
        assert dialled == [*RIG.router_endpoints, *earlier]
    assert len(set(ports)) == len(ports) == 5
    for spec in host_specs(RIG, "abb-pc", config_dir):
        assert "--mode" not in spec.args and "--listen" not in spec.args


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"name": "abb-pc", "peer_ports_from": 7450}, "only the router's host"),
        ({"name": "sensor-pc", "zenoh_config": None, "router_zenoh_config": None}, "TLS files"),
        ({"name": "sensor-pc", "peer_ports_from": 7445}, "port 7447 is the router's"),
        ({"name": "sensor-pc", "peer_ports_from": 65533}, "need ports to 65537"),
    ],
    ids=["not-the-router", "plain", "router-port", "past-65535"],
)
def test_a_rig_file_refuses_peer_links_that_would_not_be_safe_in_one_line(
    tmp_path: Path, change: dict, problem: str
) -> None:
    data = RIG.model_dump(mode="json")
    host = next(h for h in data["hosts"] if h["name"] == change["name"])
    host.update(change)
    if host["name"] == "sensor-pc" and "peer_ports_from" not in change:
        host["peer_ports_from"] = 7450
    with pytest.raises(ValueError, match=problem):
        RigFile.model_validate(data)


def test_the_shipped_rig_says_how_to_make_its_tls_files() -> None:
    text = RIG_TOML.read_text()
    assert "bellabot certs --rig-file deploy/rig.toml" in text
    assert "--install-dir /etc/bellabot/tls" in text


def test_shipped_profiles_keep_records_run_state_and_weights() -> None:
    expected = {
        RIG_TOML: lambda name: STATE_DIR / name,
        SIM_TOML: lambda name: Path("runs/sim") / name,
    }
    for path, where in expected.items():
        services = load_rig_file(path).services
        orchestrator, learner = services["orchestrator"], services["learner"]
        assert Path(orchestrator["records_file"]) == where("records.jsonl"), path
        assert Path(orchestrator["run_file"]) == where("run.json"), path
        assert Path(learner["state_file"]) == where("learner.json"), path
    for key in ("records_file", "run_file", "state_file"):
        for path in expected:
            lines = path.read_text().splitlines()
            line = next(n for n, text in enumerate(lines) if text.startswith(f"{key} ="))
            assert lines[line - 1].startswith("#"), f"{path}: {key} has no comment"


# --- the gate: no plain tcp off loopback ----------------------------------------------------


def rig_toml(
    router_endpoints: str = "tls/sensor-pc:7447",
    router_listen: str = "tls/0.0.0.0:7447",
    connect: str = "tls/10.0.0.5:7447",
) -> str:
    return (
        f'rig = "x"\nrouter_endpoints = ["{router_endpoints}"]\n'
        f'[[hosts]]\nname = "sensor-pc"\nrouter = true\nrouter_listen = ["{router_listen}"]\n'
        'services = ["map"]\n'
        f'[[hosts]]\nname = "abb-pc"\nconnect = ["{connect}"]\nservices = ["neck"]\n'
    )


PLAIN_OFF_LOOPBACK = {
    "router_endpoints": {"router_endpoints": "tcp/sensor-pc:7447"},
    "router_listen": {"router_listen": "tcp/0.0.0.0:7447"},
    "connect": {"connect": "tcp/10.0.0.5:7447"},
    "router_listen [::]": {"router_listen": "tcp/[::]:7447"},
    "connect 128.0.0.1": {"connect": "tcp/128.0.0.1:7447"},
    "connect udp": {"connect": "udp/10.0.0.5:7447"},
}


@pytest.mark.parametrize("fields", PLAIN_OFF_LOOPBACK.values(), ids=PLAIN_OFF_LOOPBACK.keys())
def test_a_rig_file_with_plain_tcp_off_loopback_is_refused(
    tmp_path: Path, fields: dict[str, str]
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(rig_toml(**fields))
    with pytest.raises(ConfigError) as refused:
        load_rig_file(path)
    message = str(refused.value)
    ((field, endpoint),) = fields.items()
    assert "\n" not in message and field in message and endpoint in message, message
    assert "use tls/" in message, message


@pytest.mark.parametrize(
    "endpoint", ["tcp/127.0.0.1:7447", "tcp/127.3.4.5:7447", "tcp/[::1]:7447", "tcp/localhost:7447"]
)
def test_plain_tcp_on_loopback_and_tls_anywhere_are_accepted(tmp_path: Path, endpoint: str) -> None:
    """The control of the refusals: the same file with the endpoint on loopback loads."""
    path = tmp_path / "rig.toml"
    path.write_text(rig_toml(endpoint, endpoint, endpoint))
    rig = load_rig_file(path)
    assert rig.router_endpoints == [endpoint]
    path.write_text(rig_toml())
    assert load_rig_file(path).router_endpoints == ["tls/sensor-pc:7447"]


def refusal(*args: str) -> list[str]:
    """The stderr lines of a `bellabot` command expected to refuse at once (exit 2). Were the
    refusal gone, `up` would start the host's processes: they are a process group of their own,
    killed by its id when the command does not end in time."""
    process = subprocess.Popen(
        [sys.executable, "-m", "bellabot.services", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, stderr = process.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        pytest.fail(f"bellabot {' '.join(args)} did not refuse")
    assert process.returncode == 2, stderr
    return stderr.strip().splitlines()


def test_up_and_certs_refuse_plain_tcp_with_one_line(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    # TEST-NET-1: no interface of this machine has it, so nothing could listen there anyway.
    path.write_text(rig_toml(router_listen="tcp/192.0.2.1:7447"))
    for command in (
        ("up", "--rig-file", str(path), "--host", "sensor-pc", "--log-dir", str(tmp_path / "up")),
        ("certs", "--rig-file", str(path), "--out", str(tmp_path / "tls")),
    ):
        lines = refusal(*command)
        assert len(lines) == 1 and "router_listen" in lines[0] and "tls/" in lines[0], lines
    assert not (tmp_path / "tls").exists()


def test_the_sim_profile_and_the_demo_layout_still_load(tmp_path: Path) -> None:
    assert load_rig_file(SIM_TOML).router_endpoints == ["tcp/127.0.0.1:7447"]
    ports = {name: 1 for name in ("abb", "abb_logger", "sensor", "deap", "camera")}
    demo = sim_rig_file(DemoOptions(out=tmp_path), ports)
    assert all(e.startswith("tcp/127.0.0.1:") for e in demo.router_endpoints)
    # `bellabot demo --listen tcp/ADDR:PORT` lets a laptop join an emulated rig: an explicit
    # choice the demo marks in its rig file, refused on a rig with no emulator.
    laptop_joins = sim_rig_file(
        DemoOptions(out=tmp_path, router_listen=("tcp/10.0.0.5:7447",)), ports
    )
    assert "tcp/10.0.0.5:7447" in laptop_joins.hosts[0].router_listen
    no_emulator = laptop_joins.model_dump() | {"hosts": [{"name": "pc", "services": ["map"]}]}
    no_emulator["router_endpoints"] = ["tcp/10.0.0.5:7447"]
    with pytest.raises(ValueError, match="insecure_tcp"):
        RigFile.model_validate(no_emulator)


def test_a_demo_that_joins_a_router_starts_none_and_every_service_connects_to_it(
    tmp_path: Path,
) -> None:
    """`bellabot demo --rig NAME --join ENDPOINT`: several emulated rigs on one router. The
    joined demo's host runs no router, its services connect to the endpoint given, and the
    rig's keys are its own name's."""
    ports = {name: 1 for name in ("abb", "abb_logger", "sensor", "deap", "camera")}
    joined = DemoOptions(out=tmp_path, rig="second", join="tcp/127.0.0.1:7999")
    layout = sim_rig_file(joined, ports)
    assert layout.rig == "second" and layout.router_endpoints == ["tcp/127.0.0.1:7999"]
    assert not layout.hosts[0].router and not layout.hosts[0].router_listen
    specs = host_specs(layout, "localhost", tmp_path / "config")
    assert "router" not in {spec.name for spec in specs}
    assert joined.router_endpoint == "tcp/127.0.0.1:7999"
    own = sim_rig_file(DemoOptions(out=tmp_path, router_port=7448), ports)
    assert own.hosts[0].router and own.router_endpoints == ["tcp/127.0.0.1:7448"]


def test_a_joined_demo_refuses_listen_and_a_bad_endpoint_in_one_line(tmp_path: Path) -> None:
    for flags, field in (
        (("--join", "tcp/127.0.0.1:7999", "--listen", "tcp/127.0.0.1:7998"), "--listen"),
        (("--join", "nonsense"), "--join"),
    ):
        lines = refusal("demo", "--out", str(tmp_path / "run"), *flags)
        assert len(lines) == 1 and field in lines[0], lines


# --- the systemd units ----------------------------------------------------------------------


def unit_sections(path: Path) -> dict[str, dict[str, list[str]]]:
    """A unit file as section → key → values (systemd allows a key more than once)."""
    sections: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        sections[section][key.strip()].append(value.strip())
    return sections


def test_there_are_units_for_the_router_and_the_services() -> None:
    assert [unit.name for unit in UNITS] == ["bellabot-router.service", "bellabot@.service"]


@pytest.mark.parametrize("unit", UNITS, ids=[unit.name for unit in UNITS])
def test_units_run_unprivileged_and_sandboxed(unit: Path) -> None:
    service = unit_sections(unit)["Service"]
    one = {key: values[-1] for key, values in service.items()}
    assert one.get("User") == "bellabot" and one.get("Group") == "bellabot", one
    assert one.get("StateDirectory") == "bellabot"
    assert one.get("NoNewPrivileges") == "yes"
    assert one.get("ProtectSystem") == "strict"
    assert one.get("ProtectHome") == "yes"
    assert one.get("PrivateTmp") == "yes"
    writable = [path for value in service.get("ReadWritePaths", []) for path in value.split()]
    assert all(Path(path.lstrip("-")).is_relative_to(STATE_DIR) for path in writable), writable
    assert one.get("CapabilityBoundingSet") == ""
    text = unit.read_text()
    for key in ("User", "NoNewPrivileges", "ProtectSystem"):
        line = next(n for n, t in enumerate(text.splitlines()) if t.startswith(f"{key}="))
        assert text.splitlines()[line - 1].startswith("#"), f"{unit.name}: {key} has no comment"


def test_the_service_unit_may_open_the_serial_ports_and_the_router_no_device() -> None:
    services = unit_sections(DEPLOY / "systemd" / "bellabot@.service")["Service"]
    router = unit_sections(DEPLOY / "systemd" / "bellabot-router.service")["Service"]
    assert "dialout" in services["SupplementaryGroups"][-1].split()
    assert "PrivateDevices" not in services  # the serial ports and the camera are devices
    assert "SupplementaryGroups" not in router and router["PrivateDevices"] == ["yes"]
    assert "ReadWritePaths" not in router  # it writes nothing


# What the service unit names: its own identity's files, %i's on host $BELLABOT_HOST.
UNIT_IDENTITY = service_files(UNIT_TLS, "%i", "${BELLABOT_HOST}")


@pytest.mark.parametrize(
    ("unit", "config"),
    [
        ("bellabot@.service", str(UNIT_IDENTITY.zenoh_config)),
        ("bellabot-router.service", "${BELLABOT_ROUTER_ZENOH_CONFIG}"),
    ],
)
def test_units_join_the_rig_with_tls_and_the_hosts_certs_config(unit: str, config: str) -> None:
    """The router with its host's router config, each service with its own identity's config
    (`<service>@<host>.json5` as `bellabot certs` names it, where rig.toml installs it)."""
    service = unit_sections(DEPLOY / "systemd" / unit)["Service"]
    exec_start = service["ExecStart"][-1]
    assert "tcp/" not in exec_start, exec_start
    assert f"--zenoh-config {config}" in exec_start.split(" --connect ")[-1], exec_start
    assert exec_start.count("--zenoh-config") == 1
    assert service["EnvironmentFile"][0] == "/etc/bellabot/zenoh.env"
    assert "BELLABOT_HOST=" in (DEPLOY / "systemd" / "bellabot@.service").read_text()
    assert f"--install-dir {UNIT_TLS}" in RIG_TOML.read_text()


def test_each_service_unit_loads_its_own_key_as_the_credential_the_runtime_reads() -> None:
    """The key, root's alone on disk, reaches only its unit's processes (systemd's
    LoadCredential=), under the name the runtime looks for, from the folder the host's
    keys/<host>/ of the certs folder installs to."""
    service = unit_sections(DEPLOY / "systemd" / "bellabot@.service")["Service"]
    source = UNIT_KEYS / UNIT_IDENTITY.private_key.name
    assert service["LoadCredential"] == [f"{KEY_CREDENTIAL}:{source}"]


def test_the_router_unit_loads_the_routers_own_key_as_the_credential() -> None:
    """The router's key (router@<host>), root's alone, as `bellabot certs` names it under the
    host's keys/<host>/; the host's tools' key is not the router's."""
    router = unit_sections(DEPLOY / "systemd" / "bellabot-router.service")["Service"]
    key = host_files(UNIT_TLS, "${BELLABOT_HOST}").router_key
    assert router["LoadCredential"] == [f"{KEY_CREDENTIAL}:{UNIT_KEYS / key.name}"]


def test_a_peer_services_unit_takes_the_flags_certs_wrote_for_it(tmp_path: Path) -> None:
    """bellabot@.service reads /etc/bellabot/<service>.env if there is one (the
    `<service>@<host>.env` certs writes for a peer) and appends its flags: exactly the flags
    `bellabot up` gives that service (deployment.peer_flags)."""
    service = unit_sections(DEPLOY / "systemd" / "bellabot@.service")["Service"]
    assert service["EnvironmentFile"] == ["/etc/bellabot/zenoh.env", "-/etc/bellabot/%i.env"]
    assert service["ExecStart"][-1].endswith(f" ${UNIT_FLAGS_VARIABLE}")
    make_rig_credentials(RIG, tmp_path, {})
    host = RIG.host("sensor-pc")
    for name in host.services:
        written = service_files(tmp_path, name, host.name).unit_environment.read_text()
        values = [line for line in written.splitlines() if not line.startswith("#")]
        assert values == [f"{UNIT_FLAGS_VARIABLE}={' '.join(peer_flags(host, name))}"]
    assert not service_files(tmp_path, "neck", "abb-pc").unit_environment.exists()


def test_up_gives_each_service_its_own_identity_or_the_hosts_config(tmp_path: Path) -> None:
    """`bellabot up` hands each service the config of its own identity, found beside the host's
    config under the name `bellabot certs` gives it; a service without one (certificates made
    before identities per service) gets the host's, and is named in up's one-line note."""
    tls = tmp_path / "tls"
    host_config = tls / "sensor-pc.json5"
    host = {
        "name": "sensor-pc",
        "router": True,
        "router_listen": ["tls/0.0.0.0:7447"],
        "services": ["map", "learner"],
        "zenoh_config": str(host_config),
        "router_zenoh_config": str(tls / "router.json5"),
    }
    rig = RigFile.model_validate(
        {"rig": "x", "router_endpoints": ["tls/sensor-pc:7447"], "hosts": [host]}
    )
    own = service_files(tls, "map", "sensor-pc").zenoh_config
    tls.mkdir()
    own.write_text("{}")

    def zenoh_configs() -> dict[str, str]:
        specs = host_specs(rig, "sensor-pc", tmp_path / "up")
        return {spec.name: spec.args[spec.args.index("--zenoh-config") + 1] for spec in specs}

    configs = zenoh_configs()
    assert configs["map"] == str(own) and configs["learner"] == str(host_config)
    assert configs["router"] == str(tls / "router.json5")
    assert services_without_identity(rig, "sensor-pc") == ["learner"]
    service_files(tls, "learner", "sensor-pc").zenoh_config.write_text("{}")
    assert services_without_identity(rig, "sensor-pc") == []
    assert zenoh_configs()["learner"] == str(
        service_files(tls, "learner", "sensor-pc").zenoh_config
    )


# --- the per-service key table against the code ---------------------------------------------

SERVICE_CODE = {
    **{service: sorted((REPO / "services" / service).glob("*.py")) for service in SERVICES},
    "sim": sorted((REPO / "services" / "sim").glob("*.py")),
}


def declared_topics(paths: list[Path]) -> dict[str, set[str]]:
    """The topics a service's code passes to `publisher(...)` (what it publishes) and
    `queryable(...)` (what it serves) or to `run_actuator(..., ctl=...)` (its ctl, served),
    read from the syntax trees of its modules."""
    found: dict[str, set[str]] = {"publisher": set(), "queryable": set()}
    nodes = [node for path in paths for node in ast.walk(ast.parse(path.read_text()))]
    for node in nodes:
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
            continue
        if node.func.attr == "run_actuator":
            (ctl,) = [k.value for k in node.keywords if k.arg == "ctl"]
            assert isinstance(ctl, ast.Attribute) and ast.unparse(ctl.value) == "topics"
            found["queryable"].add(getattr(topics, ctl.attr).name)
            continue
        if node.func.attr not in found or not node.args:
            continue
        topic = node.args[0]
        assert isinstance(topic, ast.Attribute) and ast.unparse(topic.value) == "topics", (
            f"{paths}: {ast.unparse(topic)} is not a topic of the table"
        )
        found[node.func.attr].add(getattr(topics, topic.attr).name)
    return found


@pytest.mark.parametrize("service", SERVICE_CODE, ids=list(SERVICE_CODE))
def test_the_key_table_is_what_each_service_publishes_and_serves(service: str) -> None:
    """The router grants a host the keys of RigKeys.published_by/served_by for its services: a
    key the code publishes but the table lacks would be dropped, one the table has but the code
    never uses is a right nobody needs."""
    keys = RigKeys("x")
    code = declared_topics(SERVICE_CODE[service])
    assert code["publisher"], f"{SERVICE_CODE[service]}: no publisher found"
    published = {getattr(keys, name) for name in code["publisher"]}
    assert set(keys.published_by(service)) == {*published, keys.health(service)}
    served = {getattr(keys, name) for name in code["queryable"]}
    assert set(keys.served_by(service)) == {*served, keys.clock(service)}


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_systemd_accepts_the_units(tmp_path: Path) -> None:
    """`systemd-analyze verify` on copies whose ExecStart runs /bin/true (it checks that the
    program exists): a key in the wrong section or misspelt is reported."""
    for unit in UNITS:
        name = unit.name.replace("@.", "@whiskers.")
        text = unit.read_text().replace("/opt/bellabot/.venv/bin/bellabot", "/bin/true")
        (tmp_path / name).write_text(text)
    done = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", *sorted(map(str, tmp_path.iterdir()))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0 and done.stderr.strip() == "", done.stderr


# --- the name a host goes by --------------------------------------------------------------------


def test_up_gives_its_services_the_rig_files_host_name(tmp_path: Path) -> None:
    """The router's access control knows a host by its rig-file name (its certificate's common
    name) and lets it hold only alive/<service>/<that name>: `bellabot up` hands that name to
    its children, whatever this machine calls itself."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rig = tmp_path / "rig.toml"
    rig.write_text(
        f'rig = "named"\nrouter_endpoints = ["{endpoint}"]\n[[hosts]]\nname = "abb-pc"\n'
        f'router = true\nrouter_listen = ["{endpoint}"]\nservices = ["map"]\n'
    )
    keys = RigKeys("named")
    expected = {("router", "abb-pc"), ("map", "abb-pc")}
    with bellabot_process(
        "up", "--rig-file", str(rig), "--host", "abb-pc", "--log-dir", str(tmp_path / "up")
    ):
        settings = ZenohSettings(Mode.CLIENT, connect=(endpoint,))
        with open_when_reachable(settings, timeout_s=30.0) as session:

            def alive() -> set[tuple[str, str]]:
                replies = session.liveliness().get(keys.all_alive(), timeout=1.0)
                tokens = [parse_token(str(r.ok.key_expr)) for r in replies if r.ok is not None]
                return {(t.service, t.host) for t in tokens if t is not None and t.session}

            assert wait_until(lambda: alive() == expected, 40.0, interval_s=0.2), alive()
