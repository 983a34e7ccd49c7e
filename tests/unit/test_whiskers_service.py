"""The whiskers service against a fake sensor board, the test playing both the board's reader
thread (frames) and the service's loop (commands, ticks, posted handlers): a baseline sets the
thresholds, an arm calls one contact at its onset and disarms, commands take effect at the next
frame, and a contact leaves from the reader's own call, with no hop through the loop."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fake_rig import FakeRuntime
from support import BUILT_TO_DESIGN, wait_until

from bellabot.common.config import ConfigError, validate
from bellabot.common.devices.sensor_board.codec import SensorCommand, SensorErrorCode, SensorFrame
from bellabot.common.devices.sensor_board.driver import SensorBoardError
from bellabot.common.devices.sensor_board.fake import REST_NOISE_COUNTS, FakeSensorBoard
from bellabot.common.devices.sensor_board.wiring import Wiring
from bellabot.common.heads.sensing import OffsetDrift, WhiskerSensing
from bellabot.common.science.actuator import angle_to_voltage
from bellabot.common.science.contact import DetectorParams
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.wire import topics
from bellabot.common.wire.messages import (
    ContactMsg,
    WhiskersCmdMsg,
    WhiskersCommand,
    WhiskersStatusMsg,
)
from bellabot.services.sim.rig_world import RigWorld, RigWorldParams
from bellabot.services.whiskers.service import (
    MAX_WAITING_COMMANDS,
    WhiskersConfig,
    WhiskersService,
)

BASELINE_S = 0.02  # 10 frames at 500 Hz
SAMPLES_ABOVE = 5
TOUCH_COUNTS = 5000.0
STEP_S = 0.002  # the emulator's 500 Hz


class Whiskers:
    def __init__(self, **config: Any) -> None:
        self.sent: list[tuple[str, Any]] = []
        self.runtime = FakeRuntime(lambda key, message: self.sent.append((key, message)))
        self.board = FakeSensorBoard()
        detector = DetectorParams(samples_above=SAMPLES_ABOVE)
        self.service = WhiskersService(
            self.runtime, WhiskersConfig(detector=detector, **config), self.board.attach
        )

    def of(self, kind: type) -> list[Any]:
        return [message for _, message in self.sent if isinstance(message, kind)]

    def statuses(self) -> list[WhiskersStatusMsg]:
        return self.of(WhiskersStatusMsg)

    def command(self, command: WhiskersCommand, request_id: int) -> None:
        self.service.on_command(
            WhiskersCmdMsg(command=command, request_id=request_id, duration_s=BASELINE_S)
        )

    def baseline(self) -> WhiskersStatusMsg:
        self.command(WhiskersCommand.BASELINE, 1)
        self.board.quiet(10)
        self.runtime.run_pending()
        return self.statuses()[-1]

    def armed(self, request_id: int = 2) -> WhiskersStatusMsg:
        self.command(WhiskersCommand.ARM, request_id)
        self.board.quiet(1)
        self.runtime.run_pending()
        return self.statuses()[-1]


@pytest.fixture
def rig() -> Whiskers:
    rig = Whiskers()
    rig.service.tick()
    assert rig.board.connected
    return rig


def test_a_baseline_sets_thresholds_and_is_answered_once_complete(rig: Whiskers) -> None:
    rig.command(WhiskersCommand.BASELINE, 1)
    rig.board.quiet(9)
    rig.runtime.run_pending()
    assert not any(status.request_id == 1 for status in rig.statuses())
    rig.board.quiet(1)
    rig.runtime.run_pending()
    status = rig.statuses()[-1]
    assert status.request_id == 1 and status.baseline_ready and not status.armed
    params = DetectorParams()
    assert len(status.thresholds) == 20 and min(status.thresholds) >= params.min_counts


def test_an_arm_calls_one_contact_at_its_onset_from_the_readers_call_and_disarms(
    rig: Whiskers,
) -> None:
    rig.baseline()
    status = rig.armed(request_id=2)
    assert status.request_id == 2 and status.armed
    touching = rig.board.touch(whisker=3, counts=TOUCH_COUNTS, frames=SAMPLES_ABOVE)
    contacts = rig.of(ContactMsg)
    assert len(contacts) == 1, "the contact left within the reader's call, before any loop ran"
    contact = contacts[0]
    assert contact.whisker == 4 and contact.samples_above == SAMPLES_ABOVE
    assert contact.onset_frame_seq == touching[0].seq
    assert contact.magnitude == pytest.approx(TOUCH_COUNTS, abs=2 * REST_NOISE_COUNTS)
    rig.board.touch(whisker=5, counts=TOUCH_COUNTS, frames=3 * SAMPLES_ABOVE)
    assert len(rig.of(ContactMsg)) == 1, "a contact disarms"
    rig.runtime.run_pending()
    assert not rig.service.reported.armed


def test_a_contact_leaves_before_the_stream_copy_of_the_frame_that_completed_it(
    rig: Whiskers,
) -> None:
    rig.baseline()
    rig.armed()
    touching = rig.board.touch(whisker=3, counts=TOUCH_COUNTS, frames=SAMPLES_ABOVE)
    order = [
        ("contact", message.seq)
        if isinstance(message, ContactMsg)
        else ("frame", topics.WHISKER_STREAM.decode(message).seq)
        for _, message in rig.sent
        if isinstance(message, ContactMsg | bytes)
    ]
    completing = touching[-1].seq
    assert order.index(("contact", 1)) + 1 == order.index(("frame", completing)), order[-3:]


def test_an_arm_before_any_baseline_is_answered_unarmed(rig: Whiskers) -> None:
    status = rig.armed(request_id=7)
    assert status.request_id == 7 and not status.armed and not status.baseline_ready


def test_a_command_takes_effect_at_the_next_frame(rig: Whiskers) -> None:
    rig.baseline()
    rig.command(WhiskersCommand.ARM, 2)
    rig.runtime.run_pending()
    assert not rig.statuses()[-1].armed, "no frame yet: the arm waits for one"
    rig.armed(request_id=3)
    rig.command(WhiskersCommand.DISARM, 4)
    rig.board.touch(whisker=0, counts=TOUCH_COUNTS, frames=3 * SAMPLES_ABOVE)
    assert not rig.of(ContactMsg), "the disarm came before the frames that would have touched"
    rig.runtime.run_pending()
    assert rig.statuses()[-1].request_id == 4 and not rig.statuses()[-1].armed


def test_commands_beyond_the_queue_are_dropped_while_no_frames_arrive(rig: Whiskers) -> None:
    for request_id in range(1, MAX_WAITING_COMMANDS + 10):
        rig.command(WhiskersCommand.DISARM, request_id)
    assert len(rig.service.commands) == MAX_WAITING_COMMANDS
    rig.board.quiet(1)
    rig.runtime.run_pending()
    assert rig.statuses()[-1].request_id == MAX_WAITING_COMMANDS


def test_every_nth_frame_is_streamed_and_detection_sees_all() -> None:
    rig = Whiskers(stream_every=3)
    rig.service.tick()
    rig.baseline()
    rig.armed()
    streamed_before = sum(isinstance(m, bytes) for _, m in rig.sent)
    rig.board.touch(whisker=1, counts=TOUCH_COUNTS, frames=SAMPLES_ABOVE + 1)
    streamed = sum(isinstance(m, bytes) for _, m in rig.sent) - streamed_before
    assert streamed == 2 and len(rig.of(ContactMsg)) == 1


def test_the_board_is_connected_when_it_answers_and_a_stale_stream_is_reported() -> None:
    rig = Whiskers(stale_after_s=0.05)
    rig.board.reachable = False
    rig.service.tick()
    rig.service.tick()
    assert not rig.board.connected and not rig.statuses()[-1].link_up, "retried, still down"
    rig.board.reachable = True
    answered = len(rig.statuses())
    rig.service.tick()
    assert rig.board.connected and len(rig.statuses()) == answered + 1
    assert not rig.statuses()[-1].link_up, "connected, but no frame yet"
    rig.board.quiet(1)
    rig.service.tick()
    assert rig.statuses()[-1].link_up, "frames flow"

    def stale() -> bool:
        rig.service.tick()
        return not rig.statuses()[-1].link_up

    assert wait_until(stale, 2.0), "no frames for stale_after_s: the stream is down"


def test_the_health_reports_the_links_error_counters(rig: Whiskers) -> None:
    """CRC-valid packets that are no valid message were counted by the driver and told to no
    one: the health carries them beside the CRC errors."""
    rig.board.link.crc_errors, rig.board.link.protocol_errors = 2, 3
    rig.service.tick()
    extra = rig.runtime.counters.extra
    assert (extra["crc_errors"], extra["protocol_errors"]) == (2, 3)


def test_a_board_that_refuses_at_connect_is_tried_again_on_the_next_tick() -> None:
    rig = Whiskers()
    rig.board.connect_errors.append(
        SensorBoardError(SensorCommand.IDENTIFY, SensorErrorCode.UNKNOWN_COMMAND)
    )
    rig.service.tick()
    assert not rig.board.connected
    rig.service.tick()
    assert rig.board.connected


def _sweep(
    rig: Whiskers, world: RigWorld, whisker: int, start_deg: float, frames: int, speed_deg_s: float
) -> float:
    """Drive one emulated whisker (the others retracted) and hand each sample to the service
    as the board would, until `frames` or a contact; the angle commanded last."""
    truth = world.truth
    angle = start_deg
    for _ in range(frames):
        angle += speed_deg_s * STEP_S
        commanded = np.full(truth.count, -truth.whisk_range_deg)
        commanded[whisker] = angle
        volts = angle_to_voltage(commanded, truth.whisk_range_deg, 4000.0)
        sample, _ = world.step(STEP_S, volts, hv_enabled=True)
        rig.board.deliver(sample.hall_counts, sample.angle_deg)
        if rig.of(ContactMsg):
            break
    return angle


TRUTH = WhiskerArray.from_spec(load_array_spec())


def emulated_contact(
    rig: Whiskers,
    whisker: int,
    fraction: float,
    seed: int,
    head: int = 11,
    params: RigWorldParams = BUILT_TO_DESIGN,
) -> ContactMsg:
    """A whisker of the emulated head `head` (its own mechanics; its tolerances drawn from that
    seed) swept at 150 °/s into a ball at a known fraction of its length, after a baseline of
    free whisking, as the rig meets one; the noise drawn from `seed`."""
    touch_deg, speed_deg_s = 2.0, 150.0
    rig.service.tick()
    world = RigWorld(TRUTH, params, seed=head)
    world.rng = np.random.default_rng(seed)
    rig.service.on_command(
        WhiskersCmdMsg(command=WhiskersCommand.BASELINE, request_id=1, duration_s=0.2)
    )
    angle = _sweep(rig, world, whisker, touch_deg - 8.0, 50, speed_deg_s)
    angle = _sweep(rig, world, whisker, angle, 50, -speed_deg_s)
    rig.runtime.run_pending()
    rig.command(WhiskersCommand.ARM, 2)
    _sweep(rig, world, whisker, angle, 1, 0.0)
    rig.runtime.run_pending()
    point = TRUTH.shaft_point(np.array(whisker), np.array(touch_deg), fraction)
    side = TRUTH.sweep_direction(np.array(whisker), point)
    world.ball_world = world.to_world(point + world.params.ball_radius_mm * side)
    _sweep(rig, world, whisker, angle, 400, speed_deg_s)
    (contact,) = rig.of(ContactMsg)
    assert contact.whisker == whisker + 1
    return contact


@pytest.mark.parametrize("fraction", [0.6, 0.75, 0.9, 0.98])
def test_a_contact_says_where_along_the_shaft_it_was_met(fraction: float) -> None:
    """The contact message carries the radius its Hall slope implies, from the frames between
    onset and detection, near the truth. Measured here with nominal constants on a head built
    to the design: 3.8-7.3 mm short of it, every one low. Five or six frames from onset to
    detection still hold the onset's ringing; the 25 frames of tests/unit/test_radial.py give
    1.2-2.0 mm median."""
    whisker = 6
    contact = emulated_contact(Whiskers(), whisker, fraction, seed=11)
    assert contact.slope_counts_per_rad is not None and contact.radius_mm is not None
    radius = fraction * float(TRUTH.lengths[whisker])
    assert abs(contact.radius_mm - radius) < 10.0, (contact.radius_mm, radius)
    assert 0 < contact.radius_sd_mm < 30.0


def press(rig: Whiskers, contact_seq: int, radius_mm: float, request_id: int = 9) -> str:
    """A calibration press naming a contact; the service's refusal ("" if it took it)."""
    rig.service.on_command(
        WhiskersCmdMsg(
            command=WhiskersCommand.CALIBRATE_RADIUS,
            request_id=request_id,
            contact_seq=contact_seq,
            radius_mm=radius_mm,
        )
    )
    rig.board.quiet(1)
    rig.runtime.run_pending()
    (status,) = [s for s in rig.statuses() if s.request_id == request_id]
    return status.refusal


