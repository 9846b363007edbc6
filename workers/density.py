"""Gaussian kernel density (section 2.4, Eq. 5.2; Table A.6: Gaussian kernel, bandwidth 0.5).

Exact: every query is scored against every window point; the result is the definition up to
floating-point rounding (tests/test_density.py checks it against a brute-force log-sum-exp).
sklearn's ``KernelDensity(kernel="gaussian").score_samples`` agrees within about 1e-8 in the
log at 4,000 points, except for queries whose kernels all underflow, where its tree is far off.
The window side is prepared once (``GaussianKDE``): the novelty search scores 50 populations
per decision step against a window that changes only at episode ends.

The log kernels -|x - y|^2 / 2h^2 come out of one matrix product of augmented vectors,
|x - y|^2 = |x|^2 + |y|^2 - 2 x.y, after centring both sets on the window's mean so that the
expansion does not cancel badly (absolute error about 1e-16 (|x - c|^2 + |y - c|^2)); a query
whose kernels all underflow (farther than about 38 h from every point) is redone with the
log-sum-exp shift.
"""

from __future__ import annotations

import numpy as np

_TINY = 1e-280  # below this a kernel sum has lost digits to underflow: redo it shifted
# Log kernels are raised to at least this before exp: exp of -708..-745 (subnormal results)
# costs about 100x a normal one on x86, and novelty candidates sit far from most points. A raised
# term adds at most n e^-700 ~ 4e-301 to a sum that is >= _TINY (else it is redone shifted):
# a relative change below 1e-20.
_LOG_KERNEL_FLOOR = -700.0
_BLOCK_ELEMENTS = 4_000_000  # queries x points of one block of the kernel matrix (32 MB)


class GaussianKDE:
    """f_h(x) = 1/n sum_i N(x; x_i, h^2 I) on the rows of ``points`` (n, d), sklearn's normalisation."""

    def __init__(self, points: np.ndarray, bandwidth: float) -> None:
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        n, d = points.shape
        if n == 0:
            raise ValueError("a KDE needs at least one point")
        self.n, self.bandwidth = n, bandwidth
        self.centre = points.mean(axis=0)
        p = points - self.centre
        s = 0.5 / (bandwidth * bandwidth)
        # [q, |q|^2, 1] . [2s p, -s, -s |p|^2] = -s |q - p|^2
        self._augmented_t = np.ascontiguousarray(
            np.hstack([2 * s * p, np.full((n, 1), -s), -s * np.einsum("nd,nd->n", p, p)[:, None]]).T)
        self._log_norm = np.log(n) + 0.5 * d * np.log(2.0 * np.pi * bandwidth * bandwidth)
        # A row's log kernels are >= -s (|q - c| + max |p - c|)^2, so none can fall below the floor
        # while |q - c|^2 <= _floor_norm2 (-1: some always may).
        reach = np.sqrt(-_LOG_KERNEL_FLOOR / s) - np.sqrt(np.min(self._augmented_t[-1]) / -s)
        self._floor_norm2 = reach * reach if reach > 0 else -1.0
        self._ones = np.ones(n)  # row sums as one matrix-vector product
        self._kernel = np.empty((0, n))  # the reused kernel-matrix buffer (see log_density)

    def log_density(self, queries: np.ndarray) -> np.ndarray:
        """log f_h(x) for each row x of ``queries``.

        The kernel matrix of a block is written into one buffer kept between calls: a fresh
        (16 x 4,000) array each of the 50 populations of a search costs more in page faults
        than its exponentials. So one instance serves one thread. The common case -- one block,
        no floor, no underflow -- is a dozen numpy calls: at 8 x 4,000 kernels each one counts.
        """
        queries = np.atleast_2d(np.asarray(queries, dtype=np.float64))
        m, d = queries.shape
        augmented = np.empty((m, d + 2))
        q = np.subtract(queries, self.centre, out=augmented[:, :d])
        q_norm2 = np.add.reduce(q * q, axis=1, out=augmented[:, d])
        augmented[:, d + 1] = 1.0
        out = np.empty(m)
        block = max(1, _BLOCK_ELEMENTS // self.n)
        for start in range(0, m, block):
            qa = augmented[start : start + block]
            if len(self._kernel) < len(qa):
                self._kernel = np.empty((len(qa), self.n))
            log_kernel = np.matmul(qa, self._augmented_t, out=self._kernel[: len(qa)])
            if q_norm2[start : start + block].max() > self._floor_norm2:
                np.maximum(log_kernel, _LOG_KERNEL_FLOOR, out=log_kernel)
            total = np.exp(log_kernel, out=log_kernel) @ self._ones  # exp <= 1 up to rounding
            log_sum = out[start : start + block]
            if total.min() >= _TINY:
                np.log(total, out=log_sum)
            else:  # log-sum-exp shifted by the row maximum, for the far-away queries
                np.log(np.maximum(total, _TINY), out=log_sum)
                low = total < _TINY
                lk = qa[low] @ self._augmented_t
                peak = lk.max(axis=1, keepdims=True)
                log_sum[low] = peak[:, 0] + np.log(np.exp(lk - peak).sum(axis=1))
        out -= self._log_norm
        return out


def gaussian_kde_log_density(queries: np.ndarray, points: np.ndarray, bandwidth: float) -> np.ndarray:
    """log f_h(x) for each row x of ``queries`` under a Gaussian KDE on ``points`` (n, d)."""
    return GaussianKDE(points, bandwidth).log_density(queries)
