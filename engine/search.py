"""The action search (A.3, Table A.2): pycma in our own ask/tell loop, or a lean compiled CMA-ES.

The caller owns the loop, as in pycma's own examples: each iteration asks for a whole
population, evaluates it in one call, tells, and the loop records why it stopped. Both
searches share one signature, ``(objective, mean, sigma0, popsize, maxiter, seed) ->
SearchResult``; the lean one also takes its loop compiled with the objective, where the
caller has one (``CompiledLoop``). The config's ``search`` field says which the strategy runs.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from engine.kernels import ask, initial_distribution, tell

Objective = Callable[[np.ndarray], np.ndarray]  # (popsize, dim) -> (popsize,), lower is better


class CompiledLoop(Protocol):
    """``lean_search``'s whole loop compiled together with one objective (for the novelty
    objective: engine.kernels.lean_novelty_search). Given the search's standard normals ``zs``
    (maxiter, popsize, dim), its start and constants, it returns (best, best value): exactly
    what the Python loop of ``lean_search`` returns for the same objective."""

    def __call__(
        self, zs: np.ndarray, mean: np.ndarray, sigma0: float, weights: np.ndarray, mu: int, constants: _Constants
    ) -> tuple[np.ndarray, float]: ...


@dataclass(frozen=True)
class SearchResult:
    best: np.ndarray  # the best candidate seen over all iterations
    best_value: float
    iterations: int
    evaluations: int
    stop_reason: str


def cma_search(
    objective: Objective, mean: np.ndarray, sigma0: float, popsize: int, maxiter: int, seed: int
) -> SearchResult:
    """Minimise ``objective`` with CMA-ES from ``mean``; ``seed`` >= 1 (pycma reads 0 as "clock")."""
    if seed < 1:
        raise ValueError("pycma takes seed 0 as 'seed from the clock': pass a seed >= 1")
    import cma  # only a run with search "cma" pays for pycma's import

    es = cma.CMAEvolutionStrategy(
        np.asarray(mean, dtype=np.float64),
        sigma0,
        {"popsize": popsize, "maxiter": maxiter, "seed": seed, "verbose": -9, "verb_log": 0, "verb_disp": 0},
    )
    best, best_value, evaluations = np.asarray(mean, dtype=np.float64), np.inf, 0
    while not es.stop():
        candidates = np.asarray(es.ask())
        values = objective(candidates)
        es.tell(list(candidates), values.tolist())
        evaluations += len(values)
        i = int(np.argmin(values))
        if values[i] < best_value:
            best, best_value = candidates[i].copy(), float(values[i])
    return SearchResult(best, best_value, es.countiter, evaluations, ",".join(sorted(es.stop())))


def lean_search(
    objective: Objective,
    mean: np.ndarray,
    sigma0: float,
    popsize: int,
    maxiter: int,
    seed: int,
    compiled: CompiledLoop | None = None,
) -> SearchResult:
    """Minimise ``objective`` with a compact (mu/mu_w, lambda) CMA-ES; same contract as ``cma_search``.

    The algorithm of Hansen's tutorial (arXiv:1604.00772, Fig. 6): log-linear weights, the best
    mu = lambda // 2 recombined (c_m = 1), the other lambda - mu weighted negatively in the
    rank-mu update (active CMA, rescaled by n / ||C^-1/2 y||^2); cumulative step-size adaptation;
    rank-one (with the h_sigma stall) and rank-mu covariance updates; an eigendecomposition of C
    every iteration (cheap at dimension 7). Its constants and the parts of the update where
    pycma departs from the tutorial are pycma's defaults (``_pycma_constants``: c_sigma,
    d_sigma, c_mu with its rank-mu offset, the h_sigma test on ||p_sigma||^2, the step-size
    change capped at a factor e per iteration, the 1e-9 in the negative weights' rescaling);
    tests/test_lean_search.py checks them against pycma's own. The best candidate of all
    iterations is returned, as by ``cma_search``. Sampling and the update are compiled
    (engine.kernels' ``ask`` and ``tell``): at dimension 7 and popsize 16 numpy's per-call
    overhead was most of their cost. ``compiled``, where given, runs this loop compiled together
    with ``objective`` (the novelty objective offers one: all iterations in one call); it must
    return what this loop returns.

    What still differs from pycma (``cma_search``):

    - it runs exactly ``maxiter`` iterations: none of pycma's other termination criteria
      (tolfun, tolx, tolstagnation, tolflatfitness, conditioncov, ...); the stop reason is
      always "maxiter" (every thesis-setting pycma search also runs its 50 iterations);
    - no boundary handling (none is passed to pycma either: Eq. A.1's penalty keeps the
      search inside the velocity box) and none of pycma's optional refinements (all off by
      default for this problem: diagonal decoding, mirrored sampling, path-length clipping);
    - its random numbers come from ``numpy.random.default_rng(seed)`` (pycma draws from the
      global numpy generator, which it reseeds), so for one seed it proposes other
      candidates: the actions differ from pycma's, but come from the same distribution of
      searches (tests/test_lean_search.py checks that the exploration statistics agree;
      benchmarks/bench_lean_equivalence.py tests their equivalence at the protocol's scale).

    ``seed`` >= 1, as for pycma, so one seed stream serves both searches.
    """
    if seed < 1:
        raise ValueError("pass a seed >= 1 (the same contract as cma_search)")
    rng = np.random.default_rng(seed)
    m = np.array(mean, dtype=np.float64)
    n, lam = m.size, int(popsize)
    weights, mu, constants = _pycma_constants(n, lam)
    zs = rng.standard_normal((maxiter, lam, n))  # the same stream as one (lam, n) draw per iteration
    if compiled is not None:
        best, best_value = compiled(zs, m, float(sigma0), weights, mu, constants)
        return SearchResult(best, float(best_value), maxiter, maxiter * lam, "maxiter")

    # The state: mean m, step size sigma, C = B diag(D)^2 B^T, BD_t = (B diag(D))^T, the paths
    # (kernels.lean_novelty_search starts from the same).
    sigma = np.array([float(sigma0)])
    C, B, BD_t = initial_distribution(n)
    p_sigma, p_c = np.zeros(n), np.zeros(n)
    y, candidates = np.empty((lam, n)), np.empty((lam, n))
    best, best_value = m.copy(), math.inf
    for g in range(maxiter):
        ask(zs[g], m, sigma[0], BD_t, y, candidates)
        values = np.asarray(objective(candidates), dtype=np.float64)
        first = tell(zs[g], y, values, g, weights, mu, constants, m, sigma, C, B, BD_t, p_sigma, p_c)
        if values[first] < best_value:
            best, best_value = candidates[first].copy(), float(values[first])
    return SearchResult(best, best_value, maxiter, maxiter * lam, "maxiter")


class _Constants(NamedTuple):
    c_sigma: float
    d_sigma: float
    c_c: float
    c_1: float
    c_mu: float
    chi_n: float
    sqrt_cs: float  # sqrt(c_sigma (2 - c_sigma) mu_eff)
    sqrt_cc: float  # sqrt(c_c (2 - c_c) mu_eff)
    h_sigma_bound: float  # h_sigma = 1 while ||p_sigma||^2 / (1 - (1 - c_sigma)^(2 (g + 1))) < this
    weights_sum: float
    max_delta_log_sigma: float  # |log sigma_new / sigma_old| <= this
    negative_norm_offset: float  # a negative weight's rescaling: n / (||C^-1/2 y|| + this)^2


# pycma's settings behind its defaults (cma 4.6, CMAOptions and sigma_adaptation): no mirrored
# samples, path length not squared, learning-rate multipliers 1.
PYCMA_CS_MAX = 0.5  # c_sigma's cap
PYCMA_DAMP_INNER = 3.0  # d_sigma's mu_eff factor, attenuated below dimension PYCMA_DAMP_DIMENSION
PYCMA_DAMP_DIMENSION = 9.0
PYCMA_RANKMU_OFFSET = 0.25  # c_mu's numerator: alpha_cov (offset + mu_eff + 1 / mu_eff - 2)
PYCMA_ALPHA_COV = 2.0
PYCMA_NEGATIVE_NORM_OFFSET = 1e-9  # negative weights' rescaling n / (||C^-1/2 y|| + offset)^2
PYCMA_MAX_DELTA_LOG_SIGMA = 1.0


@functools.cache
def _pycma_constants(n: int, lam: int) -> tuple[np.ndarray, int, _Constants]:
    """pycma's default constants for dimension n and population lam (the tutorial's Table 1
    where pycma keeps it: the weights, c_c, c_1 and the negative weights' sum; E||N(0, I)||
    exact, as pycma tabulates it): weights
    (read-only: one array serves every search), mu, the rest."""
    mu = lam // 2
    # Log-linear raw weights for all lambda ranks, the best mu positive (summing to 1, the
    # recombination weights), the rest negative (active CMA).
    w_raw = math.log((lam + 1) / 2) - np.log(np.arange(1, lam + 1))
    w_pos, w_neg = w_raw[:mu], w_raw[mu:]
    mu_eff = float(w_pos.sum() ** 2 / np.sum(w_pos * w_pos))
    mu_eff_neg = float(w_neg.sum() ** 2 / np.sum(w_neg * w_neg)) if w_neg.size else 0.0
    c_sigma = min(PYCMA_CS_MAX, (mu_eff + 2) / (n + mu_eff + 3))
    damp_inner = max(1.0, PYCMA_DAMP_INNER * (1 - 0.5 ** (n / PYCMA_DAMP_DIMENSION)))
    d_sigma = 1 + 2 * max(0.0, damp_inner * math.sqrt((mu_eff - 1) / (n + 1)) - 1) + c_sigma
    c_c = (4 + mu_eff / n) / (n + 4 + 2 * mu_eff / n)
    c_1 = min(1.0, lam / 6) * 2 / ((n + 1.3) ** 2 + mu_eff)
    c_mu = min(
        1 - c_1,
        PYCMA_ALPHA_COV
        * (PYCMA_RANKMU_OFFSET + mu_eff + 1 / mu_eff - 2)
        / ((n + 2) ** 2 + PYCMA_ALPHA_COV * mu_eff / 2),
    )
    alpha_neg = (
        min(1 + c_1 / c_mu, 1 + 2 * mu_eff_neg / (mu_eff + 2), (1 - c_1 - c_mu) / (n * c_mu)) if c_mu > 0 else 0.0
    )
    weights = np.concatenate([w_pos / w_pos.sum(), alpha_neg * w_neg / -w_neg.sum() if w_neg.size else w_neg])
    weights.setflags(write=False)
    chi_n = math.sqrt(2) * math.exp(math.lgamma((n + 1) / 2) - math.lgamma(n / 2))  # E||N(0, I)||, as pycma's table
    return (
        weights,
        mu,
        _Constants(
            c_sigma,
            d_sigma,
            c_c,
            c_1,
            c_mu,
            chi_n,
            math.sqrt(c_sigma * (2 - c_sigma) * mu_eff),
            math.sqrt(c_c * (2 - c_c) * mu_eff),
            n * (2 + 4 / (n + 1)),  # pycma: ||p_sigma||^2 / (1 - ...) / n - 1 < 1 + 4 / (n + 1)
            float(weights.sum()),
            PYCMA_MAX_DELTA_LOG_SIGMA,
            PYCMA_NEGATIVE_NORM_OFFSET,
        ),
    )
