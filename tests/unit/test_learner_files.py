"""The learner's files: save and load take the name of a saved state inside the learner's state
folder (never a path), read nothing but bounded regular files, restore nothing that is not a sane
state, and a corrupt checkpoint at start-up is kept aside instead of crash-looping the service."""

from __future__ import annotations

import base64
import json
import logging
import math
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import pytest
from fake_rig import KeepingRuntime
from support import contact_on

from bellabot.common import persist
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import LEARNER_NAMES, make_learner
from bellabot.common.science.learners.base import Learner, LearnerStateError
from bellabot.common.science.sensory_map import MapParams
from bellabot.common.wire.messages import (
    BiasMsg,
    CtlReplyMsg,
    LearnerCommand,
    LearnerCtlMsg,
    ObservationMsg,
)
from bellabot.services.learner.service import LOAD_REFUSED, LearnerConfig, LearnerService

SAVE, LOAD = LearnerCommand.SAVE, LearnerCommand.LOAD
TRUTH = WhiskerArray.from_spec(load_array_spec())
# What the map tells the learner it believes: the head as built, no morph.
BELIEF = Belief.of(TRUTH.spec, None)
# How long a request may take before the test calls the learner's loop blocked.
ANSWER_S = 5.0


def stub_runtime() -> KeepingRuntime:
    """What LearnerService uses of a ServiceRuntime, with the messages it sends kept."""
    return KeepingRuntime("files", "bellabot.learner")


@pytest.fixture
def folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The learner's state folder, also the working directory: a name that the learner took
    for a relative path would land in the same place, so only the refusals differ."""
    state = tmp_path / "state"
    state.mkdir()
    monkeypatch.chdir(state)
    return state


def learner_service(folder: Path, **fields: object) -> LearnerService:
    """A learner checkpointing in `folder`, told to keep its saved states there too."""
    config = LearnerConfig(state_file=folder / "learner.json", state_dir=folder, **fields)
    return LearnerService(stub_runtime(), config, BELIEF)


def ask(service: LearnerService, command: LearnerCommand, name: str = "") -> CtlReplyMsg:
    return service.on_ctl(LearnerCtlMsg(command=command, path=name))


def trained(service: LearnerService) -> LearnerService:
    service.learner.weights[:] = 1.5
    service.learner.updates = 7
    return service


def tree(root: Path) -> set[str]:
    return {str(path.relative_to(root)) for path in root.rglob("*")}


def in_time(action: Callable[[], object], unblock: Callable[[], None]) -> list[object]:
    """action's result, from a thread given ANSWER_S; `unblock` frees it if it hangs."""
    result: list[object] = []
    worker = threading.Thread(target=lambda: result.append(action()), daemon=True)
    worker.start()
    worker.join(ANSWER_S)
    if worker.is_alive():
        unblock()
        worker.join(ANSWER_S)
        pytest.fail(f"blocked for more than {ANSWER_S} s")
    return result


def feed_fifo(fifo: Path) -> Callable[[], None]:
    """Open the FIFO for writing and close it: a reader blocked on it sees end of file."""

    def unblock() -> None:
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))

    return unblock


def assert_read_like_a_missing_name(service: LearnerService, names: Iterable[str]) -> None:
    """Each name's load is refused in the words of a missing name's, changing nothing."""
    missing = ask(service, LOAD, "nothing.json")
    assert not missing.ok
    for name in names:
        reply = ask(service, LOAD, name)
        assert (reply.ok, reply.message) == (False, missing.message), name
    assert (service.learner.weights == 1.5).all() and service.learner.updates == 7


# ---------------------------------------------------------------- save


def test_save_writes_a_named_state_in_the_folder_and_load_restores_it(folder: Path) -> None:
    service = trained(learner_service(folder))
    saved = ask(service, SAVE, "before-swap.json")
    assert saved.ok, saved.message
    assert json.loads((folder / "before-swap.json").read_text())["updates"] == 7
    service.learner.reset()
    loaded = ask(service, LOAD, "before-swap.json")
    assert loaded.ok, loaded.message
    assert service.learner.updates == 7 and (service.learner.weights == 1.5).all()
    assert tree(folder) == {"before-swap.json"}, "no temp file is left behind"


