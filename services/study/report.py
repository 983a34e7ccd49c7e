"""The compare study's report, `docs/calibration.md`, rendered from what the study returned.

Every number in it comes from the rows, and so does every verdict: each sentence that says how
the learners compare is chosen by a condition computed on the rows (the thresholds of
`report_discussion`, which writes the discussion; `report_format` writes the numbers and tables),
and where the condition does not hold the report says what does instead. Nothing is typed by
hand, not even what each learner is: its registration and its own `describe()` say that.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bellabot.common.offline.scenarios import REPLACED_WHISKER, get_scenario
from bellabot.common.science.learners import DEFAULT_LEARNER
from bellabot.common.science.learners import describe_learner as role_and_description
from bellabot.common.science.sensory_map import MapParams
from bellabot.services.study.active import EARLY_CONTACTS, REACH_FACTOR
from bellabot.services.study.report_discussion import SAME_START_MM, discussion
from bellabot.services.study.report_format import (
    best_of,
    first_at_most,
    fmt_contacts,
    fmt_mm,
    listed,
    md_table,
    median_of,
    protocols,
    whisker_span,
)
from bellabot.services.study.runs import (
    BETA,
    DEFINITIONS,
    MILESTONES,
    PROTOCOL_SCENARIO,
    RADIAL_SCENARIOS,
    TARGET_RATIO,
    TARGET_RECOVERY_CONTACTS,
    base_rows,
    default_truth,
    group_rows,
    mean_field,
    median_milestone,
    target_claims,
)


def describe_learner(name: str, params: MapParams, depth_mm: float) -> str:
    """One line about a learner, its role and its own description (`Learner.describe`), read
    off the one the registry builds for the study (not typed twice)."""
    return role_and_description(
        name, params, BETA, orient_depth_mm=depth_mm, assumed=default_truth()
    )


# The map error's definition, said once for every figure on the page (the recorder's docstring
# says the same for the code: bellabot.common.offline.recorder).
WHAT_THE_MAP_ERROR_MEASURES = [
    "## What the map error measures",
    "",
    "Every run here is scored in the one world the rig runs in "
    "(`bellabot.common.science.world`): an 8 mm ball, placed for whisk angles within the "
    "whisk range less 8° (±12° on the default head), contacts between 90 % and 100 % of the "
    "shaft, and an orient made from the recoiled pose (10 mm back along the head's axis), as "
    "the orchestrator makes it. A whisker's **map error** is the RMS, over whisk angles "
    "spanning that placement range, of the distance between the calibrated estimate (assumed "
    "tip + bias) and the map point whose orient centres the ball touching the whisker's real "
    "tip: the ball's centre is one radius off the tip on the sweep side, and the target is "
    "`World.ideal_map_point` of it. Group figures (all, inner, outer) are the RMS of the "
    "per-whisker errors. A ball the oriented camera cannot see teaches nothing and is counted "
    "unseen. The **orient error** is what a lab can measure without ground truth: the camera's "
    "|e| over frozen contacts (learning off) before and after the training "
    "(`bellabot experiment --eval-contacts N`), the contacts after standing at the same "
    "placements, in the same order, as those before (the camera's noise drawn anew): "
    "summary.json's `orient_error_mm.paired` is |e| after − before per placement, its median "
    "and a bootstrap 95 % interval of the median (2,000 resamples), over the pairs the camera "
    "saw in both phases (`dropped`: the others). Beside it, `orient_error_mm.camera_floor_mm` "
    "(median, p90) is a perfect map's orient error at the same placements, each orient aimed "
    "at the ideal map point of its ball: the camera's own error, which no map removes "
    "(offline: its noise, σ per axis, median σ√(2 ln 2); on the rig, `bellabot demo`: the "
    "camera service's detector on the emulated camera's frame of each frozen ball on the "
    "optical axis). trials.csv has a row per contact in the order met: `phase` (before, "
    "training, after; a frozen row's index counts within its phase and its map error is the "
    "map's then), `angle_deg` (the placement's whisk angle; on the rig the contact's as "
    "detected), `radius_true_mm` (the real distance from the base: offline the placement's "
    "fraction of the real shaft, on the rig the emulator's true contact) and `radius_est_mm` "
    "(the radial estimate), empty where not known.",
    "",
]


def render_markdown(result: dict[str, Any], figures: dict[str, str]) -> str:
    """The report, generated from compare.json: tables, figures, verdicts and discussion."""
    rows = base_rows(result)
    settings = result["settings"]
    learners, scenarios = settings["learners"], settings["scenarios"]
    seeds = settings["seeds"]
    new = [name for name in learners if name != DEFAULT_LEARNER]
    finals = {s: {name: mean_field(rows, s, name) for name in learners} for s in scenarios}
    outers = {
        s: {name: mean_field(rows, s, name, "final_outer_mm") for name in learners}
        for s in scenarios
    }
    mean_contact = {
        s: mean_field(rows, s, DEFAULT_LEARNER, "mean_contact_error_mm") for s in scenarios
    }
    initial = {s: mean_field(rows, s, DEFAULT_LEARNER, "initial_rms_mm") for s in scenarios}
    outer_whiskers = result.get("outer_whiskers")

    def bold_best(values: dict[str, float]) -> list[str]:
        best = best_of(values)
        return [
            f"**{fmt_mm(values[name])}**" if name == best else fmt_mm(values[name])
            for name in learners
        ]

    text = [
        "# Calibrating the map: the paper's filter and the alternatives",
        "",
        "*Generated by `bellabot compare` (`bellabot.services.study`) from "
        f"`compare.json`: {len(learners)} learners × {len(scenarios)} scenarios × "
        f"{len(seeds)} seeds (seeds {', '.join(map(str, seeds))}), {settings['contacts']} "
        f"contacts per run, {protocols(scenarios, settings['contacts'])} protocol, head "
        f"`{settings['array']}`, {settings['seconds']:.0f} s. Do not edit by hand: rerun the "
        "command.*",
        "",
        *WHAT_THE_MAP_ERROR_MEASURES,
        "## What is compared",
        "",
    ]
    params, depth = MapParams(), settings["orient_depth_mm"]
    text += [f"- **{name}** — {describe_learner(name, params, depth)}" for name in learners]
    text += ["", "Scenarios (the map's assumptions never change; the truth may):", ""]
    text += [f"- **{name}** — {get_scenario(name).summary}." for name in scenarios]
    text += [
        "",
        "## Definitions",
        "",
        *[f"- `{key}`: {value}." for key, value in DEFINITIONS.items()],
        "",
        "## Final map error",
        "",
        "Mean over seeds of the map error after the last contact, all whiskers (mm); best in bold. "
        "`initial` is the uncalibrated map's error (`shared_initial_rms_mm`), `mean contact` "
        "the mean-contact predictor's error (`mean_contact_error_mm`): a reference, not a "
        "bound.",
        "",
        md_table(
            ["scenario", "initial", *learners, "mean contact"],
            [
                [s, fmt_mm(initial[s]), *bold_best(finals[s]), fmt_mm(mean_contact[s])]
                for s in scenarios
            ],
        ),
        "",
        f"Outer circle ({whisker_span(outer_whiskers)}) only:"
        if outer_whiskers
        else "Outer circle only:",
        "",
        md_table(["scenario", *learners], [[s, *bold_best(outers[s])] for s in scenarios]),
        "",
        f"![final errors]({figures['finals']})",
        "",
        "## Convergence",
        "",
        "Median over seeds of `contacts_to_50pct` / `contacts_to_90pct`: contacts until a "
        "learner's map error is at most the level 50 % / 90 % of the way from the uncalibrated "
        "map's error (`shared_initial_rms_mm`) to the paper filter's final error, one level per "
        "scenario and seed, the same for every learner whatever its own start (0: there before "
        "the first contact; 'never' when most seeds did not get there within the run)."
        + _own_starts(rows, learners, scenarios),
        "",
        md_table(
            ["scenario", *learners],
            [
                [
                    s,
                    *[
                        " / ".join(
                            fmt_contacts(median_milestone(rows, s, name, f"contacts_to_{pct}pct"))
                            for pct in MILESTONES
                        )
                        for name in learners
                    ],
                ]
                for s in scenarios
            ],
        ),
        "",
        f"![learning curves]({figures['curves']})",
        "",
    ]
    if "replaced" in scenarios:
        text += _replacement_section(rows, learners, figures)
    text += _target_section(result, new)
    text += _beyond_tip_section(result)
    text += _drawn_section(result)
    text += discussion(result, finals, outers, mean_contact, new)
    return "\n".join(text) + "\n"


def _drawn_section(result: dict[str, Any]) -> list[str]:
    """The same learners and seeds on drawn heads (`compare --beside-drawn`), beside the default
    head's: the final map error and the frozen orient error, each the mean over seeds."""
    beside = result.get("beside_drawn")
    if not beside:
        return []
    rows, drawn = base_rows(result), base_rows(beside)
    learners = result["settings"]["learners"]
    scenarios = [s for s in beside["settings"]["scenarios"] if s in result["settings"]["scenarios"]]

    def pair(scenario: str, learner: str, field: str) -> str:
        values = []
        for source in (rows, drawn):
            picked = [
                r[field]
                for r in source
                if r["scenario"] == scenario and r["learner"] == learner and r.get(field)
            ]
            values.append(fmt_mm(sum(picked) / len(picked)) if picked else "—")
        return " / ".join(values)

    lines = [
        "## On drawn heads",
        "",
        "The same learners, scenarios and seeds with the real head drawn per seed "
        "(`--head drawn`: curved shafts, bases and axes off in 3-D, a nonlinear follicle and "
        "Hall chain, a camera that blurs and misses; docs/whisker.md), the map still the array "
        "file's. Each cell is default head / drawn heads, the mean over seeds (mm). The "
        "pre-registered study of the gap is `studies/reality-gap` (its plan.toml and "
        "results.md).",
        "",
        "Final map error (all whiskers):",
        "",
        md_table(
            ["scenario", *learners],
            [[s, *(pair(s, n, "final_rms_mm") for n in learners)] for s in scenarios],
        ),
        "",
        "Frozen orient error after training (median |e|):",
        "",
        md_table(
            ["scenario", *learners],
            [[s, *(pair(s, n, "orient_error_mm") for n in learners)] for s in scenarios],
        ),
        "",
    ]
    return lines


