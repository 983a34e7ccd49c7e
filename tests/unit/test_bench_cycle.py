"""The bench's cycle split (bench/cycle.py): software is each phase's time beyond what the arm
physically needs, and a phase with no motion is all software."""

from __future__ import annotations

import pytest

from bellabot.bench.cycle import split_cycle


def trial(explore: float, capture: float, cycle: float, ok: bool = True) -> dict:
    return {
        "ok": ok,
        "run_phase": "train",
        "cycle_s": cycle,
        "phase_s": {"explore": explore, "capture": capture},
        "motion_s": {"explore": 0.2, "capture": 0.0},
    }


def test_the_software_share_is_what_the_motions_do_not_explain() -> None:
    cycle = split_cycle([trial(0.25, 0.1, 0.4), trial(0.25, 0.1, 0.4), trial(9, 9, 99, False)])
    assert cycle["trials"] == 2
    assert cycle["software_share"] == pytest.approx(1 - 0.4 / 0.8)
    assert cycle["phases"]["explore"] == {
        "total_s": 0.25,
        "physical_s": 0.2,
        "software_s": 0.05,
    }
    assert cycle["phases"]["capture"]["software_s"] == 0.1


def test_a_motion_longer_than_its_phase_counts_as_the_phase() -> None:
    """A model of the arm slower than the arm is (a fake) never makes software negative."""
    record = trial(0.1, 0.1, 0.3)
    cycle = split_cycle([record])
    assert cycle["phases"]["explore"]["software_s"] == 0.0
    assert 0.0 <= cycle["software_share"] <= 1.0


def test_no_successful_trial_is_an_error_not_a_figure() -> None:
    with pytest.raises(ValueError, match="no successful trial"):
        split_cycle([trial(1, 1, 2, ok=False)])


def test_runs_combine_into_medians_with_their_spread_and_counts_stay_counts() -> None:
    from bellabot.bench.pipeline import combine_runs

    runs = [
        {"lat": {"p50": p50, "p99": p99, "n": 100}, "fan": [{"extra_subscribers": 4, "p50": p50,
         "p99": p99}], "bytes": 138}
        for p50, p99 in ((1.0, 3.0), (2.0, 9.0), (1.5, 4.0))
    ]  # fmt: skip
    combined = combine_runs(runs)
    assert combined["lat"]["p50"] == 1.5 and combined["lat"]["p99"] == 4.0
    assert combined["lat"]["spread"] == {"p50": [1.0, 2.0], "p99": [3.0, 9.0]}
    assert combined["lat"]["runs"][1] == {"p50": 2.0, "p99": 9.0}
    assert combined["lat"]["n"] == 100 and combined["fan"][0]["extra_subscribers"] == 4
    assert combined["bytes"] == 138
