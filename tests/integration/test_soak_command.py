"""`bellabot soak` end to end, as short as it can be: the demo's rig for 4 trials, sampled every
2; every process of the rig is in every sample, and the report and its figure are written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from support import bellabot

from bellabot.common.wire.topics import SERVICES

TRIALS, EVERY = 4, 2


def test_a_short_soak_samples_every_process_of_the_rig_and_reports(tmp_path: Path) -> None:
    out = tmp_path / "soak"
    done = bellabot(
        "soak", "--trials", str(TRIALS), "--every", str(EVERY), "--out", str(out), timeout_s=180
    )
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((out / "soak.json").read_text())
    assert [s["trial"] for s in report["samples"]] == [0, 2, 4]
    for sample in report["samples"]:
        assert set(sample["processes"]) == {"router", "sim", *SERVICES}
        for name, process in sample["processes"].items():
            assert process["pid"] and process["restarts"] == 0, (name, process)
            assert process["rss_bytes"] > 20e6 and process["threads"] > 1, (name, process)
            assert process["open_files"] > 3 and process["log_bytes"] > 0, (name, process)
    last = report["samples"][-1]
    assert last["stores"]["records"] > 0 and last["stores"]["run_file"] > 0
    assert last["trial_rate_per_min"] > 0
    assert len((out / "records.jsonl").read_text().splitlines()) >= TRIALS
    assert report["held"] is True and report["failed"] == []
    assert {v["subject"] for v in report["verdicts"] if v["target"] == "logs"} == set(
        last["processes"]
    )
    assert (out / "soak.png").read_bytes().startswith(b"\x89PNG")
    assert "every target held" in done.stderr


@pytest.mark.parametrize("command", ["soak", "demo"])
def test_an_output_folder_that_cannot_be_made_is_one_line_before_the_rig_starts(
    tmp_path: Path, command: str
) -> None:
    taken = tmp_path / "a-file"
    taken.write_text("not a folder\n")
    done = bellabot(command, "--out", str(taken / "run"), "--port", "0", timeout_s=60)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--out" in lines[0], lines
