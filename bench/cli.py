"""`bellabot bench --out DIR`: every benchmark in one run, bench.json and docs/performance.md (the
command line is services/cli/bench.py's, which imports this module when the command runs)."""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
import platform
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
from rich.console import Console

from bellabot.bench import report

console = Console(stderr=True)


# The reference workload's size: Python arithmetic and small NumPy calls, the shape of this
# stack's own work: tens of milliseconds on the 2-core machines this project runs on.
REFERENCE_LOOPS = 200_000
REFERENCE_NUMPY_CALLS = 20_000
REFERENCE_REPEATS = 5


def reference_ms() -> float:
    """The fastest of a few runs of a fixed piece of CPU work (ms): the same code on a slower
    machine (or a busy host under a virtual one) takes longer, so runs on different days can
    be told apart from changes in the code."""
    best = math.inf
    for _ in range(REFERENCE_REPEATS):
        started = time.perf_counter()
        total = 0
        for i in range(REFERENCE_LOOPS):
            total += i * i % 7
        values = np.ones(64)
        for _ in range(REFERENCE_NUMPY_CALLS):
            values = np.sqrt(values * 1.0001)
        best = min(best, time.perf_counter() - started)
    return round(best * 1e3, 1)


def machine() -> dict[str, object]:
    return {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "zenoh": version("eclipse-zenoh"),
        "platform": platform.platform(),
        "reference_ms": reference_ms(),
    }


def run_all(quick: bool, say) -> dict:
    """Every section of bench.json; the targets table is derived from them."""
    # Imported here: the measurements load the emulator, which no other command needs (a
    # service process started by `bellabot run` must not load it: the learner is blind).
    from bellabot.bench import cli_start, emulator, micro, offline, pipeline, scaling, stream

    started = time.monotonic()
    bench: dict = {"machine": machine(), "quick": quick}
    say("learner step, offline calibration, emulator")
    bench.update(micro.measure_learner(quick=quick))
    bench.update(micro.measure_offline(quick=quick))
    bench.update(offline.measure_by_learner(quick=quick))
    say("bellabot compare")
    bench.update(offline.measure_compare(quick=quick))
    say("the command line's start")
    bench.update(cli_start.measure(quick=quick))
    bench.update(micro.measure_emulator(quick=quick))
    say("the whisker stream")
    bench.update(stream.measure(say, quick=quick))
    say("contact → command, and the zenoh floor, as clients and as peers")
    bench.update(pipeline.measure(say, quick=quick))
    say("the emulator's share of a core in the demo, and the behaviour cycle")
    bench.update(emulator.measure_emulator_cpu(quick=quick))
    say("several rigs on one router")
    bench.update(scaling.measure(say, quick=quick))
    # Again at the end: other load on the host that came during the run shows here.
    bench["machine"]["reference_ms_end"] = reference_ms()
    bench["targets"] = report.targets(bench)
    bench["seconds"] = round(time.monotonic() - started, 1)
    return bench


def run_bench(out: Path, docs: Path | None, quick: bool) -> None:
    """`bellabot bench`: every benchmark, bench.json in `out`, the Markdown report at `docs`."""
    out.mkdir(parents=True, exist_ok=True)
    # The emulated devices in this process log every connection; the bench speaks for itself.
    logging.getLogger("bellabot").setLevel(logging.WARNING)
    with console.status("benchmarking") as status:
        result = run_all(quick, lambda text: status.update(f"benchmarking: {text}"))
    (out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    if docs is not None and docs.name:
        report.write(result, docs)
    for row in result["targets"]:
        mark = {True: "[green]met[/]", False: "[red]MISSED[/]", None: "not measured"}[row["met"]]
        measured = report.fmt(row["measured"])
        console.print(f"{row['name']}: {measured} {row['unit']} (target {row['target']}) {mark}")
    console.print(
        f"bench.json in {out}/"
        + (f", report {docs}" if docs is not None and docs.name else "")
        + f" ({result['seconds']:.0f} s)",
        highlight=False,
    )
