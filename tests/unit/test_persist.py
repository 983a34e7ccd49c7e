"""Files that must survive a full disk: an appended record is whole or not there at all."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import pytest

from bellabot.common import persist
from bellabot.common.persist import append_json_line


def test_a_record_the_disk_refuses_half_way_leaves_no_half_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Seen on a full disk: the write took part of a record before ENOSPC, and the whole record
    appended again after resume followed the torn one, so the file no longer read as JSON."""
    records = tmp_path / "records.jsonl"
    append_json_line(records, {"trial": 1})
    real_write = os.write
    calls = [0]

    def full_disk(fd: int, data: bytes) -> int:
        calls[0] += 1
        if calls[0] == 1:
            return real_write(fd, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(persist.os, "write", full_disk)
    with pytest.raises(OSError, match="No space"):
        append_json_line(records, {"trial": 2, "reason": "x" * 200})
    monkeypatch.setattr(persist.os, "write", real_write)
    append_json_line(records, {"trial": 2, "reason": "x" * 200})
    lines = [json.loads(line) for line in records.read_text().splitlines()]
    assert [line["trial"] for line in lines] == [1, 2]
