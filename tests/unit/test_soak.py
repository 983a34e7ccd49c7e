"""`bellabot soak`'s pure parts: reading a process from /proc (one the test starts, whose memory,
files and threads it sets), the growth fit and the verdicts on synthetic series whose growth is
known, and the report."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from support import wait_until

from bellabot.common.soak import (
    MB,
    RSS_GROWTH_MB_PER_1000,
    Bounds,
    ProcessSample,
    Sample,
    bytes_of,
    fitted_growth,
    growth_per_1000,
    log_files,
    read_process,
    soak_report,
    verdicts,
)
from bellabot.services.launch import processes
from bellabot.services.launch.demo import DemoOptions
from bellabot.services.launch.processes import CollectedLines
from bellabot.services.launch.soak import SoakOptions

BOUNDS = Bounds(log_bytes=60 * MB, learner_state_bytes=16 * MB)

# A child that holds what it is told to, one line at a time, and says "ok" after each.
HOLDER = """
import sys, threading
held, stop = [], threading.Event()
for line in sys.stdin:
    what, count = line.split()
    for _ in range(int(count)):
        if what == "mb":
            held.append(b"x" * 1_000_000)
        elif what == "file":
            held.append(open(sys.executable, "rb"))
        elif what == "thread":
            thread = threading.Thread(target=stop.wait, daemon=True)
            thread.start()
            held.append(thread)
    print("ok", flush=True)