def _orient_and_radial(rows: list[dict[str, Any]], scenario: str, learner: str) -> list[str]:
    """Frozen orient error at the tip and with the radial estimate, and the estimate's error."""

    def of(radial: bool) -> list[dict[str, Any]]:
        return [
            r
            for r in rows
            if r["scenario"] == scenario
            and r["learner"] == learner
            and r.get("protocol", "random") == "random"
            and bool(r.get("radial")) is radial
        ]

    tip = median_of(of(False), lambda r: r.get("orient_error_mm"))
    radial = median_of(of(True), lambda r: r.get("orient_error_mm"))
    ratio = f"{radial / tip:.2f}" if tip and radial is not None else "—"
    error = median_of(of(True), lambda r: (r.get("radial_error_mm") or {}).get("median"))
    p90 = median_of(of(True), lambda r: (r.get("radial_error_mm") or {}).get("p90"))
    floor = median_of(of(True) + of(False), lambda r: r.get("camera_alone_mm"))
    return [
        learner,
        fmt_mm(tip) if tip is not None else "—",
        fmt_mm(radial) if radial is not None else "—",
        ratio,
        f"{fmt_mm(error)} / {fmt_mm(p90)}" if error is not None and p90 is not None else "—",
        fmt_mm(floor) if floor is not None else "—",
    ]


