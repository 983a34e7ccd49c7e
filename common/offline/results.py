"""Writing a run's results: trials.csv, summary.json and the figures, the same for every mode."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from bellabot.common.offline.experiment import ExperimentResult
from bellabot.common.offline.figures import plot_calibration, plot_learning

TRIALS_HEADER = (
    "index",
    "whisker",
    "error_x_mm",
    "error_y_mm",
    "rms_all_mm",
    "rms_inner_mm",
    "rms_outer_mm",
)


def write_results(result: ExperimentResult, out_dir: Path, mode: str = "offline") -> dict:
    """Write everything a run produces into out_dir and return the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with (out_dir / "trials.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(TRIALS_HEADER)
        for trial in result.trials:
            writer.writerow(
                [
                    trial.index,
                    trial.whisker,
                    f"{trial.error_mm[0]:.4f}",
                    f"{trial.error_mm[1]:.4f}",
                    f"{trial.rms_mm['all']:.4f}",
                    f"{trial.rms_mm['inner']:.4f}",
                    f"{trial.rms_mm['outer']:.4f}",
                ]
            )
    summary = result.summary(mode)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_calibration(result, out_dir / "calibration.png")
    plot_learning(result, out_dir / "learning.png")
    return summary
