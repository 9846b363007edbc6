"""The encoders an evaluation compresses a run's data with: the run's own (what it had after c
episodes), one fitted on the data, and the shared PCA fitted on all runs of an experiment."""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Sequence

import numpy as np
import torch

from engine.autoencoder import AutoencoderEncoder
from engine.config import ExperimentConfig
from engine.encoders import PCAEncoder
from engine.variants import ENCODER_KINDS
from evaluation.data import RunData, check_compatible, check_run_checkpoints, check_runs_checkpoints, run_order

Encoder = PCAEncoder | AutoencoderEncoder
SHARED_ENCODER_KIND = "pca"  # deterministic: no training budget to argue about
SharedEncoders = dict[int, tuple[PCAEncoder, np.ndarray]]  # checkpoint -> (encoder, value ranges (d, 2))


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    # As the runner: one intra-op thread, so a fitted autoencoder is the same process after process.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class TooFewPairs(ValueError):
    """An encoder cannot be fitted on the pairs asked for: a checkpoint too early to evaluate."""


def fit_encoder(kind: str, pairs: np.ndarray, config: ExperimentConfig, seed: int) -> Encoder:
    """A PCA (Table A.5) fitted on ``pairs``, or a fresh autoencoder (Tables A.3, A.4) trained on them
    once for ``config.ae_epochs`` epochs (initialisation and shuffling from ``seed``)."""
    pairs = np.asarray(pairs, dtype=np.float64)
    if len(pairs) <= config.latent_dim:
        raise TooFewPairs(
            f"fitting a {kind} encoder needs more than latent_dim={config.latent_dim} pairs, got {len(pairs)}"
        )
    if kind == "pca":
        encoder: Encoder = PCAEncoder(config)
        encoder.fit(pairs)
    elif kind == "autoencoder":
        encoder = AutoencoderEncoder(config, seed=int(seed))
        with _one_torch_thread():
            encoder.train(pairs, seed=int(seed))
    else:
        raise ValueError(f"unknown encoder kind {kind!r}; known: {', '.join(ENCODER_KINDS)}")
    return encoder


def own_encoder(run: RunData, c: int) -> Encoder | None:
    """The encoder the run itself had after c episodes; None for variants without one."""
    check_run_checkpoints(run, [c])
    if run.variant == "pca":
        window = run.pairs[run.rows(max(0, c - run.config.pca_window_episodes)) : run.rows(c)]
        return fit_encoder("pca", window, run.config, seed=0)  # Algorithm 4, line 7: last L episodes
    if run.variant == "autoencoder":
        state = (run.autoencoder_states or {}).get(c - 1)
        if state is None:
            raise ValueError(f"run {run.run_id}: no autoencoder state stored with episode {c - 1} (checkpoint {c})")
        encoder = AutoencoderEncoder(run.config, seed=0)
        encoder.load_state_dict(state)
        return encoder
    return None


def fit_shared(runs: Sequence[RunData], c: int) -> tuple[PCAEncoder, np.ndarray]:
    """ONE PCA on the union of data[:c] of all runs, and the (d, 2) min..max of all runs' codes
    (a degenerate range widened by +-0.5)."""
    if not runs:
        raise ValueError("no runs")
    check_compatible(runs)
    check_runs_checkpoints(runs, [c])
    ordered = sorted(runs, key=run_order)
    encoder = fit_encoder(SHARED_ENCODER_KIND, np.concatenate([r.data(c) for r in ordered]), ordered[0].config, seed=0)
    codes = np.concatenate([encoder.encode(r.data(c)) for r in ordered])
    lo, hi = codes.min(axis=0), codes.max(axis=0)
    degenerate = ~(hi > lo)
    lo, hi = np.where(degenerate, lo - 0.5, lo), np.where(degenerate, hi + 0.5, hi)
    return encoder, np.column_stack([lo, hi])


def fit_shared_encoders(runs: Sequence[RunData], checkpoints: Iterable[int]) -> SharedEncoders:
    """fit_shared at every checkpoint: fit once per experiment, pass to run_metrics."""
    return {c: fit_shared(runs, c) for c in sorted(set(int(c) for c in checkpoints))}
