"""`bellabot soak`: the demo's emulated rig run for N trials, each process sampled every K
trials (RSS, open files, threads, its logs' bytes) with the files the run keeps, and the report
of what a night does (`soak.json`, `soak.png`) judged against its targets (common/soak.py).

The rig is the demo's own launcher (`emulated_rig`); the sampler reads each child by the pid
its supervisor holds now, so a crashed and restarted service shows as a new life in the samples
(and its restarts), never as a gap that stops the sampling."""

from __future__ import annotations

import itertools
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import zenoh

from bellabot.common.science.learners.base import STATE_MAX_BYTES
from bellabot.common.soak import (
    MB,
    Bounds,
    ProcessSample,
    Sample,
    bytes_of,
    log_files,
    read_process,
    soak_report,
)
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import OrchestratorCommand, OrchestratorCtlMsg, Phase
from bellabot.services.launch.demo import (
    LEARNER_STATE_FILE,
    MISSES_FOLDER,
    RECORDS_FILE,
    RUN_FILE,
    DemoOptions,
    RunLog,
    control,
    emulated_rig,
)
from bellabot.services.launch.processes import LOG_BACKUPS, MAX_LOG_BYTES, PUMP_READ_BYTES
from bellabot.services.launch.supervisor import Supervisor

log = logging.getLogger("bellabot.soak")

REPORT_FILE = "soak.json"
FIGURE_FILE = "soak.png"
# The run keeps these (under the run folder), each sampled for its bytes.
STORES = {
    "records": RECORDS_FILE,
    "run_file": RUN_FILE,
    "learner_state": LEARNER_STATE_FILE,
    "misses": MISSES_FOLDER,
}
# A run whose last trial record is older than this has stalled (s): the soak stops and says so.
STALL_TIMEOUT_S = 300.0
# After the last trial, how long the orchestrator may take to say it is done (s).
DONE_TIMEOUT_S = 60.0

ProgressFn = Callable[[int, int, Sample], None]