def _beyond_tip_section(result: dict[str, Any]) -> list[str]:
    """The radial estimate's rows and the protocols' contacts-to-level, if the study ran them."""
    rows = result["rows"]
    settings = result["settings"]
    learners, scenarios = settings["learners"], settings["scenarios"]
    radial_scenarios = [s for s in RADIAL_SCENARIOS if s in scenarios]
    text: list[str] = []
    if any(r.get("radial") for r in rows) and radial_scenarios:
        text += [
            "## Where along the shaft: the radial estimate",
            "",
            "Median over seeds of the frozen orient error (`orient_error_mm`, mm) with the map's "
            "Gaussian at the assumed tip and at the radial estimate's contact point (after the "
            "calibration routine's presses at known radii, docs/whisker.md), and the estimate's "
            "own error along the shaft (median / 90th percentile, mm); beside them a perfect "
            "map's orient error at the same frozen placements (`camera_alone_mm`: the camera's "
            "own error, which no map removes).",
            "",
        ]
        for scenario in radial_scenarios:
            text += [
                f"**{scenario}** — {get_scenario(scenario).summary}.",
                "",
                md_table(
                    [
                        "learner",
                        "at the tip",
                        "radial",
                        "radial / tip",
                        "radial error",
                        "perfect map (camera alone)",
                    ],
                    [_orient_and_radial(rows, scenario, name) for name in learners],
                ),
                "",
            ]
    curves = result.get("protocol_curves") or {}
    if curves:
        text += [
            "## Where to touch next: random, tapping and active placement",
            "",
            f"Map error (all, mm) after each contact on {PROTOCOL_SCENARIO}, mean over seeds. "
            f"`first {EARLY_CONTACTS}`: the mean of that curve over contacts 1-{EARLY_CONTACTS}; "
            "`to random's final`: contacts until the mean curve is at most random placement's "
            f"error after the last contact (`to {REACH_FACTOR:g}×`: at most {REACH_FACTOR:g} "
            "times it); `to 5 mm`: until it is at most 5 mm ('never' within the run: —). Active "
            "placement's criterion is `plan` ([active-placement.md](active-placement.md)); the "
            "pre-registered comparison of the criteria over 20 seeds is "
            "[studies/active-placement](../studies/active-placement/README.md).",
            "",
        ]
        table = []
        for learner, by_protocol in curves.items():
            goal = (by_protocol.get("random") or [None])[-1]
            for protocol, curve in by_protocol.items():
                to_goal = first_at_most(curve, goal) if goal is not None else None
                near = first_at_most(curve, REACH_FACTOR * goal) if goal is not None else None
                table.append(
                    [
                        learner,
                        protocol,
                        fmt_mm(curve[-1]),
                        fmt_mm(float(np.mean(curve[1 : EARLY_CONTACTS + 1]))),
                        fmt_contacts(near),
                        fmt_contacts(to_goal),
                        fmt_contacts(first_at_most(curve, 5.0)),
                    ]
                )
        headers = ["learner", "protocol", "final", f"first {EARLY_CONTACTS}"]
        headers += [f"to {REACH_FACTOR:g}× random's final", "to random's final", "to 5 mm"]
        text += [md_table(headers, table), ""]
    return text


