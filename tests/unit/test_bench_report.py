"""docs/performance.md says, for every target a run misses, what bounds it in that run's own
figures; a met target gets no such line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bellabot.bench import report
from bellabot.bench.harness import cpu_by_thread_name

pytestmark = pytest.mark.unit

COMMITTED = Path(__file__).resolve().parents[2] / "docs" / "bench" / "bench.json"


def committed_bench() -> dict:
    return json.loads(COMMITTED.read_text())


def test_every_target_has_its_bound_named() -> None:
    assert {row["name"] for row in report.targets({})} == set(report.WHY_MISSED)


def test_each_missed_target_gets_a_line_with_figures_and_a_met_one_none() -> None:
    bench = committed_bench()
    bench["targets"] = report.targets(bench)
    for row in bench["targets"]:
        row["met"] = row["name"] != "whiskers service CPU at 500 Hz × 20"
    bench["stream"]["bare_publisher"] = {"cpu_percent": 3.7, "rate_hz": 500, "payload_bytes": 389}
    lines = [line for line in report.missed(bench) if line.startswith("- ")]
    assert len(lines) == 1
    assert "whiskers service CPU" in lines[0] and "3.7 %" in lines[0] and "389-byte" in lines[0]


def test_a_run_that_meets_every_target_has_no_such_section() -> None:
    bench = committed_bench()
    bench["targets"] = [row | {"met": True} for row in report.targets(bench)]
    assert report.missed(bench) == []
    assert "What bounds the missed targets" not in report.render(bench)


@pytest.mark.parametrize(
    ("repeats", "verdict"),
    [([4000.0, 6000.0], "the best repeat meets"), ([3000.0, 4000.0], "even the best repeat")],
)
def test_a_missed_rate_says_whether_load_or_code_is_to_blame(
    repeats: list[float], verdict: str
) -> None:
    bench = committed_bench()
    rates = bench["offline_by_learner_detail"]["rates"]["geometry"]
    rates.update(min=min(repeats), max=max(repeats), repeats=repeats)
    bench["offline_contacts_per_second_by_learner"]["geometry"] = min(repeats)
    bench["targets"] = report.targets(bench)
    line = next(line for line in report.missed(bench) if "geometry learner" in line)
    assert verdict in line


def test_a_missed_cycle_share_names_the_explores_step_and_the_frame_wait_is_physical() -> None:
    """The explore's stop waits for the step under way, which a rig's own arm sets: a missed
    share says so. The camera's next frame comes on the camera's clock: the cycle section counts
    it physical, at the rate named."""
    bench = committed_bench()
    bench["cycle"] |= {"camera_fps": 12.5, "explore_step_mm": 1.5}
    bench["targets"] = [
        row | {"met": row["name"] != "software share of the behaviour cycle"}
        for row in report.targets(bench)
    ]
    (line,) = [line for line in report.missed(bench) if line.startswith("- ")]
    assert "1.5 mm step" in line and "fps" not in line
    (intro,) = [line for line in report.cycle_section(bench) if "Software share" in line]
    assert "next frame at 12.5 fps" in intro


def test_a_missed_cycle_share_says_why_of_each_phase_it_names() -> None:
    """Each of the two phases with the most software gets its own reason, not another's."""
    bench = committed_bench()
    bench["cycle"]["phases"] = {
        "reset": {"total_s": 0.4, "physical_s": 0.3, "software_s": 0.1},
        "capture": {"total_s": 0.2, "physical_s": 0.15, "software_s": 0.05},
        "explore": {"total_s": 0.2, "physical_s": 0.19, "software_s": 0.01},
    }
    bench["targets"] = [
        row | {"met": row["name"] != "software share of the behaviour cycle"}
        for row in report.targets(bench)
    ]
    (line,) = [line for line in report.missed(bench) if line.startswith("- ")]
    assert "reset 0.1 s (the move's command" in line
    assert "capture 0.05 s (after the camera's frame" in line
    assert "explore" not in line and "MoveL" not in line


@pytest.mark.parametrize(
    ("plain_p50", "verdict"),
    [
        (
            2.0,
            "measured 2 ms, so the secured links' encryption and access checks at each end "
            "take 1.5 ms",
        ),
        (4.0, "no faster (4 ms)"),
    ],
)
def test_a_missed_p50_says_what_the_secured_links_cost(plain_p50: float, verdict: str) -> None:
    """The shipped path is secured; plain peers on the same run say how much of its p50 the
    TLS and access control take, or that they take none."""
    bench = committed_bench()
    bench["contact_to_command_ms"]["p50"] = 3.5  # 1.5 ms above the plain peers at 2
    bench["topology"]["contact_to_command_ms"]["peer"] = {"p50": plain_p50, "p99": 9.0}
    bench["targets"] = [
        row | {"met": row["name"] != "contact → command p50, shipped topology"}
        for row in report.targets(bench)
    ]
    (line,) = [line for line in report.missed(bench) if line.startswith("- ")]
    assert verdict in line


def test_a_missed_emulator_share_names_its_threads_by_what_they_do() -> None:
    bench = committed_bench()
    bench["emulator_cpu_detail"]["threads"] = {
        "sim-world": 20.0,
        "abb-logger": 5.0,
        "tx-0": 2.0,
        "python3": 1.0,
    }
    bench["emulator_real_time_factor"] = 20.0
    bench["targets"] = report.targets(bench)
    for row in bench["targets"]:
        row["met"] = row["name"] != "emulator CPU in the demo"
    (line,) = [line for line in report.missed(bench) if line.startswith("- ")]
    assert "the world thread (the 500 Hz step" in line and "20 %" in line
    assert "the ABB logger" in line and "5 %" in line
    assert "other threads 3 %" in line, "zenoh's and unnamed threads are summed"
    assert "took 4× that" in line, "20 % in the demo against 5 % alone"


def test_cpu_by_thread_name_sums_a_name_and_counts_a_new_thread_from_zero() -> None:
    before = {1: ("sim-world", 10.0), 2: ("tx-0", 1.0), 3: ("tx-1", 2.0)}
    after = {1: ("sim-world", 11.0), 2: ("tx-0", 1.5), 4: ("abb-logger", 0.25)}
    shares = cpu_by_thread_name(before, after, wall_s=5.0)
    assert shares == {"sim-world": 20.0, "tx-0": 10.0, "abb-logger": 5.0}
    assert list(shares) == ["sim-world", "tx-0", "abb-logger"], "largest first"
