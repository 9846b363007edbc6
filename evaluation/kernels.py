"""The compiled kernel of the metrics (numba): the candidates for each row's nearest
neighbours, for ``knn_entropy``."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def nearest_candidates(gram, first, norms, out, edge):
    """For each row r of ``gram`` = x[first : first + B] @ x.T (B, n): the indices of the
    out.shape[1] smallest e_j = |x_i|^2 + |x_j|^2 - 2 gram[r, j] (i = first + r) into out[r],
    nearest first, and the largest of those e into edge[r]: every other j has e_j >= edge[r].
    The expansion is off by rounding (of a float32 Gram matrix, say): the caller measures the
    candidates exactly and checks that no other row can be nearer (``edge``)."""
    rows, n = gram.shape
    keep = out.shape[1]
    best = np.empty(keep)
    for r in range(rows):
        base = norms[first + r]
        best[:] = np.inf
        chosen = out[r]
        for j in range(n):
            e = base + norms[j] - 2.0 * gram[r, j]
            if e < best[keep - 1]:
                m = keep - 1
                while m > 0 and best[m - 1] > e:
                    best[m] = best[m - 1]
                    chosen[m] = chosen[m - 1]
                    m -= 1
                best[m] = e
                chosen[m] = j
        edge[r] = best[keep - 1]
