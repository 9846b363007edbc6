"""The lean CMA-ES (engine.search.lean_search, config ``search="lean"``).

(a) As an optimiser: it minimises a sphere and a rotated ill-conditioned ellipsoid in 7-D, as
    fast as pycma, and keeps ``cma_search``'s contract.
(b) As the thesis' search: its random stream differs from pycma's, so its actions differ, but
    the exploration they produce must come from the same distribution, for pca and for the
    autoencoder. Criterion, per variant and statistic: Welch's two-sided t-test between the
    per-run values of the pycma runs and the lean runs (SEEDS runs each; a run is one seed, the
    independent unit) must NOT reject equality at alpha = 0.01. The statistics: coverage (joint grid cells,
    workspace voxels),
    the k-NN entropy of the pairs, mean |a|, and two densities (Eq. 5.2 under a PCA fitted on
    the run, and the mean log density of the chosen pairs under the search's own KDE window).
    Six statistics at 0.01 keep the chance of a false alarm, were the two searches equivalent,
    below 6 % per variant (12 % for both). A non-rejection only means something if the test
    can see a real difference: the same t-test, with the same number of runs, must reject
    equality between the lean novelty runs and the baseline (p < 0.01) for mean |a| and for
    the k-NN entropy. It also rejects the tutorial's older positive-weights-only CMA-ES, whose
    actions are about 0.28 deg/s slower than pycma's (p = 0.006 for mean |a| for pca). At this
    scale (4 episodes x 20 steps) the two coverage counts cannot even tell novelty from the
    baseline (p = 0.4-0.7), so their non-rejection is weak evidence; mean |a| and the k-NN
    entropy carry the test.
"""

import numpy as np
import pyarrow as pa
import pytest
from pydantic import ValidationError
from scipy import stats

from engine.config import ExperimentConfig
from engine.encoders import PCAEncoder
from engine.env import KukaEnv
from engine.kernels import ask, tell
from engine.runner import JobSpec, run_job
from engine.search import _tutorial_constants, lean_search
from evaluation import metrics

DIM = 7


def sphere(x):
    return np.sum(x * x, axis=1)


def rotated_ellipsoid(x, condition=1e6):
    rotation, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(DIM, DIM)))
    scales = condition ** (np.arange(DIM) / (DIM - 1))
    return np.sum((x @ rotation) ** 2 * scales, axis=1)


# -- (a) the optimiser ----------------------------------------------------------------------
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_lean_search_minimises_a_sphere_and_a_rotated_ellipsoid(seed):
    assert lean_search(sphere, np.ones(DIM), 0.3, 16, 150, seed).best_value < 1e-12
    lean = lean_search(rotated_ellipsoid, np.ones(DIM), 0.3, 16, 300, seed)
    assert lean.best_value < 1e-12  # from f = 2e6 at the start: C has learnt the ellipsoid
    # About as fast as pycma (which also gets there in 200 iterations, ~1e-12).
    assert lean_search(rotated_ellipsoid, np.ones(DIM), 0.3, 16, 200, seed).best_value < 1e-10


def test_lean_search_keeps_the_contract_of_cma_search():
    shapes = []

    def objective(x):
        shapes.append(x.shape)
        return sphere(x)

    state = np.random.get_state()[1].copy()
    result = lean_search(objective, np.full(DIM, 0.5), 0.25, 16, 50, 7)
    assert np.array_equal(np.random.get_state()[1], state)  # the global generator is untouched
    assert shapes == [(16, DIM)] * 50
    assert (result.iterations, result.evaluations, result.stop_reason) == (50, 800, "maxiter")
    assert result.best_value == pytest.approx(sphere(result.best[None])[0])
    again = lean_search(sphere, np.full(DIM, 0.5), 0.25, 16, 50, 7)
    other = lean_search(sphere, np.full(DIM, 0.5), 0.25, 16, 50, 8)
    assert np.array_equal(result.best, again.best) and not np.array_equal(result.best, other.best)
    with pytest.raises(ValueError):
        lean_search(sphere, np.zeros(DIM), 0.25, 16, 50, 0)