def routine_then_contacts(folder, whisker: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One routine on one whisker of a printed emulated head (the head's tolerances drawn from
    `seed`; the rod at 60 % and 95 %, two presses each, each press a service of its own that
    reloads the constants file the last one kept), then the same ten contacts at 65-95 % read
    with nominal and with the calibrated constants: the errors (mm, estimate − truth)."""
    printed = RigWorldParams()
    length = float(TRUTH.lengths[whisker])
    constants = {"radial": {"constants_file": folder / f"radial-{seed}.json"}}
    seeds = iter(range(seed, seed + 100))
    for fraction in (0.6, 0.6, 0.95, 0.95):
        rig = Whiskers(**constants)
        contact = emulated_contact(rig, whisker, fraction, next(seeds), seed, printed)
        assert press(rig, contact.seq, fraction * length) == ""
        assert rig.statuses()[-1].radial_presses >= 1
    nominal, calibrated = [], []
    for fraction in (0.65, 0.75, 0.85, 0.9, 0.95) * 2:
        at = next(seeds)
        before = emulated_contact(Whiskers(), whisker, fraction, at, seed, printed)
        after = emulated_contact(Whiskers(**constants), whisker, fraction, at, seed, printed)
        assert before.slope_counts_per_rad == after.slope_counts_per_rad, "the same contact"
        assert before.radius_mm is not None and after.radius_mm is not None
        nominal.append(before.radius_mm - fraction * length)
        calibrated.append(after.radius_mm - fraction * length)
    return np.array(nominal), np.array(calibrated)


def test_the_routines_presses_on_the_services_own_slopes_halve_its_radial_error(
    tmp_path,
) -> None:
    """A printed head's gains and follicles are off the design, so nominal constants read each
    whisker off by its own bias; the routine's presses fit it out, the short window's bias
    with it (it is in the slopes the constants are fitted to). The per-contact noise of 5-6
    frames stays, and four presses leave each routine an error of its own. Measured over 30
    routines (whiskers 3, 7, 16 × heads 100-1000): median |error| nominal 2.4-18.8 mm (median
    6.8), calibrated 1.1-5.1 mm (median 2.9), p90 calibrated 2.6-9.4 mm; calibrated ÷ nominal
    0.13-1.27 per routine (median 0.41: where nominal happened to be right, four noisy presses
    do worse). Held here over five heads."""
    runs = [routine_then_contacts(tmp_path, 6, seed) for seed in range(100, 600, 100)]
    nominal = [np.median(np.abs(before)) for before, _ in runs]
    calibrated = [np.median(np.abs(after)) for _, after in runs]
    assert np.median(calibrated) < 0.6 * np.median(nominal), (calibrated, nominal)
    assert max(np.percentile(np.abs(after), 90) for _, after in runs) <= 10.0


def test_a_press_the_service_cannot_use_is_refused_in_words_and_changes_nothing(
    tmp_path,
) -> None:
    rig = Whiskers(radial={"constants_file": tmp_path / "radial.json"})
    contact = emulated_contact(rig, 6, 0.9, seed=3)
    before = rig.service.watch.radial.constants.copy()
    assert "no slope" in press(rig, contact.seq + 1, 80.0, request_id=5)
    assert "beyond" in press(rig, contact.seq, 500.0, request_id=6)
    assert rig.service.watch.radial.constants.tolist() == before.tolist()
    assert not (tmp_path / "radial.json").exists(), "nothing learned, nothing written"
    assert press(rig, contact.seq, 99.0, request_id=7) == ""
    assert "no slope" in press(rig, contact.seq, 99.0, request_id=8), "a contact counts once"
    assert (tmp_path / "radial.json").exists()


def test_an_unusable_constants_file_is_kept_aside_and_the_nominal_constants_used(
    tmp_path,
) -> None:
    path = tmp_path / "radial.json"
    path.write_text('{"format": "bellabot-radial-1", "lengths_mm": [1, 2]}')
    rig = Whiskers(radial={"constants_file": path})
    nominal = Whiskers().service.watch.radial.constants
    assert rig.service.watch.radial.constants.tolist() == nominal.tolist()
    assert not path.exists()
    (aside,) = tmp_path.glob("radial.json.corrupt-*")
    assert "lengths_mm" in aside.read_text()


def test_a_contact_without_a_turn_says_nothing_of_its_radius(rig: Whiskers) -> None:
    """The fake board's touch holds every encoder still: no slope, so no radius."""
    rig.baseline()
    rig.armed()
    rig.board.touch(whisker=2, counts=TOUCH_COUNTS, frames=SAMPLES_ABOVE)
    (contact,) = rig.of(ContactMsg)
    assert contact.slope_counts_per_rad is None and contact.radius_mm is None


# A drawn head's offsets (±2 % of full scale per axis) and a warming far faster than any drawn
# one: 300 counts per axis with a 10 s time constant (common/heads/sensing.py draws 10-60 counts
# over 60-300 s), so that half a minute of it moves the resting level past the threshold.
DRIFTING = WhiskerSensing(
    hall_offset_counts=(500.0, -400.0),
    drift_warming_counts=(300.0, -300.0),
    drift_warming_s=10.0,
    drift_walk_counts_per_sqrt_s=2.0,
)
QUIET_RUN_S = 30.0


def test_an_offset_and_its_drift_neither_raise_the_threshold_nor_fire_nor_shift_a_slope() -> None:
    """The resting level each axis reads (a Hall IC's offset, moving as the board warms) is
    taken from the baseline and followed on quiet frames: thresholds are those of an
    offset-free head, a minute of drift calls no contact, and a contact's slope after it is the
    offset-free one."""
    drift = OffsetDrift((DRIFTING,) * TRUTH.count, seed=3)
    clean, drawn = Whiskers(), Whiskers()
    for rig in (clean, drawn):
        rig.service.tick()
        rig.command(WhiskersCommand.BASELINE, 1)
    for _ in range(10):
        noise = clean.board.rest()
        clean.board.deliver(noise)
        drawn.board.deliver(noise + drift.step(STEP_S, 0.0))
    for rig in (clean, drawn):
        rig.runtime.run_pending()
    offset_free = np.array(clean.statuses()[-1].thresholds)
    thresholds = np.array(drawn.statuses()[-1].thresholds)
    assert np.all(np.abs(thresholds - offset_free) <= 0.05 * offset_free), thresholds
    drawn.armed()
    steps = int(QUIET_RUN_S / STEP_S)
    for step in range(steps):
        drawn.board.deliver(drawn.board.rest() + drift.step(STEP_S, (step + 1) * STEP_S))
    assert not drawn.of(ContactMsg), "a drifting rest called a contact"
    moved = drift.step(0.0, QUIET_RUN_S) - drift.start
    assert np.all(np.hypot(*moved.T) > offset_free), "the drift did not move past a threshold"
    whisker, turn_deg, counts_per_frame = 6, 0.3, 1500.0
    for rig, offsets in (
        (clean, np.zeros((TRUTH.count, 2))),
        (drawn, drift.step(0.0, QUIET_RUN_S)),
    ):
        if rig is clean:
            rig.armed()
        angles = np.zeros(TRUTH.count)
        for frame in range(1, 2 * SAMPLES_ABOVE):
            hall = np.zeros((TRUTH.count, 2))
            hall[whisker, 0] = counts_per_frame * frame
            angles[whisker] = turn_deg * frame
            rig.board.deliver(np.rint(hall + offsets), angles.copy())
    (clean_contact,), (drawn_contact,) = clean.of(ContactMsg), drawn.of(ContactMsg)
    assert drawn_contact.onset_frame_seq - drawn.board.seq == (
        clean_contact.onset_frame_seq - clean.board.seq
    ), "the drift moved the onset"
    assert drawn_contact.slope_counts_per_rad == pytest.approx(
        clean_contact.slope_counts_per_rad, rel=0.02
    )


def crossed_file(tmp_path: Path, count: int = 20) -> tuple[Path, Wiring]:
    """A head whose board channel 4 carries whisker 8, read inverted, and channel 8 whisker 4."""
    channels = list(range(1, count + 1))
    channels[3], channels[7] = 8, 4
    signs = [1] * count
    signs[3] = -1
    wiring = Wiring(channels=tuple(channels), signs=tuple(signs))
    path = tmp_path / "wiring.toml"
    path.write_text(wiring.toml())
    return path, wiring


def test_a_wiring_file_turns_board_channels_into_whiskers_for_the_stream_and_contacts(
    tmp_path: Path,
) -> None:
    path, _ = crossed_file(tmp_path)
    rig = Whiskers(wiring_file=path)
    rig.service.tick()
    rig.baseline()
    rig.armed()
    rig.board.touch(whisker=3, counts=TOUCH_COUNTS, frames=SAMPLES_ABOVE)
    assert [contact.whisker for contact in rig.of(ContactMsg)] == [8]
    frame = topics.WHISKER_STREAM.decode([m for _, m in rig.sent if isinstance(m, bytes)][-1])
    assert frame.hall[7][0] == -round(TOUCH_COUNTS)
    assert abs(frame.hall[3][0]) <= REST_NOISE_COUNTS


def test_a_wiring_file_of_another_head_or_malformed_is_one_line_naming_the_field(
    tmp_path: Path,
) -> None:
    path, _ = crossed_file(tmp_path, count=12)
    with pytest.raises(ConfigError) as caught:
        validate(WhiskersConfig, {"wiring_file": str(path)}, "whiskers.toml")
    assert str(caught.value).startswith("whiskers.toml: wiring_file: ")
    assert "names 12 channels, the head has 20" in str(caught.value)
    path.write_text("channels = [1, 1]\n")
    with pytest.raises(ConfigError, match=r"^whiskers.toml: wiring_file: .*once"):
        validate(WhiskersConfig, {"wiring_file": str(path)}, "whiskers.toml")


def test_no_wiring_file_is_the_identity() -> None:
    assert WhiskersConfig().wiring.is_identity


def test_stream_stamps_are_the_boards_sample_times_not_the_reads_that_bunch_them() -> None:
    """The serial driver reads frames in chunks, all of one chunk at one host time; the stream's
    `t_ns` is each frame's sample time (the board's clock on the sensor PC's), 2 ms apart at
    500 Hz however they were read, and never later than the read."""
    rig = Whiskers()
    read_ns = 1_700_000_000_000_000_000
    start_us = 7_000_000
    frames = 400
    for seq in range(frames):
        # Four frames a read, the read 0.3-1.9 ms after the chunk's last sample.
        chunk_end = seq - seq % 4 + 3
        delay_ns = 300_000 + (chunk_end * 7919 % 17) * 100_000
        t_host_ns = read_ns + chunk_end * 2_000_000 + delay_ns
        frame = SensorFrame(seq, start_us + seq * 2000, rig.board.rest(), np.zeros(20))
        rig.service.on_frame(frame, t_host_ns - rig.service.wall_offset_ns)
    payloads = [message for _, message in rig.sent if isinstance(message, bytes)]
    stamps = np.array([topics.WHISKER_STREAM.decode(payload).t_ns for payload in payloads])
    assert len(stamps) == frames
    steps_ms = np.diff(stamps) / 1e6
    assert (steps_ms > 0).all(), "monotonic"
    settled = steps_ms[100:]  # settled within 0.2 s
    assert np.abs(settled - 2.0).max() < 0.01, np.unique(settled.round(3))
    reads = read_ns + (np.arange(frames) // 4 * 4 + 3) * 2_000_000 + 300_000
    assert (stamps[100:] <= reads[100:]).all(), "a sample is stamped before it was read"
