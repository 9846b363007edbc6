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


def make_strategy(variant: str, config: ExperimentConfig, rng: np.random.Generator) -> Strategy:
    try:
        return STRATEGIES[variant](config, rng)
    except KeyError:
        raise ValueError(f"unknown variant {variant!r}; known: {', '.join(STRATEGIES)}") from None


__all__ = ["STRATEGIES", "Choice", "EpisodeUpdate", "History", "Strategy", "make_strategy"]
