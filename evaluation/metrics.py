"""Exploration, reconstruction and smoothness metrics (thesis sections 5.1 and 5.3).

Pure numpy (plus ``scipy.spatial.cKDTree`` / ``scipy.special`` for the k-NN entropy, imported
there: the coverage counts of every stored episode's event need numpy alone).

Thesis measures:

* ``entropy_bits`` / ``entropy_per_dimension`` -- Eq. 5.1, H(X) = -sum_i P(x_i) log P(x_i),
  of one dimension of the compressed representation, discretised into 1000 bins. The
  thesis quotes the maximum as log(1000) = 9.966, i.e. the logarithm is base 2 (bits).
* ``mean_kde_density`` -- Eq. 5.2, the Gaussian KDE f_h(x) = 1/(n h) sum_i K((x - x_i)/h)
  (sklearn normalisation, bandwidth 0.5 per Table A.6), exponentiated from the log density
  and averaged over the data, as in the second performance measure of section 5.2.
* ``reconstruction_mse`` -- Eq. 5.3, L(X) = 1/n sum_i (x_i - y_i)^2.

Extra coverage / smoothness measures (not in the thesis): occupied joint-space grid cells,
occupied end-effector workspace voxels, a Kozachenko-Leonenko k-NN differential entropy,
the acceleration jump across decision-step boundaries (the discontinuity the action
blending of section 4 / Figure 4.2 is meant to remove) and the peak jerk.
"""

from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from engine.density import GaussianKDE, gaussian_kde_log_density, on_threads
from evaluation.neighbours import nearest_candidates

ENTROPY_BINS = 1000  # section 5.1: "the data was discretized ... 1000" -> max log2(1000) = 9.966
KDE_BANDWIDTH = 0.5  # Table A.6: Gaussian kernel, bandwidth 0.5
JOINT_GRID_BINS = 4  # coarse: with 10 bins per joint in 7-D every sample gets its own cell
VOXEL_SIZE = 0.05  # metres, edge of a workspace voxel
KNN_K = 3  # k-th nearest neighbour of the Kozachenko-Leonenko estimator
KNN_BLOCK = 256  # rows per tile of the Gram matrix of kth_neighbour_distances
KNN_TILE = 2048  # columns per tile
KNN_SPARE = 8  # candidates beyond the row itself and its k nearest, measured exactly: a margin for near ties
KNN_ROUNDING = 2.0 * float(np.finfo(np.float32).eps)  # per term of a float32 dot product, with room
CONTROL_DT = 0.05  # seconds per control step
STEPS_PER_DECISION = 20  # control steps per decision (action) step


def _entropy_of_counts(counts: np.ndarray) -> float:
    """Eq. 5.1 on histogram counts: -sum p log2 p over the non-empty bins."""
    total = counts.sum()
    p = counts[counts > 0] / total
    # ``+ 0.0`` turns the -0.0 of a single full bin into 0.0.
    return float(-(p * np.log2(p)).sum()) + 0.0


def entropy_bits(
    values: np.ndarray,
    bins: int = ENTROPY_BINS,
    value_range: tuple[float, float] | None = None,
) -> float:
    """Shannon entropy in bits (Eq. 5.1) of a ``bins``-bin histogram of a 1-D array.

    ``value_range=None``: the bins span the data's own min..max (the thesis' form, so the
    score is invariant to the scale of the data). With a range, the bins are fixed (the
    shared-range form, comparable between runs); values outside it are clipped into the
    edge bins. A constant array has entropy 0; one sample per bin gives log2(bins).
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    if bins < 1:
        raise ValueError("bins must be at least 1")
    if values.size == 0:
        raise ValueError("entropy of an empty array is undefined")
    if not np.all(np.isfinite(values)):
        raise ValueError("values must be finite")
    if value_range is None:
        lo, hi = float(values.min()), float(values.max())
        if lo == hi:
            return 0.0  # all mass in one bin
    else:
        lo, hi = float(value_range[0]), float(value_range[1])
        if not hi > lo:
            raise ValueError("value_range must satisfy low < high")
        values = np.clip(values, lo, hi)
    # np.histogram puts the upper edge into the last bin.
    counts, _ = np.histogram(values, bins=bins, range=(lo, hi))
    return _entropy_of_counts(counts)


def entropy_per_dimension(
    codes: np.ndarray,
    bins: int = ENTROPY_BINS,
    value_ranges: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 5.1 for each column of ``codes`` (n, d); ``value_ranges`` is (d, 2) or None."""
    codes = np.asarray(codes, dtype=np.float64)
    if codes.ndim == 1:
        codes = codes[:, None]
    if codes.ndim != 2:
        raise ValueError("codes must be (n, d)")
    d = codes.shape[1]
    if value_ranges is not None:
        value_ranges = np.asarray(value_ranges, dtype=np.float64)
        if value_ranges.shape != (d, 2):
            raise ValueError(f"value_ranges must have shape ({d}, 2), got {value_ranges.shape}")
    return np.array(
        [
            entropy_bits(
                codes[:, j],
                bins=bins,
                value_range=None if value_ranges is None else (value_ranges[j, 0], value_ranges[j, 1]),
            )
            for j in range(d)
        ],
        dtype=np.float64,
    )


