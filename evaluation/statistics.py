"""Statistics over the seeds of a variant: mean and sample variance, and whether a difference of
two means exceeds the seed-to-seed spread."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from evaluation.models import Comparison, SeedStat, Stat

SPREAD_FACTOR = 2.0  # |mean diff| > SPREAD_FACTOR x pooled sd counts as beyond seed-to-seed spread


def _to_list(x: Any) -> Stat:
    return x.tolist() if isinstance(x, np.ndarray) else float(x)


def seed_stat(values: Sequence[Any], run_ids: Sequence[str] | None = None) -> SeedStat:
    """Mean and sample variance (ddof=1) over seeds of scalars or equal-length vectors.

    None values (a metric not available for a run) are left out; variance is None with fewer
    than two values ("not available", never 0).
    """
    run_ids = list(run_ids) if run_ids is not None else [None] * len(values)
    kept = [(v, r) for v, r in zip(values, run_ids, strict=False) if v is not None]
    kept_values, kept_ids = [v for v, _ in kept], [r for _, r in kept]
    if not kept:
        return SeedStat(mean=None, variance=None, n=0, values=kept_values, run_ids=kept_ids)
    arr = np.asarray(kept_values, dtype=np.float64)
    variance = _to_list(arr.var(axis=0, ddof=1)) if len(kept) >= 2 else None
    return SeedStat(
        mean=_to_list(arr.mean(axis=0)), variance=variance, n=len(kept), values=kept_values, run_ids=kept_ids
    )


def compare(a: SeedStat, b: SeedStat) -> Comparison:
    """Difference of two scalar seed stats (a - b), the spread (SPREAD_FACTOR x pooled sample
    standard deviation), whether |difference| exceeds it, and a verdict: "higher" / "lower" (beyond
    the spread), "within spread", or None when the spread is not available (fewer than 2 seeds)."""
    if a.mean is None or b.mean is None:
        return Comparison(difference=None, spread=None, exceeds_spread=None, verdict=None)
    difference = float(a.mean - b.mean)
    if a.variance is None or b.variance is None:
        return Comparison(difference=difference, spread=None, exceeds_spread=None, verdict=None)
    pooled = ((a.n - 1) * a.variance + (b.n - 1) * b.variance) / (a.n + b.n - 2)
    spread = SPREAD_FACTOR * math.sqrt(pooled)
    exceeds = bool(abs(difference) > spread)
    verdict = ("higher" if difference > 0 else "lower") if exceeds else "within spread"
    return Comparison(difference=difference, spread=spread, exceeds_spread=exceeds, verdict=verdict)