def test_save_without_a_name_writes_the_checkpoint(folder: Path) -> None:
    service = trained(learner_service(folder))
    assert ask(service, SAVE).ok
    assert json.loads((folder / "learner.json").read_text())["updates"] == 7


@pytest.mark.parametrize(
    "name",
    ["../escape.json", "{outside}/deep/stolen.json", "sub/inner.json", ".hidden.json", "..", "."],
)
def test_save_refuses_anything_but_a_plain_name(folder: Path, name: str) -> None:
    root = folder.parent
    before = tree(root)
    reply = ask(trained(learner_service(folder)), SAVE, name.format(outside=root / "elsewhere"))
    assert not reply.ok
    assert "name" in reply.message and "\n" not in reply.message
    assert tree(root) == before, "nothing written, no folder made"


def test_save_never_follows_or_replaces_a_link(folder: Path) -> None:
    precious = folder.parent / "precious.pem"
    precious.write_text("-----BEGIN PRIVATE KEY-----")
    (folder / "link.json").symlink_to(precious)
    reply = ask(trained(learner_service(folder)), SAVE, "link.json")
    assert not reply.ok
    assert precious.read_text() == "-----BEGIN PRIVATE KEY-----"
    assert (folder / "link.json").is_symlink()


def test_save_does_not_replace_a_file_that_is_no_learner_state(folder: Path) -> None:
    records = folder / "records.jsonl"
    records.write_text('{"trial": 1, "ok": true}\n')
    reply = ask(trained(learner_service(folder)), SAVE, "records.jsonl")
    assert not reply.ok
    assert records.read_text() == '{"trial": 1, "ok": true}\n'


def test_save_replaces_a_saved_state_of_the_same_name(folder: Path) -> None:
    service = trained(learner_service(folder))
    assert ask(service, SAVE, "mine.json").ok
    service.learner.updates = 9
    assert ask(service, SAVE, "mine.json").ok
    assert json.loads((folder / "mine.json").read_text())["updates"] == 9


def test_save_refuses_a_state_above_the_size_cap(folder: Path) -> None:
    service = learner_service(folder, state_max_bytes=2048)
    service.learner.weights[:] = 1 / 3
    assert len(json.dumps(service.learner.state())) > 2048
    reply = ask(service, SAVE, "mine.json")
    assert not reply.ok and "state_max_bytes" in reply.message
    assert tree(folder) == set()


def test_the_state_folder_is_made_but_never_its_parents(tmp_path: Path) -> None:
    deep = LearnerService(
        stub_runtime(), LearnerConfig(state_dir=tmp_path / "missing" / "states"), BELIEF
    )
    assert not ask(deep, SAVE, "mine.json").ok
    assert not (tmp_path / "missing").exists()
    shallow = LearnerService(stub_runtime(), LearnerConfig(state_dir=tmp_path / "states"), BELIEF)
    assert ask(shallow, SAVE, "mine.json").ok
    assert (tmp_path / "states" / "mine.json").is_file()


def test_without_a_state_folder_save_and_load_are_refused(folder: Path) -> None:
    service = LearnerService(stub_runtime(), LearnerConfig(), BELIEF)
    for command in (SAVE, LOAD):
        reply = ask(service, command, "mine.json")
        assert not reply.ok and "state_dir" in reply.message, reply.message
    assert tree(folder) == set()


# ---------------------------------------------------------------- load


def test_load_tells_no_missing_name_from_a_forbidden_one(folder: Path) -> None:
    """A valid state outside the folder, reached by path, by .. or by a link, a hidden one and a
    folder inside it: each refused in the words used for a name that does not exist."""
    service = trained(learner_service(folder))
    other = make_learner("paper", MapParams(), 0.5)
    other.weights[:] = 2.0
    valid = json.dumps(other.state())
    outside = folder.parent / "outside"
    outside.mkdir()
    (outside / "valid.json").write_text(valid)
    (folder / ".hidden.json").write_text(valid)
    (folder / "link.json").symlink_to(outside / "valid.json")
    (folder / "sub").mkdir()
    assert ask(service, LOAD, "nothing.json").message == LOAD_REFUSED
    names = (str(outside / "valid.json"), "../outside/valid.json", "link.json", ".hidden.json")
    assert_read_like_a_missing_name(service, (*names, "sub", "/etc/hostname"))


