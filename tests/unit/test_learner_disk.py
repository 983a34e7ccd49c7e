"""The learner on a disk that refuses its checkpoint (full, say): it learns on, publishes every
update (the trial waiting for it is not failed) and tries the checkpoint again each update."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest
from fake_rig import KeepingRuntime
from support import teach

from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import load_array_spec
from bellabot.common.wire.messages import LearnerUpdateMsg
from bellabot.services.learner import service as learner_service
from bellabot.services.learner.service import LearnerConfig, LearnerService


def test_a_full_disk_loses_no_update_and_the_checkpoint_is_tried_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runtime = KeepingRuntime("disk", "bellabot.learner")
    service = LearnerService(
        runtime,
        LearnerConfig(state_file=tmp_path / "learner.json"),
        Belief.of(load_array_spec(), None),
    )
    real_save = learner_service.save_state
    tries: list[Path] = []

    def full(path: Path, state: dict) -> None:
        tries.append(path)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(learner_service, "save_state", full)
    teach(service, 1, 3, 0.0, [2.0, -1.0])
    teach(service, 2, 4, 0.0, [2.0, -1.0])
    updates = [m for m in runtime.sent if isinstance(m, LearnerUpdateMsg)]
    assert [u.updates for u in updates] == [1, 2], "every update published on a full disk"
    assert len(tries) == 2 and runtime.counters.extra["checkpoint_failures"] == 2
    monkeypatch.setattr(learner_service, "save_state", real_save)
    teach(service, 3, 5, 0.0, [2.0, -1.0])
    assert (tmp_path / "learner.json").exists(), "the disk freed, the next update is kept"
