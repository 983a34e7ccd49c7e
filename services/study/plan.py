"""A study stated before it runs: its plan (studies/<name>/plan.toml) as a validated value, and
the rule of each hypothesis applied to measured figures.

The plan fixes the hypotheses, their metrics and rules, the seeds, learners and heads; the
runner (`services/study/reality.py`) measures, and `judge` here says, per hypothesis, what was
measured, with its spread, and whether the rule held. Nothing in this module measures: it is
pure, so that the rules can be tested on figures made up for the purpose.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bellabot.common.offline.claims import bootstrap_median_ci

PLAN_FILE = "plan.toml"
# The bootstrap the plan states for every median over seeds.
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 20_070_101
HEAD_KINDS = ("default", "drawn")
# A figure within this of a rule's bound is at the bound: fractions of seeds and ratios are
# floats (1.0 − 0.85 is 0.15000000000000002), and a rule's bound is meant as written.
AT_THE_BOUND = 1e-9


class SeedRange(BaseModel):
    model_config = ConfigDict(extra="forbid")

    first: int = Field(ge=0)
    count: int = Field(ge=1, le=10_000)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.first, self.first + self.count))


class PlanSeeds(BaseModel):
    model_config = ConfigDict(extra="forbid")

    offline: SeedRange
    rig: SeedRange


class PlanHeads(BaseModel):
    model_config = ConfigDict(extra="forbid")

    compare: list[str] = Field(min_length=1)


class PlanLearners(BaseModel):
    model_config = ConfigDict(extra="forbid")

    field: list[str] = Field(min_length=1)
    geometry: list[str] = Field(min_length=1)


class PlanRuns(BaseModel):
    """What every offline run shares unless a hypothesis says otherwise."""

    model_config = ConfigDict(extra="forbid")

    morphs: list[int] = Field(min_length=1)
    protocol: str = "random"
    contacts: int = Field(ge=1, le=100_000)
    eval_contacts: int = Field(ge=1, le=10_000)
    beta: float = Field(gt=0, lt=2)


class PlanRig(BaseModel):
    """The rig runs (`bellabot demo`), each mirrored offline."""

    model_config = ConfigDict(extra="forbid")

    head: str
    morph: int = Field(ge=1, le=4)
    contacts: int = Field(ge=1, le=10_000)
    eval_contacts: int = Field(ge=1, le=1_000)
    shaft_range: tuple[float, float]
    radial: bool
    learner: str


class Hypothesis(BaseModel):
    """One hypothesis as stated: what it says, the metric, the rule and its threshold; the
    conditions it is measured under are the fields it names (head, shaft range, radial ...)."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(pattern=r"^H\d+$")
    statement: str = Field(min_length=1)
    rule: str = Field(min_length=1)
    threshold: float
    metric: str | list[str]
    head: str | None = None
    heads: list[str] | None = None
    shaft_range: tuple[float, float] | None = None
    radial: bool | None = None
    factors: list[str] | None = None
    morphs: list[int] | None = None
    claim: str | None = None


class PlanClaims(BaseModel):
    model_config = ConfigDict(extra="forbid")

    seeds: SeedRange
    heads: list[str]
    contacts: int = Field(ge=2, le=100_000)


class PlanStatement(BaseModel):
    """What every study's plan states first: its version, when it was stated, its name, and
    the seeds it runs."""

    model_config = ConfigDict(extra="forbid")

    plan_version: int = Field(ge=1)
    stated: str
    name: str
    seeds: PlanSeeds


class StudyPlan(PlanStatement):
    heads: PlanHeads
    learners: PlanLearners
    runs: PlanRuns
    rig: PlanRig
    hypotheses: list[Hypothesis] = Field(min_length=1)
    claims: PlanClaims

    @model_validator(mode="after")
    def _known_heads(self) -> StudyPlan:
        named = [*self.heads.compare, self.rig.head, *self.claims.heads]
        for hypothesis in self.hypotheses:
            named += [h for h in (hypothesis.head, *(hypothesis.heads or ())) if h]
        unknown = sorted(set(named) - set(HEAD_KINDS))
        if unknown:
            raise ValueError(f"heads: unknown head {unknown[0]!r} (known: {', '.join(HEAD_KINDS)})")
        ids = [h.id for h in self.hypotheses]
        if len(set(ids)) != len(ids):
            raise ValueError("hypotheses: each id must be stated once")
        return self

    def hypothesis(self, id_: str) -> Hypothesis:
        return next(h for h in self.hypotheses if h.id == id_)


# The form of plan a study states (each study's runner has its own).
Plan = TypeVar("Plan", bound=PlanStatement)


def load_plan(study: Path, model: type[Plan] = StudyPlan) -> Plan:  # type: ignore[assignment]
    """The plan of a study folder (its plan.toml), validated as `model` states a plan."""
    return model.model_validate(tomllib.loads((study / PLAN_FILE).read_text()))


