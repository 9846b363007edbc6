"""Statistics over the seeds of a variant: mean and sample variance, whether a difference of two
means exceeds the seed-to-seed spread, a weighted sum of the means of independent groups of seeds
with its Welch interval, and whether two samples are equivalent within a margin."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from evaluation.models import Comparison, SeedStat, Stat

SPREAD_FACTOR = 2.0  # |mean diff| > SPREAD_FACTOR x pooled sd counts as beyond seed-to-seed spread


def _to_list(x: Any) -> Stat:
    return x.tolist() if isinstance(x, np.ndarray) else float(x)


def seed_stat(values: Sequence[Any], run_ids: Sequence[str] | None = None) -> SeedStat:
    """Mean, sample variance (ddof=1) and sample standard deviation over seeds of scalars or
    equal-length vectors.

    None values (a metric not available for a run) are left out; variance and sd are None with
    fewer than two values ("not available", never 0).
    """
    run_ids = list(run_ids) if run_ids is not None else [None] * len(values)
    kept = [(v, r) for v, r in zip(values, run_ids, strict=False) if v is not None]
    kept_values, kept_ids = [v for v, _ in kept], [r for _, r in kept]
    if not kept:
        return SeedStat(mean=None, variance=None, sd=None, n=0, values=kept_values, run_ids=kept_ids)
    arr = np.asarray(kept_values, dtype=np.float64)
    variance = arr.var(axis=0, ddof=1) if len(kept) >= 2 else None
    return SeedStat(
        mean=_to_list(arr.mean(axis=0)),
        variance=None if variance is None else _to_list(variance),
        sd=None if variance is None else _to_list(np.sqrt(variance)),
        n=len(kept),
        values=kept_values,
        run_ids=kept_ids,
    )


def compare(a: SeedStat, b: SeedStat) -> Comparison:
    """Difference of two scalar seed stats (a - b), the spread (SPREAD_FACTOR x pooled sample
    standard deviation), whether |difference| exceeds it, and a verdict: "higher" / "lower" (beyond
    the spread), "within spread", or None when the spread is not available (fewer than 2 seeds)."""
    if a.mean is None or b.mean is None:
        return Comparison(difference=None, spread=None, exceeds_spread=None, verdict=None)
    difference = float(a.mean - b.mean)
    if a.variance is None or b.variance is None:
        return beyond_spread(difference, None)
    pooled = ((a.n - 1) * a.variance + (b.n - 1) * b.variance) / (a.n + b.n - 2)
    return beyond_spread(difference, math.sqrt(pooled))


def beyond_spread(difference: float, pooled_sd: float | None) -> Comparison:
    """A difference of means against SPREAD_FACTOR x the pooled sample standard deviation of the
    seeds: "higher" / "lower" beyond it, "within spread", or None without a spread (one seed)."""
    if pooled_sd is None:
        return Comparison(difference=difference, spread=None, exceeds_spread=None, verdict=None)
    spread = SPREAD_FACTOR * pooled_sd
    exceeds = bool(abs(difference) > spread)
    verdict = ("higher" if difference > 0 else "lower") if exceeds else "within spread"
    return Comparison(difference=difference, spread=spread, exceeds_spread=exceeds, verdict=verdict)


@dataclass(frozen=True)
class Contrast:
    """sum_k w_k mean_k over independent groups of seeds (novelty minus a control: w = (1, -1)).
    ``se``: its standard error sqrt(sum_k w_k^2 s_k^2 / n_k); ``df``: the Welch-Satterthwaite
    degrees of freedom; ``pooled_sd``: the pooled sample standard deviation of the groups;
    ``hedges_g``: estimate / pooled_sd with Hedges' small-sample factor; ``p_value``: one-sided
    Welch test of H1: the sum > 0; ``ci95``: its 95 % Welch interval. All but the estimate None
    with fewer than two values in a group; with no spread at all, df and Hedges' g too (an
    effect in units of a standard deviation of 0 is no number: JSON has none for it)."""

    estimate: float
    se: float | None
    df: float | None
    pooled_sd: float | None
    hedges_g: float | None
    p_value: float | None
    ci95: list[float] | None


def contrast(groups: Sequence[Sequence[float]], weights: Sequence[float]) -> Contrast:
    """The Contrast of the groups' values with these weights; a group of weight 0 is left out."""
    from scipy import stats  # only a report pays for scipy's import

    kept = [(np.asarray(g, dtype=np.float64), float(w)) for g, w in zip(groups, weights, strict=True) if w != 0]
    estimate = float(sum(w * x.mean() for x, w in kept))
    if min(x.size for x, _ in kept) < 2:
        return Contrast(estimate, None, None, None, None, None, None)
    variances = [x.var(ddof=1) for x, _ in kept]
    terms = [w * w * v / x.size for (x, w), v in zip(kept, variances, strict=True)]
    se2 = sum(terms)
    freedom = sum(x.size - 1 for x, _ in kept)
    pooled = math.sqrt(sum((x.size - 1) * v for (x, _), v in zip(kept, variances, strict=True)) / freedom)
    if se2 == 0.0:  # no spread at all: the interval is the point
        return Contrast(estimate, 0.0, None, pooled, None, 0.0 if estimate > 0 else 1.0, [estimate, estimate])
    df = se2**2 / sum(t**2 / (x.size - 1) for t, (x, _) in zip(terms, kept, strict=True))
    se = math.sqrt(se2)
    correction = 1 - 3 / (4 * freedom - 1)  # Hedges' small-sample factor
    g = estimate / pooled * correction  # pooled > 0: some group has spread
    half = float(stats.t.ppf(0.975, df)) * se
    p = float(stats.t.sf(estimate / se, df))
    return Contrast(estimate, se, float(df), pooled, float(g), p, [estimate - half, estimate + half])


