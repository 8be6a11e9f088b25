"""Paired comparison of the two interfaces: descriptives, the Wilcoxon signed-rank test, an effect size.

V is reported as R's `wilcox.test(x, y, paired = TRUE)` and the paper do: the sum of the ranks of the positive
differences x - y, zero differences dropped (Wilcoxon's own treatment), tied |differences| given their mean
rank. The p value is two-sided. It is exact (the permutation distribution) when no difference is zero or tied
and at most 50 remain, as R does; otherwise the normal approximation with the ties' variance correction and a
continuity correction, and the method says which. The effect size is the matched-pairs rank-biserial
correlation (W+ - W-) / (W+ + W-): -1 when every x is below its y, +1 when every one is above.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

EXACT_MAX_N = 50


class Method(enum.StrEnum):
    EXACT = "exact"
    NORMAL = "normal"  # normal approximation, ties-corrected variance, continuity correction
    NONE = "none"  # every difference was zero: nothing to test


@dataclass(frozen=True)
class Wilcoxon:
    n: int  # pairs with a non-zero difference
    v: float  # sum of the ranks of the positive differences
    p: float
    method: Method
    effect: float  # matched-pairs rank-biserial correlation

    def to_dict(self) -> dict[str, object]:
        return {"n": self.n, "V": self.v, "p": self.p, "method": self.method.value, "effect_r": self.effect}


def wilcoxon(x: Sequence[float], y: Sequence[float]) -> Wilcoxon:
    """The paired two-sided signed-rank test of x against y."""
    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired samples must have the same length ({a.size} vs {b.size})")
    d = a - b
    nz = d[d != 0]
    n = int(nz.size)
    if n == 0:
        return Wilcoxon(n=0, v=0.0, p=1.0, method=Method.NONE, effect=0.0)
    ranks = stats.rankdata(np.abs(nz))
    w_plus = float(ranks[nz > 0].sum())
    total = n * (n + 1) / 2
    exact = n <= EXACT_MAX_N and np.unique(np.abs(nz)).size == n
    method = Method.EXACT if exact else Method.NORMAL
    res = stats.wilcoxon(nz, zero_method="wilcox", correction=not exact, alternative="two-sided",
                         method="exact" if exact else "approx")
    p = float(min(1.0, res.pvalue))
    return Wilcoxon(n=n, v=w_plus, p=p, method=method, effect=(2 * w_plus - total) / total)


@dataclass(frozen=True)
class Describe:
    n: int
    mean: float
    sd: float  # sample standard deviation (n - 1)
    ci95: tuple[float, float]  # Student's t interval of the mean

    def to_dict(self) -> dict[str, object]:
        return {"n": self.n, "mean": self.mean, "sd": self.sd, "ci95_low": self.ci95[0], "ci95_high": self.ci95[1]}


def describe(values: Sequence[float]) -> Describe:
    v = np.asarray(values, dtype=float)
    n = int(v.size)
    if n == 0:
        return Describe(0, math.nan, math.nan, (math.nan, math.nan))
    mean = float(v.mean())
    if n < 2:
        return Describe(n, mean, math.nan, (math.nan, math.nan))
    sd = float(v.std(ddof=1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return Describe(n, mean, sd, (mean - half, mean + half))