def test_load_of_a_file_in_the_folder_that_is_no_learner_state_reads_like_a_missing_name(
    folder: Path,
) -> None:
    """JSON lines, JSON of another format, a list, broken JSON, bytes that are no text and a
    file above the size cap: the learner writes none of them, and a caller learns nothing of
    them (it was told "not JSON: Extra data…" and "format: expected 'bellabot-learner'")."""
    service = trained(learner_service(folder, state_max_bytes=4096))
    others = {
        "records.jsonl": b'{"trial": 1, "ok": true}\n{"trial": 2, "ok": true}\n',
        "run.json": b'{"trial": 3, "phase": "train"}',
        "list.json": b"[1, 2]",
        "broken.json": b"{half a state",
        "binary": b"\xff\xfe\x00garbage",
        "large.json": b'{"format": "bellabot-learner"' + b" " * 5000 + b"}",
    }
    for name, content in others.items():
        (folder / name).write_bytes(content)
    assert_read_like_a_missing_name(service, others)


def test_a_learner_state_that_does_not_fit_this_learner_is_refused_saying_why(
    folder: Path,
) -> None:
    """A state of another learner, or of a map of another size, is a learner state (the folder
    holds only those), so the refusal says what does not fit: the operator who saved it can
    act on it, and a caller learns no more than that a saved state has that name."""
    service = trained(learner_service(folder))
    (folder / "nlms.json").write_text(json.dumps(build("nlms").state()))
    (folder / "small.json").write_text(
        json.dumps(make_learner("paper", MapParams(grid=4), 0.5).state())
    )
    missing = ask(service, LOAD, "nothing.json")
    other_kind = ask(service, LOAD, "nlms.json")
    assert not other_kind.ok and "learner: expected 'paper'" in other_kind.message
    other_shape = ask(service, LOAD, "small.json")
    assert not other_shape.ok and "weights: shape" in other_shape.message
    assert missing.message not in (other_kind.message, other_shape.message)
    assert (service.learner.weights == 1.5).all() and service.learner.updates == 7


def test_by_default_the_state_folder_is_the_learners_own_beside_its_checkpoint(
    tmp_path: Path,
) -> None:
    """A checkpoint's folder holds the run's other files (records, run state): save and load by
    name use `learner-states` beside the checkpoint, which holds only saved states, so a name
    can neither read those files nor plant a file where another service will look for its own;
    without a name they save and load the checkpoint itself."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "records.jsonl").write_text('{"trial": 1, "ok": true}\n')
    (run / "run.json").write_text('{"trial": 3}')
    service = trained(
        LearnerService(stub_runtime(), LearnerConfig(state_file=run / "learner.json"), BELIEF)
    )
    assert_read_like_a_missing_name(service, ("records.jsonl", "run.json"))
    assert ask(service, SAVE, "first-run").ok
    assert ask(service, SAVE, "summary.json").ok
    assert tree(run) == {
        "records.jsonl", "run.json", "learner-states", "learner-states/first-run",
        "learner-states/summary.json",
    }  # fmt: skip
    assert ask(service, SAVE).ok, "no name: the checkpoint"
    assert json.loads((run / "learner.json").read_text())["updates"] == 7
    service.learner.reset()
    assert ask(service, LOAD).ok and service.learner.updates == 7
    service.learner.reset()
    assert ask(service, LOAD, "first-run").ok and service.learner.updates == 7


def test_load_of_a_fifo_answers_at_once(folder: Path) -> None:
    service = trained(learner_service(folder))
    os.mkfifo(folder / "pipe")
    missing = ask(service, LOAD, "nothing.json")
    (reply,) = in_time(lambda: ask(service, LOAD, "pipe"), feed_fifo(folder / "pipe"))
    assert (reply.ok, reply.message) == (False, missing.message)


def test_load_reads_no_device(folder: Path) -> None:
    service = trained(learner_service(folder))
    (folder / "zero").symlink_to("/dev/zero")
    missing = ask(service, LOAD, "nothing.json")
    for name in ("zero", "/dev/zero"):
        (reply,) = in_time(lambda name=name: ask(service, LOAD, name), lambda: None)
        assert (reply.ok, reply.message) == (False, missing.message), name


def test_load_refuses_a_file_above_the_size_cap(
    folder: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The learner saves no state above the cap, so a larger file is no state of its own: the
    caller is told as for a missing name, the learner's log on its host says why."""
    service = trained(learner_service(folder, state_max_bytes=4096))
    state = json.dumps(make_learner("paper", MapParams(), 0.5).state())
    assert len(state) < 4096
    (folder / "fits.json").write_text(state)
    (folder / "padded.json").write_text(state + " " * (4097 - len(state)))
    with caplog.at_level(logging.WARNING, logger="bellabot.learner"):
        too_big = ask(service, LOAD, "padded.json")
    assert (too_big.ok, too_big.message) == (False, LOAD_REFUSED)
    (logged,) = [record.getMessage() for record in caplog.records]
    assert "'padded.json'" in logged and "state_max_bytes (4096 bytes)" in logged, logged
    assert service.learner.updates == 7
    assert ask(service, LOAD, "fits.json").ok


