"""The whiskers service: sensor-board stream → zenoh, and contact detection.

Two threads, each the one owner of its state, and no lock between them:

- The driver's reader thread decodes the 500 Hz frames and, in the same callback, publishes the
  stream and runs detection (a few vector operations), so a contact leaves within one frame of
  the N-th sample above threshold, from that thread: no hop on the hot path (and ahead of that
  frame's own copy on the stream, whose put would otherwise come first). It owns the
  detection (`ContactWatch`: the baseline being collected, the thresholds, armed or not, the
  onset history).
- The service's loop owns the link (connecting until the board answers; once connected,
  reconnects are the driver's), the stream's staleness and the status it publishes.

Commands (baseline, arm, disarm, a radial calibration press) arrive on the loop, which hands
them to the reader through a small bounded deque that the reader drains before each frame (only
the loop appends, only the reader pops; both are atomic, so there is no lock, and an empty check
costs the 500 Hz path nothing): a command takes effect at the next frame (2 ms), never in the
middle of one. Once it has (or a baseline is complete, or a contact disarms), the reader posts
an immutable snapshot of the detection state to the loop, which answers with a status and
restates it once a second. The other way round (detection on the loop) would put every frame
through a thread hand-off before its contact could be called; a lock shared by both (as before)
made the 500 Hz path wait on whatever the loop held. While no frames arrive commands wait, as
there is nothing to detect on; a flood beyond the deque's bound is dropped.
"""

from __future__ import annotations

import json
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, model_validator

from bellabot.common.bounded import Recent
from bellabot.common.config import ConfigError
from bellabot.common.devices.config import old_fields_validator, with_board
from bellabot.common.devices.sensor_board import device as sensor_board
from bellabot.common.devices.sensor_board.clock import SampleClock
from bellabot.common.devices.sensor_board.codec import (
    FRAME_RATE_HZ,
    HALL_FULL_SCALE_COUNTS,
    SensorFrame,
)
from bellabot.common.devices.sensor_board.config import (
    EmulatedSensorBoard,
    SensorBoardConfig,
)
from bellabot.common.devices.sensor_board.driver import (
    BoardFactory,
    SensorBoardError,
    SensorLinkError,
)
from bellabot.common.devices.sensor_board.wiring import Wiring, load_wiring
from bellabot.common.head import (
    SHAFT_LENGTHS,
    WHISKER_COUNT,
    HeadConfig,
    Restated,
    refused_field,
)
from bellabot.common.persist import set_aside, write_json_atomic
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.contact import (
    ContactDetector,
    DetectorParams,
    RestingLevel,
    magnitude,
)
from bellabot.common.science.radial import (
    NominalWhisker,
    RadialEstimate,
    RadialEstimator,
    slope_from_frames,
)
from bellabot.common.wire import topics
from bellabot.common.wire.codec import encode, encode_fields
from bellabot.common.wire.messages import (
    ContactMsg,
    WhiskerFrameMsg,
    WhiskersCmdMsg,
    WhiskersCommand,
    WhiskersStatusMsg,
    whisker_id,
)

ONSET_HISTORY = 512
# Contacts whose slope a radial calibration press may still name (the routine names the last).
CALIBRATION_CONTACTS = 64
# Commands waiting for the next frame; more (a flood while no frames arrive) are dropped.
MAX_WAITING_COMMANDS = 16
# WhiskerFrameMsg.angle_deg's bound; the wire format carries up to ±327.67°.
STREAM_ANGLE_LIMIT_DEG = 180.0


def stream_payload(frame: SensorFrame, t_ns: int) -> bytes:
    """The frame as an encoded WhiskerFrameMsg, without building a message per frame.

    A decoded frame already satisfies the message's bounds (int16 counts, u32 seq, u64 device
    time; t_ns is the host's wall clock) except for two things the wire allows: zero whiskers and
    angles beyond ±180°. Such a frame goes through the validating constructor, which refuses it
    exactly as before. The bytes are the same either way.
    """
    hall = frame.hall.tolist()
    angle_deg = frame.angle_deg.tolist()
    fields = {
        "seq": frame.seq,
        "t_device_us": frame.t_device_us,
        "t_ns": t_ns,
        "hall": hall,
        "angle_deg": angle_deg,
    }
    limit = STREAM_ANGLE_LIMIT_DEG
    if hall and -limit <= min(angle_deg) and max(angle_deg) <= limit:
        return encode_fields(WhiskerFrameMsg, fields)
    return encode(WhiskerFrameMsg(**fields))


