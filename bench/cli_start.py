"""`cli_start_seconds`: wall time of `bellabot --help` and of every laptop verb's `--help` in a
fresh process (start-up and imports included), as a user types them; median of the repeats."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

from bellabot.bench.offline import _spread

# The commands timed: the root's help and the laptop's verbs (each loads only its own module).
LAPTOP_VERBS = ("list", "keys", "echo", "hz", "record", "replay", "recover", "report", "view")
COMMANDS = ("--help", *(f"{verb} --help" for verb in LAPTOP_VERBS))
TARGET_START_SECONDS = 0.5


def measure(quick: bool = False) -> dict:
    repeats = 1 if quick else 9
    seconds: dict[str, list[float]] = {}
    for command in COMMANDS:
        argv = [sys.executable, "-c", "from bellabot.services.cli.main import main; main()"]
        for _ in range(repeats):
            started = time.perf_counter()
            subprocess.run([*argv, *command.split()], check=True, capture_output=True)
            seconds.setdefault(command, []).append(time.perf_counter() - started)
    return {
        "cli_start_seconds": {name: statistics.median(runs) for name, runs in seconds.items()},
        "cli_start_detail": {
            "seconds": {name: _spread(runs) for name, runs in seconds.items()},
            "statistic": f"median of {repeats} runs" if repeats > 1 else "one run (quick)",
            "target": TARGET_START_SECONDS,
        },
    }
