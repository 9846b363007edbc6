"""The compiled kernel of the metrics (numba): the candidates for each row's nearest
neighbours, for ``knn_entropy``."""

from __future__ import annotations

import numba
import numpy as np

CHUNK = 256  # columns of a row whose expansions nearest_candidates computes before it inserts any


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
    e = np.empty(CHUNK)
    for r in range(rows):
        base = norms[first + r]
        best[:] = np.inf
        chosen = out[r]
        for j0 in range(0, n, CHUNK):
            # A chunk's expansions first, vectorised, counting those below the current edge;
            # only a chunk with any goes through the insertions. (Slices: indices known to be
            # non-negative, which a vectorised loop needs.)
            width = min(CHUNK, n - j0)
            g, norms_j = gram[r, j0 : j0 + width], norms[j0 : j0 + width]
            edge_now, below = best[keep - 1], 0
            for j in range(width):
                v = base + norms_j[j] - 2.0 * g[j]
                e[j] = v
                below += v < edge_now
            if below == 0:
                continue
            for j in range(width):
                v = e[j]
                if v < best[keep - 1]:
                    m = keep - 1
                    while m > 0 and best[m - 1] > v:
                        best[m] = best[m - 1]
                        chosen[m] = chosen[m - 1]
                        m -= 1
                    best[m] = v
                    chosen[m] = j0 + j
        edge[r] = best[keep - 1]
