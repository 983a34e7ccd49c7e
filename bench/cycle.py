"""The behaviour cycle of the emulated demo, split into what the rig physically needs and the rest.

The emulator's benchmark (bench/emulator.py) runs short demos; every trial's record carries,
per phase, its time (`phase_s`) and the time the hardware physically needs in it (`motion_s`:
the moves' travel or turn over the commanded speeds, the explore's way to the contact at its speed,
the capture's wait for the camera's frame: its settle, then its next frame on its own clock).
The rest of each phase, and of the cycle outside its phases, is software: waiting on messages,
detection, decoding, learning.
"""

from __future__ import annotations

import numpy as np


def _physical_s(trial: dict, phase: str) -> float:
    """What the phase physically needed, at most the phase itself."""
    return min(trial.get("motion_s", {}).get(phase, 0.0), trial["phase_s"].get(phase, 0.0))


def split_cycle(records: list[dict]) -> dict:
    """`cycle` of bench.json from the demo's trial records (successful training trials): per
    phase the median time, its physical part and its software part; the software share of the
    summed cycles."""
    trials = [r for r in records if r.get("ok") and r.get("run_phase", "train") == "train"]
    if not trials:
        raise ValueError("no successful trial to split")
    phases = sorted({phase for trial in trials for phase in trial["phase_s"]})
    table = {}
    for phase in phases:
        total = np.array([t["phase_s"].get(phase, 0.0) for t in trials])
        physical = np.array([_physical_s(t, phase) for t in trials])
        table[phase] = {
            "total_s": round(float(np.median(total)), 4),
            "physical_s": round(float(np.median(physical)), 4),
            "software_s": round(float(np.median(total - physical)), 4),
        }
    cycles = sum(t["cycle_s"] for t in trials)
    physical_total = sum(_physical_s(t, phase) for t in trials for phase in t["phase_s"])
    return {
        "software_share": round(1.0 - physical_total / cycles, 4),
        "cycle_s": round(float(np.median([t["cycle_s"] for t in trials])), 4),
        "trials": len(trials),
        "phases": table,
        "what": (
            "software = cycle - the time the rig physically needs (moves at the commanded "
            "speeds, the explore's way to the contact at its speed, the camera's settle and next "
            "frame); emulated demo, median per phase"
        ),
    }