def test_the_reader_stops_at_the_cap_whatever_the_file_claims() -> None:
    """/proc files say they are empty (st_size 0) and are not: the read itself is bounded."""
    assert os.stat("/proc/self/status").st_size == 0
    with pytest.raises(persist.FileTooLargeError):
        persist.read_regular_file_in(Path("/proc/self"), "status", max_bytes=64)
    assert len(persist.read_regular_file_in(Path("/proc/self"), "status", max_bytes=1 << 20)) > 64


@pytest.mark.parametrize(
    "content",
    [b"[1, 2]", b'"a string"', b"null", b"{not json", b"[" * 100_000, b"\xff\xfe\x00garbage"],
    ids=["list", "string", "null", "broken", "deeply-nested", "not-utf8"],
)
def test_load_of_a_file_that_is_no_json_object_is_a_one_line_refusal(
    folder: Path, content: bytes
) -> None:
    service = trained(learner_service(folder))
    (folder / "bad.json").write_bytes(content)
    reply = ask(service, LOAD, "bad.json")
    assert not reply.ok and "\n" not in reply.message, reply.message
    assert (service.learner.weights == 1.5).all() and service.learner.updates == 7


def test_a_state_of_nan_weights_is_refused_and_biases_still_flow(folder: Path) -> None:
    service = trained(learner_service(folder))
    state = service.learner.state()
    state["weights"][3][0] = math.nan
    (folder / "nan.json").write_text(json.dumps(state))
    reply = ask(service, LOAD, "nan.json")
    assert not reply.ok and "weights" in reply.message
    service.on_contact(contact_on(1, 3, 5.0))
    biases = [m for m in service.runtime.sent if isinstance(m, BiasMsg)]
    assert len(biases) == 1 and all(math.isfinite(b) for b in biases[0].bias_mm)


# ---------------------------------------------------------------- every learner's load_state


def build(name: str) -> Learner:
    learner = make_learner(
        name, MapParams(), 0.5, orient_depth_mm=TRUTH.orient_depth_mm, assumed=TRUTH
    )
    features = learner.features(np.array([60.0, -70.0]), 4, 10.0)
    learner.learn(features, np.array([3.0, -2.0]))
    return learner


def packed(shape: list[int], fill: float) -> dict:
    """A covariance as the posterior learners store it (base64 of little-endian float64)."""
    raw = np.full(shape, fill, dtype="<f8").tobytes()
    return {"shape": shape, "float64": base64.b64encode(raw).decode()}


