"""The whiskers service: sensor-board stream → zenoh, and contact detection.

Frames are decoded on the driver's reader thread; detection runs there too (it is a few vector
operations) so a contact leaves within one frame of the N-th sample above threshold. Commands
(baseline, arm, disarm) arrive on the worker loop; the two share the detector under a lock.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.devices.sensor_board.codec import SensorFrame
from bellabot.common.devices.sensor_board.driver import SensorBoardDriver, SensorLinkError
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.science.contact import (
    ContactDetector,
    DetectorParams,
    magnitude,
    thresholds_from_baseline,
)
from bellabot.common.wire.codec import encode, encode_fields
from bellabot.common.wire.messages import (
    ContactMsg,
    WhiskerFrameMsg,
    WhiskersCmdMsg,
    WhiskersCommand,
    WhiskersStatusMsg,
)

ONSET_HISTORY = 512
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


class WhiskersConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rig: str = "sim"
    # pyserial URL of the sensor board: a device path, a pty, or socket://host:port.
    url: str = "socket://127.0.0.1:5100"
    baudrate: int = Field(default=921600, gt=0)
    whiskers: int = Field(default=20, ge=1, le=255)
    # Publish every n-th frame on the stream key (1 = all 500 Hz); detection always sees all.
    stream_every: int = Field(default=1, ge=1, le=500)
    # The stream counts as down (and the orchestrator pauses) after this long without a frame.
    stale_after_s: float = Field(default=0.3, gt=0, le=10)
    detector: DetectorParams = DetectorParams()


class WhiskersService:
    def __init__(self, runtime: ServiceRuntime, config: WhiskersConfig) -> None:
        self.runtime = runtime
        self.config = config
        self.keys = runtime.keys
        self.stream = runtime.outlet(self.keys.whisker_stream, block=False)
        self.contacts = runtime.outlet(self.keys.contact, block=True)
        self.status = runtime.outlet(self.keys.whiskers_status, block=True)
        self.lock = threading.Lock()
        self.detector: ContactDetector | None = None
        self.armed = False
        self.baseline: list[np.ndarray] | None = None
        self.baseline_frames = 0
        self.request_id = 0
        self.contact_seq = 0
        self.frames_seen = 0
        self.recent: deque[tuple[int, int, np.ndarray]] = deque(maxlen=ONSET_HISTORY)
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self.driver = SensorBoardDriver(config.url, config.baudrate, on_frame=self.on_frame)
        self.link_up = False
        self.streaming = False
        self.last_frame = 0.0
        self.last_status = 0.0

    # ------------------------------------------------------------ reader thread

    def on_frame(self, frame: SensorFrame, t_host_ns: int) -> None:
        t_ns = t_host_ns + self.wall_offset_ns
        self.frames_seen += 1
        self.last_frame = time.monotonic()
        if self.frames_seen % self.config.stream_every == 0:
            self.stream.put_payload(stream_payload(frame, t_ns))
        with self.lock:
            self.recent.append((frame.seq, t_ns, frame.angle_deg))
            if self.baseline is not None:
                self.baseline.append(magnitude(frame.hall))
                if len(self.baseline) >= self.baseline_frames:
                    self._finish_baseline()
                return
            if not self.armed or self.detector is None:
                return
            detection = self.detector.feed(magnitude(frame.hall))
            if detection is None:
                return
            back = self.detector.index - 1 - detection.onset_index
            onset_seq, onset_t_ns, onset_angles = self.recent[max(0, len(self.recent) - 1 - back)]
            self.contact_seq += 1
            self.armed = False
            message = ContactMsg(
                seq=self.contact_seq,
                whisker=detection.whisker + 1,
                angle_deg=float(onset_angles[detection.whisker]),
                onset_frame_seq=onset_seq,
                onset_t_ns=onset_t_ns,
                detected_t_ns=time.time_ns(),
                magnitude=detection.magnitude,
                samples_above=self.config.detector.samples_above,
            )
        self.contacts.put(message)
        self.runtime.log.info(
            "contact %d on whisker %d at %.1f°", message.seq, message.whisker, message.angle_deg
        )

    def _finish_baseline(self) -> None:
        samples = np.array(self.baseline)
        thresholds = thresholds_from_baseline(samples, self.config.detector)
        self.detector = ContactDetector(thresholds, self.config.detector)
        self.baseline = None
        self.runtime.post(self.publish_status)
        self.runtime.log.info(
            "baseline from %d frames: thresholds %.0f..%.0f counts",
            len(samples),
            thresholds.min(),
            thresholds.max(),
        )

    # ------------------------------------------------------------ worker loop

    def on_command(self, command: WhiskersCmdMsg) -> None:
        with self.lock:
            self.request_id = command.request_id
            if command.command is WhiskersCommand.BASELINE:
                self.baseline = []
                self.baseline_frames = max(10, int(command.duration_s * 500))
                self.armed = False
                return
            if command.command is WhiskersCommand.ARM:
                if self.detector is not None:
                    self.detector = ContactDetector(self.detector.thresholds, self.config.detector)
                self.armed = self.detector is not None
            else:
                self.armed = False
        self.publish_status()

    def publish_status(self) -> None:
        with self.lock:
            thresholds = [] if self.detector is None else self.detector.thresholds.tolist()
            message = WhiskersStatusMsg(
                request_id=self.request_id,
                armed=self.armed,
                baseline_ready=self.detector is not None,
                thresholds=thresholds,
                link_up=self.streaming,
            )
        self.last_status = time.monotonic()
        self.status.put(message)

    def ensure_link(self) -> None:
        """Open the board (retrying each tick until it answers) and keep the stream going."""
        if self.link_up:
            counters = self.driver.counters()
            extra = self.runtime.counters.extra
            extra.update(
                frames=counters.frames,
                crc_errors=counters.crc_errors,
                reconnects=counters.reconnects,
                armed=self.armed,
            )
            self.runtime.counters.seq_gaps = counters.seq_gaps
            return
        try:
            self.driver.open()
            identity = self.driver.identify()
            self.driver.start_stream()
        except SensorLinkError as exc:
            self.driver.close()
            self.driver = SensorBoardDriver(
                self.config.url, self.config.baudrate, on_frame=self.on_frame
            )
            self.runtime.limited.warning("link", f"whiskers: sensor board not reachable: {exc}")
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
        streaming = self.link_up and time.monotonic() - self.last_frame < self.config.stale_after_s
        changed = streaming != self.streaming
        self.streaming = streaming
        if changed:
            level = self.runtime.log.info if streaming else self.runtime.log.warning
            level("whisker stream %s", "flowing" if streaming else "stale: no frame for a while")
        if changed or time.monotonic() - self.last_status > 1.0:
            self.publish_status()

    def close(self) -> None:
        self.driver.close()


def run(runtime: ServiceRuntime, config: WhiskersConfig) -> None:
    service = WhiskersService(runtime, config)
    runtime.subscribe(runtime.keys.whiskers_cmd, WhiskersCmdMsg, service.on_command)
    try:
        runtime.run(service.tick, tick_period_s=0.1)
    finally:
        service.close()
