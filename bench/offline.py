"""Offline calibration throughput: contacts per second with the paper's 8×8 fibres.

Run: `python -m bellabot.bench.offline [--contacts N] [--repeats R]`. Target on the 2-core
reference machine: ≥ 5,000 contacts/s. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

from bellabot.common.offline.experiment import ExperimentConfig, run_experiment
from bellabot.common.science.geometry import WhiskerArray, load_array_spec

TARGET_CONTACTS_PER_SECOND = 5000.0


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--contacts", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    result = measure(args.contacts, args.repeats)
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
