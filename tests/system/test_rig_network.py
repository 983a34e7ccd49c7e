"""The rig on a real network: four network namespaces stand in for the sensor-board PC, the ABB
PC, the analysis laptop and the rig's hardware (the emulator, reached over "cables" of its own).
Every zenoh link is TLS with mutual authentication (certificates from `bellabot certs`); each
service joins with its own identity (`<service>@<host>`, which `bellabot up` finds beside the
host's config) and the router's access control lets it send only what that service sends; a
host's own certificate (its tools) watches, steering a run only from the operator's PC (the
sensor PC); the laptop watches everything but its commands are dropped; the lab network between
the two rig PCs is cut for 5 s mid-run and the run still finishes."""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from netlab import NetLab, in_namespace, run_in
from support import RigTap, ok_trials, wait_until

from bellabot.common.offline.experiment import Evaluator, ExperimentConfig
from bellabot.common.runtime.security import identity
from bellabot.common.runtime.session import Mode, ZenohSettings, open_when_reachable
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners.base import read_state
from bellabot.common.science.morph import MorphType
from bellabot.common.wire.messages import Phase
from bellabot.common.wire.topics import SERVICES
from bellabot.services.learner.service import LearnerConfig, make_learner

# Enough contacts that the run is still going through the cut and the laptop's attempts after it.
CONTACTS = 30
# Offline, 30 contacts on morph 3 leave 0.54-0.56 of the initial map error (seeds 0-3); the
# distributed run agrees with offline within 0.10 (tests/system/test_calibration_runs.py), so 0.8 is
# the bar that says the network's faults lost no learning.
LEARNED = 0.8
CUT_S = 3.0
STALL_S = 2.0
# Each way, on the ABB PC's link to the router, for the whole run.
SLOW_LINK_S = 0.02
PORT = 7447
# Where the ABB PC dials the router: the proxy in front of it, on the sensor PC.
PROXY_PORT = 7448
# The sensor PC's services link directly (peers), each on 127.0.0.1 from this port up.
PEER_PORTS_FROM = 7450
SENSOR_PC_SERVICES = ["whiskers", "deap", "map", "learner", "orchestrator"]
# The promise: HV off within this long of the fault (the silence limit and the ramp).
HV_OFF_S = 1.0
SIM_PORTS = {"abb": 5000, "abb_logger": 5001, "sensor": 5100, "deap": 5101, "camera": 8554}
REPO = Path(__file__).resolve().parents[2]
CAMERA = str(REPO / "deploy" / "sim-camera.json")


def rig_file(lab_dir: Path, addresses: dict[str, str]) -> dict:
    """The rig file of the test network: each host connects over its own link to the router,
    the ABB PC through the proxy in front of it."""
    certs = lab_dir / "certs"

    def endpoint(host: str) -> str:
        port = PROXY_PORT if host == "abb-pc" else PORT
        return f"tls/{addresses[host + '->router']}:{port}"

    def host(name: str, services: list[str], **extra: object) -> dict:
        return {
            "name": name,
            "services": services,
            "connect": [endpoint(name)],
            "zenoh_config": str(certs / f"{name}.json5"),
            **extra,
        }

    world = addresses["world"]
    return {
        "rig": "lab",
        "router_endpoints": [endpoint("sensor-pc")],
        "hosts": [
            host(
                "sensor-pc",
                SENSOR_PC_SERVICES,
                router=True,
                router_listen=sorted(
                    {f"tls/{a}:{PORT}" for k, a in addresses.items() if k.endswith("->router")}
                ),
                router_zenoh_config=str(certs / "router" / "sensor-pc.json5"),
                operator=True,
                peer_ports_from=PEER_PORTS_FROM,
            ),
            host("abb-pc", ["neck", "camera"]),
            host("rig-world", ["sim"]),
            host("laptop", [], may_command=False),
        ],
        "services": {
            "sim": {
                "host": "0.0.0.0",
                **{f"{name}_port": port for name, port in SIM_PORTS.items()},
                "intrinsics": CAMERA,
            },
            "whiskers": {"url": f"socket://{world}:{SIM_PORTS['sensor']}"},
            "deap": {"url": f"socket://{world}:{SIM_PORTS['deap']}", "vmax_v": 4000.0},
            "neck": {
                "host": addresses["world-for-abb"],
                "port": SIM_PORTS["abb"],
                "logger_port": SIM_PORTS["abb_logger"],
            },
            "camera": {
                "source": f"http://{addresses['world-for-abb']}:{SIM_PORTS['camera']}/stream.mjpg",
                "intrinsics": CAMERA,
            },
            "map": {"morph": 3},
            "learner": {"state_file": str(lab_dir / "learner.json")},
            "orchestrator": {
                "ball": "auto",
                "run_file": str(lab_dir / "run.json"),
                "records_file": str(lab_dir / "records.jsonl"),
            },
        },
    }


