"""`bellabot bench`: one run writes bench.json with every section the performance targets need,
and docs/performance.md is generated from it, never typed."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from bellabot.bench import report, stream
from bellabot.common.devices.sensor_board.emulator import MAX_CATCH_UP_FRAMES

REPO = Path(__file__).resolve().parents[2]
SIZES = ("64", "256", "1024", "4096")


@pytest.fixture(scope="module")
def quick_bench(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("bench")
    doc = out / "performance.md"
    done = subprocess.run(
        [sys.executable, "-m", "bellabot.services", "bench", "--quick", "--out", str(out),
         "--docs", str(doc)],
        capture_output=True, text=True, timeout=540,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads((out / "bench.json").read_text()), doc.read_text()


def finite_positive(value: object) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_bench_json_has_every_section(quick_bench) -> None:
    bench, _ = quick_bench
    for name in ("contact_to_command_ms", "zenoh_floor_ms", "contact_to_stop_ms"):
        stats = bench[name]
        assert stats["n"] >= 50, name
        assert 0 < stats["p50"] <= stats["p99"] <= stats["max"], (name, stats)
    # The latency excludes the detector's N samples, which are reported apart.
    detector = bench["detector_samples"]
    assert detector["n"] >= 1 and detector["wait_ms"]["p50"] > 0
    # The pipeline runs through the floor's processes and more: it cannot beat the floor.
    assert bench["contact_to_command_ms"]["p50"] > bench["zenoh_floor_ms"]["p50"]
    hops = bench["hops_ms"]
    contacts = bench["contact_to_command_ms"]["n"]
    # The map is off the path: the learner works the estimate out of the contact itself.
    assert list(hops) == ["detection → contact here", "contact → bias", "bias → orient command"]
    assert all(hop["n"] == contacts for hop in hops.values())
    assert finite_positive(bench["machine"]["reference_ms"])
    stream = bench["stream"]
    assert stream["rate_hz"] == 500 and stream["whiskers"] == 20
    assert stream["frames_received"] + stream["lost"] == stream["frames_sent"]
    assert finite_positive(stream["whiskers_cpu_percent"])
    assert stream["max_whiskers_zero_loss"] >= 20 and finite_positive(stream["headroom"])
    assert set(bench["learner_update_us"]) == set(SIZES)
    assert all(finite_positive(bench["learner_update_us"][size]) for size in SIZES)
    assert finite_positive(bench["offline_contacts_per_second"])
    assert finite_positive(bench["emulator_real_time_factor"])
    assert [p["extra_subscribers"] for p in bench["floor_with_subscribers_ms"]] == [1, 4, 16]
    topology = bench["topology"]
    # The shipped rig's way (its sensor PC's services peers over loopback TLS) is the one
    # the latency sections measure; the plain and client ways beside it.
    assert topology["default"] == "peer-tls"
    for mode in ("client", "peer", "client-tls", "peer-tls"):
        figure = topology["contact_to_command_ms"][mode]
        assert 0 < figure["p50"] <= figure["p99"], (mode, figure)
    assert finite_positive(bench["emulator_cpu_percent"])
    assert set(bench["offline_contacts_per_second_by_learner"]) == {"paper", "geometry"}
    assert all(finite_positive(v) for v in bench["offline_contacts_per_second_by_learner"].values())
    # A quick bench runs `compare` on one seed: timed, but no figure for the target.
    assert bench["compare_seconds"] is None
    assert finite_positive(bench["compare_detail"]["seconds"]["median"])
    cycle = bench["cycle"]
    assert 0 < cycle["software_share"] < 1 and cycle["phases"]
    for row in cycle["phases"].values():
        assert row["total_s"] >= row["physical_s"] >= 0 and row["software_s"] >= 0
    assert (
        bench["contact_to_command_ms"]["spread"]["p50"][0] <= bench["contact_to_command_ms"]["p50"]
    )
    assert {row["name"] for row in bench["targets"]} == {row["name"] for row in report.targets({})}
    unmeasured = {row["name"] for row in bench["targets"] if row["met"] is None}
    assert unmeasured == {"`bellabot compare`"}, "all but the one a quick bench cannot judge"


def test_the_report_is_generated_from_bench_json(quick_bench) -> None:
    bench, doc = quick_bench
    assert doc == report.render(bench)
    assert "| contact → orient command |" in doc and "quick run" in doc


def test_the_quick_bench_runs_one_and_two_rigs_on_one_router(quick_bench) -> None:
    """Each rig its own demo joined to one router: every contact of every rig heard with its
    bias, each rig's cycle, the router's CPU, and the report's section."""
    bench, doc = quick_bench
    scaling = bench["scaling"]
    contacts = scaling["contacts_per_rig"]
    assert [point["rigs"] for point in scaling["points"]] == [1, 2]
    for point in scaling["points"]:
        assert len(point["per_rig"]) == point["rigs"]
        for rig in point["per_rig"].values():
            assert rig["contact_to_bias_ms"]["n"] >= contacts
            assert finite_positive(rig["contact_to_bias_ms"]["p50"])
            assert finite_positive(rig["seconds_per_cycle"])
        assert finite_positive(point["router_cpu_percent_whole"])
    assert "## Several rigs on one router" in doc


def test_the_committed_report_is_the_committed_bench_json_rendered() -> None:
    committed = json.loads((REPO / "docs" / "bench" / "bench.json").read_text())
    assert (REPO / "docs" / "performance.md").read_text() == report.render(committed)
    assert committed["quick"] is False


POINT_FIELDS = {"whiskers", "rate_hz", "lost", "loss", "whiskers_cpu_percent"}


def test_the_quick_benchs_stream_accounts_for_every_frame_and_leaves_no_process(
    quick_bench,
) -> None:
    bench, _ = quick_bench
    left = subprocess.run(["pgrep", "-af", "bellabot.bench"], capture_output=True, text=True)
    assert left.stdout.strip() == "", f"processes the bench left running: {left.stdout}"
    section = bench["stream"]

    assert section["rate_hz"] == 500 and section["whiskers"] == 20
    assert section["cpu_target_percent"] == 8.0  # the target at 500 Hz × 20
    assert section["frames_received"] > 0
    assert section["frames_received"] + section["lost"] == section["frames_sent"]
    assert section["loss"] == section["lost"] / section["frames_sent"]
    # The window really is `seconds` of the board's output: no more than its rate allows.
    assert section["frames_sent"] <= 500 * section["seconds"] + MAX_CATCH_UP_FRAMES + 1
    assert section["whiskers_cpu_percent"] > 0
    assert section["detector_armed"]

    points = section["points"]
    assert points[0]["whiskers"] == 20 and points[0]["rate_hz"] == 500
    for point in points:
        assert set(point) >= POINT_FIELDS
        assert point["frames_received"] + point["lost"] == point["frames_sent"]
        assert point["loss"] == point["lost"] / point["frames_sent"]
    assert section["max_whiskers_zero_loss"] in {0, 20, *stream.QUICK_WHISKER_SWEEP}
    assert section["max_rate_hz_zero_loss"] in {0, 500, *stream.QUICK_RATE_SWEEP_HZ}
    assert section["headroom"] == max(
        section["max_whiskers_zero_loss"] / 20, section["max_rate_hz_zero_loss"] / 500
    )
    # The floor beside the service: a bare publisher of the same stream, in its own process.
    bare = section["bare_publisher"]
    assert bare["rate_hz"] == 500 and bare["payload_bytes"] == stream.stream_payload_bytes(20)
    assert 0 < bare["cpu_percent"] < 100 and bare["seconds"] > 0
