"""Direct links between one host's services (peers) that keep the router's guarantees: TLS with
the rig's CA on every link, the rig's access control applied by each peer to each link, the
router's own identity for what it relays, and listeners on loopback alone.

Each refusal is paired with a control that passes (the same attempt by an identity granted it),
so an ignored setting fails a test instead of passing. Sessions run in this process; what is
judged is what crosses a link, not timing.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from support import free_port, listening_ports, wait_until

from bellabot.common.runtime import certs as tls_certs
from bellabot.common.runtime import security
from bellabot.common.runtime.security import ROUTER_SERVICE, identity, peer_endpoint
from bellabot.common.runtime.session import (
    Mode,
    ZenohSettings,
    free_ports_in_a_row,
    session_config,
)
from bellabot.common.wire.keys import RigKeys
from bellabot.services.cli.certs import (
    CA_CERTIFICATE,
    CA_KEY,
    host_files,
    make_rig_credentials,
    rig_access_control,
    service_files,
)
from bellabot.services.launch.deployment import HostSpec, RigFile, load_rig_file, peer_flags

pytestmark = pytest.mark.integration

RIG_FILE = Path(__file__).resolve().parents[2] / "deploy" / "rig.toml"
SHIPPED = load_rig_file(RIG_FILE)
KEYS = RigKeys(SHIPPED.rig)
HOST = "sensor-pc"
ROUTER = identity(ROUTER_SERVICE, HOST)
BLOCK = zenoh.CongestionControl.BLOCK
LOOPBACK_HEX = "0100007F"


@dataclass(frozen=True)
class Rig:
    """The shipped rig file on this machine's free ports, and the files `bellabot certs` wrote
    for it (the router's certificate also naming 127.0.0.1, which the tests dial)."""

    spec: RigFile
    folder: Path

    @property
    def host(self) -> HostSpec:
        return self.spec.host(HOST)

    @property
    def services(self) -> list[str]:
        return self.host.services

    def identity_files(self, name: str) -> tuple[Path, Path]:
        """(certificate, key) of an identity: a host's tools or `<service>@<host>`."""
        service, at, host = name.partition("@")
        if at:
            files = service_files(self.folder, service, host)
            return files.certificate, files.private_key
        host_only = host_files(self.folder, name)
        return host_only.certificate, host_only.private_key


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Rig:
    base = SHIPPED.host(HOST)
    peers_from = free_ports_in_a_row(len(base.services))
    hosts = [
        host.model_copy(update={"peer_ports_from": peers_from}) if host.name == HOST else host
        for host in SHIPPED.hosts
    ]
    spec = SHIPPED.model_copy(update={"hosts": hosts})
    folder = tmp_path_factory.mktemp("peer-tls")
    make_rig_credentials(spec, folder, {HOST: ["127.0.0.1"]})
    return Rig(spec, folder)


def _written(path: Path, fragment: security.Fragment) -> Path:
    path.write_text(json.dumps(fragment))
    return path


def _json(path: Path) -> security.Fragment:
    return json.loads(
        "".join(line for line in path.read_text().splitlines(True) if not line.startswith("//"))
    )


def _open(settings: ZenohSettings) -> zenoh.Session:
    return zenoh.open(session_config(settings))


@dataclass
class Mesh:
    """The router and the host's services as peers, started as `bellabot up` starts them: each
    with the config `bellabot certs` wrote for it and its peer flags; `ports` is where each
    peer listens."""

    router: str
    ports: dict[str, int]
    sessions: dict[str, zenoh.Session]
    router_session: zenoh.Session


@contextmanager
def mesh(rig: Rig, tmp_path: Path, relay: bool = True) -> Iterator[Mesh]:
    router = f"tls/127.0.0.1:{free_port()}"
    router_config = host_files(rig.folder, HOST).router_config
    ports = {service: rig.host.peer_port(service) or 0 for service in rig.services}
    with ExitStack() as stack:
        router_session = stack.enter_context(
            _open(
                ZenohSettings(Mode.ROUTER, connect=(), listen=(router,), config_file=router_config)
            )
        )
        sessions: dict[str, zenoh.Session] = {}
        for service in rig.services:
            config = service_files(rig.folder, service, HOST).zenoh_config
            if not relay:
                without = _json(config) | rig_access_control(rig.spec)
                config = _written(tmp_path / f"{service}-no-relay.json5", without)
            flags = peer_flags(rig.host, service)  # as `bellabot up` starts it
            dials = [flags[i + 1] for i, flag in enumerate(flags) if flag == "--connect"]
            listen = flags[flags.index("--listen") + 1]
            assert listen == peer_endpoint(ports[service])
            settings = ZenohSettings(
                Mode(flags[flags.index("--mode") + 1]),
                connect=(router, *dials),
                listen=(listen,),
                config_file=config,
            )
            sessions[service] = stack.enter_context(_open(settings))
        assert wait_until(lambda: _linked(sessions), timeout_s=10.0)
        yield Mesh(router, ports, sessions, router_session)


def _linked(sessions: dict[str, zenoh.Session]) -> bool:
    return all(len(list(s.info.peers_zid())) == len(sessions) - 1 for s in sessions.values())


def client_of(rig: Rig, name: str, endpoint: str, tmp_path: Path) -> zenoh.Session:
    """A client session with `name`'s certificate, dialling one endpoint: the router, or a
    peer's own listener directly."""
    certificate, key = rig.identity_files(name)
    config = security.service_config(rig.folder / CA_CERTIFICATE, certificate, key)
    path = _written(tmp_path / f"client-{free_port()}.json5", config)
    return _open(ZenohSettings(Mode.CLIENT, connect=(endpoint,), config_file=path))


class Heard:
    """Payloads a session's subscriber heard on each key."""

    def __init__(self, session: zenoh.Session, keys: Sequence[str]) -> None:
        self.payloads: dict[str, list[bytes]] = {key: [] for key in keys}
        self._subscribers = [
            session.declare_subscriber(
                key, lambda sample, key=key: self.payloads[key].append(sample.payload.to_bytes())
            )
            for key in keys
        ]

    def of(self, key: str) -> list[bytes]:
        return self.payloads[key]


def put_then_mark(sender: zenoh.Session, key: str, marker_key: str, heard: Heard) -> None:
    """Put TRY on key, then on marker_key (a key the sender may put) until the listener hears
    it: one link keeps the order of one priority, so by then TRY has arrived if let through."""
    sender.put(key, b"TRY", congestion_control=BLOCK)
    assert wait_until(
        lambda: (
            sender.put(marker_key, b"mark", congestion_control=BLOCK)
            or b"mark" in heard.of(marker_key)
        ),
        timeout_s=10.0,
    )


def test_peers_hear_each_other_over_their_direct_links_once_each(rig: Rig, tmp_path: Path) -> None:
    with mesh(rig, tmp_path) as peers:
        deap, orchestrator = peers.sessions["deap"], peers.sessions["orchestrator"]
        heard = Heard(deap, [KEYS.deap_cmd])
        assert wait_until(
            lambda: (
                orchestrator.put(KEYS.deap_cmd, b"first", congestion_control=BLOCK)
                or b"first" in heard.of(KEYS.deap_cmd)
            )
        )
        sent = [b"command %d" % number for number in range(50)]
        for payload in sent:
            orchestrator.put(KEYS.deap_cmd, payload, congestion_control=BLOCK)

        def numbered() -> list[bytes]:
            return [p for p in heard.of(KEYS.deap_cmd) if p.startswith(b"command")]

        assert wait_until(lambda: len(numbered()) >= len(sent))
        # the router does not deliver a second copy of what the direct link carried
        assert not wait_until(lambda: len(numbered()) > len(sent), timeout_s=0.5)
        assert numbered() == sent
        peers.router_session.close()
        orchestrator.put(KEYS.deap_cmd, b"without the router", congestion_control=BLOCK)
        assert wait_until(lambda: b"without the router" in heard.of(KEYS.deap_cmd))


def test_peers_listen_on_loopback_only_and_where_told(rig: Rig, tmp_path: Path) -> None:
    before = listening_ports()
    with mesh(rig, tmp_path) as peers:
        opened = listening_ports() - before
    router_port = int(peers.router.rpartition(":")[2])
    assert opened == {(LOOPBACK_HEX, port) for port in (router_port, *peers.ports.values())}


@pytest.mark.parametrize(
    ("who", "allowed"),
    [
        # the learner's identity, dialling the deap's listener, commands the board: dropped
        (identity("learner", HOST), False),
        # the host's tools' certificate there: dropped too
        (HOST, False),
        # the control: the orchestrator's identity, which commands the board
        (identity("orchestrator", HOST), True),
    ],
    ids=["learner", "host-tools", "orchestrator-control"],
)
def test_a_direct_link_carries_only_what_its_identity_may_send(
    rig: Rig, tmp_path: Path, who: str, allowed: bool
) -> None:
    with mesh(rig, tmp_path) as peers:
        marker = KEYS.estop if who == HOST else KEYS.health(who.partition("@")[0])
        heard = Heard(peers.sessions["deap"], [KEYS.deap_cmd, marker])
        with client_of(rig, who, peer_endpoint(peers.ports["deap"]), tmp_path) as sender:
            put_then_mark(sender, KEYS.deap_cmd, marker, heard)
        assert (b"TRY" in heard.of(KEYS.deap_cmd)) is allowed


def test_the_router_relays_other_hosts_services_to_the_peers(rig: Rig, tmp_path: Path) -> None:
    neck = identity("neck", "abb-pc")
    with mesh(rig, tmp_path) as peers:
        heard = Heard(peers.sessions["orchestrator"], [KEYS.neck_reply, KEYS.deap_cmd])
        with client_of(rig, neck, peers.router, tmp_path) as abb_pc:
            put_then_mark(abb_pc, KEYS.deap_cmd, KEYS.neck_reply, heard)
        # the neck's reply passed the router and the orchestrator's link to it; its deap
        # command was dropped by the router, as without peers
        assert b"mark" in heard.of(KEYS.neck_reply)
        assert b"TRY" not in heard.of(KEYS.deap_cmd)


def test_without_the_routers_relay_rights_the_peers_drop_what_it_relays(
    rig: Rig, tmp_path: Path
) -> None:
    """The control of the relay: the same put, the peers' access control without the router's
    identity, reaches the router and is never heard by the peer."""
    neck = identity("neck", "abb-pc")
    with mesh(rig, tmp_path, relay=False) as peers:
        heard = Heard(peers.sessions["orchestrator"], [KEYS.neck_reply])
        at_the_router = Heard(peers.router_session, [KEYS.neck_reply])
        with client_of(rig, neck, peers.router, tmp_path) as abb_pc:
            put_then_mark(abb_pc, KEYS.neck_reply, KEYS.neck_reply, at_the_router)
        assert not wait_until(lambda: bool(heard.of(KEYS.neck_reply)), timeout_s=1.0)


def _no_certificate(rig: Rig, endpoint: str, tmp_path: Path) -> zenoh.Session:
    tls = {"root_ca_certificate": str(rig.folder / CA_CERTIFICATE), "verify_name_on_connect": True}
    config = security.merged(
        security.no_scouting(), {"transport": {"link": {"protocols": ["tls"], "tls": tls}}}
    )
    path = _written(tmp_path / "no-certificate.json5", config)
    return _open(ZenohSettings(Mode.CLIENT, connect=(endpoint,), config_file=path))


def _client_only_certificate(rig: Rig, name: str, tmp_path: Path) -> tuple[Path, Path]:
    """A certificate of the rig's CA for `name` made as a client's only, as off a peer host."""
    key = serialization.load_pem_private_key((rig.folder / CA_KEY).read_bytes(), None)
    certificate = x509.load_pem_x509_certificate((rig.folder / CA_CERTIFICATE).read_bytes())
    authority = tls_certs.Credentials(key, certificate)  # type: ignore[arg-type]
    made = tls_certs.make_service_certificate(authority, rig.spec.rig, name)
    paths = tmp_path / "client-only.pem", tmp_path / "client-only.key"
    tls_certs.write_certificate(paths[0], made.certificate)
    tls_certs.write_private_key(paths[1], made.key)
    return paths


def test_a_peers_listener_takes_only_the_rigs_certificates_and_proves_its_name(
    rig: Rig, tmp_path: Path
) -> None:
    """A session with no certificate cannot link to a peer; a service certificate made
    without serving (a client's only) cannot pass for a peer at 127.0.0.1; the control: the
    same dialler links to a real peer."""
    learner = identity("learner", HOST)
    with mesh(rig, tmp_path) as peers:
        real = peer_endpoint(peers.ports["deap"])
        with pytest.raises(zenoh.ZError):
            _no_certificate(rig, real, tmp_path)
        certificate, key = _client_only_certificate(rig, identity("deap", HOST), tmp_path)
        fake = security.peer_service_config(
            rig.folder / CA_CERTIFICATE, certificate, key, rig_access_control(rig.spec)
        )
        impostor = peer_endpoint(free_port())
        fake_settings = ZenohSettings(
            Mode.PEER,
            connect=(peers.router,),
            listen=(impostor,),
            config_file=_written(tmp_path / "impostor.json5", fake),
        )
        with _open(fake_settings), pytest.raises(zenoh.ZError):
            client_of(rig, learner, impostor, tmp_path)
        with client_of(rig, learner, real, tmp_path) as dialler:
            assert list(dialler.info.peers_zid())
