"""Exploration via state-action novelty (section 4.2): Variant I (autoencoder, Algorithm 3)
and Variant II (PCA, Algorithm 4).

At every decision step CMA-ES searches for the action whose compressed (state, action) pair
has the lowest Gaussian kernel density under the compressed pairs of the last K episodes.

Choices where the thesis is ambiguous (see docs/fidelity.md):
- Windows hold *completed* episodes: the KDE (K) and PCA (L) windows, and the autoencoder,
  change only at episode ends, so they are fitted once per episode, not per decision step.
- Before the first encoder is fitted there is nothing to be novel against: the variant draws
  the baseline's action. The autoencoder is first trained at the end of episode 0; PCA is first
  fitted at the first episode end whose L-window holds more than latent_dim pairs.
- Eq. A.1's penalty when some joints exceed the limit: B + sum_i max(|a_i| - a_c, 0).
- The search minimises the log density: the same order as the density wherever the density
  is representable, without ties where it underflows to 0. The best candidate of all
  iterations is chosen (Algorithm 3, line 8).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from engine.config import N_JOINTS, ExperimentConfig
from engine.density import GaussianKDE
from engine.encoders import AutoencoderEncoder, CandidateEncoder, PCAEncoder
from engine.kernels import constraint_penalty, lean_novelty_search, novelty_values
from engine.search import CompiledLoop, SearchResult, cma_search, lean_search
from engine.strategies.base import Choice, EpisodeUpdate, History, Strategy
from engine.strategies.baseline import sample_baseline_action

SEED_BOUND = 2**31 - 1  # seeds drawn for pycma and torch lie in [1, SEED_BOUND)


class NoveltyObjective:
    """Eq. A.1 in one state, for whole populations: the penalty if infeasible, else the log
    density of the code under the KDE window. Where the encoder has a compiled form, a
    population is one compiled call (engine.kernels.novelty_values), and ``compiled_loop`` is
    the lean search's whole loop compiled with this objective; otherwise the same steps one
    after another, and ``compiled_loop`` is None."""

    def __init__(self, config: ExperimentConfig, encode_actions: CandidateEncoder, kde: GaussianKDE) -> None:
        self.limit, self.penalty = config.velocity_limit, config.constraint_penalty
        self.encode_actions, self.kde = encode_actions, kde
        self.compiled = encode_actions.kernel_args is not None
        self.compiled_loop: CompiledLoop | None = self._compiled_loop if self.compiled else None
        if self.compiled:
            self._args = (self.limit, self.penalty, encode_actions.kernel_args, kde.kernel_args)
            self._codes = np.empty((config.cma_popsize, config.latent_dim))

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        if self.compiled:
            if len(actions) > len(self._codes):
                self._codes = np.empty((len(actions), self._codes.shape[1]))
            values, queries, kernels = novelty_values(
                np.ascontiguousarray(actions, dtype=np.float64), *self._args, self._codes
            )
            self._count(queries, kernels)
            return values
        values = constraint_penalty(actions, self.limit, self.penalty)
        feasible = values == 0.0
        if feasible.any():
            values[feasible] = self.kde.log_density(self.encode_actions(actions[feasible]))
        return values

    def _compiled_loop(self, zs, mean, sigma0, weights, mu, constants):
        """engine.search.lean_search's loop, compiled with this objective: (best, best value)."""
        best, best_value, queries, kernels = lean_novelty_search(zs, mean, sigma0, weights, mu, constants, *self._args)
        self._count(queries, kernels)
        return best, best_value

    def _count(self, queries: int, kernels: int) -> None:
        """The compiled calls' work, on the KDE's counters (as its own calls count theirs)."""
        self.kde.queries += queries
        self.kde.kernel_evaluations += kernels