def _own_starts(rows: list[dict[str, Any]], learners: list[str], scenarios: list[str]) -> str:
    """Which learners' maps start away from the uncalibrated map's error, and where."""
    elsewhere = {
        name: [
            s
            for s in scenarios
            if abs(
                mean_field(rows, s, name, "initial_rms_mm")
                - mean_field(rows, s, name, "shared_initial_rms_mm")
            )
            >= SAME_START_MM
        ]
        for name in learners
    }
    moved = {name: where for name, where in elsewhere.items() if where}
    if not moved:
        return " Every learner's map starts at the uncalibrated map's error."
    return (
        " "
        + "; ".join(
            f"{name}'s map starts elsewhere on {listed(where)}" for name, where in moved.items()
        )
        + " (the initial errors are in the discussion), and races to the same levels."
    )


def _replacement_section(
    rows: list[dict[str, Any]], learners: list[str], figures: dict[str, str]
) -> list[str]:
    grouped = group_rows(rows)
    lines = []
    for learner in learners:
        runs = grouped[("replaced", learner)]
        lines.append(
            [
                learner,
                ", ".join(fmt_contacts(r["recovery_contacts"]) for r in runs),
                ", ".join(fmt_contacts(r["recovery_touches"]) for r in runs),
                ", ".join(fmt_contacts(r["first_touch_after_change"]) for r in runs),
                ", ".join(
                    f"{r['whisker_error_before_mm']:.1f}→{r['whisker_error_after_mm']:.1f}"
                    f"→{r['whisker_error_final_mm']:.1f}"
                    for r in runs
                ),
            ]
        )
    return [
        f"## Whisker {REPLACED_WHISKER} replaced mid-run",
        "",
        "Per seed: contacts and touches of the replaced whisker until recovered, the first touch "
        "after the replacement (the earliest any learner could react), and the whisker's error "
        "before → just after → at the end (mm).",
        "",
        md_table(
            ["learner", "recovery contacts", "recovery touches", "first touch", "error (mm)"],
            lines,
        ),
        "",
        f"![recovery]({figures['recovery']})",
        "",
    ]


def _target_section(result: dict[str, Any], new: list[str]) -> list[str]:
    claims = target_claims(result)
    text = [
        "## The target",
        "",
        f"Some learner reaches ≤ {TARGET_RATIO:g}× the paper filter's final RMS on morph 4 and on "
        "the outer circle (here: morph 4's outer circle), at no worse convergence on morphs 1-3 "
        f"(median `contacts_to_50pct` and `_90pct` no later than the paper's), and recovers from "
        f"the replacement within {TARGET_RECOVERY_CONTACTS} contacts (median over seeds).",
        "",
    ]
    header = ["learner", "morph 4 all", "morph 4 outer", "convergence 1-3", "recovery", "all met"]
    lines = []
    for learner in new:
        parts = claims[learner]
        cells = [learner]
        for key in ("morph4_all", "morph4_outer"):
            part = parts.get(key)
            cells.append(
                "—"
                if part is None
                else f"{'✓' if part['met'] else '✗'} {part['learner_mm']:.1f} vs "
                f"{part['paper_mm']:.1f} mm (×{part['ratio']:.2f})"
            )
        convergence = parts["convergence_morph1_3"]
        cells.append(
            "✓"
            if convergence["met"]
            else "✗ slower: "
            + "; ".join(
                f"{late['scenario']} {late['pct']}%: {fmt_contacts(late['learner'])} vs "
                f"{late['paper']:.0f}"
                for late in convergence["slower"]
            )
        )
        recovery = parts.get("recovery")
        cells.append(
            "—"
            if recovery is None
            else f"{'✓' if recovery['met'] else '✗'} {fmt_contacts(recovery['median_contacts'])}"
        )
        cells.append("**yes**" if parts["met"] else "no")
        lines.append(cells)
    met = [learner for learner in new if claims[learner]["met"]]
    text += [
        md_table(header, lines),
        "",
        f"Met by {listed(met)}." if met else "No learner meets every part of the target.",
        "",
    ]
    return text
