"""The strategies, by the variant names clients use (engine.variants).

A strategy's module is imported when a run first asks for it: a baseline run never imports
the novelty search's encoders, torch or the compiled kernels.
"""

from __future__ import annotations

import importlib

import numpy as np

from engine.config import ExperimentConfig
from engine.strategies.base import Choice, EpisodeUpdate, History, Strategy
from engine.variants import VARIANTS

# variant -> (module, class); every name of engine.variants.VARIANTS has one (tests/test_engine.py)
STRATEGY_CLASSES: dict[str, tuple[str, str]] = {
    "baseline": ("engine.strategies.baseline", "Baseline"),
    "pca": ("engine.strategies.pca", "PCANovelty"),
    "autoencoder": ("engine.strategies.autoencoder", "AutoencoderNovelty"),
    "uniform": ("engine.strategies.controls", "Uniform"),
    "max_speed": ("engine.strategies.controls", "MaxSpeed"),
    "pink": ("engine.strategies.noise", "Pink"),
    "ou": ("engine.strategies.noise", "OrnsteinUhlenbeck"),
}


def strategy_class(variant: str) -> type[Strategy]:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
    module, name = STRATEGY_CLASSES[variant]
    return getattr(importlib.import_module(module), name)


def make_strategy(variant: str, config: ExperimentConfig, rng: np.random.Generator) -> Strategy:
    return strategy_class(variant)(config, rng)


__all__ = ["STRATEGY_CLASSES", "Choice", "EpisodeUpdate", "History", "Strategy", "make_strategy", "strategy_class"]