@dataclass(frozen=True)
class SoakOptions:
    rig: DemoOptions
    trials: int
    every: int = 100
    warmup_trials: int | None = None
    stall_timeout_s: float = STALL_TIMEOUT_S

    @property
    def warmup(self) -> int:
        """Trials left out of the fit at the start of each process's life (default: a tenth of
        the run, and never the first sample, taken before any trial)."""
        if self.warmup_trials is not None:
            return self.warmup_trials
        return max(self.trials // 10, min(self.every, self.trials))


class Sampler:
    """Reads every child of the supervisor by its current pid, and the run's stores."""

    def __init__(self, supervisor: Supervisor, out: Path) -> None:
        self.supervisor = supervisor
        self.out = out
        self.started = time.monotonic()

    def sample(self, trial: int) -> Sample:
        processes = {}
        for child in self.supervisor.children:
            name = child.spec.name
            running = child.running
            reading = read_process(running.pid) if running is not None else None
            processes[name] = ProcessSample(
                **(reading.model_dump() if reading is not None else {}),
                log_bytes=bytes_of(log_files(self.supervisor.log_dir, name)),
                restarts=len(child.exits),
            )
        stores = {name: bytes_of([self.out / path]) for name, path in STORES.items()}
        return Sample(
            trial=trial,
            t_s=time.monotonic() - self.started,
            processes=processes,
            stores=stores,
        )


def bounds() -> Bounds:
    """The sizes the supervisor and the learner are configured to keep within."""
    return Bounds(
        log_bytes=(LOG_BACKUPS + 1) * (MAX_LOG_BYTES + PUMP_READ_BYTES),
        learner_state_bytes=STATE_MAX_BYTES,
    )


def run_soak(options: SoakOptions, ports: dict[str, int], on_progress: ProgressFn) -> dict:
    """Run the rig for options.trials trials, sampling every options.every; write the report
    and its figure into the run folder and return the report."""
    out = options.rig.out
    keys = RigKeys(options.rig.rig)
    run = RunLog()
    samples: list[Sample] = []
    problems: list[str] = []
    with emulated_rig(options.rig, ports, run) as (session, supervisor):
        sampler = Sampler(supervisor, out)
        samples.append(sampler.sample(0))
        on_progress(0, options.trials, samples[-1])
        reply = control(
            session,
            keys,
            OrchestratorCtlMsg(
                command=OrchestratorCommand.START,
                contacts=options.trials,
                protocol=options.rig.protocol.value,
                eval_contacts=0,
            ),
        )
        if not reply.ok:
            raise RuntimeError(f"the orchestrator refused to start: {reply.message}")
        try:
            problems += follow(run, sampler, samples, options, on_progress)
        except KeyboardInterrupt:
            # Ctrl-C: the samples so far are still a report (and the run a failed one).
            samples.append(sampler.sample(min(len(run.trials), options.trials)))
            problems.append(f"interrupted after {samples[-1].trial} trials")
        if problems:
            log.warning("soak: %s", "; ".join(problems))
        else:
            finish(session, keys, run, options.trials)
    report = soak_report(samples, options.warmup, bounds(), problems)
    report["every"] = options.every
    report["router"] = options.rig.router_endpoint
    (out / REPORT_FILE).write_text(json.dumps(report, indent=2) + "\n")
    plot_soak(samples, report, out / FIGURE_FILE)
    return report


def follow(
    run: RunLog,
    sampler: Sampler,
    samples: list[Sample],
    options: SoakOptions,
    on_progress: ProgressFn,
) -> list[str]:
    """Sample after every options.every trial records and after the last; what went wrong with
    the run itself (a fault, a stall), if anything."""
    next_at = min(options.every, options.trials)
    heard_at = time.monotonic()
    heard = 0
    while heard < options.trials:
        with run.condition:
            run.condition.wait_for(lambda n=next_at: len(run.trials) >= n or faulted(run), 1.0)
            now_heard = min(len(run.trials), options.trials)
            state = run.state
        if now_heard > heard:
            heard, heard_at = now_heard, time.monotonic()
        if heard >= next_at:
            samples.append(sampler.sample(heard))
            next_at = min(options.trials, (heard // options.every + 1) * options.every)
            on_progress(heard, options.trials, samples[-1])
        if state is not None and state.phase is Phase.FAULT:
            samples.append(sampler.sample(heard))
            return [f"the run faulted after {heard} trials: {state.message}"]
        if time.monotonic() - heard_at > options.stall_timeout_s:
            samples.append(sampler.sample(heard))
            return [
                f"the run stalled: no trial record for {options.stall_timeout_s:.0f} s "
                f"after {heard} trials"
            ]
    return []


def faulted(run: RunLog) -> bool:
    return run.state is not None and run.state.phase is Phase.FAULT


def ended(run: RunLog) -> bool:
    return run.state is not None and run.state.phase in (Phase.DONE, Phase.FAULT)


def finish(session: zenoh.Session, keys: RigKeys, run: RunLog, trials: int) -> None:
    """End the run once its N trials are in: one whose trials all succeeded has made its N
    contacts and is done by itself; one with failed trials is still going and is stopped."""
    with run.condition:
        succeeded = sum(record.ok for record in run.trials[:trials])
    if succeeded < trials:
        control(session, keys, OrchestratorCtlMsg(command=OrchestratorCommand.STOP))
    with run.condition:
        if not run.condition.wait_for(lambda: ended(run), timeout=DONE_TIMEOUT_S):
            log.warning("soak: the orchestrator did not end its run in %.0f s", DONE_TIMEOUT_S)


def plot_soak(samples: list[Sample], report: dict, path: Path) -> None:
    """One panel per quantity, a line per process; restarts marked where a pid changed."""
    panels = (
        ("RSS (MB)", lambda p: None if p.rss_bytes is None else p.rss_bytes / MB),
        ("open files", lambda p: p.open_files),
        ("threads", lambda p: p.threads),
        ("log bytes (MB)", lambda p: p.log_bytes / MB),
    )
    fig, axes = plt.subplots(3, 2, figsize=(12, 11), sharex=True)
    trials = [s.trial for s in samples]
    names = list(samples[0].processes)
    for axis, (title, value) in zip(axes.flat, panels, strict=False):
        for name in names:
            axis.plot(trials, [value(s.processes[name]) for s in samples], ".-", label=name)
        axis.set_title(title)
    store_axis, rate_axis = axes.flat[4], axes.flat[5]
    for store in STORES:
        store_axis.plot(trials, [s.stores.get(store, 0) / MB for s in samples], ".-", label=store)
    store_axis.set_title("kept by the run (MB)")
    store_axis.legend(fontsize=7)
    rated = [s for s in report["samples"] if s["trial_rate_per_min"] is not None]
    rate_axis.plot([s["trial"] for s in rated], [s["trial_rate_per_min"] for s in rated], ".-")
    rate_axis.set_title("trial rate (trials per minute, per window)")
    for name in names:
        for before, after in itertools.pairwise(samples):
            if after.processes[name].restarts > before.processes[name].restarts:
                for axis in axes.flat[:4]:
                    axis.axvline(after.trial, color="red", lw=0.6, ls="--")
                axes.flat[0].annotate(f"{name} restarted", (after.trial, 0), fontsize=7)
    axes.flat[0].legend(fontsize=7, ncol=3)
    for axis in axes[-1]:
        axis.set_xlabel("trials")
    verdict = "every target held" if report["held"] else "FAILED: " + "; ".join(report["failed"])
    fig.suptitle(f"bellabot soak, {report['trials']} trials: {verdict}"[:160], fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
