"""Gaussian kernel density (section 2.4, Eq. 5.2; Table A.6: Gaussian kernel, bandwidth 0.5).

Exact: every query is scored against every window point that can matter; the result is the
definition up to floating-point rounding (tests/test_density.py checks it against a
brute-force log-sum-exp). sklearn's ``KernelDensity(kernel="gaussian").score_samples`` agrees
within about 1e-8 in the log at 4,000 points, except for queries whose kernels all underflow,
where its tree is far off. The window side is prepared once per window (``GaussianKDE``, or
``fit`` in place): the novelty search scores 50 populations per decision step against the
window of that step.

The log kernels -|x - y|^2 / 2h^2 come out of one matrix product of augmented vectors,
|x - y|^2 = |x|^2 + |y|^2 - 2 x.y, after centring both sets on the window's mean so that the
expansion does not cancel badly (absolute error about 1e-16 (|x - c|^2 + |y - c|^2)); a query
whose kernels all underflow (farther than about 38 h from every point) is redone with the
log-sum-exp shift. That runs in blocks through BLAS and numpy's exp for the whole window (the
metrics), and compiled, one query at a time, for a ``near`` copy (engine.kernels), where a
search's 50 calls of about 8 queries cost more in numpy's per-call overhead than in arithmetic.

One search's candidates lie close together (they share the state, so their codes spread over
a small part of the window's extent), so ``GaussianKDE.near`` orders the points by
their distance from a reference code once per decision step, and each call then sums only
over the nearest points that can matter: a point left out has a kernel below ``RTOL / n`` of
the query's largest (the bound is in ``near``), so a density changes by less than ``RTOL``
relative. How much that leaves out depends on where the state's code lies: little for pca,
whose state lies inside its recent history, most of the window for the autoencoder, whose
candidates' codes lie far from most of it (docs/performance.md).
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from engine.kernels import (
    LOG_KERNEL_FLOOR,
    TINY,
    augment_queries,
    distances,
    near_log_density,
    upper_kernel_sums,
)

RTOL = 1e-12  # the largest relative change of a density that leaving out far points may cause
# Log kernels are raised to at least LOG_KERNEL_FLOOR (-700) before exp: exp of -708..-745
# (subnormal results) takes a slow microcode path on x86, and novelty candidates sit far from
# most points. A raised term adds at most n e^-700 ~ 4e-301 to a sum that is >= TINY (1e-280;
# a smaller sum has lost digits to underflow and is redone shifted): a relative change below 1e-20.
_SELF_BLOCK = 1024  # points per column block of mean_self_density: a block's columns stay in cache
_BLOCK_ELEMENTS = 4_000_000  # queries x points of one block of the kernel matrix (32 MB)


class GaussianKDE:
    """f_h(x) = 1/n sum_i N(x; x_i, h^2 I) on the rows of ``points`` (n, d), sklearn's normalisation."""

    def __init__(self, points: np.ndarray, bandwidth: float) -> None:
        self.bandwidth = bandwidth
        self._s = 0.5 / (bandwidth * bandwidth)
        self._buffer = np.empty(0)  # the reused kernel-matrix storage (see log_density)
        # The window side's storage (see fit), and that of the copies made by ``near`` (the
        # ordered columns, the kernels' scratch), shared by them and reused: fresh arrays each
        # decision step would cost page faults. A copy is valid until the next near() or fit():
        # the generation counts them.
        self._storage: dict[str, np.ndarray] = {}
        self._near_generation, self._generation = [0], 0
        self.kernel_evaluations = 0  # query x point kernels computed so far (the cost of the calls)
        self.queries = 0  # queries scored so far
        self.fit(points)

    def fit(self, points: np.ndarray) -> None:
        """The KDE on ``points`` (n, d) from now on, in this instance's storage: the novelty
        search's window slides, and its KDE is refitted at every decision step. Supersedes the
        copies made by ``near`` before."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        n, d = points.shape
        if n == 0:
            raise ValueError("a KDE needs at least one point")
        self.n, s = n, self._s
        self.centre = points.mean(axis=0)
        self._points = p = np.subtract(points, self.centre, out=self._stored("points", (n, d)))
        # [q, |q|^2, 1] . [2s p, -s, -s |p|^2] = -s |q - p|^2
        self._augmented_t = augmented = self._stored("augmented", (d + 2, n))
        np.multiply(p.T, 2 * s, out=augmented[:d])
        augmented[d] = -s
        np.multiply(np.einsum("nd,nd->n", p, p), -s, out=augmented[d + 1])
        self._log_norm = np.log(n) + 0.5 * d * np.log(2.0 * np.pi * self.bandwidth * self.bandwidth)
        # A row's log kernels are >= -s (|q - c| + max |p - c|)^2, so none can fall below the floor
        # while |q - c|^2 <= _floor_norm2 (-1: some always may).
        reach = np.sqrt(-LOG_KERNEL_FLOOR / s) - np.sqrt(np.min(augmented[-1]) / -s)
        self._floor_norm2 = reach * reach if reach > 0 else -1.0
        self._ones = self._stored("ones", (n,))  # row sums as one matrix-vector product
        self._ones.fill(1.0)
        # Set on the copies made by ``near``: the reference (centred), the points' distances
        # from it in ascending order (the columns of _augmented_t in that order), and the
        # squared-distance margin log(n / RTOL) / s of the bound.
        self._reference = np.zeros(d)
        self._distance: np.ndarray | None = None
        self._margin2 = (math.log(n) - math.log(RTOL)) / s
        self._near_generation[0] += 1

    def _stored(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A C-contiguous array of ``shape`` in the storage ``name``, grown by doubling."""
        size = math.prod(shape)
        flat = self._storage.get(name)
        if flat is None or flat.size < size:
            flat = self._storage[name] = np.empty(max(size, 2 * flat.size if flat is not None else 0))
        return flat[:size].reshape(shape)

    def near(self, reference: np.ndarray) -> GaussianKDE:
        """This KDE for queries close to ``reference`` (d,): its points in order of distance
        from it, so that ``log_density`` can sum over a prefix. The bound: let d_0 be the
        smallest distance, and rho the largest |q - reference| of a call's queries. Every query
        then has a point within d_0 + rho, i.e. a kernel >= exp(-s (d_0 + rho)^2) (s = 1/2h^2),
        and a point farther than rho + sqrt((d_0 + rho)^2 + log(n / RTOL) / s) from the
        reference has a kernel below RTOL / n times that: all of them together change the
        query's sum by less than RTOL of it. Any reference is correct; a close one leaves more
        out. Costs one sort of the window per search, far less than the kernels it saves. The
        copy is valid until the next ``near`` or ``fit`` of this instance (their storage is
        reused); it raises after that."""
        columns = self._stored("near columns", self._augmented_t.shape)
        work = self._stored("near work", (2, self.n))  # near_log_density's scratch
        view = copy.copy(self)
        view._reference = r = np.asarray(reference, dtype=np.float64) - self.centre
        distance = distances(self._points, r)
        order = np.argsort(distance)
        view._distance = distance[order]
        view._work = work
        view._augmented_t = np.take(self._augmented_t, order, axis=1, out=columns)
        self._near_generation[0] += 1
        view._generation = self._near_generation[0]
        view.kernel_evaluations = view.queries = 0
        return view

    @property
    def kernel_args(self) -> tuple:
        """A ``near`` copy's arrays as engine.kernels.near_log_density takes them, its scratch last."""
        if self._distance is None:
            raise ValueError("only a copy made by near() sums over a prefix")
        if self._generation != self._near_generation[0]:
            raise RuntimeError("this near() copy was superseded by a later near() or fit() of its KDE")
        return (
            self.centre,
            self._reference,
            self._augmented_t,
            self._distance,
            self._margin2,
            self._log_norm,
            self._work,
        )

    def log_density(self, queries: np.ndarray) -> np.ndarray:
        """log f_h(x) for each row x of ``queries``.

        A copy made by ``near`` sums each query over the points that can matter, in one compiled
        call (engine.kernels.near_log_density). Otherwise the kernel matrix goes in blocks
        through BLAS and numpy's exp (the metrics' whole-run densities), written into storage
        kept between calls. So one instance serves one thread.
        """
        queries = np.asarray(queries, dtype=np.float64)
        if queries.ndim != 2:
            queries = queries.reshape(-1, len(self.centre))
        m, d = queries.shape
        out = np.empty(m)
        if self._distance is not None:
            k = near_log_density(queries, *self.kernel_args, out)
            self.kernel_evaluations += m * k
            self.queries += m
            return out
        augmented = np.empty((m, d + 2))
        top_centre, _ = augment_queries(queries, self.centre, self._reference, augmented)
        k, floor = self.n, top_centre > self._floor_norm2
        self.kernel_evaluations += m * k
        self.queries += m
        columns, ones = self._augmented_t, self._ones
        block = max(1, _BLOCK_ELEMENTS // k)
        for start in range(0, m, block):
            qa = augmented[start : start + block]
            size = len(qa) * k
            if self._buffer.size < size:
                self._buffer = np.empty(size)
            log_kernel = np.matmul(qa, columns, out=self._buffer[:size].reshape(len(qa), k))
            if floor:
                np.maximum(log_kernel, LOG_KERNEL_FLOOR, out=log_kernel)
            total = np.exp(log_kernel, out=log_kernel) @ ones  # exp <= 1 up to rounding
            log_sum = out[start : start + block]
            if total.min() >= TINY:
                np.log(total, out=log_sum)
            else:  # log-sum-exp shifted by the row maximum, for the far-away queries
                np.log(np.maximum(total, TINY), out=log_sum)
                low = total < TINY
                lk = qa[low] @ columns
                peak = lk.max(axis=1, keepdims=True)
                log_sum[low] = peak[:, 0] + np.log(np.exp(lk - peak).sum(axis=1))
        out -= self._log_norm
        return out

    def mean_self_density(self, threads: int | None = None) -> float:
        """(1/n) sum_i f_h(x_i) over this KDE's own points (Eq. 5.2 averaged over the data, as
        section 5.2 evaluates it): the sum of the whole kernel matrix over n^2 (2 pi h^2)^(d/2).
        The matrix is symmetric with ones on its diagonal, so only the kernels above it are
        computed, compiled, their rows split among ``threads`` (default: the CPUs this process
        may use). Each row is summed in a fixed order and the rows' sums then in index order:
        the result does not depend on the number of threads."""
        n, d = self._points.shape
        augmented = np.empty((n, d + 2))
        augment_queries(self._points, np.zeros(d), np.zeros(d), augmented)  # [p, |p|^2, 1], centred
        row_sums = np.zeros(n)
        block = min(n, _SELF_BLOCK)
        columns = self._augmented_t
        on_threads(
            n,
            threads,
            lambda start, step: upper_kernel_sums(
                columns, augmented, start, step, block, np.empty((2, block)), row_sums
            ),
        )
        total = n + 2.0 * float(np.sum(row_sums))
        return total / n * math.exp(-self._log_norm)


def on_threads(rows: int, threads: int | None, kernel: Callable[[int, int], None]) -> None:
    """Calls ``kernel(start, step)`` for start = 0 .. step - 1 on ``step`` threads (default: the
    CPUs this process may use, at most ``rows``): a compiled kernel that releases the GIL and
    takes the rows start, start + step, ... of a row-by-row computation."""
    step = max(1, min(threads or len(os.sched_getaffinity(0)), rows))
    with ThreadPoolExecutor(step) as pool:
        for done in [pool.submit(kernel, start, step) for start in range(step)]:
            done.result()


def gaussian_kde_log_density(queries: np.ndarray, points: np.ndarray, bandwidth: float) -> np.ndarray:
    """log f_h(x) for each row x of ``queries`` under a Gaussian KDE on ``points`` (n, d)."""
    return GaussianKDE(points, bandwidth).log_density(queries)