class RadialSensing(BaseModel):
    """Where along the shaft a contact is, from the slope of its Hall signal between onset and
    detection (common/science/radial.py; docs/whisker.md)."""

    model_config = ConfigDict(extra="forbid")

    # The whisker and follicle as designed: the estimate's constants until calibrated.
    nominal: NominalWhisker = NominalWhisker()
    # The constants the calibration routine (`bellabot ctl calibrate-radial`) fitted, kept here
    # after every press and reloaded at start (None: memory only). A file that cannot be used
    # is renamed <name>.corrupt-<time> beside it, and the nominal constants are used.
    constants_file: Path | None = None


class WhiskersConfig(HeadConfig):
    """The head's whisker count and shaft lengths are its array file's (`array`)."""

    model_config = ConfigDict(extra="forbid")
    RESTATED: ClassVar[dict[tuple[str, ...], Restated]] = {
        ("whiskers",): WHISKER_COUNT,
        ("radial", "length_mm"): SHAFT_LENGTHS,
    }

    rig: str = "sim"
    # The sensor board, by type: serial (port, baudrate), socket (host, port), emulated (the
    # port `bellabot sim` serves it on) or fake (frames at rest, no emulator). Older configs'
    # url and baudrate still load, read into it.
    board: SensorBoardConfig = EmulatedSensorBoard()
    # Publish every n-th frame on the stream key (1 = all 500 Hz); detection always sees all.
    stream_every: int = Field(default=1, ge=1, le=500)
    # The stream counts as down (and the orchestrator pauses) after this long without a frame.
    stale_after_s: float = Field(default=0.3, gt=0, le=10)
    detector: DetectorParams = DetectorParams()
    radial: RadialSensing = RadialSensing()
    # Which whisker sits on each board channel and its Hall sign, as `bellabot doctor --wiring`
    # writes it (docs/bring-up.md); everything downstream sees whisker ids. None: channel i
    # carries whisker i, as designed. The DEAP board's channels are not remapped by it.
    wiring_file: Path | None = None

    _old_board_fields = old_fields_validator(with_board, "whiskers")
    _wiring: Wiring | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _wiring_of_this_head(self) -> WhiskersConfig:
        if self.wiring_file is not None:
            try:
                self._wiring = load_wiring(self.wiring_file, self.head.count)
            except ConfigError as exc:
                raise refused_field(
                    type(self).__name__, ("wiring_file",), str(exc), str(self.wiring_file)
                ) from None
        return self

    @property
    def wiring(self) -> Wiring:
        """The board's wiring: the file's, or the identity."""
        return self._wiring or Wiring.identity(self.head.count)

    @property
    def whiskers(self) -> int:
        """The head's whisker count: the board's IDENTIFY and every frame must say as many."""
        return self.head.count


@dataclass(frozen=True)
class DetectionState:
    """What the loop reports of the detection: a snapshot the reader thread posts."""

    request_id: int = 0
    armed: bool = False
    thresholds: tuple[float, ...] = ()
    radial_presses: int = 0
    refusal: str = ""

    @property
    def baseline_ready(self) -> bool:
        return bool(self.thresholds)


