"""The engine (search="cma") and the naive reference (reference/) choose the same actions.

The reference computes the novelty variants as the thesis' algorithms read, with the thesis'
own tools (sklearn's KernelDensity and PCA refitted from scratch at every decision step on the
sliding windows of the replay buffer, one ``score_samples`` per population, torch's autograd),
and shares with the engine only the physics and the parameters. The engine computes the same
objective compiled, its PCA refitted from the window's sums slid pair by pair. With one config
and seed both must ask pycma the same candidates, get the same objective values (log densities
within 1e-9 absolute, i.e. densities within 1e-9 relative; penalties exactly), keep the same
best candidate and so execute identical actions.
"""

import numpy as np
import pyarrow as pa
import pytest

from engine.config import ExperimentConfig
from engine.records import EE, pairs_from_table
from engine.runner import JobSpec, run_job
from engine.strategies.novelty import NoveltyStrategy, constraint_penalty
from reference.exploration import explore, make_explorer

pytestmark = pytest.mark.slow  # every test runs the reference, which refits at every decision step


@pytest.fixture
def engine_searches(monkeypatch):
    """The engine's novelty strategies, recorded as the runner drives them: every objective call
    of their searches (candidates, values) and every choice."""
    calls, choices = [], []
    search_objective, choose_action = NoveltyStrategy.search_objective, NoveltyStrategy.choose_action

    def recording_search_objective(self, state):
        objective = search_objective(self, state)

        def recording_objective(actions):
            values = objective(actions)
            calls.append((actions.copy(), values.copy()))
            return values

        return recording_objective

    def recording_choose_action(self, state, history):
        choice = choose_action(self, state, history)
        choices.append(choice)
        return choice

    monkeypatch.setattr(NoveltyStrategy, "search_objective", recording_search_objective)
    monkeypatch.setattr(NoveltyStrategy, "choose_action", recording_choose_action)
    return calls, choices


def recorded(explorer):
    """Log every objective call of the reference's searches: (candidates, values)."""
    calls, objective = [], explorer.objective

    def recording_objective(state, actions, compress):
        values = objective(state, actions, compress)
        calls.append((actions.copy(), values.copy()))
        return values

    explorer.objective = recording_objective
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
def test_engine_and_reference_choose_the_same_actions(engine_searches, variant, kde_refit, windows):
    config = ExperimentConfig(
        episodes=3,
        steps_per_episode=6,
        seed=3,
        cma_popsize=16,
        cma_maxiter=50,
        kde_window_episodes=windows,
        pca_window_episodes=2 * windows,
        search="cma",  # the engine with pycma, as the reference
    )
    engine_calls, engine_choices = engine_searches
    table = pa.concat_tables([r.pairs for r in run_job(JobSpec("r", variant, config))])
    explorer = make_explorer(variant, config, kde_refit)
    reference_calls = recorded(explorer)
    episodes = list(explore(explorer, config))

    # Episode 0 draws the baseline (pca: R holds at most latent_dim pairs before each of its
    # 6 steps; the autoencoder: untrained); episodes 1-2 search at 6 steps x 50 iterations each.
    assert len(engine_calls) == len(reference_calls) == 2 * 6 * 50
    for (engine_x, engine_f), (reference_x, reference_f) in zip(engine_calls, reference_calls, strict=True):
        np.testing.assert_array_equal(engine_x, reference_x)  # same candidates, bit for bit
        infeasible = constraint_penalty(engine_x, config.velocity_limit, config.constraint_penalty) > 0
        np.testing.assert_array_equal(engine_f[infeasible], reference_f[infeasible])
        np.testing.assert_allclose(engine_f[~infeasible], reference_f[~infeasible], rtol=0, atol=1e-9)
        assert np.argmin(engine_f) == np.argmin(reference_f)
    assert (~np.isfinite(np.concatenate([f for _, f in engine_calls]))).sum() == 0

    decisions = [d for e in episodes for d in e.decisions]
    assert len(engine_choices) == len(decisions) == 3 * 6
    for choice, decision in zip(engine_choices, decisions, strict=True):
        np.testing.assert_array_equal(choice.action, decision.action)
        assert (choice.iterations, choice.evaluations, choice.stop_reason) == (
            decision.iterations,
            decision.evaluations,
            decision.stop_reason,
        )
        assert choice.log_density == pytest.approx(decision.log_density, abs=1e-9, nan_ok=True)

    # The pairs the engine's runner stored are the reference's: states, actions, end effector.
    pairs = pairs_from_table(table)
    ee = np.column_stack([table.column(c).to_numpy() for c in EE])
    np.testing.assert_array_equal(pairs, np.concatenate([np.hstack([e.states, e.actions]) for e in episodes]))
    np.testing.assert_array_equal(ee, np.concatenate([e.ee for e in episodes]))
