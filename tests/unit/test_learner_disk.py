"""The learner on a disk that refuses its checkpoint (full, say): it learns on, publishes every
update (the trial waiting for it is not failed) and tries the checkpoint again each update. On
any disk the update goes out first: the trial waits for it, not for the checkpoint's fsync."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest
from fake_rig import KeepingRuntime
from support import camera_saw, contact_on, teach

from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import load_array_spec
from bellabot.common.wire.messages import LearnerUpdateMsg
from bellabot.services.learner import service as learner_service
from bellabot.services.learner.service import LearnerConfig, LearnerService


def checkpointing_learner(folder: Path) -> tuple[KeepingRuntime, LearnerService]:
    """A learner service that checkpoints into folder, and the runtime that keeps what it sends."""
    runtime = KeepingRuntime("disk", "bellabot.learner")
    service = LearnerService(
        runtime,
        LearnerConfig(state_file=folder / "learner.json"),
        Belief.of(load_array_spec(), None),
    )
    return runtime, service


def updates_sent(runtime: KeepingRuntime) -> list[LearnerUpdateMsg]:
    return [m for m in runtime.sent if isinstance(m, LearnerUpdateMsg)]


def test_a_full_disk_loses_no_update_and_the_checkpoint_is_tried_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runtime, service = checkpointing_learner(tmp_path)
    real_save = learner_service.save_state
    tries: list[Path] = []

    def full(path: Path, state: dict) -> None:
        tries.append(path)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(learner_service, "save_state", full)
    teach(service, 1, 3, 0.0, [2.0, -1.0])
    teach(service, 2, 4, 0.0, [2.0, -1.0])
    published = [u.updates for u in updates_sent(runtime)]
    assert published == [1, 2], "every update published on a full disk"
    assert len(tries) == 2 and runtime.counters.extra["checkpoint_failures"] == 2
    monkeypatch.setattr(learner_service, "save_state", real_save)
    teach(service, 3, 5, 0.0, [2.0, -1.0])
    assert (tmp_path / "learner.json").exists(), "the disk freed, the next update is kept"


def test_the_update_goes_out_before_its_checkpoint_is_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runtime, service = checkpointing_learner(tmp_path)
    real_save = learner_service.save_state
    published_at_save: list[int] = []

    def save(path: Path, state: dict) -> None:
        published_at_save.append(len(updates_sent(runtime)))
        real_save(path, state)

    monkeypatch.setattr(learner_service, "save_state", save)
    service.on_contact(contact_on(1, 3, 0.0))
    service.on_observation(camera_saw(1, [2.0, -1.0]))
    assert [m.updates for m in updates_sent(runtime)] == [1]
    runtime.run_pending()
    assert published_at_save == [1], "the checkpoint was written before the update went out"
    assert (tmp_path / "learner.json").exists()
