"""The three questionnaires of the study, scored as their manuals say.

- NASA-TLX, unweighted ("raw TLX"): six dimensions marked on a 21-point scale (0..20), each worth 5 points, so a
  dimension and the overall workload (the mean of the six) run 0..100. Performance is anchored "perfect" at 0,
  so on every dimension lower means less workload; nothing is reversed.
- SUS (Brooke): ten items answered 1..5; odd (positively worded) items give answer - 1, even ones 5 - answer,
  and the sum times 2.5 is the score, 0..100.
- UEQ (Laugwitz, Held and Schrepp): 26 semantic-differential items answered 1..7 in questionnaire order; the
  items whose positive term stands on the left are reversed, every answer is shifted to -3..+3, and each of the
  six scales is the mean of its items. Each scale's mean is placed in the benchmark of Schrepp, Hinderks and
  Thomaschewski (2017); -0.8..0.8 is the manual's neutral band.

An answer sheet is a mapping of item to answer; `score_*` refuse a missing, extra or out-of-range item with a
`SheetError` naming it.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping

import numpy as np


class SheetError(ValueError):
    """An answer sheet that cannot be scored; the message names the item."""


class Questionnaire(enum.StrEnum):
    TLX = "tlx"
    SUS = "sus"
    UEQ = "ueq"


class TlxDimension(enum.StrEnum):
    MENTAL = "mental"
    PHYSICAL = "physical"
    TEMPORAL = "temporal"
    PERFORMANCE = "performance"
    EFFORT = "effort"
    FRUSTRATION = "frustration"


TLX_MARKS = 20  # 21 points: 0..20
TLX_POINTS_PER_MARK = 5.0
SUS_ITEMS = 10
UEQ_ITEMS = 26


class UeqScale(enum.StrEnum):
    ATTRACTIVENESS = "attractiveness"
    PERSPICUITY = "perspicuity"
    EFFICIENCY = "efficiency"
    DEPENDABILITY = "dependability"
    STIMULATION = "stimulation"
    NOVELTY = "novelty"


# item numbers (1-based, questionnaire order) of each scale
UEQ_SCALE_ITEMS: dict[UeqScale, tuple[int, ...]] = {
    UeqScale.ATTRACTIVENESS: (1, 12, 14, 16, 24, 25),
    UeqScale.PERSPICUITY: (2, 4, 13, 21),
    UeqScale.EFFICIENCY: (9, 20, 22, 23),
    UeqScale.DEPENDABILITY: (8, 11, 17, 19),
    UeqScale.STIMULATION: (5, 6, 7, 18),
    UeqScale.NOVELTY: (3, 10, 15, 26),
}
# the items printed with their positive term on the left: 7 is the worst answer there
UEQ_REVERSED = frozenset({3, 4, 5, 9, 10, 12, 17, 18, 19, 21, 23, 24, 25})
# (left term, right term) of each item of the English UEQ, for the form
UEQ_TERMS: tuple[tuple[str, str], ...] = (
    ("annoying", "enjoyable"), ("not understandable", "understandable"), ("creative", "dull"),
    ("easy to learn", "difficult to learn"), ("valuable", "inferior"), ("boring", "exciting"),
    ("not interesting", "interesting"), ("unpredictable", "predictable"), ("fast", "slow"),
    ("inventive", "conventional"), ("obstructive", "supportive"), ("good", "bad"), ("complicated", "easy"),
    ("unlikable", "pleasing"), ("usual", "leading edge"), ("unpleasant", "pleasant"), ("secure", "not secure"),
    ("motivating", "demotivating"), ("meets expectations", "does not meet expectations"),
    ("inefficient", "efficient"), ("clear", "confusing"), ("impractical", "practical"),
    ("organized", "cluttered"), ("attractive", "unattractive"), ("friendly", "unfriendly"),
    ("conservative", "innovative"),
)
UEQ_NEUTRAL = 0.8  # the manual's band: a mean within +-0.8 is a neutral evaluation


class Benchmark(enum.StrEnum):
    EXCELLENT = "Excellent"
    GOOD = "Good"
    ABOVE_AVERAGE = "Above average"
    BELOW_AVERAGE = "Below average"
    BAD = "Bad"


# lower borders of Excellent, Good, Above average and Below average per scale (Schrepp, Hinderks and
# Thomaschewski 2017, 452 product evaluations); anything lower is Bad
UEQ_BENCHMARK: dict[UeqScale, tuple[float, float, float, float]] = {
    UeqScale.ATTRACTIVENESS: (1.75, 1.52, 1.17, 0.70),
    UeqScale.PERSPICUITY: (1.90, 1.56, 1.08, 0.64),
    UeqScale.EFFICIENCY: (1.78, 1.47, 0.98, 0.54),
    UeqScale.DEPENDABILITY: (1.65, 1.48, 1.14, 0.78),
    UeqScale.STIMULATION: (1.55, 1.31, 0.99, 0.50),
    UeqScale.NOVELTY: (1.40, 1.05, 0.71, 0.30),
}
TLX_TEXT: dict[TlxDimension, str] = {
    TlxDimension.MENTAL: "Mental demand: how mentally demanding was the task? (very low .. very high)",
    TlxDimension.PHYSICAL: "Physical demand: how physically demanding was the task? (very low .. very high)",
    TlxDimension.TEMPORAL: "Temporal demand: how hurried or rushed was the pace? (very low .. very high)",
    TlxDimension.PERFORMANCE: "Performance: how successful were you? (perfect .. failure)",
    TlxDimension.EFFORT: "Effort: how hard did you have to work? (very low .. very high)",
    TlxDimension.FRUSTRATION: "Frustration: how insecure, irritated or stressed were you? (very low .. very high)",
}
SUS_TEXT = (
    "I think that I would like to use this system frequently.",
    "I found the system unnecessarily complex.",
    "I thought the system was easy to use.",
    "I think that I would need the support of a technical person to be able to use this system.",
    "I found the various functions in this system were well integrated.",
    "I thought there was too much inconsistency in this system.",
    "I would imagine that most people would learn to use this system very quickly.",
    "I found the system very cumbersome to use.",
    "I felt very confident using the system.",
    "I needed to learn a lot of things before I could get going with this system.",
)


def _answers(sheet: Mapping[str, object], items: list[str], lo: int, hi: int, what: str) -> dict[str, int]:
    missing = [k for k in items if k not in sheet]
    if missing:
        raise SheetError(f"{what}: item {missing[0]} unanswered")
    extra = sorted(set(sheet) - set(items))
    if extra:
        raise SheetError(f"{what}: unknown item {extra[0]!r}")
    out = {}
    for k in items:
        v = sheet[k]
        try:
            n = int(str(v).strip())
        except ValueError:
            raise SheetError(f"{what}: item {k} = {v!r} is not a whole number") from None
        if str(v).strip() != str(n) or not lo <= n <= hi:
            raise SheetError(f"{what}: item {k} = {v!r} is outside {lo}..{hi}")
        out[k] = n
    return out


def tlx_items() -> list[str]:
    return [d.value for d in TlxDimension]


def sus_items() -> list[str]:
    return [f"q{i}" for i in range(1, SUS_ITEMS + 1)]


def ueq_items() -> list[str]:
    return [f"q{i}" for i in range(1, UEQ_ITEMS + 1)]


def score_tlx(sheet: Mapping[str, object]) -> dict[str, float]:
    """Marks 0..20 per dimension -> each dimension 0..100 and `overall`, their unweighted mean."""
    a = _answers(sheet, tlx_items(), 0, TLX_MARKS, "NASA-TLX")
    out = {k: v * TLX_POINTS_PER_MARK for k, v in a.items()}
    out["overall"] = float(np.mean([out[d.value] for d in TlxDimension]))
    return out


def score_sus(sheet: Mapping[str, object]) -> float:
    """Answers 1..5 to q1..q10 -> the SUS score 0..100."""
    a = _answers(sheet, sus_items(), 1, 5, "SUS")
    total = sum((a[f"q{i}"] - 1) if i % 2 else (5 - a[f"q{i}"]) for i in range(1, SUS_ITEMS + 1))
    return total * 2.5


def ueq_transformed(sheet: Mapping[str, object]) -> dict[int, int]:
    """Answers 1..7 to q1..q26 -> -3..+3 per item, the reversed items turned round."""
    a = _answers(sheet, ueq_items(), 1, 7, "UEQ")
    return {i: (4 - a[f"q{i}"]) if i in UEQ_REVERSED else (a[f"q{i}"] - 4) for i in range(1, UEQ_ITEMS + 1)}


def score_ueq(sheet: Mapping[str, object]) -> dict[str, float]:
    """The six scale means, -3..+3."""
    t = ueq_transformed(sheet)
    return {s.value: float(np.mean([t[i] for i in items])) for s, items in UEQ_SCALE_ITEMS.items()}


def benchmark(scale: UeqScale, mean: float) -> Benchmark:
    """The benchmark category of a scale mean (over all participants)."""
    for border, category in zip(UEQ_BENCHMARK[scale], list(Benchmark)[:4], strict=True):
        if mean >= border:
            return category
    return Benchmark.BAD


def score(kind: Questionnaire, sheet: Mapping[str, object]) -> dict[str, float]:
    """One sheet's scores as a flat mapping (the SUS under `sus`)."""
    if kind is Questionnaire.TLX:
        return score_tlx(sheet)
    if kind is Questionnaire.SUS:
        return {"sus": score_sus(sheet)}
    return score_ueq(sheet)


def items_of(kind: Questionnaire) -> list[str]:
    return {Questionnaire.TLX: tlx_items, Questionnaire.SUS: sus_items, Questionnaire.UEQ: ueq_items}[kind]()