def mean_kde_density(
    codes: np.ndarray,
    bandwidth: float = KDE_BANDWIDTH,
    reference: np.ndarray | None = None,
) -> float:
    """Mean over the rows of ``codes`` of the KDE density (Eq. 5.2), as section 5.2 evaluates it.

    The KDE (Gaussian kernel, sklearn normalisation) is fitted on ``reference`` (default:
    ``codes`` itself); its log density is exponentiated and averaged. A 1-D ``codes`` is
    taken as n samples of one dimension.
    """
    codes = np.asarray(codes, dtype=np.float64)
    if codes.ndim == 1:
        codes = codes[:, None]
    if reference is None:
        reference = codes
    else:
        reference = np.asarray(reference, dtype=np.float64)
        if reference.ndim == 1:
            reference = reference[:, None]
    if codes.shape[0] == 0:
        raise ValueError("mean density of no samples is undefined")
    if codes.shape[1] != reference.shape[1]:
        raise ValueError("codes and reference must have the same number of columns")
    if not bandwidth > 0:
        raise ValueError("bandwidth must be positive")
    if reference is codes:  # the whole kernel matrix's sum, half of it computed (GaussianKDE)
        return GaussianKDE(codes, bandwidth).mean_self_density()
    log_density = gaussian_kde_log_density(codes, reference, bandwidth)
    return float(np.mean(np.exp(log_density)))


def reconstruction_mse(inputs: np.ndarray, reconstructions: np.ndarray) -> float:
    """Eq. 5.3: mean over all elements of (x_i - y_i)^2."""
    inputs = np.asarray(inputs, dtype=np.float64)
    reconstructions = np.asarray(reconstructions, dtype=np.float64)
    if inputs.shape != reconstructions.shape:
        raise ValueError(f"shape mismatch: {inputs.shape} vs {reconstructions.shape}")
    if inputs.size == 0:
        raise ValueError("MSE of empty arrays is undefined")
    return float(np.mean((inputs - reconstructions) ** 2))


def grid_cells(joint_positions: np.ndarray, lower: np.ndarray, upper: np.ndarray, bins: int) -> np.ndarray:
    """Each row's cell of a ``bins``-per-joint grid over the box [lower, upper], (n, joints)."""
    q = np.asarray(joint_positions, dtype=np.float64)
    if q.ndim == 1:
        q = q[None, :]
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    if bins < 1:
        raise ValueError("bins must be at least 1")
    if lower.shape != (q.shape[1],) or upper.shape != (q.shape[1],):
        raise ValueError("lower and upper must have one entry per joint")
    if not np.all(upper > lower):
        raise ValueError("every joint needs upper > lower")
    fraction = (np.clip(q, lower, upper) - lower) / (upper - lower)
    return np.minimum(np.floor(fraction * bins).astype(np.int64), bins - 1)


def joint_grid_cells(
    joint_positions: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    bins: int = JOINT_GRID_BINS,
) -> int:
    """Number of occupied cells of a ``bins``-per-joint grid over the box [lower, upper].

    Positions on the upper edge go into the last bin; positions outside the box are
    clipped into the edge cells.
    """
    cells = grid_cells(joint_positions, lower, upper, bins)
    return int(np.unique(cells, axis=0).shape[0]) if len(cells) else 0


