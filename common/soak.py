"""A night, measured (`bellabot soak`): what is sampled of each process of the rig (from /proc,
by pid) and of the files the run keeps, the growth per 1,000 trials fitted to those samples
after a warm-up, and the verdict on each target.

No zenoh and no plotting: reading /proc and file sizes is all it does outside its arguments, so
the fit and the verdicts are tested on synthetic series and the reading on a process of the
test's own."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

# Sizes in the report are in MB of 10^6 bytes (the targets' unit).
MB = 1_000_000
# The targets, per process, as growth per 1,000 trials fitted after the warm-up.
RSS_GROWTH_MB_PER_1000 = 5.0
# Open files and threads are counts that should not grow at all; a leak of one per 500 trials
# or faster fails.
FILES_GROWTH_PER_1000 = 2.0
THREADS_GROWTH_PER_1000 = 2.0
# A trial's record (one JSON line of records.jsonl) is at most this long: a TrialMsg with every
# field set and a 500-character reason is about 1.5 kB.
RECORD_MAX_BYTES = 4096
# A fit needs at least this many samples after the warm-up; fewer and it is not made.
MIN_FIT_SAMPLES = 3
# A growth target is judged on a fit over at least this many trials: a service's RSS moves by
# up to 1 MB between samples once warm (the camera's, over 200 trials of a soak), which over a
# shorter span would read as more than the 5 MB per 1,000 trials it is judged against.
MIN_JUDGED_SPAN_TRIALS = 500
# The quantities sampled per process, and the unit each is fitted in.
PROCESS_QUANTITIES = ("rss_bytes", "open_files", "threads", "log_bytes")


class ProcessReading(BaseModel):
    """One process as /proc shows it now."""

    pid: int
    rss_bytes: int
    open_files: int
    threads: int


class ProcessSample(BaseModel):
    """One child of the rig at one sample: its reading (all None while it is down, between a
    crash and its restart), its log files' bytes and how often it has exited so far."""

    pid: int | None = None
    rss_bytes: int | None = None
    open_files: int | None = None
    threads: int | None = None
    log_bytes: int = 0
    restarts: int = 0


class Sample(BaseModel):
    """The rig after `trial` trial records, `t_s` seconds into the run."""

    trial: int = Field(ge=0)
    t_s: float = Field(ge=0)
    processes: dict[str, ProcessSample]
    # Bytes of each file (or folder) the run keeps: records, run file, learner state, misses.
    stores: dict[str, int] = Field(default_factory=dict)


class Bounds(BaseModel):
    """The configured sizes the run's files must stay within."""

    # A child's logs: (backups + 1) files of max_bytes, each over by at most one pump read.
    log_bytes: int
    learner_state_bytes: int
    record_bytes: int = RECORD_MAX_BYTES


class Verdict(BaseModel):
    """One target for one process (or store): the figure, its limit, whether it held (None: not
    judged, the run was too short past its warm-up) and why, in words."""

    target: str
    subject: str
    value: float | None
    limit: float
    held: bool | None
    detail: str


def read_process(pid: int, proc: Path = Path("/proc")) -> ProcessReading | None:
    """RSS, open files and threads of a running process; None once it has exited (or is a
    zombie, which has no memory left to report)."""
    folder = proc / str(pid)
    try:
        status = (folder / "status").read_text()
        open_files = len(os.listdir(folder / "fd"))
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    if "VmRSS" not in fields:
        return None
    rss_kib = int(fields["VmRSS"].split()[0])
    return ProcessReading(
        pid=pid, rss_bytes=rss_kib * 1024, open_files=open_files, threads=int(fields["Threads"])
    )


def bytes_of(paths: Iterable[Path]) -> int:
    """The bytes of these files, and of every file under these folders; missing ones are 0."""
    total = 0
    for path in paths:
        if path.is_dir():
            total += bytes_of(path.iterdir())
            continue
        try:
            total += path.stat().st_size
        except FileNotFoundError:
            continue
    return total


def log_files(log_dir: Path, name: str) -> list[Path]:
    """A child's log and its rolled-over copies (`<name>.log`, `<name>.log.1`, …)."""
    return [log_dir / f"{name}.log", *sorted(log_dir.glob(f"{name}.log.*"))]


