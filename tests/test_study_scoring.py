"""The questionnaires scored as their manuals say, and the Wilcoxon test against hand-worked cases.

Expected values are worked by hand in the comments, never by the code under test."""

from __future__ import annotations

import math

import pytest

from tools.study.questionnaires import (
    Benchmark,
    SheetError,
    UeqScale,
    benchmark,
    score_sus,
    score_tlx,
    score_ueq,
)
from tools.study.stats import Method, describe, wilcoxon


def sus(*answers: int) -> dict[str, int]:
    return {f"q{i}": a for i, a in enumerate(answers, start=1)}


def ueq(**set_items: int) -> dict[str, int]:
    sheet = {f"q{i}": 4 for i in range(1, 27)}  # every item neutral
    sheet.update(set_items)
    return sheet


def test_sus_worked_sheets():
    assert score_sus(sus(5, 1, 5, 1, 5, 1, 5, 1, 5, 1)) == 100.0  # best answer everywhere: 10 x 4 x 2.5
    assert score_sus(sus(1, 5, 1, 5, 1, 5, 1, 5, 1, 5)) == 0.0
    assert score_sus(sus(3, 3, 3, 3, 3, 3, 3, 3, 3, 3)) == 50.0  # 10 x 2 x 2.5
    # odd items (answer - 1): 3 4 3 3 4 = 17; even items (5 - answer): 3 4 3 4 3 = 17; 34 x 2.5
    assert score_sus(sus(4, 2, 5, 1, 4, 2, 4, 1, 5, 2)) == 85.0
    # all fives: odd 5 x 4 = 20, even 5 x 0 = 0 -> 50: the alternation, not the sum of answers
    assert score_sus(sus(5, 5, 5, 5, 5, 5, 5, 5, 5, 5)) == 50.0


def test_tlx_unweighted_21_points_to_100():
    # marks x 5: 50, 20, 60, 30, 70, 40; mean 270 / 6 = 45
    s = score_tlx({"mental": 10, "physical": 4, "temporal": 12, "performance": 6, "effort": 14, "frustration": 8})
    assert s["mental"] == 50.0 and s["performance"] == 30.0 and s["frustration"] == 40.0
    assert s["overall"] == 45.0
    top = score_tlx(dict.fromkeys(["mental", "physical", "temporal", "performance", "effort", "frustration"], 20))
    assert top["overall"] == 100.0


def test_ueq_polarity_and_scales():
    # an all-7 sheet: the 13 reversed items score -3, the others +3, and every scale holds as many of each
    assert score_ueq(ueq(**{f"q{i}": 7 for i in range(1, 27)})) == dict.fromkeys([s.value for s in UeqScale], 0.0)
    # item 1 (annoying .. enjoyable) is an Attractiveness item, positive on the right: +3 / 6 items
    s = score_ueq(ueq(q1=7))
    assert s["attractiveness"] == 0.5 and s["novelty"] == 0.0
    # item 3 (creative .. dull) is Novelty, positive on the LEFT: 1 ticked is +3, / 4 items
    assert score_ueq(ueq(q3=1))["novelty"] == 0.75
    # item 9 (fast .. slow) reversed Efficiency, item 20 (inefficient .. efficient) not: (+3 + 3) / 4
    assert score_ueq(ueq(q9=1, q20=7))["efficiency"] == 1.5
    # item 8 (unpredictable .. predictable) and 17 (secure .. not secure): +2 and -2 cancel on Dependability
    assert score_ueq(ueq(q8=6, q17=6))["dependability"] == 0.0
    # Stimulation is items 5, 6, 7, 18; Perspicuity 2, 4, 13, 21
    assert score_ueq(ueq(q5=1, q6=7, q7=7, q18=1))["stimulation"] == 3.0
    assert score_ueq(ueq(q2=7, q4=1, q13=7, q21=1))["perspicuity"] == 3.0


