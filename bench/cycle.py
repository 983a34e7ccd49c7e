"""The behaviour cycle of the emulated demo, split into what the arm physically needs and the rest.

The emulator's benchmark (bench/emulator.py) runs short demos; every trial's record carries,
per phase, its time (`phase_s`) and the time its motions physically need at the commanded speeds
(`motion_s`: the moves' travel or turn over speed, the explore's advance until the contact).
The camera's settle after the orient (its config's `settle_s`: exposure and the arm coming to
rest) is physical too. The rest of each
phase, and of the cycle outside its phases, is software: waiting on messages and frames,
detection, capture, learning.
"""

from __future__ import annotations

import numpy as np


def _physical_s(trial: dict, phase: str, settle_s: dict[str, float]) -> float:
    """What the phase physically needed: its motion and settle, at most the phase itself."""
    needed = trial.get("motion_s", {}).get(phase, 0.0) + settle_s.get(phase, 0.0)
    return min(needed, trial["phase_s"].get(phase, 0.0))


def split_cycle(records: list[dict], settle_s: dict[str, float] | None = None) -> dict:
    """`cycle` of bench.json from the demo's trial records (successful training trials): per
    phase the median time, its physical part (motion, and the settle given per phase) and its
    software part; the software share of the summed cycles."""
    settle = settle_s or {}
    trials = [r for r in records if r.get("ok") and r.get("run_phase", "train") == "train"]
    if not trials:
        raise ValueError("no successful trial to split")
    phases = sorted({phase for trial in trials for phase in trial["phase_s"]})
    table = {}
    for phase in phases:
        total = np.array([t["phase_s"].get(phase, 0.0) for t in trials])
        physical = np.array([_physical_s(t, phase, settle) for t in trials])
        table[phase] = {
            "total_s": round(float(np.median(total)), 4),
            "physical_s": round(float(np.median(physical)), 4),
            "software_s": round(float(np.median(total - physical)), 4),
        }
    cycles = sum(t["cycle_s"] for t in trials)
    physical_total = sum(_physical_s(t, phase, settle) for t in trials for phase in t["phase_s"])
    return {
        "software_share": round(1.0 - physical_total / cycles, 4),
        "cycle_s": round(float(np.median([t["cycle_s"] for t in trials])), 4),
        "trials": len(trials),
        "phases": table,
        "what": (
            "software = cycle - the time the rig physically needs (moves at the commanded "
            "speeds, the explore's advance until the contact, the camera's settle); emulated "
            "demo, median per phase"
        ),
    }
