"""`bellabot sim`: the emulated rig behind the real wire protocols.

Serves the sensor board and the DEAP board (pty and raw TCP, as ser2net would), the ABB RAPID
socket server, and an MJPEG camera stream; steps the world at 500 Hz from the emulated arm's pose
and the DEAP board's output voltages; places the ball each time the orchestrator closes a trial,
per the protocol of its run (its own `protocol` until a run announces one); publishes ground
truth on sim-only zenoh keys.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from ipaddress import IPv4Address
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, IPvAnyAddress, model_validator

from bellabot.common.devices.abb.arm import ArmConfig, EmulatedArm
from bellabot.common.devices.abb.emulator import AbbLoggerServer, AbbServer
from bellabot.common.devices.abb.logger_versions import LoggerSchedule, LoggerVersion
from bellabot.common.devices.camera.emulator import MjpegServer
from bellabot.common.devices.camera.intrinsics import WIDE_CAMERA, load_intrinsics
from bellabot.common.devices.camera.render import BallScene, NoiseBank, make_background
from bellabot.common.devices.deap_board.emulator import DeapBoardEmulator
from bellabot.common.devices.sensor_board.emulator import SensorBoardEmulator
from bellabot.common.devices.sensor_board.wiring import load_wiring
from bellabot.common.devices.threads import device_thread
from bellabot.common.devices.transport import ByteLinkServer
from bellabot.common.heads.drawn import HeadKind, head_truth
from bellabot.common.heads.sensing import CAMERA_MISS_STREAM
from bellabot.common.offline.experiment import (
    ExperimentConfig,
    Placement,
    PlannedPhases,
    TrainingProtocol,
    WorldParams,
    run_phases,
)
from bellabot.common.runtime.service import Outlet, ServiceRuntime
from bellabot.common.science.actuator import BOARD_MAX_V
from bellabot.common.science.geometry import DEFAULT_ARRAY_FILE, WhiskerArray
from bellabot.common.science.transforms import quat_to_matrix
from bellabot.common.wire import topics
from bellabot.common.wire.messages import (
    TRUE_SHAFT_POINTS,
    BallPlacedMsg,
    BallReadyMsg,
    ContactTruthMsg,
    CtlReplyMsg,
    PlacementMsg,
    SimDevice,
    SimFaultMsg,
    SimFlickMsg,
    StateMsg,
    TrialMsg,
    TrueHeadMsg,
    whisker_id,
    whisker_index,
)
from bellabot.services.sim.placement import BallPlacer, PlacementRule
from bellabot.services.sim.rig_world import (
    ContactTruth,
    RigWorld,
    RigWorldParams,
    sensed_params,
)

logger = logging.getLogger("bellabot.sim")

# The true head (sim/truth/head) is sent this often: a `view` or `record` that joins late has it
# within this time.
TRUE_HEAD_PERIOD_S = 2.0

# A flick by hand, in Hall counts at the nominal gain: well above the rest noise (25 counts).
FLICK_COUNTS = 1500.0


class RunPlan(BaseModel):
    """A run planned ahead: the settings of the offline experiment it mirrors that the sim does
    not already have (its seed, protocol, taps and world are the sim's)."""

    model_config = ConfigDict(extra="forbid")

    contacts: int = Field(ge=1, le=1_000_000)
    eval_contacts: int = Field(default=0, ge=0, le=100_000)

    @model_validator(mode="before")
    @classmethod
    def _no_morph(cls, data: object) -> object:
        """An older plan named the map's morph, which the plan's draws once had to follow: they
        have a stream of their own now (`training_stream`), so it is left out."""
        if isinstance(data, dict):
            return {k: v for k, v in data.items() if k not in ("morph", "morph_params")}
        return data

    def phases(self, sim: SimConfig, nominal: WhiskerArray) -> PlannedPhases:
        experiment = ExperimentConfig(
            protocol=sim.protocol,
            contacts=self.contacts,
            seed=sim.seed,
            taps=sim.taps,
            eval_contacts=self.eval_contacts,
            world=WorldParams(**sim.world.placing().model_dump()),
        )
        return run_phases(experiment, nominal)


# The LOGGER.mod the emulated controller plays with no version named: open_abb's current one
# (joints only, 100 Hz at its shipped 0.01 s), what a lab installing open_abb today runs.
DEFAULT_LOGGER = LoggerVersion.JOINTS


class SimConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # The head the emulator stands for, its truth: its own, never the map's (which may assume
    # another on purpose) nor anything a service sends.
    array: Path = DEFAULT_ARRAY_FILE
    seed: int = 0
    protocol: TrainingProtocol = TrainingProtocol.RANDOM
    taps: int = Field(default=15, ge=1)

    # Address the emulated devices listen on: 127.0.0.1 keeps them on this machine. A network
    # namespace of a test's own may serve them on 0.0.0.0, standing in for the rig's cables.
    host: IPvAnyAddress = IPv4Address("127.0.0.1")
    # TCP ports; 0 lets the OS choose (the chosen ports are printed).
    abb_port: int = Field(default=5000, ge=0, le=65535)
    abb_logger_port: int = Field(default=5001, ge=0, le=65535)
    # The LOGGER.mod version the emulated controller plays (split, paired, joints: see
    # common/devices/abb/logger_versions.py), at its shipped loggerWaitTime unless
    # abb_logger_wait_s is given. None: open_abb's current one (joints, 100 Hz).
    abb_logger: LoggerVersion | None = None
    abb_logger_wait_s: float | None = Field(default=None, gt=0, le=1)
    sensor_port: int = Field(default=5100, ge=0, le=65535)
    deap_port: int = Field(default=5101, ge=0, le=65535)
    camera_port: int = Field(default=8554, ge=0, le=65535)
    # Also serve both boards on ptys (paths printed), like a USB CDC device node.
    pty: bool = True
    step_hz: float = Field(default=500.0, gt=0, le=5000)
    # The sensor board's frames reach the host this many at a time (each stamped with its own
    # sample time), as a USB serial bridge's latency timer delivers them: the world steps them
    # together, after the last one's time. 1: each frame on its own, as it is sampled.
    frames_per_write: int = Field(default=2, ge=1, le=8)
    # Rendered frames per second; the camera service only needs the first frame after an orient.
    camera_fps: float = Field(default=15.0, gt=0, le=120)
    # The emulated camera's intrinsics file; a wide-angle VGA camera (see WIDE_CAMERA) if omitted.
    intrinsics: Path | None = None
    world: RigWorldParams = RigWorldParams()
    # The offline run this one mirrors (the demo sets it): the balls are placed as
    # `bellabot experiment` with these settings places them, so the two compare contact for
    # contact; None: the seed's own sequence.
    plan: RunPlan | None = None
    # The real head: the array file's own, or one drawn about it from `seed` (common/heads); the
    # draw is the emulator's alone: no other service is given it.
    head: HeadKind = HeadKind.DEFAULT
    # A crossed head: the whisker on each sensor-board channel and its Hall sign, in the format
    # `bellabot doctor --wiring` writes (None: wired as designed). The board's side only: the
    # DEAP board's channels still drive the whiskers of their own index.
    wiring_file: Path | None = None
    # Home with the wrist half bent (J5 = 60°): the head looks down with room to turn 50° any way.
    arm: ArmConfig = ArmConfig(home_joints_deg=(0.0, 0.0, 30.0, 0.0, 60.0, 0.0))


def logger_schedule(config: SimConfig) -> LoggerSchedule:
    """The emulated LOGGER.mod's loop: the version's shipped wait unless one is given."""
    version = config.abb_logger or DEFAULT_LOGGER
    if config.abb_logger_wait_s is not None:
        return LoggerSchedule(version, config.abb_logger_wait_s)
    return LoggerSchedule.shipped(version)


@dataclass(frozen=True)
class Endpoints:
    abb: str
    abb_logger: str
    sensor_tcp: str
    sensor_pty: str | None
    deap_tcp: str
    deap_pty: str | None
    camera: str

    def lines(self) -> list[str]:
        rows = [
            f"abb       tcp://{self.abb}",
            f"logger    tcp://{self.abb_logger}",
            f"sensor    {self.sensor_tcp}"
            + (f"  pty {self.sensor_pty}" if self.sensor_pty else ""),
            f"deap      {self.deap_tcp}" + (f"  pty {self.deap_pty}" if self.deap_pty else ""),
            f"camera    {self.camera}",
        ]
        return rows


class RigSim:
    """Owns every emulated device and the world thread; start() serves, close() stops all."""

    def __init__(
        self,
        config: SimConfig,
        nominal: WhiskerArray,
    ) -> None:
        """`nominal` is the array file's head; the real one is `config.head`'s about it."""
        self.config = config
        spec, draw = head_truth(config.head, nominal.spec, config.seed)
        truth = self.truth = WhiskerArray.from_spec(spec)
        self.intrinsics = load_intrinsics(config.intrinsics) if config.intrinsics else WIDE_CAMERA
        tapers = draw.taper_scales() if draw else None
        if draw is not None:
            config = self.config = config.model_copy(
                update={"world": sensed_params(config.world, draw.sensing)}
            )
        self.world = RigWorld(truth, config.world, seed=config.seed, tapers=tapers)
        self.arm = EmulatedArm(config.arm)
        host = str(config.host)
        self.abb = AbbServer(self.arm, host=host, port=config.abb_port)
        schedule = logger_schedule(config)
        logger.info(
            "emulated LOGGER.mod: %s, loggerWaitTime %.3f s", schedule.version, schedule.wait_s
        )
        self.abb_logger = AbbLoggerServer(
            self.arm,
            host=host,
            port=config.abb_logger_port,
            main_server=self.abb,
            schedule=schedule,
        )
        self.deap_link = ByteLinkServer(
            pty=config.pty, tcp=True, tcp_port=config.deap_port, tcp_host=host, name="link-deap"
        )
        self.deap = DeapBoardEmulator(truth.count, self.deap_link, vmax_hw_v=BOARD_MAX_V)
        self.sensor_link = ByteLinkServer(
            pty=config.pty,
            tcp=True,
            tcp_port=config.sensor_port,
            tcp_host=host,
            name="link-sensor",
        )
        # ConfigError (one line) for a wiring file that is not this head's.
        self.wiring = load_wiring(config.wiring_file, truth.count) if config.wiring_file else None
        # Paced by the world thread: each step's sample is offered as the step makes it.
        self.sensor = SensorBoardEmulator(
            truth.count,
            None,
            rate_hz=config.step_hz,
            link=self.sensor_link,
            frames_per_write=config.frames_per_write,
        )
        self._lock = threading.Lock()
        self._placer = BallPlacer(
            PlacementRule.of(config.protocol, config.taps),
            truth,
            config.world.placing(),
            config.seed + 1,
            config.plan.phases(config, nominal) if config.plan else None,
        )
        background = make_background(self.intrinsics, config.seed)
        self._render_rng = np.random.default_rng(config.seed + 2)
        camera = config.world.camera
        self._scene = BallScene(
            self.intrinsics,
            config.world.ball_radius_mm,
            background,
            NoiseBank(background.shape, camera.noise_grey, self._render_rng),
            blur_sigma_px=camera.blur_sigma_px,
            miss_rate=camera.miss_rate,
            misses=np.random.default_rng([CAMERA_MISS_STREAM, config.seed]),
        )
        self._camera: MjpegServer | None = None
        self._stop = threading.Event()
        self._thread = device_thread(self._run, "sim-world")
        self._head_orientation = b""
        self._head_rotation = np.eye(3)
        self._cycle_ended = False
        # An active run's trial that asked for its ball (its state), for the world thread; the
        # run's ball to stand again once a press of the radial routine ended (a failed trial's
        # ball is the placer's to stand again).
        self._asked: StateMsg | None = None
        self._stand_again = False
        self.contacts = 0
        self.truth_out: Outlet | None = None
        self.head_out: Outlet | None = None
        self._true_head: TrueHeadMsg | None = None
        self.ball_out: Outlet | None = None
        self.ready_out: Outlet | None = None

    def attach(self, runtime: ServiceRuntime) -> None:
        """Publish ground truth from now on (the devices serve before the network is up), and
        place the ball for the next cycle whenever the orchestrator closes a trial (its record
        comes after the reset), as the person at a real rig does, per the protocol of the run
        the orchestrator announces on its state."""
        self.ball_out = runtime.publisher(topics.SIM_BALL)
        self.ready_out = runtime.publisher(topics.SIM_BALL_READY)
        self.truth_out = runtime.publisher(topics.SIM_CONTACT_TRUTH)
        self.head_out = runtime.publisher(topics.SIM_HEAD_TRUTH)
        runtime.subscribe(topics.TRIAL, self.on_trial)
        runtime.subscribe(topics.ORCHESTRATOR_STATE, self.on_state)
        runtime.queryable(topics.SIM_FAULT, self.on_fault)
        runtime.queryable(topics.SIM_FLICK, self.on_flick)

    def on_flick(self, flick: SimFlickMsg) -> CtlReplyMsg:
        """Flick a whisker by hand, as the operator would when the wiring check asks."""
        if flick.whisker > self.truth.count:
            return CtlReplyMsg(ok=False, message=f"the head has {self.truth.count} whiskers")
        with self._lock:
            self.world.flick(whisker_index(flick.whisker), flick.push_s, FLICK_COUNTS)
        logger.info("whisker %d flicked for %.2f s", flick.whisker, flick.push_s)
        return CtlReplyMsg(ok=True, message=f"whisker {flick.whisker} flicked")

    def on_fault(self, fault: SimFaultMsg) -> CtlReplyMsg:
        """Unplug a board's link (pty and TCP ends alike); it comes back by itself."""
        link = self.sensor_link if fault.device is SimDevice.SENSOR_BOARD else self.deap_link
        try:
            link.unplug(fault.unplug_s)
        except TimeoutError as exc:
            return CtlReplyMsg(ok=False, message=str(exc))
        logger.warning("fault injected: %s unplugged for %.1f s", fault.device, fault.unplug_s)
        return CtlReplyMsg(ok=True, message=f"{fault.device} unplugged for {fault.unplug_s} s")

    def on_trial(self, record: TrialMsg) -> None:
        with self._lock:
            if record.run_phase == "radial-calibration":
                self._stand_again = True
            else:
                self._placer.trial_ended(record)
                self._cycle_ended = self._placer.at_trial_end()

    def on_state(self, state: StateMsg) -> None:
        with self._lock:
            self._placer.follow(state)
            if self._placer.asks(state):
                self._asked = state

    def start(self) -> Endpoints:
        self.abb.start()
        self.abb_logger.start()
        self.deap.start()
        self.sensor.start()
        self._camera = MjpegServer(
            self._render,
            host=str(self.config.host),
            port=self.config.camera_port,
            fps=self.config.camera_fps,
        )
        self._update_head(time.monotonic())
        self._place_next_ball()
        self._thread.start()
        return self.endpoints()

    def endpoints(self) -> Endpoints:
        assert self._camera is not None
        host = self.config.host
        return Endpoints(
            abb=f"{host}:{self.abb.port}",
            abb_logger=f"{host}:{self.abb_logger.port}",
            sensor_tcp=f"socket://{host}:{self.sensor_link.tcp_port}",
            sensor_pty=self.sensor_link.pty_path,
            deap_tcp=f"socket://{host}:{self.deap_link.tcp_port}",
            deap_pty=self.deap_link.pty_path,
            camera=self._camera.url,
        )

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        if self._camera is not None:
            self._camera.close()
        self.sensor.stop()
        self.deap.stop()
        self.abb_logger.stop()
        self.abb.stop()

    def _render(self) -> np.ndarray:
        """The camera's frame source: a new frame only when the ball moved in view."""
        with self._lock:
            ball = self.world.ball_in_camera()
        return self._scene.frame(ball, self._render_rng)

    def _update_head(self, at: float) -> None:
        """The head where the arm is at `at`; its rotation made again only when the arm's
        orientation changed (still, or advancing on the ball, for most of a trial)."""
        position, quat, _ = self.arm.pose_at(at)
        orientation = quat.tobytes()
        if orientation != self._head_orientation:
            self._head_orientation = orientation
            self._head_rotation = quat_to_matrix(quat)
        self.world.set_head_pose(self._head_rotation, position)

    def _place_next_ball(self) -> None:
        self._stand(self._placer.next(), None)

    def _place_asked_ball(self, state: StateMsg) -> None:
        """An active run's trial asked for its ball: stand it, and say so for that trial (the
        orchestrator waits for it, as for the operator's `ctl ball-placed`: `sim/ball_ready`,
        which says when, for which trial and touch, and whether no spot on the shaft suited,
        never where)."""
        spot = self._placer.asked(state, self.world.first_met)
        self._stand(spot, state.trial, state.placement, self._placer.unreachable)

    def _stand(
        self,
        placement: Placement,
        trial: int | None,
        asked: PlacementMsg | None = None,
        unreachable: bool = False,
    ) -> None:
        if placement.moved or self.world.ball_world is None:
            ball = self.world.place_ball(placement)
            logger.info(
                "ball placed for whisker %d at %s mm", whisker_id(placement.whisker), ball.round(1)
            )
        else:
            ball = self.world.ball_world.copy()
        now_ns = time.time_ns()
        if self.ball_out is not None:
            self.ball_out.put(
                BallPlacedMsg(
                    t_ns=now_ns,
                    whisker=whisker_id(placement.whisker),
                    ball_world_mm=ball.tolist(),
                    trial=trial,
                )
            )
        if self.ready_out is not None:
            self.ready_out.put(
                BallReadyMsg(t_ns=now_ns, trial=trial, placement=asked, unreachable=unreachable)
            )

    def _publish_truth(self, onset: ContactTruth) -> None:
        self.contacts += 1
        logger.info(
            "true contact %d: whisker %d at %.1f°, %.0f mm from its tip",
            self.contacts,
            whisker_id(onset.whisker),
            onset.whisk_angle_deg,
            float(np.linalg.norm(onset.contact_head_mm - onset.true_tip_head_mm)),
        )
        if self.truth_out is None:
            return
        message = ContactTruthMsg(
            t_ns=time.time_ns(),
            whisker=whisker_id(onset.whisker),
            whisk_angle_deg=onset.whisk_angle_deg,
            contact_head_mm=onset.contact_head_mm.tolist(),
            contact_world_mm=onset.contact_world_mm.tolist(),
            true_tip_head_mm=onset.true_tip_head_mm.tolist(),
        )
        self.truth_out.put(message)

    def true_head(self) -> TrueHeadMsg:
        """The head as built, each shaft at rest (its bend or drawn shape included), stamped now.
        The shafts never change during a run: they are built and validated once (it took 3 ms,
        on the world thread, every time it was sent)."""
        if self._true_head is None:
            shafts = [
                self.truth.shaft_polyline(index, 0.0, TRUE_SHAFT_POINTS).round(3).tolist()
                for index in range(self.truth.count)
            ]
            self._true_head = TrueHeadMsg(t_ns=time.time_ns(), shafts_mm=shafts)
        return self._true_head.model_copy(update={"t_ns": time.time_ns()})

    def step(self, period_s: float, at: float | None = None) -> list[ContactTruth]:
        """One world step (the world thread's), ending at `at` on the arm's clock (default: now):
        the head where the arm was then, the whiskers as the board drives them, and the balls the
        trials' ends and asks call for; the contacts whose onset it saw. A world that runs behind
        and catches up steps the head along its path, so the whisker met first is the one the
        path meets first, however late the steps run. The step's sample goes to the sensor board
        as its frame due at `at`: each sample sent once, in order, as a real board samples
        (written with the next ones when `frames_per_write` is more than 1)."""
        at = time.monotonic() if at is None else at
        with self._lock:
            self._update_head(at)
            sample, onsets = self.world.step(period_s, *self.deap.output())
            # A trial's end comes before the next trial's ask: a ball asked for in the same
            # step is stood last.
            if self._cycle_ended:
                self._cycle_ended = False
                self._place_next_ball()
            if self._stand_again:
                self._stand_again = False
                spot = self._placer.drawn_again()
                if spot is not None:
                    self._stand(spot, None)
            if self._asked is not None:
                self._place_asked_ball(self._asked)
                self._asked = None
        hall, angle = sample.hall_counts, sample.angle_deg
        if self.wiring is not None:
            hall, angle = self.wiring.to_board(hall, angle)
        self.sensor.offer(hall, angle, at)
        return onsets

    def _run(self) -> None:
        """Steps of the world on their deadlines, `frames_per_write` of them each time the last
        one's deadline has passed (the arm's pose at each step's own time)."""
        period = 1.0 / self.config.step_hz
        together = self.config.frames_per_write
        deadline = time.monotonic()
        head_due = deadline
        while not self._stop.is_set():
            delay = deadline + together * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # a plain sleep costs less than an Event's; the loop checks stop
            elif delay < -0.1:
                deadline = time.monotonic() - together * period
            for _ in range(together):
                deadline += period
                for onset in self.step(period, deadline):
                    self._publish_truth(onset)
            if self.head_out is not None and deadline >= head_due:
                head_due = deadline + TRUE_HEAD_PERIOD_S
                self.head_out.put(self.true_head())
