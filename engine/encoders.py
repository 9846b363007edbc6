"""The compressions of a 21-D (state, action) pair to ``latent_dim`` = 5 dimensions, and what
they share: Variant II's PCA (A.5, Table A.5) here; Variant I's autoencoder (A.4, Tables A.3,
A.4) in engine.autoencoder, the only engine module that imports torch. Both take an optional
standardisation of the pairs (not in the thesis; off by default).

sklearn is imported by ``PCAEncoder.fit`` (the naive reference and the evaluation), not here:
the engine's per-step refit (``fit_moments``) needs numpy alone, and a pca run need not wait
for sklearn's import.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from engine.config import PAIR_DIM, ExperimentConfig
from engine.kernels import pca_candidates, slide_moments

if TYPE_CHECKING:
    from sklearn.decomposition import PCA


@dataclass(frozen=True)
class CandidateEncoder:
    """Codes of (state, a) for the actions a (n, 7) of one search in one state -> (n, latent).
    ``kernel_args``, where there are any, are the same map for engine.kernels'
    ``encode_candidates``, so that a whole search can run compiled."""

    encode: Callable[[np.ndarray], np.ndarray]
    kernel_args: tuple | None = None

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        return self.encode(actions)


def kernel_encoder(kernel: Callable, args: tuple, latent: int, compiled: bool = True) -> CandidateEncoder:
    """A CandidateEncoder that calls ``kernel(*args, actions, out)``; ``compiled``: ``kernel`` is
    what engine.kernels' ``encode_candidates`` runs on ``args``."""

    def encode(actions: np.ndarray) -> np.ndarray:
        out = np.empty((len(actions), latent))
        kernel(*args, np.ascontiguousarray(actions, dtype=np.float64), out)
        return out

    return CandidateEncoder(encode, args if compiled else None)