def test_three_hosts_with_mutual_tls_access_control_and_a_link_cut(tmp_path: Path) -> None:
    lab = NetLab("r")
    hosts: dict[str, subprocess.Popen] = {}
    probes: list[subprocess.Popen[str]] = []  # ended in `finally` if still running
    stack = contextlib.ExitStack()
    try:
        world, sensor, abb, laptop = (
            lab.namespace(name) for name in ("world", "sensor", "abb", "laptop")
        )
        sensor_cable = lab.link(world, sensor)
        abb_cable = lab.link(world, abb)
        lan_abb = lab.link(sensor, abb)
        lan_laptop = lab.link(sensor, laptop)
        tap = lab.link(None, sensor)  # this test's own view of the rig, as a second laptop
        addresses = {
            "world": sensor_cable.a_address,
            "world-for-abb": abb_cable.a_address,
            "rig-world->router": sensor_cable.b_address,
            "sensor-pc->router": lan_abb.a_address,
            "abb-pc->router": lan_abb.a_address,
            "laptop->router": lan_laptop.a_address,
            "tap->router": tap.b_address,
        }
        rig = tmp_path / "rig.json"
        rig.write_text(json.dumps(rig_file(tmp_path, addresses), indent=2))
        router_ips = sorted({a for k, a in addresses.items() if k.endswith("->router")})
        made = subprocess.run(
            [
                sys.executable, "-m", "bellabot.services", "certs",
                "--rig-file", str(rig), "--out", str(tmp_path / "certs"),
                *(flag for ip in router_ips for flag in ("--address", f"sensor-pc={ip}")),
            ],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert made.returncode == 0, made.stderr

        def zenoh_flags(host: str) -> list[str]:
            return [
                "--rig", "lab",
                "--connect", f"tls/{addresses[host + '->router']}:{PORT}",
                "--zenoh-config", str(tmp_path / "certs" / f"{host}.json5"),
            ]  # fmt: skip

        proxy = subprocess.Popen(
            [
                "ip", "netns", "exec", sensor, sys.executable, str(REPO / "tests" / "tcp_proxy.py"),
                lan_abb.a_address, str(PROXY_PORT), lan_abb.a_address, str(PORT),
            ],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        probes.append(proxy)

        def to_proxy(command: str) -> None:
            assert proxy.stdin is not None and proxy.stdout is not None
            proxy.stdin.write(command + "\n")
            proxy.stdin.flush()
            assert proxy.stdout.readline() == "ok\n"

        assert proxy.stdout is not None and proxy.stdout.readline() == "ready\n"
        to_proxy(f"delay {SLOW_LINK_S}")

        for name, namespace in (("sensor-pc", sensor), ("rig-world", world), ("abb-pc", abb)):
            log = (tmp_path / f"{name}.log").open("w")
            hosts[name] = subprocess.Popen(
                in_namespace(
                    namespace, "up", "--rig-file", str(rig), "--host", name,
                    "--log-dir", str(tmp_path / name),
                ),
                stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip

        def probe_neck(namespace: str, name: str) -> subprocess.Popen[str]:
            """tests/laptop_probe.py with one identity's config, a host's (`host`) or a
            service's (`service@host`), over that host's link to the router."""
            host = name.rpartition("@")[2]
            process = subprocess.Popen(
                [
                    "ip", "netns", "exec", namespace,
                    sys.executable, str(REPO / "tests" / "laptop_probe.py"),
                    str(tmp_path / "certs" / f"{name}.json5"),
                    f"tls/{addresses[host + '->router']}:{PORT}",
                    "lab",
                ],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )  # fmt: skip
            probes.append(process)
            return process

        def probe_result(process: subprocess.Popen[str]) -> dict:
            out, err = process.communicate(timeout=120)
            assert process.returncode == 0, err
            return json.loads(out)

        listing = [""]

        def everyone_listed() -> bool:
            listing[0] = run_in(laptop, "list", *zenoh_flags("laptop")).stdout
            return all(f" {s} " in listing[0] for s in ("router", "sim", *SERVICES))

        assert wait_until(everyone_listed, 90.0, interval_s=0.5), listing[0]
        # The sensor PC's services are peers, each listening on its loopback port alone; the
        # router where the rig file says and the test's proxy are all that the LAN can reach.
        peers = {f"127.0.0.1:{PEER_PORTS_FROM + n}" for n in range(len(SENSOR_PC_SERVICES))}
        router_ips = {a for k, a in addresses.items() if k.endswith("->router")}
        expected = {f"{ip}:{PORT}" for ip in router_ips} | {f"{lan_abb.a_address}:{PROXY_PORT}"}
        assert wait_until(lambda: listening(sensor) >= peers, 30.0, interval_s=0.2)
        assert listening(sensor) == expected | peers
        started = run_in(
            sensor, "ctl", "start", "--contacts", str(CONTACTS), *zenoh_flags("sensor-pc")
        )
        assert started.returncode == 0, started.stderr

        records = tmp_path / "records.jsonl"
        watching = ZenohSettings(
            Mode.CLIENT,
            connect=(f"tls/{tap.b_address}:{PORT}",),
            config_file=tmp_path / "certs" / "laptop.json5",
        )
        session = stack.enter_context(open_when_reachable(watching, timeout_s=30.0))
        watched = stack.enter_context(RigTap(session, "lab"))
        # The ABB PC's link is slow from the start: the run goes on as on a fast one ...
        assert wait_until(lambda: ok_trials(records) >= 4, 180.0, interval_s=0.2)
        assert not [s for s in watched.phases_since(0.0) if s.phase is Phase.FAULT], "slow link"

        def faulted_and_resumed(
            fault: str, lasting_s: float, start: Callable[[], None], end: Callable[[], None]
        ) -> float:
            """The fault mid-explore for `lasting_s`: HV off within HV_OFF_S of it, the run
            paused in FAULT; then, the fault over, the operator resumes from the sensor PC
            (again, if the ABB PC was not heard yet) and the run goes on. When it began (wall
            clock)."""
            watched.exploring()
            start()
            began, began_wall = time.monotonic(), time.time()
            try:
                state = watched.wait_phase(Phase.FAULT, began, lasting_s + 2.0)
                assert "fell silent" in state.message, (fault, state.message)
                assert watched.hv_off_after(began) - began < HV_OFF_S, fault
                assert wait_until(lambda: time.monotonic() > began + lasting_s, lasting_s + 1.0)
            finally:
                end()
            paused_until = time.monotonic()
            on = [at for at, s in watched.deap_since(began + HV_OFF_S) if s.hv_enabled]
            assert not [at for at in on if at < paused_until], f"HV on while paused ({fault})"
            done = ok_trials(records)

            def resumed() -> bool:
                run_in(sensor, "ctl", "resume", *zenoh_flags("sensor-pc"))
                return wait_until(lambda: ok_trials(records) > done, 10.0, interval_s=0.2)

            assert wait_until(resumed, 120.0, interval_s=0.5), (
                tmp_path / "sensor-pc" / "orchestrator.log"
            ).read_text()[-3000:]
            return began_wall

        # ... it stalls for 2 s mid-trial, and the lab network between the rig PCs goes down for
        # 3 s mid-trial; through each the arm starts no move once the neck has missed its
        # commander for a second (the emulated controller logs every MoveL it begins).
        sim_log = tmp_path / "rig-world" / "sim.log"
        stalled = faulted_and_resumed(
            "stall", STALL_S, lambda: to_proxy(f"stall {STALL_S}"), lambda: None
        )
        assert not moves_begun(sim_log, stalled + HV_OFF_S, stalled + STALL_S)
        before_cut = ok_trials(records)
        cut = faulted_and_resumed(
            "partition",
            CUT_S,
            lambda: lab.set_link(lan_abb, up=False),
            lambda: lab.set_link(lan_abb, up=True),
        )
        assert not moves_begun(sim_log, cut + HV_OFF_S, cut + CUT_S)

        def resumed_while(running: Callable[[], bool], timeout_s: float = 150.0) -> None:
            """Until `running()` is false: a pause in FAULT that this machine's load causes
            meanwhile (a service starved past its silence bound) is resumed from the sensor PC,
            as the operator would, so the run goes on sending the neck its commands."""
            deadline = time.monotonic() + timeout_s
            while running() and time.monotonic() < deadline:
                phases = watched.phases_since(0.0)
                if phases and phases[-1].phase is Phase.FAULT:
                    run_in(sensor, "ctl", "resume", *zenoh_flags("sensor-pc"))
                wait_until(lambda: not running(), 1.0, interval_s=0.1)

        # ... and while the run goes on, identities that may not command try the neck (all at
        # once, while the orchestrator still sends it commands): the laptop's, the ABB PC's own
        # (its tools; the neck runs there, not the orchestrator) and the sensor PC's own (any
        # process there that reads only the host's key).
        trying = {
            name: probe_neck(namespace, name)
            for namespace, name in ((laptop, "laptop"), (abb, "abb-pc"), (sensor, "sensor-pc"))
        }
        # The laptop watches everything ...
        echoed = run_in(laptop, "echo", "whiskers/stream", "--count", "3", *zenoh_flags("laptop"))
        assert echoed.returncode == 0 and len(echoed.stdout.splitlines()) == 3, echoed.stderr
        # ... but its control queries get no answer, nor do the ABB PC's; the sensor PC's do.
        for command in (["ctl", "stop"], ["ctl", "status"], ["ctl", "learner", "do", "reset"]):
            refused = run_in(laptop, *command, *zenoh_flags("laptop"))
            assert refused.returncode != 0 and "no answer" in refused.stderr, refused
        refused = run_in(abb, "ctl", "status", *zenoh_flags("abb-pc"))
        assert refused.returncode != 0 and "no answer" in refused.stderr, refused
        assert run_in(sensor, "ctl", "status", *zenoh_flags("sensor-pc")).returncode == 0
        # The router dropped their neck commands (had one reached the neck, it would have been
        # refused as a second commander's and counted, and every probe would see the count).
        # Then the orchestrator's identity, alone: its command reaches the neck, which refuses
        # a second commander (the probe holds no run) and counts it.
        probing = time.monotonic()
        resumed_while(lambda: any(p.poll() is None for p in trying.values()))
        probed = {name: probe_result(process) for name, process in trying.items()}
        orchestrator = identity("orchestrator", "sensor-pc")
        probed[orchestrator] = probe_result(probe_neck(sensor, orchestrator))
        while_probing = [(s.phase.value, s.message) for s in watched.phases_since(probing)]
        assert {name: result["reached"] for name, result in probed.items()} == {
            "laptop": False,
            "abb-pc": False,
            "sensor-pc": False,
            orchestrator: True,
        }, probed
        assert all(
            probed[name]["other_replies"] >= 3 for name in ("laptop", "abb-pc", "sensor-pc")
        ), (probed, while_probing)

        resumed_while(lambda: ok_trials(records) < CONTACTS, 300.0)
        assert ok_trials(records) >= CONTACTS, (
            tmp_path / "sensor-pc" / "orchestrator.log"
        ).read_text()[-3000:]
        status = run_in(sensor, "ctl", "status", *zenoh_flags("sensor-pc"))
        assert status.returncode == 0 and "done" in status.stdout, status
        kept = {json.loads(line)["trial"] for line in records.read_text().splitlines()}
        assert kept == {t.trial for t in watched.trials}, "a published record was not kept"
    finally:
        stack.close()
        for process in probes:
            if process.poll() is None:
                process.kill()
                process.communicate()
        for process in hosts.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for process in hosts.values():
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
        lab.close()
    assert before_cut < CONTACTS
    initial, final = map_rms_before_and_after(tmp_path / "learner.json")
    assert final < LEARNED * initial, (initial, final)


def listening(namespace: str) -> set[str]:
    """address:port of every TCP socket listening in the namespace."""
    shown = subprocess.run(
        ["ip", "netns", "exec", namespace, "ss", "-ltnH"],
        capture_output=True, text=True, timeout=10, check=True,
    )  # fmt: skip
    return {line.split()[3] for line in shown.stdout.splitlines() if line.strip()}


def moves_begun(sim_log: Path, start: float, end: float) -> list[str]:
    """The emulated controller's MoveLs begun between two wall-clock times (its log says each:
    every step of an explore is one)."""
    begun = []
    for line in sim_log.read_text().splitlines():
        if "linear move to" in line:
            at = dt.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
            if start <= at <= end:
                begun.append(line)
    return begun


def map_rms_before_and_after(state_file: Path) -> tuple[float, float]:
    """The map's RMS error against the true geometry with no learning and with the learner's
    checkpointed weights (the demo's evaluation, done on the state file the run left)."""
    truth = WhiskerArray.from_spec(load_array_spec())
    belief = Belief.of(truth.spec, MorphType.EXPAND_ROTATE)
    learner = make_learner(LearnerConfig(), belief)
    evaluator = Evaluator.build(truth, belief.assumed(), learner, ExperimentConfig().world)
    initial = evaluator.rms(evaluator.whisker_errors(evaluator.estimates(learner)))["all"]
    learner.load_state(read_state(state_file))
    final = evaluator.rms(evaluator.whisker_errors(evaluator.estimates(learner)))["all"]
    return initial, final