def test_ueq_benchmark_borders():
    assert benchmark(UeqScale.ATTRACTIVENESS, 1.75) is Benchmark.EXCELLENT
    assert benchmark(UeqScale.ATTRACTIVENESS, 1.74) is Benchmark.GOOD
    assert benchmark(UeqScale.NOVELTY, 0.71) is Benchmark.ABOVE_AVERAGE
    assert benchmark(UeqScale.DEPENDABILITY, 0.78) is Benchmark.BELOW_AVERAGE
    assert benchmark(UeqScale.EFFICIENCY, 0.53) is Benchmark.BAD
    assert benchmark(UeqScale.PERSPICUITY, -2.0) is Benchmark.BAD


@pytest.mark.parametrize(("sheet", "words"), [
    ({**sus(3, 3, 3, 3, 3, 3, 3, 3, 3, 3), "q10": 6}, "q10"),
    ({k: v for k, v in sus(3, 3, 3, 3, 3, 3, 3, 3, 3, 3).items() if k != "q4"}, "q4 unanswered"),
    ({**sus(3, 3, 3, 3, 3, 3, 3, 3, 3, 3), "q11": 3}, "q11"),
    ({**sus(3, 3, 3, 3, 3, 3, 3, 3, 3, 3), "q2": "2.5"}, "q2"),
])
def test_a_bad_sheet_names_its_item(sheet, words):
    with pytest.raises(SheetError, match=words):
        score_sus(sheet)


def test_wilcoxon_exact_without_ties():
    # d = 1 2 3 -4 5: ranks 1..5, V = 1+2+3+5 = 11; rank sums <= 4 (the smaller, W- = 4): {}, {1}, {2}, {3}, {4},
    # {1,2}, {1,3} -> 7 of 32 sign patterns, two-sided 14/32
    w = wilcoxon([1, 2, 3, -4, 5], [0, 0, 0, 0, 0])
    assert (w.n, w.v, w.method) == (5, 11.0, Method.EXACT)
    assert w.p == pytest.approx(14 / 32)
    assert w.effect == pytest.approx((11 - 4) / 15)


def test_wilcoxon_all_lower_small_n():
    # every gesture value below its RC value: V = 0; exact two-sided p = 2 / 2^3
    w = wilcoxon([1, 2, 3], [2, 4, 6])
    assert (w.v, w.p, w.effect) == (0.0, 0.25, -1.0)


def test_wilcoxon_ties_and_zero_differences():
    # d = 0 1 -1 2 2 3: the zero is dropped (n = 5); |d| ranks 1.5 1.5 3.5 3.5 5; V = 1.5+3.5+3.5+5 = 13.5.
    # Normal: mean 5*6/4 = 7.5; var 5*6*11/24 - (2^3-2 + 2^3-2)/48 = 13.75 - 0.25 = 13.5;
    # z = (13.5 - 7.5 - 0.5) / sqrt(13.5) = 1.49691; p = 2 (1 - Phi(z)) = 0.13442
    w = wilcoxon([0, 1, -1, 2, 2, 3], [0, 0, 0, 0, 0, 0])
    assert (w.n, w.v, w.method) == (5, 13.5, Method.NORMAL)
    z = 5.5 / math.sqrt(13.5)
    assert w.p == pytest.approx(math.erfc(z / math.sqrt(2)), rel=1e-6)
    assert w.p == pytest.approx(0.13442, abs=1e-5)


def test_wilcoxon_nothing_differs():
    w = wilcoxon([3, 4], [3, 4])
    assert (w.n, w.p, w.method) == (0, 1.0, Method.NONE)


def test_describe_sd_and_ci():
    d = describe([2.0, 4.0, 6.0])  # mean 4, SD 2 (n - 1); t(0.975, 2) = 4.302653: half-width 4.302653 * 2 / sqrt 3
    assert (d.mean, d.sd) == (4.0, 2.0)
    assert d.ci95[1] - 4.0 == pytest.approx(4.302653 * 2 / math.sqrt(3), rel=1e-6)
