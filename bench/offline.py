"""Offline calibration throughput: contacts per second of the offline experiment, with the
paper's 8×8 fibres (`measure`) and per learner (`measure_by_learner`), and the wall time of
`bellabot compare` (`measure_compare`).

Run: `python -m bellabot.bench.offline [--contacts N] [--repeats R]`. Targets on the 2-core
reference machine: ≥ 5,000 contacts/s for `measure` (the paper's filter, its default run);
per learner ≥ 20,000 (paper) and ≥ 5,000 (geometry); compare ≤ 15 s. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bellabot.common.offline.experiment import ExperimentConfig, run_experiment, run_learner
from bellabot.common.science.geometry import WhiskerArray, load_array_spec

TARGET_CONTACTS_PER_SECOND = 5000.0
# Per learner (contacts/s), the targets: the paper's filter and the geometry learner.
TARGET_BY_LEARNER = {"paper": 20000.0, "geometry": 5000.0}
# `bellabot compare` with its defaults (every learner × scenario × 3 seeds), seconds.
TARGET_COMPARE_SECONDS = 15.0


def measure(contacts: int, repeats: int) -> dict:
    truth = WhiskerArray.from_spec(load_array_spec())
    rates = [
        run_experiment(ExperimentConfig(contacts=contacts, seed=seed), truth).contacts_per_second
        for seed in range(repeats)
    ]
    best = max(rates)
    return {
        "offline_contacts_per_second": {
            "median": statistics.median(rates),
            "best": best,
            "repeats": repeats,
            "contacts": contacts,
            "fibres": 64,
        },
        "target": TARGET_CONTACTS_PER_SECOND,
        "met": statistics.median(rates) >= TARGET_CONTACTS_PER_SECOND,
    }


def _spread(values: list[float]) -> dict[str, float | list[float]]:
    return {
        "median": statistics.median(values),
        "min": min(values),
        "max": max(values),
        "repeats": values,
    }


def learner_rate(name: str, contacts: int, seed: int, truth: WhiskerArray) -> float:
    """Contacts per second of one offline run (the experiment's defaults: morph 3, random
    protocol, every contact evaluated) with the named learner."""
    config = ExperimentConfig(contacts=contacts, seed=seed)
    return run_experiment(config, truth, run_learner(name, config, truth)).contacts_per_second


def measure_by_learner(quick: bool = False) -> dict:
    """`offline_contacts_per_second_by_learner`: the median over repeats (one seed each) per
    learner of TARGET_BY_LEARNER, and their repeats and spread in a detail dict."""
    contacts, repeats = (1000, 3) if quick else (3000, 5)
    truth = WhiskerArray.from_spec(load_array_spec())
    rates = {
        name: [learner_rate(name, contacts, seed, truth) for seed in range(repeats)]
        for name in TARGET_BY_LEARNER
    }
    medians = {name: statistics.median(values) for name, values in rates.items()}
    return {
        "offline_contacts_per_second_by_learner": medians,
        "offline_by_learner_detail": {
            "run": (
                "run_experiment with the experiment's defaults (morph 3, random protocol, "
                "map error evaluated after every contact), seeds 0..repeats-1; contacts/s "
                "from the run's own clock, the evaluation of every contact included"
            ),
            "contacts": contacts,
            "rates": {name: _spread(values) for name, values in rates.items()},
            "targets": TARGET_BY_LEARNER,
            "met": {name: medians[name] >= TARGET_BY_LEARNER[name] for name in medians},
        },
    }


def measure_compare(quick: bool = False) -> dict:
    """`compare_seconds`: wall time of `bellabot compare` with its defaults as a user runs it
    (a fresh process: start-up, the runs, compare.json, the figures and the report), into a
    temporary folder; the median of 3 runs. Quick: one run of one seed, which says the
    command works and how long a seed takes, not whether the target is met."""
    repeats = 1 if quick else 3
    one_seed = ["--seeds", "1"] if quick else []
    seconds = []
    with tempfile.TemporaryDirectory(prefix="bellabot-bench-compare-") as tmp:
        out = Path(tmp)
        command = [
            sys.executable,
            "-c",
            "from bellabot.services.cli.main import main; main()",
            "compare",
            "--out",
            str(out / "compare"),
            "--docs",
            str(out / "calibration.md"),
            *one_seed,
        ]
        for _ in range(repeats):
            started = time.perf_counter()
            subprocess.run(command, check=True, capture_output=True)
            seconds.append(time.perf_counter() - started)
    return {
        # A quick bench's one seed is not the run the target is set for: no figure for it.
        "compare_seconds": None if quick else statistics.median(seconds),
        "compare_detail": {
            "run": " ".join(
                ["bellabot compare --out TMP --docs TMP/calibration.md", *one_seed, "(defaults)"]
            ),
            "seconds": _spread(seconds),
            "statistic": "median of 3 runs" if repeats > 1 else "one run of one seed (quick)",
            "target": TARGET_COMPARE_SECONDS,
            "met": None if quick else statistics.median(seconds) <= TARGET_COMPARE_SECONDS,
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--contacts", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    result = measure(args.contacts, args.repeats)
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
