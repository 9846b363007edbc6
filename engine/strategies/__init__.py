"""The five strategies, by the variant names clients use."""

from __future__ import annotations

import numpy as np

from engine.config import ExperimentConfig
from engine.strategies.base import Choice, EpisodeUpdate, History, Strategy
from engine.strategies.baseline import Baseline
from engine.strategies.controls import MaxSpeed, Uniform
from engine.strategies.novelty import AutoencoderNovelty, PCANovelty

STRATEGIES: dict[str, type[Strategy]] = {
    cls.name: cls for cls in (Baseline, PCANovelty, AutoencoderNovelty, Uniform, MaxSpeed)
}

# The variants by their measured cost per decision step, dearest first (novelty search and, for
# the autoencoder, training at every episode end; benchmarks/bench_decision_step.py). The runs
# of one experiment are queued in this order: with the long ones started first, two workers
# finish a protocol of unequal runs close to together (longest-processing-time-first).
DEAREST_FIRST: tuple[str, ...] = ("autoencoder", "pca", "baseline", "uniform", "max_speed")


def make_strategy(variant: str, config: ExperimentConfig, rng: np.random.Generator) -> Strategy:
    try:
        return STRATEGIES[variant](config, rng)
    except KeyError:
        raise ValueError(f"unknown variant {variant!r}; known: {', '.join(STRATEGIES)}") from None


__all__ = ["DEAREST_FIRST", "STRATEGIES", "Choice", "EpisodeUpdate", "History", "Strategy", "make_strategy"]
