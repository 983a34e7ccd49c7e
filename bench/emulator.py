"""The emulator's CPU share in a real demo: `bellabot sim` as the demo runs it (500 Hz world, the
camera at its rate, every device served and spoken to by the real services), measured from
outside by its process's CPU seconds over the wall time of the trials.

Each repeat runs `bellabot demo --contacts N --eval-contacts 0` as a child, finds the sim among
the demo's children by its config file (`OUT/config/sim.json`), and samples its CPU time from
the moment the rig is up (the demo's "rig up" line) to the moment the orchestrator has written
its last trial record; start-up and shut-down are outside the window.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bellabot.bench.cycle import split_cycle
from bellabot.bench.harness import (
    BenchError,
    Processes,
    cpu_by_thread_name,
    cpu_seconds,
    thread_cpu_seconds,
    wait_for,
)
from bellabot.services.camera.service import CameraConfig
from bellabot.services.neck.service import NeckConfig
from bellabot.services.sim.rig import SimConfig

# The demo's contacts per repeat: enough trials for a window of tens of seconds.
DEMO_CONTACTS = 8
STARTUP_TIMEOUT_S = 120.0
RUN_TIMEOUT_S = 300.0
READY_LINE = "rig up"


def _sim_pid(config: Path) -> int | None:
    """The pid of the process started with this sim config, if it runs."""
    found = subprocess.run(
        ["pgrep", "-f", str(config)], capture_output=True, text=True, check=False
    )
    pids = [int(pid) for pid in found.stdout.split()]
    return min(pids) if pids else None


def _records(path: Path) -> int:
    return len(path.read_text().splitlines()) if path.exists() else 0


def _one_demo(folder: Path, contacts: int) -> dict:
    """One demo run; the sim's CPU seconds, the wall seconds of its trials, and its trial
    records (the behaviour cycle is measured on the same runs)."""
    out = folder / "demo"
    children = Processes(folder)
    try:
        demo = children.bellabot(
            "demo",
            "demo",
            "--contacts",
            str(contacts),
            "--eval-contacts",
            "0",
            "--port",
            "0",
            "--out",
            str(out),
        )
        log = demo.output.path

        def ready() -> bool:
            children.check_alive()
            return log.exists() and READY_LINE in log.read_text(errors="replace")

        wait_for(ready, STARTUP_TIMEOUT_S, "the demo's rig")
        pid = _sim_pid(out / "config" / "sim.json")
        if pid is None:
            raise BenchError(f"no sim process for {out}/config/sim.json")
        threads_start = thread_cpu_seconds(pid)
        cpu_start, wall_start = cpu_seconds(pid), time.monotonic()
        records = out / "records.jsonl"
        wait_for(lambda: _records(records) >= contacts, RUN_TIMEOUT_S, "the demo's trials")
        cpu_end, wall_end = cpu_seconds(pid), time.monotonic()
        threads = cpu_by_thread_name(threads_start, thread_cpu_seconds(pid), wall_end - wall_start)
        children.ended("demo", timeout_s=60.0)
        trials = [json.loads(line) for line in records.read_text().splitlines()]
    finally:
        children.close()
    return {
        "cpu_s": cpu_end - cpu_start,
        "wall_s": wall_end - wall_start,
        "threads": threads,
        "trials": trials,
    }


def _median_shares(runs: list[dict[str, float]]) -> dict[str, float]:
    """Per thread name, the median of its % of a core over the repeats (0 where a repeat had
    none of that name), largest first."""
    names = {name for run in runs for name in run}
    medians = {name: float(np.median([run.get(name, 0.0) for run in runs])) for name in names}
    return {name: round(share, 1) for name, share in sorted(medians.items(), key=lambda i: -i[1])}


def measure_emulator_cpu(quick: bool = False, folder: Path | None = None) -> dict:
    """`emulator_cpu_percent`: the sim process's CPU share of one core (median of the repeats)
    while a demo runs its trials, and `emulator_cpu_detail` with every repeat and the spread;
    and `cycle`, the behaviour cycle of the same demos' trials (bench/cycle.py)."""
    repeats = 1 if quick else 3
    with tempfile.TemporaryDirectory(prefix="bench-emulator-") as scratch:
        base = folder or Path(scratch)
        runs = [_one_demo(base / f"run{index}", DEMO_CONTACTS) for index in range(repeats)]
    percents = [100.0 * run["cpu_s"] / run["wall_s"] for run in runs]
    trials = [trial for run in runs for trial in run["trials"]]
    cycle = split_cycle(trials) | {
        "settle_s": CameraConfig().settle_s,  # the demo runs the camera service's default
        "camera_fps": SimConfig().camera_fps,  # the demo's sim and neck run their defaults
        "explore_step_mm": NeckConfig().explore_step_mm,
    }
    return {
        "cycle": cycle,
        "emulator_cpu_percent": round(float(np.median(percents)), 1),
        "emulator_cpu_detail": {
            "what": (
                f"CPU seconds of the `bellabot sim` process / wall seconds, from the rig up to "
                f"the last trial record of `bellabot demo --contacts {DEMO_CONTACTS} "
                f"--eval-contacts 0` (median of the repeats; 100 = one core)"
            ),
            "contacts": DEMO_CONTACTS,
            # The demo's sim runs its defaults: the world steps this often, waking once for
            # every frames_per_write of its steps (the board's frames written together).
            "step_hz": SimConfig().step_hz,
            "frames_per_write": SimConfig().frames_per_write,
            "repeats": [
                {
                    "cpu_percent": round(percent, 1),
                    "cpu_s": round(run["cpu_s"], 2),
                    "wall_s": round(run["wall_s"], 2),
                }
                for percent, run in zip(percents, runs, strict=True)
            ],
            "min_percent": round(min(percents), 1),
            "max_percent": round(max(percents), 1),
            "threads": _median_shares([run["threads"] for run in runs]),
        },
    }


def main() -> None:
    """`python -m bellabot.bench.emulator [--quick]`: the figures as one JSON line."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="one demo instead of three")
    args = parser.parse_args()
    sys.stdout.write(json.dumps(measure_emulator_cpu(args.quick)) + "\n")


if __name__ == "__main__":
    main()