class ContactWatch:
    """Contact detection as a state machine, owned by the one thread that feeds it frames: a
    baseline (free whisking) sets each whisker's threshold; armed, the first whisker N samples
    in a row above its threshold is one contact, which disarms."""

    def __init__(self, params: DetectorParams, radial: RadialEstimator) -> None:
        self.params = params
        self.radial = radial
        self.detector: ContactDetector | None = None
        self.resting: RestingLevel | None = None
        self.armed = False
        self.baseline: list[np.ndarray] | None = None
        self.baseline_frames = 0
        self.request_id = 0
        self.contact_seq = 0
        # (seq, host time, angles, Hall deflection from rest) of the latest frames: the onset's,
        # and the frames from it to the detection that the radial estimate's slope is fitted to.
        self.recent: deque[tuple[int, int, np.ndarray, np.ndarray]] = deque(maxlen=ONSET_HISTORY)
        # The latest contacts' (0-based whisker, Hall slope), for a calibration press naming one;
        # why the last press asked for was not used; whether a press is not yet on disk.
        self.slopes: Recent[int, tuple[int, float]] = Recent(CALIBRATION_CONTACTS)
        self.refusal = ""
        self.unsaved = False

    def state(self) -> DetectionState:
        thresholds = () if self.detector is None else tuple(self.detector.thresholds.tolist())
        presses = int(self.radial.presses.sum())
        return DetectionState(self.request_id, self.armed, thresholds, presses, self.refusal)

    def command(self, command: WhiskersCmdMsg) -> bool:
        """Apply a command; True if its effect is to be reported now (a baseline is reported
        once it is complete)."""
        self.request_id = command.request_id
        self.refusal = ""
        if command.command is WhiskersCommand.CALIBRATE_RADIUS:
            self.refusal = self.calibrate(command.contact_seq, command.radius_mm)
            return True
        if command.command is WhiskersCommand.BASELINE:
            self.baseline = []
            self.baseline_frames = max(10, int(command.duration_s * FRAME_RATE_HZ))
            self.armed = False
            return False
        if command.command is WhiskersCommand.ARM and self.detector is not None:
            self.detector = ContactDetector(self.detector.thresholds, self.params)
            self.armed = True
        else:
            self.armed = False
        return True

    def feed(self, frame: SensorFrame, t_ns: int) -> tuple[ContactMsg | None, bool]:
        """One frame: the contact it completes (if any), and whether it completed a baseline."""
        if self.baseline is not None:
            self.recent.append((frame.seq, t_ns, frame.angle_deg, frame.hall))
            self.baseline.append(frame.hall)
            if len(self.baseline) < self.baseline_frames:
                return None, False
            self.resting = RestingLevel(np.array(self.baseline), self.params)
            self.detector = ContactDetector(self.resting.thresholds, self.params)
            self.baseline = None
            return None, True
        if self.resting is None or self.detector is None:
            self.recent.append((frame.seq, t_ns, frame.angle_deg, frame.hall))
            return None, False
        deflection = self.resting.deflection(frame.hall)
        self.recent.append((frame.seq, t_ns, frame.angle_deg, deflection))
        magnitudes = magnitude(deflection)
        self.resting.follow(deflection, magnitudes)
        if not self.armed:
            return None, False
        detection = self.detector.feed(magnitudes)
        if detection is None:
            return None, False
        back = self.detector.index - 1 - detection.onset_index
        onset = max(0, len(self.recent) - 1 - back)
        onset_seq, onset_t_ns, onset_angles, _ = self.recent[onset]
        slope, radius = self.where_along(detection.whisker, onset)
        self.contact_seq += 1
        self.armed = False
        if slope is not None:
            self.slopes.put(self.contact_seq, (detection.whisker, slope))
        contact = ContactMsg(
            seq=self.contact_seq,
            whisker=whisker_id(detection.whisker),
            angle_deg=float(onset_angles[detection.whisker]),
            onset_frame_seq=onset_seq,
            onset_t_ns=onset_t_ns,
            detected_t_ns=time.time_ns(),
            magnitude=detection.magnitude,
            samples_above=self.params.samples_above,
            slope_counts_per_rad=slope,
            radius_mm=None if radius is None else radius.r_mm,
            radius_sd_mm=None if radius is None else radius.sigma_mm,
        )
        return contact, False

    def where_along(self, whisker: int, onset: int) -> tuple[float | None, RadialEstimate | None]:
        """The Hall slope of the frames from the onset (an index into `recent`) to now, and
        the radius it implies; None for both when they give no slope."""
        frames = [self.recent[index] for index in range(onset, len(self.recent))]
        hall = np.array([frame[3][whisker] for frame in frames])
        angles = np.array([frame[2][whisker] for frame in frames])
        slope = slope_from_frames(hall, angles, HALL_FULL_SCALE_COUNTS)
        if slope is None:
            return None, None
        return slope, self.radial.estimate(whisker, slope)

    def calibrate(self, contact_seq: int | None, radius_mm: float | None) -> str:
        """A press of the routine: contact `contact_seq` met a rod `radius_mm` from its base.
        The refusal in words, or "" once its whisker's constants are fitted to its slope."""
        if contact_seq is None or radius_mm is None:
            return "a calibration press names a contact_seq and a radius_mm"
        found = self.slopes.get(contact_seq)
        if found is None:
            return f"contact {contact_seq} gave no slope (or is no longer kept)"
        whisker, slope = found
        length = float(self.radial.lengths[whisker])
        if radius_mm > length:
            named = whisker_id(whisker)
            return f"radius {radius_mm:.1f} mm is beyond whisker {named}'s {length:.0f} mm"
        self.radial.calibrate(whisker, radius_mm, slope)
        self.slopes.pop(contact_seq)
        self.unsaved = True
        return ""