class Standardizer:
    """z-score per column on the fitting data; the identity when standardisation is off."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.mean = np.zeros(PAIR_DIM)
        self.scale = np.ones(PAIR_DIM)

    def fit(self, pairs: np.ndarray) -> None:
        if self.enabled:
            self._set(pairs.mean(axis=0), pairs.std(axis=0))

    def fit_moments(self, mean: np.ndarray, variance: np.ndarray) -> None:
        """``fit`` from the fitting data's mean and (population) variance per column."""
        if self.enabled:
            self._set(mean, np.sqrt(variance))

    def _set(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.mean = mean
        self.scale = np.where(std > 0, std, 1.0)

    def __call__(self, pairs: np.ndarray) -> np.ndarray:
        return (pairs - self.mean) / self.scale if self.enabled else pairs


class WindowMoments:
    """The count, mean and covariance of the last ``size`` pairs of the replay buffer R, kept as
    sums about a shift while the window slides: the sufficient statistics of Variant II's PCA
    refit at every decision step (PCAEncoder.fit_moments), O(d^2) per pair that joins or leaves
    instead of O(size d^2) per refit.

    ``rebuild`` sums the window afresh, about its own mean (so the sums cancel little when the
    covariance is formed); ``advance`` then adds each pair that joins R and removes each that
    leaves the window, in order (engine.kernels.slide_moments). Both depend on R's pairs alone:
    a strategy rebuilds at every episode end and on a resume from a checkpoint, so a resumed run
    continues with the same bits as an uninterrupted one."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.end = 0  # the window is R[max(0, end - size) : end]
        self.shift = np.zeros(PAIR_DIM)
        self.total = np.zeros(PAIR_DIM)  # sum of (x - shift) over the window
        self.gram = np.zeros((PAIR_DIM, PAIR_DIM))  # sum of (x - shift)(x - shift)^T

    @property
    def count(self) -> int:
        return min(self.end, self.size)

    def rebuild(self, pairs: np.ndarray) -> None:
        """The sums over the last ``size`` rows of ``pairs`` (all of R), afresh."""
        window = pairs[max(0, len(pairs) - self.size) :]
        self.end = len(pairs)
        self.shift = window.mean(axis=0) if len(window) else np.zeros(PAIR_DIM)
        centred = window - self.shift
        self.total = centred.sum(axis=0)
        self.gram = centred.T @ centred

    def advance(self, pairs: np.ndarray) -> None:
        """Slide to the last ``size`` rows of ``pairs``: all of R, which has only grown since."""
        if len(pairs) < self.end:
            raise ValueError("the replay buffer only grows")
        slide_moments(pairs, self.end, len(pairs), self.size, self.shift, self.total, self.gram)
        self.end = len(pairs)

    def mean_and_covariance(self) -> tuple[np.ndarray, np.ndarray]:
        """The window's mean and covariance (divided by n - 1, as sklearn's PCA); n >= 2."""
        n = self.count
        if n < 2:
            raise ValueError("a covariance needs two pairs")
        mean = self.shift + self.total / n
        return mean, (self.gram - np.outer(self.total, self.total) / n) / (n - 1)


class PCAEncoder:
    """PCA, 5 whitened components, svd_solver "auto" (Table A.5): fitted by sklearn (``fit``: the
    naive reference and the evaluation), or the same map from a window's moments
    (``fit_moments``: the engine's refit at every decision step)."""

    def __init__(self, config: ExperimentConfig) -> None:
        self.config = config
        self.standardizer = Standardizer(config.standardize)
        self.pca: PCA | None = None

    def fit(self, pairs: np.ndarray) -> None:
        from sklearn.decomposition import PCA

        self.standardizer.fit(pairs)
        self.pca = PCA(n_components=self.config.latent_dim, whiten=True, random_state=0).fit(self.standardizer(pairs))
        # The fitted map as plain arrays: transform(x) = (x - mean) @ W, W = components.T / sqrt(var).
        self._mean = self.pca.mean_
        self._projection = self.pca.components_.T / np.sqrt(self.pca.explained_variance_)

    def fit_moments(self, moments: WindowMoments) -> None:
        """``fit`` on the pairs of ``moments``' window, from their mean and covariance: the
        arithmetic of sklearn's "covariance_eigh" solver (which its "auto" policy takes for a
        window of at least 10 x 21 pairs, and which decomposes the covariance where the others
        decompose the centred pairs: the same components, to rounding), its sign convention
        (each component's largest entry positive) and whitening. tests/test_encoders.py checks
        the components against sklearn's refit."""
        mean, covariance = moments.mean_and_covariance()
        if self.standardizer.enabled:  # the standardised pairs: mean 0, covariance C / (s s^T)
            n = moments.count
            self.standardizer.fit_moments(mean, np.diag(covariance) * ((n - 1) / n))
            scale = self.standardizer.scale
            mean, covariance = np.zeros(PAIR_DIM), covariance / np.outer(scale, scale)
        eigenvalues, vectors = np.linalg.eigh(covariance)  # ascending
        k = self.config.latent_dim
        variance = np.maximum(eigenvalues[::-1][:k], 0.0)  # sklearn clips rounding below 0
        components = vectors[:, ::-1][:, :k].T
        components *= np.sign(components[np.arange(k), np.argmax(np.abs(components), axis=1)])[:, None]
        self.pca = None  # no sklearn model behind this map (reconstruct needs ``fit``)
        self._mean = mean
        self._projection = components.T / np.sqrt(variance)

    def encode(self, pairs: np.ndarray) -> np.ndarray:
        return (self.standardizer(pairs) - self._mean) @ self._projection

    def candidate_encoder(self, state: np.ndarray) -> CandidateEncoder:
        """Codes of (``state``, a) for the actions a of one search. PCA is affine, so the
        state's share, (s - mean_s) W_s, is computed once per decision step, not per population."""
        s_dim = state.size
        pair = np.concatenate([state, np.zeros(PAIR_DIM - s_dim)])
        centred = self.standardizer(pair) - self._mean  # its action half: (0 - m_a) / sc_a - mean_a
        offset = centred[:s_dim] @ self._projection[:s_dim] + centred[s_dim:] @ self._projection[s_dim:]
        action_projection = np.ascontiguousarray(self._projection[s_dim:] / self.standardizer.scale[s_dim:, None])
        return kernel_encoder(pca_candidates, (offset, action_projection), self.config.latent_dim)

    def reconstruct(self, pairs: np.ndarray) -> np.ndarray:
        assert self.pca is not None
        x = self.pca.inverse_transform(self.pca.transform(self.standardizer(pairs)))
        return x * self.standardizer.scale + self.standardizer.mean if self.config.standardize else x
