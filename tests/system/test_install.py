"""A non-editable install runs on its own: the default whisker array and the emulated rig's files
are package data, found with no checkout around (run from another folder)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_a_plain_pip_install_runs_the_experiment_from_anywhere(tmp_path: Path) -> None:
    # A copy of the sources: pip builds in the source tree, which must stay clean.
    source = tmp_path / "source"
    shutil.copytree(
        REPO,
        source,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "build", "*.egg-info", "runs", "__pycache__", "node_modules"
        ),
    )
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    installed = subprocess.run(
        [str(venv / "bin" / "pip"), "install", "-q", str(source)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert installed.returncode == 0, installed.stderr[-2000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    done = subprocess.run(
        [str(venv / "bin" / "bellabot"), "experiment", "--contacts", "20", "--out", "x"],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads((elsewhere / "x" / "summary.json").read_text())
    assert summary["contacts"] == 20
    assert summary["rms_mm"]["final"]["all"] < summary["rms_mm"]["initial"]["all"]