"""


def samples_of(
    series: dict[str, list[float]],
    every: int = 100,
    pids: list[int] | None = None,
    quantity: str = "rss_bytes",
) -> list[Sample]:
    """Samples every `every` trials of processes whose `quantity` follows the given series (the
    others constant), each with the given pid per sample (one life if None)."""
    length = len(next(iter(series.values())))
    found = []
    for index in range(length):
        processes_now = {}
        for name, values in series.items():
            reading = {"rss_bytes": 100 * MB, "open_files": 20, "threads": 12}
            reading[quantity] = int(values[index])
            pid = pids[index] if pids is not None else 1000
            processes_now[name] = ProcessSample(pid=pid, **reading)
        found.append(
            Sample(trial=index * every, t_s=index * every * 1.2, processes=processes_now, stores={})
        )
    return found


def leak(mb_per_1000: float, trials: int = 2000, every: int = 100, seed: int = 0) -> list[float]:
    """RSS from 150 MB growing by mb_per_1000 per 1,000 trials, with ±1 MB of noise."""
    noise = np.random.default_rng(seed).uniform(-1, 1, trials // every + 1)
    steps = np.arange(0, trials + 1, every)
    return list((150 + mb_per_1000 * steps / 1000 + noise) * MB)


def by_target(found, target: str, subject: str):
    (verdict,) = [v for v in found if v.target == target and v.subject == subject]
    return verdict


def test_a_process_read_from_proc_shows_the_memory_files_and_threads_it_holds() -> None:
    output = CollectedLines("holder")
    child = processes.start([sys.executable, "-c", HOLDER], output, talk=True)
    try:

        def hold(what: str, count: int) -> None:
            child.process.stdin.write(f"{what} {count}\n")
            child.process.stdin.flush()
            assert child.process.stdout.readline().strip() == "ok"

        hold("mb", 0)
        before = read_process(child.pid)
        hold("mb", 60)
        hold("file", 7)
        hold("thread", 3)
        after = read_process(child.pid)
    finally:
        child.stop()
        output.finish(5.0)
    assert before is not None and after is not None
    assert after.pid == child.pid
    assert after.open_files - before.open_files == 7
    assert after.threads - before.threads == 3
    assert after.rss_bytes - before.rss_bytes >= 60 * MB


def test_a_process_that_has_exited_reads_as_none_zombie_or_reaped() -> None:
    output = CollectedLines("quitter")
    child = processes.start([sys.executable, "-c", "pass"], output)
    status = Path(f"/proc/{child.pid}/status")
    try:
        assert wait_until(lambda: "State:\tZ" in status.read_text(), timeout_s=10.0)
        assert read_process(child.pid) is None
    finally:
        child.stop()
        output.finish(5.0)
    assert read_process(child.pid) is None


def test_a_leak_above_the_target_fails_and_one_below_holds() -> None:
    samples = samples_of({"map": leak(6.0), "learner": leak(4.0), "camera": leak(0.0)})
    found = verdicts(samples, warmup_trials=200, bounds=BOUNDS)
    assert by_target(found, "rss", "map").held is False
    assert by_target(found, "rss", "map").value == pytest.approx(6.0, abs=0.5)
    assert by_target(found, "rss", "learner").held is True
    assert by_target(found, "rss", "learner").value == pytest.approx(4.0, abs=0.5)
    assert by_target(found, "rss", "camera").held is True
    report = soak_report(samples, 200, BOUNDS)
    assert report["held"] is False
    assert [line.split(":")[0] for line in report["failed"]] == ["rss of map"]


def test_the_warm_up_is_left_out_of_the_fit() -> None:
    """30 MB taken over the first few hundred trials (caches, buffers, arenas filling), level
    after: no leak once the warm-up is left out, a failed target if it is not."""
    trials = np.arange(0, 2001, 100)
    warming = (150 + 30 * (1 - np.exp(-trials / 300))) * MB
    samples = samples_of({"orchestrator": list(warming)})
    after = fitted_growth(samples, "orchestrator", "rss_bytes", warmup_trials=200)
    assert after is not None and after < RSS_GROWTH_MB_PER_1000 * MB
    whole = fitted_growth(samples, "orchestrator", "rss_bytes", warmup_trials=0)
    assert whole is not None and whole > RSS_GROWTH_MB_PER_1000 * MB


def test_one_burst_is_no_trend_and_a_steady_leak_is() -> None:
    burst = [150 * MB] * 21
    burst[12] = 170 * MB  # 20 MB held at the moment of one sample, given back by the next
    assert fitted_growth(samples_of({"map": burst}), "map", "rss_bytes", 0) == 0.0
    steady = [150 * MB + 6 * t * 1000 for t in range(0, 2001, 100)]
    assert fitted_growth(samples_of({"map": steady}), "map", "rss_bytes", 0) == 6 * MB


def test_a_restart_does_not_hide_a_leak_and_shows_in_the_report() -> None:
    """10 MB per 1,000 trials, then a crash at trial 1,000 and a fresh process that leaks
    alike: a fit over the whole series would see little growth (the restart drops the memory
    back), each life fitted on its own sees the leak."""
    trials = np.arange(0, 2001, 100)
    rss = [(150 + 10 * (t if t < 1000 else t - 1000) / 1000) * MB for t in trials]
    pids = [1000 if t < 1000 else 2000 for t in trials]
    samples = samples_of({"map": rss}, pids=pids)
    for sample in samples[10:]:
        sample.processes["map"].restarts = 1
    assert growth_per_1000(trials, rss) < RSS_GROWTH_MB_PER_1000 * MB
    growth = fitted_growth(samples, "map", "rss_bytes", warmup_trials=200)
    assert growth == pytest.approx(10 * MB)
    report = soak_report(samples, 200, BOUNDS)
    assert report["restarts"] == {"map": {"exits": 1, "new_life_at_trials": [1000]}}
    assert "rss of map" in report["failed"][0]


def test_samples_while_a_process_is_down_belong_to_no_life() -> None:
    samples = samples_of({"camera": leak(0.0)})
    samples[10].processes["camera"] = ProcessSample(log_bytes=100, restarts=1)
    for sample in samples[11:]:
        sample.processes["camera"].pid = 2000
        sample.processes["camera"].restarts = 1
    report = soak_report(samples, 200, BOUNDS)
    assert report["restarts"] == {"camera": {"exits": 1, "new_life_at_trials": [1100]}}
    assert report["held"] is True, report["failed"]
    assert report["samples"][10]["processes"]["camera"]["rss_bytes"] is None


@pytest.mark.parametrize(
    ("quantity", "series", "held"),
    [
        ("open_files", [20 + t // 100 for t in range(0, 2001, 100)], False),  # 10 per 1,000
        ("open_files", [20 + (t // 100) % 2 for t in range(0, 2001, 100)], True),  # flickers
        # The orchestrator's files over 200 trials of a soak, sampled every 10: 3 samples near
        # the end caught the file it opens for a moment every trial (a least-squares fit made
        # that +2.1 per 1,000).
        ("open_files", [24] * 12 + [25, 24, 25, 24, 24, 24, 24, 25, 24], True),
        ("threads", [12 + t // 400 for t in range(0, 2001, 100)], False),  # 2.5 per 1,000
        ("threads", [12, 14, 13, 12, 13, 14, 12, 12, 13, 12, 14, 13, 12, 13, 12, 12], True),
    ],
)
def test_files_and_threads_must_stay_flat(quantity: str, series: list[int], held: bool) -> None:
    samples = samples_of({"neck": series}, quantity=quantity)
    target = {"open_files": "open files", "threads": "threads"}[quantity]
    assert by_target(verdicts(samples, 200, BOUNDS), target, "neck").held is held


def test_a_short_run_reports_its_first_and_last_sample_and_judges_no_growth() -> None:
    samples = samples_of({"map": leak(50.0, trials=50, every=50)}, every=50)
    report = soak_report(samples, 5, BOUNDS)
    assert [s["trial"] for s in report["samples"]] == [0, 50]
    assert by_target(verdicts(samples, 5, BOUNDS), "rss", "map").held is None
    assert report["growth_per_1000_trials"]["map"]["rss_mb"] is None
    assert report["held"] is True


def test_the_trial_rate_is_each_windows_trials_per_minute() -> None:
    samples = samples_of({"map": leak(0.0, trials=300)})
    samples[2].t_s, samples[3].t_s = 240.0, 300.0  # the third window twice as fast
    rates = [s["trial_rate_per_min"] for s in soak_report(samples, 0, BOUNDS)["samples"]]
    assert rates[0] is None
    assert rates[1:] == pytest.approx([50.0, 100 / (240 - 120) * 60, 100.0])


def test_logs_beyond_their_bound_and_oversized_records_fail(tmp_path: Path) -> None:
    (tmp_path / "map.log").write_bytes(b"x" * 300)
    (tmp_path / "map.log.1").write_bytes(b"x" * 500)
    (tmp_path / "map.log.2").write_bytes(b"x" * 500)
    (tmp_path / "mapper.log").write_bytes(b"x" * 999)  # another child's
    files = log_files(tmp_path, "map")
    assert [path.name for path in files] == ["map.log", "map.log.1", "map.log.2"]
    samples = samples_of({"map": leak(0.0, trials=300)})
    for sample in samples:
        sample.processes["map"].log_bytes = bytes_of(files)
        sample.stores = {"records": 900 * sample.trial, "learner_state": 3000}
    tight = Bounds(log_bytes=1000, learner_state_bytes=2999, record_bytes=800)
    found = verdicts(samples, 0, tight)
    assert by_target(found, "logs", "map").held is False
    assert by_target(found, "logs", "map").value == 1300
    assert by_target(found, "records", "records").held is False
    assert by_target(found, "learner state", "learner").held is False
    assert not [v for v in verdicts(samples, 0, BOUNDS) if v.held is False]


def test_bytes_of_counts_folders_and_skips_missing_files(tmp_path: Path) -> None:
    (tmp_path / "misses").mkdir()
    (tmp_path / "misses" / "trial-1.jpg").write_bytes(b"x" * 10)
    (tmp_path / "misses" / "trial-2.jpg").write_bytes(b"x" * 15)
    (tmp_path / "run.json").write_bytes(b"x" * 7)
    assert bytes_of([tmp_path / "misses", tmp_path / "run.json", tmp_path / "gone"]) == 32


def test_a_fit_over_too_few_trials_is_reported_but_not_judged() -> None:
    """300 trials sampled every 10: a level series that steps up by 1.5 MB halfway (the camera's
    RSS moved by 1 MB between samples in a soak) reads as a leak of more than 5 MB per 1,000
    trials; it is in the growth table, not in a verdict."""
    rss = [150 * MB] * 16 + [int(151.5 * MB)] * 15
    samples = samples_of({"camera": rss}, every=10)
    report = soak_report(samples, 30, BOUNDS)
    assert report["growth_per_1000_trials"]["camera"]["rss_mb"] > RSS_GROWTH_MB_PER_1000
    assert by_target(verdicts(samples, 30, BOUNDS), "rss", "camera").held is None
    assert report["held"] is True


@pytest.mark.parametrize(
    ("trials", "every", "warmup"), [(2000, 100, 200), (200, 10, 20), (6, 3, 3), (50, 100, 50)]
)
def test_the_default_warm_up_is_a_tenth_and_never_takes_the_sample_before_the_run(
    trials: int, every: int, warmup: int
) -> None:
    assert SoakOptions(rig=DemoOptions(), trials=trials, every=every).warmup == warmup