class WhiskersService:
    def __init__(
        self, runtime: ServiceRuntime, config: WhiskersConfig, make_board: BoardFactory
    ) -> None:
        self.runtime = runtime
        self.config = config
        self.stream = runtime.publisher(topics.WHISKER_STREAM)
        self.contacts = runtime.publisher(topics.CONTACT)
        self.status = runtime.publisher(topics.WHISKERS_STATUS)
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()
        # The hand-over from the loop (appends) to the reader thread (pops).
        self.commands: deque[WhiskersCmdMsg] = deque()
        # The reader thread's.
        radial = RadialEstimator(config.head.lengths, config.radial.nominal)
        self.constants_file = config.radial.constants_file
        if self.constants_file is not None:
            self._load_constants(radial, self.constants_file)
        self.watch = ContactWatch(config.detector, radial)
        self.frames_seen = 0
        # The head's count, read once: the 500 Hz reader checks every frame against it.
        self.whiskers = config.whiskers
        # Board channels → whiskers, unless wired as designed (then the frame passes as it is).
        self.wiring = None if config.wiring.is_identity else config.wiring
        self.frames_refused = 0
        self.sample_clock = SampleClock()
        # The loop's.
        self.board = make_board(self.on_frame)
        self.reported = DetectionState()
        self.link_up = False
        self.streaming = False
        self.frames_counted = 0
        self.last_frame = -np.inf
        self.last_status = 0.0

    def _load_constants(self, radial: RadialEstimator, path: Path) -> None:
        """The routine's constants from a run before; a file that cannot be used is kept aside
        (a calibration would otherwise overwrite it) and the nominal constants stay."""
        if not os.path.lexists(path):
            return
        try:
            radial.load_state(json.loads(path.read_text()))
        except (OSError, ValueError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) else str(exc)
            try:
                aside = set_aside(path, "corrupt").name
            except OSError as aside_exc:
                aside = f"not set aside ({aside_exc.strerror}): calibrations stay in memory"
                self.constants_file = None
            self.runtime.log.error(
                "whiskers: radial constants %s unusable (%s): %s; nominal constants",
                path,
                reason,
                aside,
            )
            return
        self.runtime.log.info(
            "whiskers: radial constants from %d presses, from %s", radial.presses.sum(), path
        )

    # ------------------------------------------------------------ reader thread

    def on_frame(self, frame: SensorFrame, t_host_ns: int) -> None:
        if frame.n_whiskers != self.whiskers:
            self.frames_refused += 1  # another head's frame: nothing to stream or detect on
            return
        if self.wiring is not None:
            hall, angle_deg = self.wiring.to_whiskers(frame.hall, frame.angle_deg)
            frame = SensorFrame(frame.seq, frame.t_device_us, hall, angle_deg)
        # The sample's own time, not the read's that bunches the frames of one chunk.
        t_ns = self.sample_clock.stamp(frame.t_device_us, t_host_ns + self.wall_offset_ns)
        self.frames_seen += 1
        announce = self.take_commands()
        contact, baseline_done = self.watch.feed(frame, t_ns)
        if contact is not None:
            self.contacts.put(contact)
        if self.frames_seen % self.config.stream_every == 0:
            self.stream.put_payload(stream_payload(frame, t_ns))
        if contact is not None:  # logged once both have left: the frame waits for no log write
            self.runtime.log.info(
                "contact %d on whisker %d at %.1f°", contact.seq, contact.whisker, contact.angle_deg
            )
        if baseline_done:
            thresholds = self.watch.state().thresholds
            self.runtime.log.info(
                "baseline from %d frames: thresholds %.0f..%.0f counts",
                self.watch.baseline_frames,
                min(thresholds),
                max(thresholds),
            )
        if announce or baseline_done or contact is not None:
            self.runtime.post(self.on_detection, self.watch.state(), announce or baseline_done)

    def take_commands(self) -> bool:
        """Apply the commands the loop handed over; True if one asks for a status."""
        announce = False
        while self.commands:
            announce = self.watch.command(self.commands.popleft()) or announce
            if self.watch.unsaved:
                self.watch.unsaved = False
                self.runtime.post(self.keep_constants, self.watch.radial.state())
        return announce

    # ------------------------------------------------------------ worker loop

    def on_command(self, command: WhiskersCmdMsg) -> None:
        if len(self.commands) >= MAX_WAITING_COMMANDS:
            self.runtime.limited.warning(
                "commands", "whiskers: commands are waiting for frames; dropping the newest"
            )
            return
        self.commands.append(command)

    def keep_constants(self, state: dict) -> None:
        """A press's constants on disk (the reader's snapshot), so a restart keeps them."""
        if self.constants_file is None:
            return
        try:
            write_json_atomic(self.constants_file, state)
        except OSError as exc:
            self.runtime.log.error(
                "whiskers: cannot keep the radial constants in %s: %s (kept in memory)",
                self.constants_file,
                exc.strerror,
            )

    def on_detection(self, state: DetectionState, announce: bool) -> None:
        """The reader's word on the detection; a command's effect or a baseline is answered."""
        self.reported = state
        if announce:
            self.publish_status()

    def publish_status(self) -> None:
        state = self.reported
        self.last_status = time.monotonic()
        self.status.put(
            WhiskersStatusMsg(
                request_id=state.request_id,
                armed=state.armed,
                baseline_ready=state.baseline_ready,
                thresholds=list(state.thresholds),
                link_up=self.streaming,
                radial_presses=state.radial_presses,
                refusal=state.refusal,
            )
        )

    def ensure_link(self) -> None:
        """Connect until the board answers; after that the driver keeps the link."""
        if self.link_up:
            return
        try:
            identity = self.board.connect()
        except (SensorLinkError, SensorBoardError) as exc:
            self.runtime.limited.warning("link", f"whiskers: sensor board not reachable: {exc}")
            return
        if identity.n_whiskers != self.whiskers:
            self.board.close()
            self.runtime.limited.warning(
                "identity",
                f"whiskers: sensor board {identity.firmware} (serial {identity.serial_number}) "
                f"reports {identity.n_whiskers} whiskers, the head ({self.config.array}) has "
                f"{self.whiskers}: refused (another head's board, or another array file?)",
            )
            return
        self.link_up = True
        self.runtime.log.info(
            "sensor board %s: %d whiskers at %d Hz",
            identity.firmware,
            identity.n_whiskers,
            identity.rate_hz,
        )
        self.publish_status()

    def tick(self) -> None:
        """Keep the board open, notice a stale stream, and restate the detector's state."""
        self.ensure_link()
        now = time.monotonic()
        counters = self.board.counters()
        if counters.frames != self.frames_counted:
            self.frames_counted = counters.frames
            self.last_frame = now
        self.runtime.counters.extra.update(
            frames=counters.frames,
            crc_errors=counters.crc_errors,
            protocol_errors=counters.protocol_errors,
            reconnects=counters.reconnects,
            armed=self.reported.armed,
        )
        self.runtime.counters.seq_gaps = counters.seq_gaps
        if self.frames_refused:
            self.runtime.limited.warning(
                "frames",
                f"whiskers: {self.frames_refused} frames refused: not {self.whiskers} "
                "whiskers, as the head's array file says",
            )
        streaming = self.link_up and now - self.last_frame < self.config.stale_after_s
        changed = streaming != self.streaming
        self.streaming = streaming
        if changed:
            level = self.runtime.log.info if streaming else self.runtime.log.warning
            level("whisker stream %s", "flowing" if streaming else "stale: no frame for a while")
        if changed or now - self.last_status > 1.0:
            self.publish_status()

    def close(self) -> None:
        self.board.close()


def run(runtime: ServiceRuntime, config: WhiskersConfig) -> None:
    for note in config.head_notes:
        runtime.log.info("whiskers: %s", note)
    service = WhiskersService(runtime, config, sensor_board.open(config.board, config.whiskers))
    runtime.subscribe(topics.WHISKERS_CMD, service.on_command)
    try:
        runtime.run(service.tick, tick_period_s=0.1)
    finally:
        service.close()
