"""The fast engine (search="cma") and the naive reference (benchmarks/naive.py) choose the same actions.

The naive reference computes the novelty variants as the thesis' tools would (sklearn's
KernelDensity and PCA refitted from scratch at every decision step on the sliding windows of
the replay buffer, one ``score_samples`` per population); the engine computes the same
objective compiled, its PCA refitted from the window's sums slid pair by pair.
With one config and seed both must ask pycma the same candidates, get the same objective
values (log densities within 1e-9 absolute, i.e. densities within 1e-9 relative; penalties
exactly), keep the same best candidate and so execute identical actions.
"""

import numpy as np
import pyarrow as pa
import pytest

from benchmarks.naive import make_naive_strategy, run_strategy
from engine.config import ExperimentConfig
from engine.runner import JobSpec, run_job
from engine.strategies import make_strategy
from engine.strategies.novelty import constraint_penalty

pytestmark = pytest.mark.slow  # every test runs the naive reference, which refits at every decision step

COLUMNS = [f"q{i}" for i in range(1, 8)] + [f"dq{i}" for i in range(1, 8)] + [f"a{i}" for i in range(1, 8)]


def recorded(strategy):
    """Log every objective call of ``strategy``'s searches: (candidates, values)."""
    calls, search_objective = [], strategy.search_objective

    def logging_search_objective(state):
        objective = search_objective(state)

        def logging_objective(actions):
            values = objective(actions)
            calls.append((actions.copy(), values.copy()))
            return values

        return logging_objective

    strategy.search_objective = logging_search_objective
    return calls


@pytest.mark.parametrize(
    "variant, kde_refit, windows",
    [
        ("pca", "step", 20),
        ("autoencoder", "step", 20),
        ("pca", "call", 20),
        # K = 1, L = 2 episodes: the windows slide, pairs leave them
        ("pca", "step", 1),
        ("autoencoder", "step", 1),
    ],
)
def test_fast_engine_and_naive_reference_choose_the_same_actions(variant, kde_refit, windows):
    config = ExperimentConfig(
        episodes=3,
        steps_per_episode=6,
        seed=3,
        cma_popsize=16,
        cma_maxiter=50,
        kde_window_episodes=windows,
        pca_window_episodes=2 * windows,
        search="cma",  # the engine with pycma, as the naive reference
    )
    fast = make_strategy(variant, config, np.random.default_rng(config.seed))
    naive = make_naive_strategy(variant, config, np.random.default_rng(config.seed), kde_refit)
    fast_calls, naive_calls = recorded(fast), recorded(naive)
    fast_run, naive_run = list(run_strategy(fast, config)), list(run_strategy(naive, config))

    # Episode 0 draws the baseline (pca: R holds at most latent_dim pairs before each of its
    # 6 steps; the autoencoder: untrained); episodes 1-2 search at 6 steps x 50 iterations each.
    assert len(fast_calls) == len(naive_calls) == 2 * 6 * 50
    for (fast_x, fast_f), (naive_x, naive_f) in zip(fast_calls, naive_calls, strict=False):
        np.testing.assert_array_equal(fast_x, naive_x)  # same candidates, bit for bit
        infeasible = constraint_penalty(fast_x, config.velocity_limit, config.constraint_penalty) > 0
        np.testing.assert_array_equal(fast_f[infeasible], naive_f[infeasible])
        np.testing.assert_allclose(fast_f[~infeasible], naive_f[~infeasible], rtol=0, atol=1e-9)
        assert np.argmin(fast_f) == np.argmin(naive_f)
    assert (~np.isfinite(np.concatenate([f for _, f in fast_calls]))).sum() == 0

    for a, b in zip(fast_run, naive_run, strict=False):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.actions, b.actions)
        for ca, cb in zip(a.choices, b.choices, strict=False):
            assert (ca.iterations, ca.evaluations, ca.stop_reason) == (cb.iterations, cb.evaluations, cb.stop_reason)
            assert ca.log_density == pytest.approx(cb.log_density, abs=1e-9, nan_ok=True)

    # The loop both were driven by is the runner's: the engine's own run_job records the same pairs.
    table = pa.concat_tables([r.pairs for r in run_job(JobSpec("r", variant, config))])
    pairs = np.column_stack([table.column(c).to_numpy() for c in COLUMNS])
    ee = np.column_stack([table.column(c).to_numpy() for c in ("ee_x", "ee_y", "ee_z")])
    np.testing.assert_array_equal(pairs, np.concatenate([np.hstack([e.states, e.actions]) for e in fast_run]))
    np.testing.assert_array_equal(ee, np.concatenate([e.ee for e in fast_run]))
