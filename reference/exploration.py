"""The thesis' exploration, read top to bottom: Algorithm 2 (the baseline) and Algorithms 3 and 4
(state-action novelty, Variants I and II), with the tools the thesis names and every refit done
afresh where the algorithms ask for it.

``thesis.txt:N`` cites line N of the thesis' plain text (docs/fidelity.md). The tools: pycma
(A.3), sklearn's KernelDensity (A.7) and PCA (A.5), torch (A.4; reference.compression). The
"Environment" of the algorithms, and their settings (Appendix A), are the engine's physics and
parameters (engine.env, engine.config); nothing else of the engine is used.

Where the thesis leaves a choice open, this reads it as the engine does (docs/fidelity.md), so
that for one config and seed it chooses exactly the engine's actions with ``search: "cma"``
(tests/test_equivalence.py):

- the run's one random stream, ``numpy.random.default_rng(seed)``, feeds, in this order: the
  autoencoder's initialisation seed (Variant I, line 1); at each decision step either the
  baseline's draws (while no compression can be fitted: nothing to be novel against) or the seed
  of that step's pycma search; at each episode end the autoencoder's shuffling seed (line 12);
- Eq. A.1's density is the log density, its penalty B plus the excess summed over the joints;
- the KDE window is the last K x M pairs of R as it stands (so at step j of an episode it holds
  that episode's pairs 0..j-1), the PCA window the last L x M; before a window is full, all of R.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import cma
import numpy as np
import torch
from sklearn.neighbors import KernelDensity
from threadpoolctl import threadpool_limits

from engine.config import N_JOINTS, PAIR_DIM, ExperimentConfig
from engine.env import KukaEnv
from reference.compression import Autoencoder, PCACompression

KdeRefit = Literal["step", "call"]
Compress = Callable[[np.ndarray], np.ndarray]  # pairs (n, 21) -> codes (n, 5)
SEED_BOUND = 2**31 - 1  # pycma's and torch's seeds are drawn from [1, SEED_BOUND): pycma reads 0 as "the clock"


def draw_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(1, SEED_BOUND))


@dataclass(frozen=True)
class Decision:
    """The action of one decision step, and what its search saw (nothing for a baseline draw)."""

    action: np.ndarray
    log_density: float = math.nan  # Eq. A.1 of the chosen action
    iterations: int = 0
    evaluations: int = 0
    stop_reason: str = ""


# -- Algorithm 2 and Eq. A.1 ---------------------------------------------------------------------
def sample_until_feasible(rng: np.random.Generator, limit: float) -> np.ndarray:
    """Algorithm 2, lines 6-8 (thesis.txt:285-289): "repeat: sample a ~ N(0, sigma) until a
    satisfies C", with A.6's sigma = a_c / sqrt(2) (thesis.txt:729) read as the standard deviation
    and C: |a_i| <= a_c for every joint."""
    sigma = limit / math.sqrt(2.0)
    while True:
        action = rng.normal(0.0, sigma, N_JOINTS)
        if np.all(np.abs(action) <= limit):
            return action


def penalty(actions: np.ndarray, limit: float, b: float) -> np.ndarray:
    """Eq. A.1's first case (thesis.txt:695-698), per candidate: B + |a - a_c| where a exceeds a_c,
    the excess summed joint after joint; 0 where a satisfies C."""
    excess = np.zeros(len(actions))
    for joint in range(actions.shape[1]):
        excess += np.maximum(np.abs(actions[:, joint]) - limit, 0.0)
    return np.where(excess > 0, b + excess, 0.0)


class BaselineExplorer:
    """Algorithm 2 (thesis.txt:275-295): the baseline, stochastic sampling."""

    def __init__(self, config: ExperimentConfig) -> None:
        self.config = config
        self.rng = np.random.default_rng(config.seed)

    def choose_action(self, state: np.ndarray, R: np.ndarray) -> Decision:
        return Decision(sample_until_feasible(self.rng, self.config.velocity_limit))

    def end_episode(self, R: np.ndarray) -> None:
        pass


# -- Algorithms 3 and 4 --------------------------------------------------------------------------
class NoveltyExplorer:
    """Lines 6-8 of Algorithm 3 (and 6-9 of Algorithm 4), shared by both variants; a variant says
    how a pair is compressed (``compression``) and what it does at an episode end.

    ``kde_refit``: "step" fits the KDE once per decision step (line 6); "call" fits it again in
    every objective call, the other reading of A.3 ("a density estimation is performed on every
    state-action pair", thesis.txt:693); both give the same values. For the benchmarks,
    ``timings`` adds up the seconds of "fit" (PCA and KDE), "encode" (window and candidates) and
    "density" (``score_samples``), and ``queries`` counts the candidates scored.
    """

    def __init__(self, config: ExperimentConfig, kde_refit: KdeRefit = "step") -> None:
        if kde_refit not in ("step", "call"):
            raise ValueError("kde_refit is 'step' or 'call'")
        self.config, self.kde_refit = config, kde_refit
        self.rng = np.random.default_rng(config.seed)
        self.window_codes: np.ndarray | None = None
        self.kde: KernelDensity | None = None
        self.timings: dict[str, float] = defaultdict(float)
        self.queries = 0

    def compression(self, R: np.ndarray) -> Compress | None:
        """This decision step's compression; None while none can be fitted on R."""
        raise NotImplementedError

    def end_episode(self, R: np.ndarray) -> None:
        pass

    def choose_action(self, state: np.ndarray, R: np.ndarray) -> Decision:
        """One decision step in ``state`` (14,) with R the pairs so far (n, 21), oldest first."""
        cfg = self.config
        compress = self.compression(R)  # Algorithm 4: line 7, which makes the codes of line 6
        if compress is None:  # nothing to be novel against yet: Algorithm 2's draw (docs/fidelity.md)
            return Decision(sample_until_feasible(self.rng, cfg.velocity_limit))
        # Line 6: "Perform density estimation on all K previous data points" (thesis.txt:426):
        # sklearn's Gaussian KDE, bandwidth 0.5 (Table A.6, thesis.txt:735), on the codes of the
        # last K x M pairs of R.
        with self.timed("encode"):
            self.window_codes = compress(R[-cfg.kde_window_pairs :])
        if self.kde_refit == "step":
            self.kde = self.fit_kde()
        # Line 7 (Algorithm 4: 8): "Initialize CMA-ES with mu and Sigma" (thesis.txt:428): pycma
        # from the current joint velocity, sigma 0.25, 16 candidates, 50 iterations (Table A.2,
        # thesis.txt:680-681), seeded from the run's stream.
        velocity = state[N_JOINTS:]
        options = {"popsize": cfg.cma_popsize, "maxiter": cfg.cma_maxiter, "seed": draw_seed(self.rng)}
        es = cma.CMAEvolutionStrategy(
            velocity, cfg.cma_sigma0, {**options, "verbose": -9, "verb_log": 0, "verb_disp": 0}
        )
        # Line 8 (Algorithm 4: 9): "a_j <- argmin density(AE(s_j, a)), where a satisfies C"
        # (thesis.txt:429): each population scored by Eq. A.1 in one call (thesis.txt:689), the
        # best candidate of all iterations chosen (thesis.txt:253, 418).
        best, best_value, evaluations = velocity.copy(), math.inf, 0
        while not es.stop():
            candidates = es.ask()
            values = self.objective(state, np.array(candidates), compress)
            es.tell(candidates, values.tolist())
            evaluations += len(values)
            i = int(np.argmin(values))
            if values[i] < best_value:
                best, best_value = candidates[i].copy(), float(values[i])
        # The best candidate is feasible unless none ever was; then it is clipped into C.
        action = np.clip(best, -cfg.velocity_limit, cfg.velocity_limit)
        return Decision(action, best_value, es.countiter, evaluations, ",".join(sorted(es.stop())))

    def objective(self, state: np.ndarray, actions: np.ndarray, compress: Compress) -> np.ndarray:
        """Eq. A.1 (thesis.txt:689-698) for one population of ``actions`` in ``state``: each action
        concatenated with the state, compressed, and scored by the KDE of the window's codes (its
        log density: docs/fidelity.md); B + the excess where the action violates C."""
        cfg = self.config
        values = penalty(actions, cfg.velocity_limit, cfg.constraint_penalty)
        feasible = values == 0.0
        if feasible.any():
            pairs = np.hstack([np.broadcast_to(state, (int(feasible.sum()), state.size)), actions[feasible]])
            with self.timed("encode"):
                codes = compress(pairs)
            if self.kde_refit == "call":
                self.kde = self.fit_kde()
            with self.timed("density"):
                values[feasible] = self.kde.score_samples(codes)
            self.queries += len(codes)
        return values

    def fit_kde(self) -> KernelDensity:
        with self.timed("fit"):
            return KernelDensity(kernel="gaussian", bandwidth=self.config.kde_bandwidth).fit(self.window_codes)

    @contextmanager
    def timed(self, part: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[part] += time.perf_counter() - start


class PCAExplorer(NoveltyExplorer):
    """Variant II, Algorithm 4 (thesis.txt:444-460)."""

    def compression(self, R: np.ndarray) -> Compress | None:
        # Line 7: "Perform PCA on all L previous data points in (s, a) in R" (thesis.txt:452), "at
        # the beginning of each decision step" (thesis.txt:442): a fresh fit on the last L x M
        # pairs, which needs one pair more than its 5 components.
        window = R[-self.config.pca_window_pairs :]
        if len(window) <= self.config.latent_dim:
            return None
        with self.timed("fit"):
            return PCACompression(self.config, window).encode


class AutoencoderExplorer(NoveltyExplorer):
    """Variant I, Algorithm 3 (thesis.txt:420-434)."""

    def __init__(self, config: ExperimentConfig, kde_refit: KdeRefit = "step") -> None:
        super().__init__(config, kde_refit)
        self.autoencoder = Autoencoder(config, seed=draw_seed(self.rng))  # line 1: "Initialize ... AE"

    def compression(self, R: np.ndarray) -> Compress | None:
        # AE(s, a) of line 8 is the autoencoder as last trained (line 12); none before the first episode end.
        return self.autoencoder.encode if self.autoencoder.trained else None

    def end_episode(self, R: np.ndarray) -> None:
        self.autoencoder.train(R, seed=draw_seed(self.rng))  # line 12: "Train AE on all data points (s, a) in R"


Explorer = BaselineExplorer | NoveltyExplorer


def make_explorer(variant: str, config: ExperimentConfig, kde_refit: KdeRefit = "step") -> Explorer:
    """Line 1 of the variant's algorithm: its explorer, with the run's random stream."""
    if variant == "baseline":
        return BaselineExplorer(config)
    explorers = {"pca": PCAExplorer, "autoencoder": AutoencoderExplorer}
    if variant not in explorers:
        raise ValueError(f"the reference covers baseline, pca and autoencoder, not {variant!r}")
    return explorers[variant](config, kde_refit)


# -- the episodes --------------------------------------------------------------------------------
@dataclass
class EpisodeRecord:
    """One episode's pairs, recorded at each decision step before the action is taken, and its
    decisions; with the seconds of each part for the benchmarks."""

    episode: int
    states: np.ndarray  # (M, 14): s_j
    actions: np.ndarray  # (M, 7): a_j
    ee: np.ndarray  # (M, 3): the end effector's position in s_j
    decisions: list[Decision] = field(default_factory=list)
    physics_seconds: float = 0.0
    decide_seconds: float = 0.0
    fit_seconds: float = 0.0  # the episode end's (the autoencoder's training)


def single_threaded() -> None:
    """One BLAS thread and one torch thread, as the engine runs: its sums then add in one order,
    the engine's (docs/fidelity.md, Determinism). On one thread the CPU kernels used here are
    deterministic without torch's deterministic mode, which the engine sets too."""
    threadpool_limits(1)
    torch.set_num_threads(1)


def explore(explorer: Explorer, config: ExperimentConfig) -> Iterator[EpisodeRecord]:
    """The loops of Algorithms 2-4 (lines 2-5), the pair joining R and the step (Algorithm 3, lines
    9-10) and the episode end (line 12), around the explorer's decision: one record per episode."""
    single_threaded()
    m = config.steps_per_episode
    R = np.empty((config.episodes * m, PAIR_DIM))  # line 1: the replay buffer R, its first n rows filled
    n = 0
    env = KukaEnv(config)  # line 2: "Start Environment"
    try:
        for i in range(config.episodes):  # line 3
            record = EpisodeRecord(i, np.empty((m, 2 * N_JOINTS)), np.empty((m, N_JOINTS)), np.empty((m, 3)))
            state = env.reset()  # line 4: "s_0 <- ResetEnvironment()"
            for j in range(m):  # line 5
                start = time.perf_counter()
                decision = explorer.choose_action(state, R[:n])  # lines 6-8 (Algorithm 4: 6-9)
                decided = time.perf_counter()
                record.states[j], record.actions[j], record.ee[j] = state, decision.action, env.end_effector_position()
                record.decisions.append(decision)
                R[n] = np.concatenate([state, decision.action])  # line 9 (4: 10): "Add (s_j, a_j) to R"
                n += 1
                # Line 10 (4: 11): "s_j <- Environment.step(s_j, a_j)", blended by Eq. 4.1 inside.
                state = env.step(decision.action).next_state
                record.decide_seconds += decided - start
                record.physics_seconds += time.perf_counter() - decided
            start = time.perf_counter()
            explorer.end_episode(R[:n])  # Algorithm 3, line 12
            record.fit_seconds = time.perf_counter() - start
            yield record
    finally:
        env.close()


def run_reference(variant: str, config: ExperimentConfig, kde_refit: KdeRefit = "step") -> Iterator[EpisodeRecord]:
    """A whole run of ``variant``: its explorer, episode after episode."""
    return explore(make_explorer(variant, config, kde_refit), config)
