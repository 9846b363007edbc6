"""The compiled kernel of the metrics (numba): the candidates for each row's nearest
neighbours, for ``knn_entropy``."""

from __future__ import annotations

import numba
import numpy as np

CHUNK = 256  # columns of a row whose expansions nearest_candidates computes before it inserts any


@numba.njit(cache=True, nogil=True)
def nearest_candidates(gram, first, column, norms, best, out):
    """For each row r of ``gram`` = x[first : first + B] @ x[column : column + W].T (B, W), a
    tile of the Gram matrix: merges the tile's e_j = |x_i|^2 + |x_j|^2 - 2 gram[r, j]
    (i = first + r, j = column + ...) into row r's ``best`` (ascending, out.shape[1] of them)
    and their indices ``out[r]``. Over all tiles of a row, best[r] ends as its smallest e and
    best[r, -1] as the edge: every other j has e_j >= it. The expansion is off by rounding (of
    a float32 Gram matrix, say): the caller measures the candidates exactly and checks that no
    other row can be nearer."""
    rows, width = gram.shape
    keep = out.shape[1]
    e = np.empty(CHUNK)
    for r in range(rows):
        base = norms[first + r]
        b, chosen = best[r], out[r]
        for j0 in range(0, width, CHUNK):
            # A chunk's expansions first, vectorised, counting those below the current edge;
            # only a chunk with any goes through the insertions. (Slices: indices known to be
            # non-negative, which a vectorised loop needs.)
            size = min(CHUNK, width - j0)
            g, norms_j = gram[r, j0 : j0 + size], norms[column + j0 : column + j0 + size]
            edge_now, below = b[keep - 1], 0
            for j in range(size):
                v = base + norms_j[j] - 2.0 * g[j]
                e[j] = v
                below += v < edge_now
            if below == 0:
                continue
            for j in range(size):
                v = e[j]
                if v < b[keep - 1]:
                    m = keep - 1
                    while m > 0 and b[m - 1] > v:
                        b[m] = b[m - 1]
                        chosen[m] = chosen[m - 1]
                        m -= 1
                    b[m] = v
                    chosen[m] = column + j0 + j