def corruptions(state: dict) -> Iterator[tuple[str, dict]]:
    """(the field named in the refusal, a state with that field gone wrong)."""
    rows = len(state["weights"])
    for bad in (math.nan, math.inf, 1e300, -1e300):
        weights = [list(row) for row in state["weights"]]
        weights[rows // 2][1] = bad
        yield "weights", {**state, "weights": weights}
    yield "weights", {**state, "weights": "many"}
    yield "weights", {**state, "weights": [[0.0, 0.0]] * (rows + 1)}
    for bad in (-1, "many", 2**70, 1.5, None):
        yield "updates", {**state, "updates": bad}
    if "covariance" not in state:
        return
    shape = state["covariance"]["shape"]
    for bad in (math.nan, 1e300):
        yield "covariance", {**state, "covariance": packed(shape, bad)}
    yield "covariance", {**state, "covariance": packed([shape[0] + 1, shape[1] + 1], 1.0)}
    yield "covariance", {**state, "covariance": packed(shape, -1.0)}
    yield "covariance", {**state, "covariance": [[1.0]]}
    if "noise_var" in state:
        for bad in (math.nan, 1e300, -4.0, "loud"):
            yield "noise_var", {**state, "noise_var": bad}
        yield "forgotten", {**state, "forgotten": -3}


@pytest.mark.parametrize("name", LEARNER_NAMES)
def test_load_state_refuses_a_bad_array_or_count_and_changes_nothing(name: str) -> None:
    learner = build(name)
    before = learner.state()
    cases = list(corruptions(before))
    assert len(cases) >= 11
    for field, state in cases:
        with pytest.raises(LearnerStateError, match=field):
            learner.load_state(state)
        assert learner.state() == before, f"{field}: the learner changed"
    for not_a_state in ([1, 2], "state", None):
        with pytest.raises(LearnerStateError):
            learner.load_state(not_a_state)  # type: ignore[arg-type]
    learner.load_state(json.loads(json.dumps(before)))
    assert learner.state() == before


# ---------------------------------------------------------------- the checkpoint at start-up


def corrupt_checkpoints() -> dict[str, bytes]:
    nan_state = build("paper").state()
    nan_state["weights"][0][0] = math.nan
    huge_state = build("paper").state()
    huge_state["weights"][1][1] = 1e300
    return {
        "nan-weights": json.dumps(nan_state).encode(),
        "huge-weights": json.dumps(huge_state).encode(),
        "not-json": b"{half a checkpo",
        "a-list": b"[1, 2, 3]",
        "other-learner": json.dumps(build("nlms").state()).encode(),
    }


@pytest.mark.parametrize("kind", [*corrupt_checkpoints(), "fifo"])
def test_a_corrupt_checkpoint_is_kept_aside_and_the_learner_starts_from_zero(
    folder: Path, kind: str, caplog: pytest.LogCaptureFixture
) -> None:
    checkpoint = folder / "learner.json"
    if kind == "fifo":
        os.mkfifo(checkpoint)
    else:
        checkpoint.write_bytes(corrupt_checkpoints()[kind])
    content = None if kind == "fifo" else checkpoint.read_bytes()
    with caplog.at_level(logging.INFO, logger="bellabot.learner"):
        (service,) = in_time(lambda: learner_service(folder), feed_fifo(checkpoint))
    assert isinstance(service, LearnerService)
    assert service.learner.updates == 0 and not service.learner.weights.any()
    (aside,) = [path for path in folder.iterdir() if path.name != "learner.json"]
    assert aside.name.startswith("learner.json.corrupt-")
    if content is not None:
        assert aside.read_bytes() == content, "the corrupt checkpoint is kept as it was"
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and aside.name in errors[0].getMessage()
    assert "\n" not in errors[0].getMessage()
    teach(service)
    assert json.loads(checkpoint.read_text())["updates"] == 1
    assert aside.exists()


def teach(service: LearnerService) -> None:
    """One estimate and its orient error: one learning step, checkpointed."""
    service.on_contact(contact_on(1, 3, 5.0))
    service.on_observation(
        ObservationMsg(
            request_id=1, trial=1, contact_seq=1, detected=True, error_mm=[4.0, -3.0], frame_t_ns=1
        )
    )
    service.runtime.run_pending()  # the loop's part: the checkpoint, once the update is out


def test_a_good_checkpoint_is_resumed(folder: Path) -> None:
    first = learner_service(folder)
    teach(first)
    resumed = learner_service(folder)
    assert resumed.learner.updates == 1
    assert np.array_equal(resumed.learner.weights, first.learner.weights)
    assert tree(folder) == {"learner.json"}


def test_a_reset_is_checkpointed_so_a_restart_keeps_it(folder: Path) -> None:
    first = learner_service(folder)
    teach(first)
    assert first.on_ctl(LearnerCtlMsg(command=LearnerCommand.RESET)).ok
    restarted = learner_service(folder)
    assert restarted.learner.updates == 0 and not restarted.learner.weights.any()