def reference_update(z, values, g, m, sigma, C, B, p_sigma, p_c, n, lam):
    """One iteration of the tutorial's Fig. 6 in plain numpy, the equations as written."""
    weights, mu, k = _tutorial_constants(n, lam)
    eigenvalues, vectors = np.linalg.eigh(C)
    assert np.allclose(vectors, B)
    y = z @ (B * np.sqrt(eigenvalues)).T
    order = np.argsort(values, kind="stable")
    y_r, z_r = y[order], z[order]
    y_w = weights[:mu] @ y_r[:mu]
    m = m + sigma * y_w
    p_sigma = (1 - k.c_sigma) * p_sigma + k.sqrt_cs * (B @ (weights[:mu] @ z_r[:mu]))
    norm_ps = np.linalg.norm(p_sigma)
    h_sigma = norm_ps / np.sqrt(1 - (1 - k.c_sigma) ** (2 * (g + 1))) < k.h_sigma_bound
    p_c = (1 - k.c_c) * p_c + (k.sqrt_cc * y_w if h_sigma else 0.0)
    delta_h = 0.0 if h_sigma else k.c_c * (2 - k.c_c)
    w_circ = weights.copy()
    w_circ[mu:] *= n / np.sum(z_r[mu:] ** 2, axis=1)
    C = (
        (1 + k.c_1 * delta_h - k.c_1 - k.c_mu * weights.sum()) * C
        + k.c_1 * np.outer(p_c, p_c)
        + k.c_mu * sum(w * np.outer(v, v) for w, v in zip(w_circ, y_r, strict=False))
    )
    sigma = sigma * np.exp((k.c_sigma / k.d_sigma) * (norm_ps / k.chi_n - 1))
    return y, order[0], m, sigma, C, p_sigma, p_c, h_sigma