@dataclass(frozen=True)
class Spread:
    """A median over seeds (or pairs) with its bootstrap 95 % interval and range."""

    median: float
    low: float
    high: float
    minimum: float
    maximum: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> Spread:
        data = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
        if not data.size:
            nan = float("nan")
            return cls(nan, nan, nan, nan, nan, 0)
        low, high = bootstrap_median_ci(data, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED)
        return cls(
            float(np.median(data)), low, high, float(data.min()), float(data.max()), int(data.size)
        )

    def text(self, digits: int = 2) -> str:
        if not self.n:
            return "not measured"
        f = f"{{:.{digits}f}}"
        return (
            f"{f.format(self.median)} (95 % CI {f.format(self.low)}-{f.format(self.high)}, "
            f"range {f.format(self.minimum)}-{f.format(self.maximum)}, n = {self.n})"
        )


@dataclass
class Verdict:
    """What a hypothesis's rule says of the figures: held, not held, or not measured."""

    id: str
    held: bool | None
    measured: str
    details: list[str] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)

    @property
    def word(self) -> str:
        return {True: "held", False: "did not hold", None: "not measured"}[self.held]


def ratio_verdict(
    id_: str, ratios: Sequence[float], bound: float, what: str, at_most: bool = True
) -> Verdict:
    """Held if the median of paired ratios is at most (or, with at_most False, at least) the
    bound."""
    spread = Spread.of(ratios)
    if not spread.n:
        return Verdict(id_, None, f"{what}: not measured")
    held = (
        spread.median <= bound + AT_THE_BOUND if at_most else spread.median >= bound - AT_THE_BOUND
    )
    sign = "≤" if at_most else "≥"
    return Verdict(
        id_, held, f"{what} = {spread.text()} (rule: {sign} {bound:g})", figures={"ratio": spread}
    )


def every_median_verdict(
    id_: str,
    ratios: Mapping[str, Sequence[float]],
    keeps: Callable[[float], bool],
    what: str,
    rule: str,
    missing_fails: bool = True,
) -> Verdict:
    """Held if the median of every named list of paired ratios keeps the rule; a name with no
    ratio is said and (by default) fails it; nothing measured at all is 'not measured'."""
    details, held, measured = [], True, False
    for name, values in ratios.items():
        spread = Spread.of(values)
        if not spread.n:
            details.append(f"{name}: not measured")
            held &= not missing_fails
            continue
        measured = True
        kept = keeps(spread.median)
        held &= kept
        details.append(f"{name} {what} = {spread.text()}" + ("" if kept else ": outside the rule"))
    if not measured:
        return Verdict(id_, None, "not measured", details)
    return Verdict(id_, held, rule, details)


def within_verdict(id_: str, ratios: Mapping[str, Sequence[float]], factor: float) -> Verdict:
    """Held if every named median of paired ratios lies within [1/factor, factor]."""
    return every_median_verdict(
        id_,
        ratios,
        lambda median: 1.0 / factor - AT_THE_BOUND <= median <= factor + AT_THE_BOUND,
        "rig / offline",
        f"every ratio within [{1 / factor:.2f}, {factor:g}]",
    )


def fractions_verdict(
    id_: str, default: Mapping[str, float], drawn: Mapping[str, float], tolerance: float
) -> Verdict:
    """Held if every claim's fraction of seeds on drawn heads is within `tolerance` of its
    fraction on the default head."""
    details, worst, held = [], 0.0, True
    for name in default:
        if name not in drawn:
            details.append(f"{name}: not measured on drawn heads")
            held = False
            continue
        gap = abs(drawn[name] - default[name])
        worst = max(worst, gap)
        kept = gap <= tolerance + AT_THE_BOUND
        held &= kept
        details.append(
            f"{name}: default {default[name]:.2f}, drawn {drawn[name]:.2f}, gap {gap:.2f}"
            + ("" if kept else " (beyond the tolerance)")
        )
    if not default:
        return Verdict(id_, None, "no claim measured")
    return Verdict(id_, held, f"largest gap {worst:.2f} (rule: ≤ {tolerance:g})", details)


def factor_verdict(
    id_: str,
    fractions: Mapping[str, Mapping[int, float]],
    at_least: float,
    types: Sequence[int] = (2, 3, 4),
    needed: int = 2,
) -> Verdict:
    """Which factors reproduce a claim: those under which it holds on at least `at_least` of
    the seeds for at least `needed` of the morph types `types`. 'Held' means some factor does."""
    details, reproducing = [], []
    for factor, by_type in fractions.items():
        met = [t for t in types if by_type.get(t, 0.0) >= at_least - AT_THE_BOUND]
        shown = ", ".join(f"type {t}: {by_type[t]:.2f}" for t in sorted(by_type))
        details.append(f"{factor}: {shown}" + (" — reproduces" if len(met) >= needed else ""))
        if len(met) >= needed:
            reproducing.append(factor)
    if not fractions:
        return Verdict(id_, None, "no factor measured")
    measured = (
        f"reproduced by: {', '.join(reproducing)}" if reproducing else "no factor reproduces it"
    )
    return Verdict(id_, bool(reproducing), measured, details)