class NoveltyStrategy(Strategy):
    """The search shared by both variants; a subclass says how the encoder is refitted."""

    def __init__(self, config: ExperimentConfig, rng: np.random.Generator) -> None:
        super().__init__(config, rng)
        self.window_codes: np.ndarray | None = None  # compressed pairs of the last K episodes
        self.kde: GaussianKDE | None = None  # the KDE on them, prepared once per episode

    # -- the encoder, per variant --------------------------------------------------------
    def encode(self, pairs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def refit(self, history: History) -> bool:
        """Refit the encoder on ``history``; False while it cannot be fitted yet."""
        raise NotImplementedError

    # -- Algorithms 3/4, lines 6-9 -----------------------------------------------------
    def prepare_window(self, history: History) -> None:
        """Compress the KDE window once per episode (the window changes only at episode ends)."""
        self.window_codes = self.encode(history.window(self.config.kde_window_episodes))
        self.kde = GaussianKDE(self.window_codes, self.config.kde_bandwidth)

    def search_objective(self, state: np.ndarray) -> NoveltyObjective:
        """Eq. A.1 in ``state``, for whole populations. The state is fixed during one search, so
        what depends on it alone (the encoder's share of it, the window's order about the
        candidates' codes) is prepared here, once per decision step."""
        encode_actions = self.candidate_encoder(state)
        # The candidates' codes lie close together, about the code of the search's mean: the
        # KDE sums over the window points near it that can matter (GaussianKDE.near). Any
        # reference is correct; two rows keep the autoencoder's compiled encoder off torch's
        # one-row path (engine.kernels.autoencoder_candidates).
        kde = self.kde.near(encode_actions(np.repeat(state[None, N_JOINTS:], 2, axis=0))[0])
        return NoveltyObjective(self.config, encode_actions, kde)

    def candidate_encoder(self, state: np.ndarray) -> CandidateEncoder:
        """The encoder's per-state map of one search (its ``candidate_encoder``)."""
        return self.encoder.candidate_encoder(state)

    def objective(self, state: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Eq. A.1 for one population of ``actions`` in ``state``."""
        return self.search_objective(state)(actions)

    def choose_action(self, state: np.ndarray, history: History) -> Choice:
        cfg = self.config
        if self.window_codes is None:
            return Choice(sample_baseline_action(self.rng, cfg.velocity_limit))
        # Algorithms 3/4, line 8: the action of least density, by CMA-ES (A.3).
        result = self.search(self.search_objective(state), state, seed=int(self.rng.integers(1, SEED_BOUND)))
        # A best candidate is feasible unless no candidate ever was; clipping keeps |a_i| <= a_c.
        action = np.clip(result.best, -cfg.velocity_limit, cfg.velocity_limit)
        return Choice(action, result.best_value, result.iterations, result.evaluations, result.stop_reason)

    def search(self, objective: NoveltyObjective, state: np.ndarray, seed: int) -> SearchResult:
        """Minimise ``objective`` from the current joint velocity (Table A.2: the search's mean)
        with pycma (config ``search: cma``) or the lean CMA-ES, whose loop runs compiled with the
        objective where the objective has a compiled form (``search: lean``)."""
        cfg = self.config
        mean = state[N_JOINTS:]
        if cfg.search == "cma":
            return cma_search(objective, mean, cfg.cma_sigma0, cfg.cma_popsize, cfg.cma_maxiter, seed)
        return lean_search(
            objective, mean, cfg.cma_sigma0, cfg.cma_popsize, cfg.cma_maxiter, seed, compiled=objective.compiled_loop
        )

    def end_episode(self, history: History) -> EpisodeUpdate:
        start = time.perf_counter()
        update = self._update_encoder(history)
        if self.refit(history):
            self.prepare_window(history)
        update.fit_seconds = time.perf_counter() - start
        return update

    def _update_encoder(self, history: History) -> EpisodeUpdate:
        return EpisodeUpdate()

    def load_state_dict(self, state: dict[str, Any], history: History) -> None:
        super().load_state_dict(state, history)
        if len(history) and self.refit(history):
            self.prepare_window(history)


class PCANovelty(NoveltyStrategy):
    """Variant II: PCA fitted on the pairs of the last L episodes (Algorithm 4, line 7)."""

    name = "pca"

    def __init__(self, config: ExperimentConfig, rng: np.random.Generator) -> None:
        super().__init__(config, rng)
        self.encoder = PCAEncoder(config)

    def encode(self, pairs: np.ndarray) -> np.ndarray:
        return self.encoder.encode(pairs)

    def refit(self, history: History) -> bool:
        window = history.window(self.config.pca_window_episodes)
        if len(window) <= self.config.latent_dim:
            return False
        self.encoder.fit(window)
        return True


class AutoencoderNovelty(NoveltyStrategy):
    """Variant I: the autoencoder, trained at every episode end for 20 epochs on all pairs
    collected so far (Algorithm 3, line 12)."""

    name = "autoencoder"
    uses_torch = True
    encoder_class = AutoencoderEncoder

    def __init__(self, config: ExperimentConfig, rng: np.random.Generator) -> None:
        super().__init__(config, rng)
        self.encoder = self.encoder_class(config, seed=int(rng.integers(1, SEED_BOUND)))

    def encode(self, pairs: np.ndarray) -> np.ndarray:
        return self.encoder.encode(pairs)

    def _update_encoder(self, history: History) -> EpisodeUpdate:
        losses, _ = self.encoder.train(
            history.all(), seed=int(self.rng.integers(1, SEED_BOUND)), torch_exact=self.torch_exact
        )
        return EpisodeUpdate(train_losses=losses)

    def refit(self, history: History) -> bool:
        return self.encoder.trained  # trained in _update_encoder, or restored from a checkpoint

    @property
    def torch_exact(self) -> bool:
        """pycma must choose the naive reference's actions, so its training and codes are
        torch's bit for bit; the lean search takes the compiled training and forward pass on
        any machine (AutoencoderEncoder.train, .candidate_encoder)."""
        return self.config.search == "cma"

    def candidate_encoder(self, state: np.ndarray) -> CandidateEncoder:
        return self.encoder.candidate_encoder(state, torch_codes=self.torch_exact)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "encoder": self.encoder.state_dict()}

    def load_state_dict(self, state: dict[str, Any], history: History) -> None:
        self.encoder.load_state_dict(state["encoder"])
        super().load_state_dict(state, history)