def growth_per_1000(trials: Sequence[float], values: Sequence[float]) -> float:
    """The slope of values over trials, per 1,000 trials, fitted robustly (Theil-Sen: the median
    of the slopes between every two samples), so a file open at the moment of one sample (a
    record being appended) or one burst of memory is no trend, while a steady leak is."""
    t = np.asarray(trials, float)
    v = np.asarray(values, float)
    first, second = np.triu_indices(len(t), k=1)
    spans = t[second] - t[first]
    usable = spans > 0
    slopes = (v[second] - v[first])[usable] / spans[usable]
    return float(np.median(slopes)) * 1000.0 if slopes.size else 0.0


def fitted_growth(
    samples: Sequence[Sample],
    name: str,
    quantity: str,
    warmup_trials: int,
    min_span_trials: int = 0,
) -> float | None:
    """The worst growth per 1,000 trials of one process's quantity over its lives: each run of
    one pid is fitted on its own, from warmup_trials after its first sample (a restarted process
    warms up again, and its fresh memory is no drop in a leak's slope). None if no life has
    MIN_FIT_SAMPLES samples past its warm-up spanning min_span_trials."""
    growths = []
    for life in lives(samples, name):
        start = life[0].trial
        points = [
            (s.trial, getattr(s.processes[name], quantity))
            for s in life
            if s.trial >= start + warmup_trials
        ]
        if len(points) >= MIN_FIT_SAMPLES and points[-1][0] - points[0][0] >= min_span_trials:
            growths.append(growth_per_1000(*zip(*points, strict=True)))
    return max(growths) if growths else None


def lives(samples: Sequence[Sample], name: str) -> list[list[Sample]]:
    """The samples of one process, split where its pid changed (a restart); samples taken while
    it was down belong to none."""
    runs: list[list[Sample]] = []
    for sample in samples:
        process = sample.processes.get(name)
        if process is None or process.pid is None or process.rss_bytes is None:
            continue
        if runs and runs[-1][-1].processes[name].pid == process.pid:
            runs[-1].append(sample)
        else:
            runs.append([sample])
    return runs


def trial_rates(samples: Sequence[Sample]) -> list[float | None]:
    """Trials per minute over the window ending at each sample (None for the first)."""
    rates: list[float | None] = [None]
    for before, after in itertools.pairwise(samples):
        seconds = after.t_s - before.t_s
        rates.append((after.trial - before.trial) / seconds * 60.0 if seconds > 0 else None)
    return rates


def verdicts(samples: Sequence[Sample], warmup_trials: int, bounds: Bounds) -> list[Verdict]:
    """Every target, per process and per store."""
    found: list[Verdict] = []
    names = list(samples[0].processes) if samples else []
    fitted = (
        ("rss", "rss_bytes", RSS_GROWTH_MB_PER_1000 * MB, "MB", MB),
        ("open files", "open_files", FILES_GROWTH_PER_1000, "files", 1),
        ("threads", "threads", THREADS_GROWTH_PER_1000, "threads", 1),
    )
    for name in names:
        for target, quantity, limit, unit, scale in fitted:
            growth = fitted_growth(samples, name, quantity, warmup_trials, MIN_JUDGED_SPAN_TRIALS)
            found.append(growth_verdict(target, name, growth, limit, unit, scale, warmup_trials))
        largest = max(s.processes[name].log_bytes for s in samples)
        found.append(bound_verdict("logs", name, largest, bounds.log_bytes, "its logs at most"))
    if samples:
        last = samples[-1]
        records = last.stores.get("records", 0)
        per_trial = records / last.trial if last.trial else 0.0
        found.append(
            bound_verdict(
                "records", "records", per_trial, bounds.record_bytes, "bytes per trial record"
            )
        )
        state = max(s.stores.get("learner_state", 0) for s in samples)
        found.append(
            bound_verdict("learner state", "learner", state, bounds.learner_state_bytes, "bytes")
        )
    return found


