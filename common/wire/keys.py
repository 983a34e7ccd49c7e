"""Every zenoh key expression of the rig, in one place: `bellabot/<rig>/<service>/<topic>`.

Services, tools and tests build keys only through these functions, so a rename happens here once.
`docs/keys.md` lists each key with its publisher, subscribers, payload, rate and congestion setting.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "bellabot"
_CHUNK = re.compile(r"^[A-Za-z0-9_-]+$")

SERVICES = ("whiskers", "deap", "neck", "camera", "map", "learner", "orchestrator")


def check_rig(rig: str) -> str:
    """A rig name is one key chunk: letters, digits, '-' and '_' (no '/', '*', '$')."""
    if not _CHUNK.match(rig):
        raise ValueError(f"rig name {rig!r} must match [A-Za-z0-9_-]+")
    return rig


def rig_prefix(rig: str) -> str:
    return f"{ROOT}/{check_rig(rig)}"


@dataclass(frozen=True)
class RigKeys:
    """The keys of one rig."""

    rig: str

    @property
    def prefix(self) -> str:
        return rig_prefix(self.rig)

    def everything(self) -> str:
        return f"{self.prefix}/**"

    # whiskers
    @property
    def whisker_stream(self) -> str:
        return f"{self.prefix}/whiskers/stream"

    @property
    def contact(self) -> str:
        return f"{self.prefix}/whiskers/contact"

    @property
    def whiskers_cmd(self) -> str:
        return f"{self.prefix}/whiskers/cmd"

    @property
    def whiskers_status(self) -> str:
        return f"{self.prefix}/whiskers/status"

    # deap
    @property
    def deap_cmd(self) -> str:
        return f"{self.prefix}/deap/cmd"

    @property
    def deap_state(self) -> str:
        return f"{self.prefix}/deap/state"

    @property
    def deap_ctl(self) -> str:
        """Queryable: operator control of the HV gate (`bellabot ctl deap arm`)."""
        return f"{self.prefix}/deap/ctl"

    # neck
    @property
    def neck_cmd(self) -> str:
        return f"{self.prefix}/neck/cmd"

    @property
    def neck_reply(self) -> str:
        return f"{self.prefix}/neck/reply"

    @property
    def neck_pose(self) -> str:
        return f"{self.prefix}/neck/pose"

    # camera
    @property
    def camera_cmd(self) -> str:
        return f"{self.prefix}/camera/cmd"

    @property
    def observation(self) -> str:
        return f"{self.prefix}/camera/observation"

    # map
    @property
    def estimate(self) -> str:
        return f"{self.prefix}/map/estimate"

    # learner
    @property
    def bias(self) -> str:
        return f"{self.prefix}/learner/bias"

    @property
    def learner_update(self) -> str:
        return f"{self.prefix}/learner/update"

    @property
    def learner_ctl(self) -> str:
        return f"{self.prefix}/learner/ctl"

    # orchestrator
    @property
    def orchestrator_state(self) -> str:
        return f"{self.prefix}/orchestrator/state"

    @property
    def trial(self) -> str:
        return f"{self.prefix}/orchestrator/trial"

    @property
    def orchestrator_ctl(self) -> str:
        return f"{self.prefix}/orchestrator/ctl"

    # access control: what a host that may not command must not send
    def command_keys(self) -> tuple[str, ...]:
        """Keys whose puts move hardware or change a service's behaviour."""
        return (self.neck_cmd, self.deap_cmd, self.whiskers_cmd, self.camera_cmd)

    def control_queryables(self) -> tuple[str, ...]:
        """Queryables whose queries steer a run (operator control)."""
        return (self.orchestrator_ctl, self.learner_ctl, self.deap_ctl)

    # who talks on which key: the router's access control grants a host exactly these
    def published_by(self, service: str) -> tuple[str, ...]:
        """Keys a service (or `sim`, or the router) puts on, its health included: a host may
        put only on the keys of the services it runs (checked against each service's code by
        tests/nodes/test_deploy.py)."""
        return (*self._talk(service)[0], self.health(service))

    def served_by(self, service: str) -> tuple[str, ...]:
        """Queryables a service declares (and replies on); nobody else may serve them."""
        return self._talk(service)[1]

    def _talk(self, service: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        talk = {
            "whiskers": ((self.whisker_stream, self.contact, self.whiskers_status), ()),
            "deap": ((self.deap_state,), (self.deap_ctl,)),
            "neck": ((self.neck_reply, self.neck_pose), ()),
            "camera": ((self.observation,), ()),
            "map": ((self.estimate,), ()),
            "learner": ((self.bias, self.learner_update), (self.learner_ctl,)),
            "orchestrator": (
                (
                    self.neck_cmd,
                    self.deap_cmd,
                    self.whiskers_cmd,
                    self.camera_cmd,
                    self.orchestrator_state,
                    self.trial,
                ),
                (self.orchestrator_ctl,),
            ),
            "sim": ((self.sim_contact_truth, self.sim_ball), (self.sim_fault,)),
            "router": ((), ()),
        }
        if service not in talk:
            raise ValueError(f"no service {service!r} (known: {', '.join(talk)})")
        return talk[service]

    # every service
    def health(self, service: str) -> str:
        return f"{self.prefix}/{service}/health"

    def all_health(self) -> str:
        return f"{self.prefix}/*/health"

    def alive(self, service: str, host: str) -> str:
        """Liveliness token of one running service instance."""
        return f"{self.prefix}/alive/{service}/{host}"

    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"

    # emulator only: no calibration code subscribes to these
    @property
    def sim_contact_truth(self) -> str:
        return f"{self.prefix}/sim/truth/contact"

    @property
    def sim_ball(self) -> str:
        return f"{self.prefix}/sim/truth/ball"

    def bench_floor(self, stage: int) -> str:
        """Benchmark only: stage N of the bare relay chain (`bellabot bench`)."""
        return f"{self.prefix}/bench/floor/{stage}"

    def bench_floor_all(self) -> str:
        return f"{self.prefix}/bench/floor/*"

    @property
    def sim_fault(self) -> str:
        """Queryable: fault injection into the emulated devices (tests, drills)."""
        return f"{self.prefix}/sim/fault"


def all_alive() -> str:
    """Liveliness tokens of every service of every rig."""
    return f"{ROOT}/*/alive/**"


def parse_alive(key: str) -> tuple[str, str, str] | None:
    """(rig, service, host) of a liveliness key, or None if it is not one."""
    parts = key.split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[2] == "alive":
        return parts[1], parts[3], parts[4]
    return None


def host_chunk(host: str) -> str:
    """A host name made safe as one key chunk."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", host) or "host"
