"""A naive reference of the novelty variants, computed as the thesis' own tools would.

Thesis lines cited as ``thesis.txt:N``: lines of the thesis' plain text (Overlöper 2020, see
docs/fidelity.md):

- Algorithm 3, line 9 / Algorithm 4, line 10 (thesis.txt:430, 455): "Add (s_i, a_i) to R"
  right after the action is chosen: the pair joins the replay buffer at once, so the windows
  of the next decision step hold it.
- Algorithm 3, line 6 / Algorithm 4, line 6 (thesis.txt:426, 451): "Perform density
  estimation on all K previous data points" at *every* decision step; done here with a fresh
  sklearn ``KernelDensity(kernel="gaussian", bandwidth=0.5)`` (A.7, Table A.6,
  thesis.txt:731-737) fitted on the codes of the last K x M pairs of R, encoded afresh.
- Algorithm 4, line 7 (thesis.txt:452, 442): "at the beginning of each decision step, PCA is
  performed on all L previous data points": a fresh sklearn ``PCA(5, whiten=True)`` (A.5,
  thesis.txt:718-725) on the last L x M pairs of R at every decision step, and sklearn's
  ``transform`` for the codes.
- Algorithm 3/4, lines 7-9 and A.3 (thesis.txt:674-698): pycma, initialised at every
  decision step with the current joint velocity and sigma 0.25, popsize 16, 50 iterations,
  asked and told one population at a time; the objective (Eq. A.1) scores a population's
  feasible candidates with one ``score_samples`` call. The best candidate of all iterations
  is chosen (thesis.txt:418, 253).
- Variant I's autoencoder (A.4, thesis.txt:700-716) in torch, trained at every episode end on
  all pairs (Algorithm 3, line 12, thesis.txt:433): ``engine.autoencoder.AutoencoderEncoder`` with
  each minibatch stepped by torch's autograd and ``optimizer.step()`` (``AutogradAutoencoder``),
  where the engine runs the same kernels by hand: the weights are the engine's, bit for bit.

The naive strategies subclass the engine's (``engine.strategies.novelty``) and replace only
what the naive tools do slowly: the per-step refits from scratch and sklearn's KDE. Everything
else -- the random stream (one ``rng.integers(1, 2**31 - 1)`` seed per search, the autoencoder's init seed
at construction and a training seed per episode end, the baseline's draws while no encoder
can be fitted), Eq. A.1's penalty, the environment (``engine.env.KukaEnv``) and the pair
semantics of ``engine/runner.py`` -- is the engine's. Hence, for one config and seed, the
naive reference and the engine with ``search="cma"`` choose the same actions
(tests/test_equivalence.py).

``kde_refit="step"`` (default) refits the KDE once per decision step, Algorithm 3/4 line 6;
``"call"`` refits it inside every objective call, the other reading of A.3's objective
("a density estimation is performed ... and evaluated on the density estimation of the
compressed representation", thesis.txt:693). Both give the same values; "call" is slower.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from sklearn.neighbors import KernelDensity
from torch import nn

from engine.autoencoder import AutoencoderEncoder
from engine.config import N_JOINTS, ExperimentConfig
from engine.env import KukaEnv
from engine.runner import configure_determinism
from engine.search import Objective
from engine.strategies import Choice, History, Strategy
from engine.strategies.autoencoder import AutoencoderNovelty
from engine.strategies.baseline import Baseline
from engine.strategies.novelty import NoveltyStrategy, constraint_penalty
from engine.strategies.pca import PCANovelty

KdeRefit = Literal["step", "call"]


class NaiveNovelty(NoveltyStrategy):
    """The engine's search with the naive objective: sklearn KDE, refits at every decision step.

    ``timings`` accumulates seconds spent in "fit" (PCA and KDE fits), "encode" (window and
    candidate codes) and "density" (``score_samples``); the rest of a decision is the search.
    ``queries`` counts the candidates scored.
    """

    def __init__(self, config: ExperimentConfig, rng: np.random.Generator, kde_refit: KdeRefit = "step") -> None:
        # The thesis' tool is pycma (A.3), whatever search the config names.
        super().__init__(config.model_copy(update={"search": "cma"}), rng)
        if kde_refit not in ("step", "call"):
            raise ValueError("kde_refit is 'step' or 'call'")
        self.kde_refit = kde_refit
        self.timings: dict[str, float] = defaultdict(float)
        self.queries = 0  # candidates scored by score_samples
        self.kde: KernelDensity | None = None

    @contextmanager
    def timed(self, what: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[what] += time.perf_counter() - start

    def can_fit(self, history: History) -> bool:
        """Whether an encoder can be fitted on R as it stands (the engine's rule)."""
        raise NotImplementedError

    def prepare_window(self, history: History) -> bool:
        """Algorithm 3/4, line 6 (and line 7 for PCA), literally, at every decision step: the
        encoder refitted on its window of R as it stands, the KDE window encoded, sklearn's KDE
        fitted on it."""
        if not self.can_fit(history):
            return False
        self.fit_encoder(history)
        with self.timed("encode"):
            self.window_codes = self.encode(history.window(self.config.kde_window_pairs))
        if self.kde_refit == "step":
            with self.timed("fit"):
                self.kde = self.fit_kde()
        return True

    def fit_encoder(self, history: History) -> None:
        """The encoder's refit inside a decision step (none for the autoencoder)."""

    def rebuild(self, history: History) -> None:
        """Nothing is kept between decision steps."""

    def fit_kde(self) -> KernelDensity:
        return KernelDensity(kernel="gaussian", bandwidth=self.config.kde_bandwidth).fit(self.window_codes)

    def search_objective(self, state: np.ndarray) -> Objective:
        return lambda actions: self.objective(state, actions)  # nothing prepared per decision step

    def objective(self, state: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Eq. A.1 for one population: B + excess if infeasible, else sklearn's log density."""
        cfg = self.config
        values = constraint_penalty(actions, cfg.velocity_limit, cfg.constraint_penalty)
        feasible = values == 0.0
        if feasible.any():
            pairs = np.hstack([np.broadcast_to(state, (int(feasible.sum()), state.size)), actions[feasible]])
            with self.timed("encode"):
                codes = self.encode(pairs)
            if self.kde_refit == "call":
                with self.timed("fit"):
                    self.kde = self.fit_kde()
            with self.timed("density"):
                values[feasible] = self.kde.score_samples(codes)
            self.queries += len(codes)
        return values


class NaivePCANovelty(NaiveNovelty, PCANovelty):
    """Variant II, refitting sklearn's PCA on the last L x M pairs of R at every decision step."""

    def can_fit(self, history: History) -> bool:
        return len(history.window(self.config.pca_window_pairs)) > self.config.latent_dim

    def fit_encoder(self, history: History) -> None:
        with self.timed("fit"):
            self.encoder.fit(history.window(self.config.pca_window_pairs))  # Algorithm 4, line 7

    def encode(self, pairs: np.ndarray) -> np.ndarray:
        encoder = self.encoder
        return encoder.pca.transform(encoder.standardizer(pairs))  # sklearn's own transform


class AutogradAutoencoder(AutoencoderEncoder):
    """The engine's autoencoder, each minibatch stepped as torch's tutorials do, by torch's own
    fused Adam (the engine's FusedAdam is its step written out)."""

    def __init__(self, config: ExperimentConfig, seed: int) -> None:
        super().__init__(config, seed)
        self.optimizer = torch.optim.Adam(
            self.net.parameters(),
            lr=config.ae_learning_rate,
            betas=(config.ae_beta1, config.ae_beta2),
            eps=config.ae_eps,
            fused=True,
        )

    @contextmanager
    def _minibatch_steps(self) -> Iterator[Callable[[torch.Tensor], torch.Tensor]]:
        loss_fn = nn.MSELoss()

        def step(xb: torch.Tensor) -> torch.Tensor:
            self.optimizer.zero_grad()
            loss = loss_fn(self.net(xb), xb)
            loss.backward()
            self.optimizer.step()
            return loss

        yield step


class NaiveAutoencoderNovelty(NaiveNovelty, AutoencoderNovelty):
    """Variant I: the autoencoder trained by autograd, the window re-encoded at every decision step."""

    encoder_class = AutogradAutoencoder

    def can_fit(self, history: History) -> bool:
        return self.encoder.trained


def make_naive_strategy(
    variant: str, config: ExperimentConfig, rng: np.random.Generator, kde_refit: KdeRefit = "step"
) -> Strategy:
    if variant == "baseline":
        return Baseline(config, rng)  # nothing to be naive about
    classes = {"pca": NaivePCANovelty, "autoencoder": NaiveAutoencoderNovelty}
    if variant not in classes:
        raise ValueError(f"the naive reference covers baseline, pca and autoencoder, not {variant!r}")
    return classes[variant](config, rng, kde_refit)


@dataclass
class Episode:
    """One episode's pairs as ``engine/runner.py`` records them, and the choices' details."""

    episode: int
    states: np.ndarray  # (M, 14): s_m, before the action
    actions: np.ndarray  # (M, 7)
    ee: np.ndarray  # (M, 3): end-effector position of s_m
    choices: list[Choice] = field(default_factory=list)
    physics_seconds: float = 0.0
    decide_seconds: float = 0.0
    fit_seconds: float = 0.0  # the strategy's end_episode


def run_strategy(
    strategy: Strategy, config: ExperimentConfig, history: History | None = None, env: KukaEnv | None = None
) -> Iterator[Episode]:
    """Episodes of ``strategy`` in the order of ``engine.runner._run_episode``: reset, then per
    decision step choose, record (s_m, a_m, ee(s_m)), append the pair to the history, step; at
    the end call ``end_episode``."""
    configure_determinism()
    history = History() if history is None else history
    own_env = env is None
    env = KukaEnv(config) if own_env else env
    m = config.steps_per_episode
    try:
        for episode in range(config.episodes):
            record = Episode(episode, np.empty((m, 2 * N_JOINTS)), np.empty((m, N_JOINTS)), np.empty((m, 3)))
            state = env.reset()
            for step in range(m):
                t0 = time.perf_counter()
                choice = strategy.choose_action(state, history)
                t1 = time.perf_counter()
                record.states[step], record.actions[step], record.ee[step] = (
                    state,
                    choice.action,
                    env.end_effector_position(),
                )
                record.choices.append(choice)
                history.append(np.concatenate([state, choice.action]))  # joins R at once, as in the runner
                state = env.step(choice.action).next_state
                record.decide_seconds += t1 - t0
                record.physics_seconds += time.perf_counter() - t1
            t2 = time.perf_counter()
            strategy.end_episode(history)
            record.fit_seconds = time.perf_counter() - t2
            yield record
    finally:
        if own_env:
            env.close()


def run_naive(variant: str, config: ExperimentConfig, kde_refit: KdeRefit = "step") -> Iterator[Episode]:
    """A whole naive run: one generator from the seed, as ``engine.runner.run_job``."""
    configure_determinism()
    rng = np.random.default_rng(config.seed)
    return run_strategy(make_naive_strategy(variant, config, rng, kde_refit), config)
