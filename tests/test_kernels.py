"""The compiled novelty search (engine/kernels.py) against the same steps run from Python.

``lean_novelty_search`` runs engine.search.lean_search's loop with Eq. A.1 compiled into it:
its asks, values and tells must be the Python loop's bit for bit, whether the Python loop calls
the compiled objective once per population or composes it from its parts (penalty, the
candidate encoder, GaussianKDE.near's log_density; for the autoencoder through torch). The KDE
and the encoders are checked against their definitions in test_density.py and test_engine.py.
"""

import numpy as np
import pytest

from engine.autoencoder import AutoencoderEncoder
from engine.config import N_JOINTS, ExperimentConfig
from engine.encoders import CandidateEncoder
from engine.records import pairs_from_table
from engine.runner import JobSpec, run_job
from engine.search import lean_search
from engine.strategies import History, make_strategy
from engine.strategies.novelty import NoveltyObjective


@pytest.fixture(scope="module")
def baseline_history():
    config = ExperimentConfig(episodes=3, steps_per_episode=40, seed=7)
    return History(np.concatenate([pairs_from_table(r.pairs) for r in run_job(JobSpec("h", "baseline", config))]))


def fitted(variant, history, standardize=False, search="lean"):
    config = ExperimentConfig(episodes=3, steps_per_episode=40, seed=7, search=search, standardize=standardize)
    strategy = make_strategy(variant, config, np.random.default_rng(3))
    strategy.end_episode(history)
    assert strategy.prepare_window(history)  # the KDE window of the next decision step
    return strategy, config


def search(objective, state, seed):
    return lean_search(objective, state[N_JOINTS:], 0.25, 16, 50, seed, compiled=objective.compiled_loop)


def same(a, b):
    return np.array_equal(a.best, b.best) and a.best_value == b.best_value


@pytest.mark.parametrize("variant,standardize", [("pca", False), ("autoencoder", False), ("autoencoder", True)])
def test_the_compiled_search_is_the_python_loop_bit_for_bit(baseline_history, variant, standardize):
    # search: lean, so the autoencoder's encoder is the compiled one on any machine
    strategy, config = fitted(variant, baseline_history, standardize)
    states = baseline_history.all()[[5, 47, 90, 119], :14]
    for i, state in enumerate(states):
        results, counts = [], set()
        for how in ("compiled", "per population", "composed"):
            objective = strategy.search_objective(state)  # valid until the next one (GaussianKDE.near)
            assert objective.compiled and objective.compiled_loop is not None  # the path a run takes
            if how == "per population":  # the Python loop, calling the compiled objective
                objective = NoveltyObjective(config, objective.encode_actions, objective.kde)
                objective.compiled_loop = None
            elif how == "composed":  # the Python loop, the objective composed of its parts
                objective = NoveltyObjective(config, CandidateEncoder(objective.encode_actions.encode), objective.kde)
                assert objective.compiled_loop is None
            results.append(search(objective, state, 11 + i))
            # the compiled calls count their work as the KDE's own calls do
            counts.add((objective.kde.queries, objective.kde.kernel_evaluations))
            objective.kde.queries = objective.kde.kernel_evaluations = 0
        assert all(same(results[0], r) for r in results[1:]), [(r.best_value, r.best) for r in results]
        assert np.isfinite(results[0].best_value)  # a feasible candidate was found
        assert len(counts) == 1 and counts.pop()[0] > 0


def pair_encoder(strategy, state):
    """The candidates' codes as encode() gives them for the whole pairs (state, a)."""
    return CandidateEncoder(lambda actions: strategy.encode(np.hstack([np.tile(state, (len(actions), 1)), actions])))


def test_the_autoencoder_searches_through_torch_where_the_compiled_encoder_differs(baseline_history, monkeypatch):
    """With search: cma, where the check finds that the compiled encoder is not torch's
    arithmetic (another BLAS, another summation order), the search encodes through torch: the
    search of encode()'s codes. Where the check holds, the compiled search gives the same result."""
    strategy, config = fitted("autoencoder", baseline_history, search="cma")
    state = baseline_history.all()[60, :14]
    genuine = strategy.encoder.compiled_matches_torch()
    compiled = search(strategy.search_objective(state), state, 5)
    monkeypatch.setattr(AutoencoderEncoder, "compiled_matches_torch", lambda self: False)
    objective = strategy.search_objective(state)
    assert not objective.compiled and objective.encode_actions.kernel_args is None
    through_torch = search(objective, state, 5)
    by_pairs = search(
        NoveltyObjective(config, pair_encoder(strategy, state), strategy.search_objective(state).kde), state, 5
    )
    assert same(through_torch, by_pairs) and np.isfinite(by_pairs.best_value)
    assert same(through_torch, compiled) or not genuine


def test_the_check_of_the_compiled_encoder_sees_another_summation_order(baseline_history, monkeypatch):
    """compiled_matches_torch compares against torch on random rows: an encoder that sums in
    another order (here: the first layer's bias added first) is found out, and the check says
    what a comparison on other random rows says."""
    from engine import autoencoder, kernels

    strategy, _ = fitted("autoencoder", baseline_history)
    original = kernels.autoencoder_candidates

    def bias_first(state_row, mean, scale, standardize, w_in, b_in, slope, w_out, b_out, actions, out):
        rows = np.hstack([np.tile(state_row, (len(actions), 1)), actions.astype(np.float32)])
        hidden = (b_in + rows @ w_in.T).astype(np.float32)
        hidden = np.where(hidden > 0, hidden, slope * hidden)
        out[:] = hidden @ w_out.T + b_out

    monkeypatch.setattr(autoencoder, "autoencoder_candidates", bias_first)
    strategy.encoder._compiled_checked = None
    assert not strategy.encoder.compiled_matches_torch()
    monkeypatch.setattr(autoencoder, "autoencoder_candidates", original)
    strategy.encoder._compiled_checked = None
    rng = np.random.default_rng(42)
    agree = True
    for rows in (3, 8, 16):
        state = baseline_history.all()[int(rng.integers(120)), :14]
        actions = rng.normal(0.0, 0.2, (rows, N_JOINTS))
        compiled = strategy.encoder.candidate_encoder(state, torch_codes=False)(actions)
        agree &= np.array_equal(compiled, pair_encoder(strategy, state)(actions))
    assert strategy.encoder.compiled_matches_torch() == agree