@pytest.mark.parametrize("stalled", [False, True])
def test_the_compiled_update_is_the_tutorials(stalled):
    """``ask`` and ``tell`` (engine.kernels) against the equations in numpy, from a random state (an SPD C, paths
    off zero); ``stalled`` makes |p_sigma| large, so h_sigma = 0 takes the other branch."""
    rng = np.random.default_rng(5)
    n, lam, g = DIM, 16, 3
    weights, mu, constants = _tutorial_constants(n, lam)
    a = rng.normal(size=(n, n))
    C = a @ a.T / n + 0.1 * np.eye(n)
    eigenvalues, B = np.linalg.eigh(C)
    BD_t = (B * np.sqrt(eigenvalues)).T
    m, sigma = rng.normal(size=n), np.array([0.3])
    p_sigma, p_c = rng.normal(size=n) * (20.0 if stalled else 0.3), rng.normal(size=n) * 0.1
    z, values = rng.standard_normal((lam, n)), rng.normal(size=lam)
    want = reference_update(z, values, g, m, sigma[0], C, B, p_sigma, p_c, n, lam)
    assert bool(want[-1]) is not stalled

    y, candidates = np.empty((lam, n)), np.empty((lam, n))
    ask(z, m, sigma[0], BD_t, y, candidates)
    np.testing.assert_allclose(y, want[0], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(candidates, m + sigma[0] * want[0], rtol=1e-12, atol=1e-14)
    first = tell(z, y, values, g, weights, mu, constants, m, sigma, C, B, BD_t, p_sigma, p_c)
    assert first == want[1] == int(np.argmin(values))
    for got, expected in zip((m, sigma[0], C, p_sigma, p_c), want[2:7], strict=False):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-14)
    assert np.array_equal(C, C.T)  # exactly symmetric
    # B and BD_t are the eigendecomposition of the new C.
    np.testing.assert_allclose(B.T @ B, np.eye(n), atol=1e-12)
    np.testing.assert_allclose(BD_t.T @ BD_t, C, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(B @ np.diag(np.linalg.eigvalsh(C)) @ B.T, C, rtol=1e-12, atol=1e-14)


def test_the_config_chooses_the_search():
    assert ExperimentConfig().search == "cma"
    with pytest.raises(ValidationError):
        ExperimentConfig(search="cmaes")
    runs = {
        s: pa.concat_tables(
            [
                r.pairs
                for r in run_job(
                    JobSpec("r", "pca", ExperimentConfig(episodes=2, steps_per_episode=8, seed=2, search=s))
                )
            ]
        )
        for s in ("cma", "lean")
    }
    first = ExperimentConfig().latent_dim + 1  # pca searches once R holds latent_dim + 1 pairs
    lean, cma = runs["lean"].slice(first), runs["cma"].slice(first)  # the searches, from episode 0's step 6
    assert set(lean.column("stop_reason").to_pylist()) == {"maxiter"}
    assert set(lean.column("search_iterations").to_pylist()) == {50}
    assert lean.column("a1").to_pylist() != cma.column("a1").to_pylist()
    assert runs["lean"].slice(0, first).equals(runs["cma"].slice(0, first))  # before: the same baseline draws


# -- (b) the exploration it produces ---------------------------------------------------------
SEEDS = range(1, 9)
EPISODES, STEPS = 4, 20
STATISTICS = (
    "joint_grid_cells",
    "workspace_voxels",
    "knn_entropy",
    "mean_abs_action_deg",
    "mean_density",
    "chosen_log_density",
)


def exploration_statistics(variant, search, seed):
    config = ExperimentConfig(episodes=EPISODES, steps_per_episode=STEPS, seed=seed, search=search)
    table = pa.concat_tables([r.pairs for r in run_job(JobSpec("r", variant, config))])

    def columns(*names):
        return np.column_stack([table.column(c).to_numpy() for c in names])

    q = columns(*(f"q{i}" for i in range(1, 8)))
    pairs = columns(*(f"q{i}" for i in range(1, 8)), *(f"dq{i}" for i in range(1, 8)), *(f"a{i}" for i in range(1, 8)))
    env = KukaEnv(config)
    lower, upper = env.lower, env.upper
    env.close()
    return {
        "joint_grid_cells": metrics.joint_grid_cells(q, lower, upper),
        "workspace_voxels": metrics.workspace_voxels(columns("ee_x", "ee_y", "ee_z")),
        "knn_entropy": metrics.knn_entropy(pairs),
        # Over episodes 1-3, which search in every run (episode 0 draws the baseline's actions:
        # the autoencoder's all of it, pca's until R holds latent_dim + 1 pairs).
        "mean_abs_action_deg": float(np.degrees(np.abs(pairs[STEPS:, 14:])).mean()),
        # Eq. 5.2 on the run's pairs under a PCA (Table A.5) fitted on them, and the density the
        # search itself reached: the log density of each chosen pair under its KDE window.
        "mean_density": metrics.mean_kde_density(fitted_pca(config, pairs).encode(pairs), config.kde_bandwidth),
        "chosen_log_density": float(np.mean(table.column("log_density").to_numpy()[STEPS:])),
    }


def fitted_pca(config, pairs):
    encoder = PCAEncoder(config)
    encoder.fit(pairs)
    return encoder


def welch_p(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.std() == 0 and b.std() == 0:
        return 1.0 if a.mean() == b.mean() else 0.0
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


@pytest.fixture(scope="module")
def baseline_runs():
    return [exploration_statistics("baseline", "cma", seed) for seed in SEEDS]


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["pca", "autoencoder"])
def test_lean_and_pycma_explore_alike(variant, baseline_runs):
    runs = {s: [exploration_statistics(variant, s, seed) for seed in SEEDS] for s in ("cma", "lean")}
    runs["baseline"] = baseline_runs
    values = {s: {k: [r[k] for r in rs] for k in STATISTICS} for s, rs in runs.items()}
    report = {
        k: (np.mean(values["cma"][k]), np.mean(values["lean"][k]), welch_p(values["cma"][k], values["lean"][k]))
        for k in STATISTICS
    }
    for k, (mean_cma, mean_lean, p) in report.items():
        assert p > 0.01, f"{k}: pycma {mean_cma:.3f} vs lean {mean_lean:.3f}, Welch p = {p:.4f}; {report}"
    for k in ("mean_abs_action_deg", "knn_entropy"):  # the test has the power to see a real difference
        assert welch_p(values["lean"][k], values["baseline"][k]) < 0.01, k
