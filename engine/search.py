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

from engine.kernels import ask, tell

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

    The default algorithm of Hansen's tutorial (arXiv:1604.00772, Fig. 6 / Table 1, its
    default constants): log-linear weights, the best mu = lambda // 2 recombined (c_m = 1),
    the other lambda - mu weighted negatively in the rank-mu update (active CMA, rescaled by
    n / ||C^-1/2 y||^2); cumulative step-size adaptation (c_sigma, d_sigma); rank-one (c_c,
    c_1, with the h_sigma stall) and rank-mu (c_mu) covariance updates; an eigendecomposition
    of C every iteration (cheap at dimension 7). The best candidate of all iterations is
    returned, as by ``cma_search``. Sampling and the update are compiled (engine.kernels' ``ask``
    and ``tell``): at dimension 7 and popsize 16 numpy's per-call overhead was most of their
    cost. ``compiled``, where given, runs this loop compiled together with ``objective``
    (the novelty objective offers one: all iterations in one call); it must return what this
    loop returns.

    How it differs from pycma (``cma_search``):

    - it runs exactly ``maxiter`` iterations: none of pycma's other termination criteria
      (tolfun, tolx, tolstagnation, tolflatfitness, conditioncov, ...); the stop reason is
      always "maxiter" (every thesis-setting pycma search also runs its 50 iterations);
    - no boundary handling (none is passed to pycma either: Eq. A.1's penalty keeps the
      search inside the velocity box), no step-size cap, no other pycma refinements; the
      constants are the tutorial's (pycma's c_sigma and c_mu differ slightly);
    - its random numbers come from ``numpy.random.default_rng(seed)`` (pycma draws from the
      global numpy generator, which it reseeds), so for one seed it proposes other
      candidates: the actions differ from pycma's, but come from the same distribution of
      searches (tests/test_lean_search.py checks that the exploration statistics agree).
      Without the negative weights (the tutorial's older, positive-only form) they did not:
      its actions were about 0.25-0.3 deg/s slower on average than pycma's.

    ``seed`` >= 1, as for pycma, so one seed stream serves both searches.
    """
    if seed < 1:
        raise ValueError("pass a seed >= 1 (the same contract as cma_search)")
    rng = np.random.default_rng(seed)
    m = np.array(mean, dtype=np.float64)
    n, lam = m.size, int(popsize)
    weights, mu, constants = _tutorial_constants(n, lam)
    zs = rng.standard_normal((maxiter, lam, n))  # the same stream as one (lam, n) draw per iteration
    if compiled is not None:
        best, best_value = compiled(zs, m, float(sigma0), weights, mu, constants)
        return SearchResult(best, float(best_value), maxiter, maxiter * lam, "maxiter")

    # The state: mean m, step size sigma, C = B diag(D)^2 B^T, BD_t = (B diag(D))^T, the paths
    # (kernels.lean_novelty_search starts from the same).
    sigma = np.array([float(sigma0)])
    C, B, BD_t = np.eye(n), np.eye(n), np.eye(n)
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
    h_sigma_bound: float  # (1.4 + 2 / (n + 1)) E||N(0, I)||
    weights_sum: float


@functools.cache
def _tutorial_constants(n: int, lam: int) -> tuple[np.ndarray, int, _Constants]:
    """The tutorial's default constants for dimension n and population lam: weights (read-only:
    one array serves every search), mu, the rest."""
    mu = lam // 2
    # Table 1 of the tutorial: log-linear raw weights for all lambda ranks, the best mu
    # positive (summing to 1, the recombination weights), the rest negative (active CMA).
    w_raw = math.log((lam + 1) / 2) - np.log(np.arange(1, lam + 1))
    w_pos, w_neg = w_raw[:mu], w_raw[mu:]
    mu_eff = float(w_pos.sum() ** 2 / np.sum(w_pos * w_pos))
    mu_eff_neg = float(w_neg.sum() ** 2 / np.sum(w_neg * w_neg)) if w_neg.size else 0.0
    c_sigma = (mu_eff + 2) / (n + mu_eff + 5)
    d_sigma = 1 + 2 * max(0.0, math.sqrt((mu_eff - 1) / (n + 1)) - 1) + c_sigma
    c_c = (4 + mu_eff / n) / (n + 4 + 2 * mu_eff / n)
    c_1 = 2 / ((n + 1.3) ** 2 + mu_eff)
    c_mu = min(1 - c_1, 2 * (mu_eff - 2 + 1 / mu_eff) / ((n + 2) ** 2 + mu_eff))
    alpha_neg = (
        min(1 + c_1 / c_mu, 1 + 2 * mu_eff_neg / (mu_eff + 2), (1 - c_1 - c_mu) / (n * c_mu)) if c_mu > 0 else 0.0
    )
    weights = np.concatenate([w_pos / w_pos.sum(), alpha_neg * w_neg / -w_neg.sum() if w_neg.size else w_neg])
    weights.setflags(write=False)
    chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))  # E||N(0, I)||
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
            (1.4 + 2 / (n + 1)) * chi_n,
            float(weights.sum()),
        ),
    )