@dataclass(frozen=True)
class Equivalence:
    """Two one-sided tests (Schuirmann) that mean(b) - mean(a) lies within +-margin, by Welch's
    t: the (1 - 2 alpha) confidence interval of the difference, and equivalence when it lies
    inside (-margin, margin), the same as both one-sided tests rejecting at level alpha."""

    difference: float
    low: float
    high: float
    margin: float
    p_value: float  # the larger of the two one-sided p-values
    equivalent: bool


def welch(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """mean(y) - mean(x), its standard error with unequal variances, and the Welch-Satterthwaite
    degrees of freedom (nan with no spread at all); two or more values a side."""
    va, vb = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    se2 = va + vb
    df = se2**2 / (va**2 / (x.size - 1) + vb**2 / (y.size - 1)) if se2 > 0 else math.nan
    return float(y.mean() - x.mean()), math.sqrt(se2), df


def equivalence(a: Sequence[float], b: Sequence[float], margin: float, alpha: float = 0.05) -> Equivalence:
    """TOST for independent samples ``a`` and ``b`` (at least two each) with unequal variances."""
    from scipy import stats  # only a caller of this test pays for scipy's import

    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if min(x.size, y.size) < 2 or not margin > 0:
        raise ValueError("needs two or more values per sample and a positive margin")
    difference, se, df = welch(x, y)
    if se == 0.0:  # no spread at all: the interval is the point
        inside = abs(difference) < margin
        return Equivalence(difference, difference, difference, margin, 0.0 if inside else 1.0, inside)
    half = float(stats.t.ppf(1 - alpha, df)) * se
    p_lower = float(stats.t.sf((difference + margin) / se, df))  # H0: difference <= -margin
    p_upper = float(stats.t.cdf((difference - margin) / se, df))  # H0: difference >= margin
    low, high = difference - half, difference + half
    return Equivalence(difference, low, high, margin, max(p_lower, p_upper), bool(-margin < low and high < margin))