def growth_verdict(
    target: str,
    name: str,
    growth: float | None,
    limit: float,
    unit: str,
    scale: float,
    warmup_trials: int,
) -> Verdict:
    if growth is None:
        return Verdict(
            target=target,
            subject=name,
            value=None,
            limit=limit / scale,
            held=None,
            detail=(
                f"not judged: no {MIN_FIT_SAMPLES} samples spanning {MIN_JUDGED_SPAN_TRIALS} "
                f"trials past the warm-up of {warmup_trials} trials"
            ),
        )
    return Verdict(
        target=target,
        subject=name,
        value=growth / scale,
        limit=limit / scale,
        held=growth <= limit,
        detail=f"{growth / scale:+.2f} {unit} per 1,000 trials (limit {limit / scale:g})",
    )


def bound_verdict(target: str, subject: str, value: float, limit: float, what: str) -> Verdict:
    return Verdict(
        target=target,
        subject=subject,
        value=value,
        limit=limit,
        held=value <= limit,
        detail=f"{value:,.0f} {what} (bound {limit:,.0f})",
    )


def failed(found: Iterable[Verdict]) -> list[Verdict]:
    return [verdict for verdict in found if verdict.held is False]


def growth_table(samples: Sequence[Sample], warmup_trials: int) -> dict[str, dict]:
    """Per process, each quantity's growth per 1,000 trials (memory and logs in MB)."""
    table: dict[str, dict] = {}
    for name in samples[0].processes if samples else []:
        row: dict[str, float | int | None] = {}
        for quantity in PROCESS_QUANTITIES:
            growth = fitted_growth(samples, name, quantity, warmup_trials)
            scale = MB if quantity.endswith("_bytes") else 1
            key = quantity.replace("_bytes", "_mb")
            row[key] = None if growth is None else growth / scale
        table[name] = row
    return table


def stores_growth(samples: Sequence[Sample], warmup_trials: int) -> dict[str, float | None]:
    """Each store's bytes per trial, fitted after the warm-up (how a longer night fills it)."""
    points = [s for s in samples if s.trial >= warmup_trials]
    names = sorted({name for s in samples for name in s.stores})
    if len(points) < MIN_FIT_SAMPLES:
        return dict.fromkeys(names)
    trials = [s.trial for s in points]
    return {
        name: growth_per_1000(trials, [s.stores.get(name, 0) for s in points]) / 1000.0
        for name in names
    }


def restarts(samples: Sequence[Sample]) -> dict[str, dict]:
    """Each process that exited during the soak: how often (the supervisor's count), and the
    trial of the first sample of each new life (a new pid)."""
    found = {}
    for name in samples[0].processes if samples else []:
        exits = samples[-1].processes[name].restarts
        later_lives = [life[0].trial for life in lives(samples, name)[1:]]
        if exits or later_lives:
            found[name] = {"exits": exits, "new_life_at_trials": later_lives}
    return found


def soak_report(
    samples: Sequence[Sample],
    warmup_trials: int,
    bounds: Bounds,
    run_problems: Sequence[str] = (),
) -> dict:
    """The whole report: samples (with each window's trial rate), growth per process, verdicts,
    and whether every target held. run_problems (a run that faulted or stalled) fail it too."""
    found = verdicts(samples, warmup_trials, bounds)
    bad = failed(found)
    rates = trial_rates(samples)
    measured = [rate for rate in rates if rate is not None]
    return {
        "trials": samples[-1].trial if samples else 0,
        "warmup_trials": warmup_trials,
        "samples": [
            {**sample.model_dump(), "trial_rate_per_min": rate}
            for sample, rate in zip(samples, rates, strict=True)
        ],
        "growth_per_1000_trials": growth_table(samples, warmup_trials),
        "store_bytes_per_trial": stores_growth(samples, warmup_trials),
        "restarts": restarts(samples),
        "trial_rate_per_min": {
            "first": measured[0] if measured else None,
            "last": measured[-1] if measured else None,
            "overall": (
                samples[-1].trial / samples[-1].t_s * 60.0
                if samples and samples[-1].t_s > 0
                else None
            ),
        },
        "bounds": bounds.model_dump(),
        "verdicts": [verdict.model_dump() for verdict in found],
        "problems": list(run_problems),
        "held": not bad and not run_problems,
        "failed": [f"{v.target} of {v.subject}: {v.detail}" for v in bad] + list(run_problems),
    }
