"""The variants: their names (a contract with clients), labels and orders, each listed once.

Every other module takes these from here: the config's ``Variant`` type, the strategies'
registry, the queue's order, the report's columns and labels.
"""

from __future__ import annotations

from typing import Literal, get_args

Variant = Literal["baseline", "pca", "autoencoder", "uniform", "max_speed", "pink", "ou"]
VARIANTS: tuple[str, ...] = get_args(Variant)
NOVELTY_VARIANTS: tuple[str, ...] = ("pca", "autoencoder")  # Variant II, Variant I (section 4.2)
# What the novelty variants must beat, none of them in the thesis: is novelty search "smarter" or
# only "faster" than the baseline (uniform, max_speed), and better than well-made noise (pink, ou)?
CONTROL_VARIANTS: tuple[str, ...] = ("uniform", "max_speed", "pink", "ou")

LABELS: dict[str, str] = {
    "autoencoder": "Autoencoder",
    "pca": "PCA",
    "baseline": "Baseline",
    "uniform": "Uniform",
    "max_speed": "Max speed",
    "pink": "Pink noise",
    "ou": "OU noise",
}
ABBREVIATIONS: dict[str, str] = {
    "autoencoder": "AE",
    "pca": "PCA",
    "baseline": "BL",
    "uniform": "UNI",
    "max_speed": "MAX",
    "pink": "PINK",
    "ou": "OU",
}

# The thesis' column order in its tables (AE, PCA, BL), the controls after them.
TABLE_ORDER: tuple[str, ...] = ("autoencoder", "pca", "baseline", "uniform", "max_speed", "pink", "ou")

# The variants by their cost per decision step, dearest first (novelty search and, for the
# autoencoder, training at every episode end; benchmarks/bench_decision_step.py). The runs of one
# experiment are queued in this order: with the long ones started first, two workers finish a
# protocol of unequal runs close together (longest-processing-time-first). The rest cost about the
# physics alone: pink and ou draw an episode's actions once, at its first step.
DEAREST_FIRST: tuple[str, ...] = ("autoencoder", "pca", "baseline", "uniform", "max_speed", "pink", "ou")

# Encoders: the kinds the novelty variants train, and what an evaluation may encode a run with
# ("own": the run's own encoder; a kind: one fitted on the run's data; "shared": one PCA on all runs).
ENCODER_KINDS: tuple[str, ...] = ("autoencoder", "pca")
ENCODER_CHOICES: tuple[str, ...] = ("own", "pca", "autoencoder", "shared")