def joint_grid_cells_over_time(
    joint_positions: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    ends: np.ndarray,
    bins: int = JOINT_GRID_BINS,
) -> np.ndarray:
    """``joint_grid_cells`` of the first e rows for each e in ``ends`` (e.g. every episode's end),
    in one pass: a cell counts from the first row that occupies it."""
    cells = grid_cells(joint_positions, lower, upper, bins)
    if not len(cells):
        return np.zeros(len(ends), dtype=np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return np.searchsorted(np.sort(first), np.asarray(ends), side="left").astype(np.int64)


def voxels(positions: np.ndarray, voxel_size: float = VOXEL_SIZE) -> np.ndarray:
    """Each row's cubic voxel (edge ``voxel_size`` m, anchored at the origin) of (n, 3) positions, (n, 3)."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim == 1:
        p = p[None, :]
    if p.shape[1] != 3:
        raise ValueError("positions must be (n, 3)")
    if not voxel_size > 0:
        raise ValueError("voxel_size must be positive")
    return np.floor(p / voxel_size).astype(np.int64)


def workspace_voxels(positions: np.ndarray, voxel_size: float = VOXEL_SIZE) -> int:
    """Number of occupied ``voxels`` of (n, 3) positions."""
    occupied = voxels(positions, voxel_size)
    return int(np.unique(occupied, axis=0).shape[0]) if len(occupied) else 0


def kth_neighbour_distances(x: np.ndarray, k: int) -> np.ndarray:
    """The distance from each row of ``x`` (n, d; distinct rows, n > k) to its k-th nearest
    other row, exactly, by brute force. The candidates come from a float32 Gram matrix, a
    tile at a time (BLAS on one thread per tile, the blocks of rows on every CPU;
    evaluation.neighbours merges each row's nearest over its tiles); their distances are then
    computed directly in float64. The float32 expansion
    of |x_i - x_j|^2 is off by at most KNN_ROUNDING (|x_i|^2 + |x_j|^2), so a row whose k-th
    distance lies below every other row's expansion minus that bound has its k nearest among
    the candidates; any other row (near ties at the edge) is measured against every row."""
    n, d = x.shape
    norms = np.einsum("ij,ij->i", x, x)
    x32, norms32 = x.astype(np.float32), norms.astype(np.float32)
    candidates = np.empty((n, min(n, k + 1 + KNN_SPARE)), dtype=np.int64)
    best = np.full(candidates.shape, np.inf)
    columns = np.ascontiguousarray(x32.T)

    def blocks(start: int, step: int) -> None:
        # Tiles of KNN_BLOCK rows x KNN_TILE columns, one buffer per thread: a tile stays in
        # cache from the product to the scan.
        gram = np.empty((min(n, KNN_BLOCK), min(n, KNN_TILE)), dtype=np.float32)
        for first in range(start * KNN_BLOCK, n, step * KNN_BLOCK):
            rows = slice(first, first + KNN_BLOCK)
            block = x32[rows]
            for column in range(0, n, KNN_TILE):
                tile = columns[:, column : column + KNN_TILE]
                if tile.shape[1] == gram.shape[1]:
                    product = np.matmul(block, tile, out=gram[: len(block)])
                else:  # the last, narrower tile: the buffer's slice would not be contiguous
                    product = block @ tile
                nearest_candidates(product, first, column, norms32, best[rows], candidates[rows])

    with threadpool_limits(limits=1, user_api="blas"):  # the threads are the rows' blocks
        on_threads(-(-n // KNN_BLOCK), None, blocks)
    edge = best[:, -1]
    diff = x[candidates] - x[:, None, :]
    d2 = np.einsum("nkd,nkd->nk", diff, diff)
    d2[candidates == np.arange(n)[:, None]] = np.inf  # the row itself
    kth = np.sort(d2, axis=1)[:, k - 1]
    slack = KNN_ROUNDING * (d + 4) * (norms + norms.max())
    if candidates.shape[1] < n:
        for i in np.flatnonzero(kth >= edge - slack):
            others = np.einsum("nd,nd->n", x - x[i], x - x[i])
            others[i] = np.inf
            kth[i] = np.partition(others, k - 1)[k - 1]
    return np.sqrt(kth)


def knn_entropy(samples: np.ndarray, k: int = KNN_K) -> float:
    """Kozachenko-Leonenko k-NN differential entropy estimate in nats of standardised samples.

    H = psi(n) - psi(k) + log(V_d) + d * mean_i log(eps_i), with eps_i the Euclidean
    distance of sample i to its k-th nearest neighbour and V_d = pi^(d/2) / Gamma(d/2 + 1)
    the volume of the d-dimensional unit ball.

    Each column is first standardised (zero mean, unit std, over all samples); a constant
    column is only centred. Exact duplicate rows (after standardisation) are then DROPPED,
    and n is the number of distinct rows: duplicates would give eps_i = 0 and log 0 = -inf,
    and for a continuous distribution they carry no extra information. Needs more than k
    distinct rows.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError("samples must be (n, d)")
    if k < 1:
        raise ValueError("k must be at least 1")
    if not np.all(np.isfinite(x)):
        raise ValueError("samples must be finite")
    if x.shape[0] <= k:
        raise ValueError(f"need more than k={k} samples, got {x.shape[0]}")
    x = x - x.mean(axis=0)
    std = x.std(axis=0)
    x = x / np.where(std > 0, std, 1.0)  # constant column: centred, not divided by 0
    x = np.unique(x, axis=0)
    n, d = x.shape
    if n <= k:
        raise ValueError(f"need more than k={k} distinct samples, got {n}")
    from scipy.special import digamma, gammaln

    eps = kth_neighbour_distances(x, k)
    log_unit_ball = 0.5 * d * np.log(np.pi) - gammaln(0.5 * d + 1.0)
    return float(digamma(n) - digamma(k) + log_unit_ball + d * np.mean(np.log(eps)))


def _as_trajectory(commanded_velocity: np.ndarray) -> np.ndarray:
    v = np.asarray(commanded_velocity, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    if v.ndim != 2:
        raise ValueError("commanded_velocity must be (T, joints)")
    return v


def acceleration_jumps(
    commanded_velocity: np.ndarray,
    dt: float = CONTROL_DT,
    steps_per_decision: int = STEPS_PER_DECISION,
) -> float:
    """Largest |change of acceleration| across a decision-step boundary (max over joints, boundaries).

    a_t = (v_{t+1} - v_t) / dt is the acceleration applied during control step t, which
    belongs to decision step floor(t / steps_per_decision). At the boundary into decision
    step m (first control step b = m * steps_per_decision) the jump is |a_b - a_{b-1}|: the
    first difference of the new decision step minus the last difference of the old one
    (a_{b-1} spans the boundary, so a velocity step at the boundary shows up as |dv| / dt).
    0.0 when there is only one decision step.
    """
    v = _as_trajectory(commanded_velocity)
    if not dt > 0:
        raise ValueError("dt must be positive")
    if steps_per_decision < 1:
        raise ValueError("steps_per_decision must be at least 1")
    T = v.shape[0]
    if T == 0 or T % steps_per_decision:
        raise ValueError(f"T={T} must be a positive multiple of steps_per_decision={steps_per_decision}")
    if T // steps_per_decision < 2:
        return 0.0
    a = np.diff(v, axis=0) / dt
    boundaries = np.arange(steps_per_decision, T, steps_per_decision)
    return float(np.max(np.abs(a[boundaries] - a[boundaries - 1])))


def peak_jerk(commanded_velocity: np.ndarray, dt: float = CONTROL_DT) -> float:
    """max |v_{t+2} - 2 v_{t+1} + v_t| / dt^2 over time and joints; 0.0 for fewer than 3 samples."""
    v = _as_trajectory(commanded_velocity)
    if not dt > 0:
        raise ValueError("dt must be positive")
    if v.shape[0] < 3:
        return 0.0
    return float(np.max(np.abs(np.diff(v, n=2, axis=0))) / (dt * dt))
