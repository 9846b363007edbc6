"""The exact Gaussian KDE (engine/density.py) against the definition and hand values.

The reference is the definition computed the slow, safe way: every squared distance, then
log-sum-exp. (sklearn's tree-based ``score_samples`` is not used as the reference: even at
atol = rtol = 0 it was off by 7e-9 in the log at 4,000 points, and by 114 for queries whose
kernels all underflow.)
"""

import math

import numba
import numpy as np
import pytest
from scipy.special import logsumexp

from engine import density, kernels
from engine.density import GaussianKDE


def reference_log_density(queries, points, bandwidth):
    d2 = ((queries[:, None, :] - points[None, :, :]) ** 2).sum(axis=-1)
    d = points.shape[1]
    return (
        logsumexp(-d2 / (2 * bandwidth**2), axis=1)
        - math.log(len(points))
        - 0.5 * d * math.log(2 * math.pi * bandwidth**2)
    )


def test_one_point_by_hand():
    kde = GaussianKDE(np.zeros((1, 2)), bandwidth=0.5)
    # N(x; 0, 0.25 I) in 2-D at x = (1, 0): exp(-1 / 0.5) / (2 pi 0.25)
    assert kde.log_density(np.array([[1.0, 0.0]]))[0] == pytest.approx(-2.0 - math.log(2 * math.pi * 0.25), abs=1e-14)


def test_one_instance_many_calls_of_other_sizes_equals_the_definition():
    """The kernel buffer is reused between calls: sizes that shrink and grow must not leak rows."""
    rng = np.random.default_rng(0)
    points = rng.normal(size=(4000, 5)) + 3.0  # off-centre: the centring must hold
    kde = GaussianKDE(points, bandwidth=0.5)
    for rows in (16, 3, 1, 16, 40, 7):
        queries = rng.normal(size=(rows, 5)) * 2 + 3.0
        np.testing.assert_allclose(
            kde.log_density(queries), reference_log_density(queries, points, 0.5), rtol=1e-12, atol=0
        )


def test_blocks_and_far_queries_equal_the_definition(monkeypatch):
    """Queries split over several blocks, some so far away that every kernel underflows."""
    monkeypatch.setattr(density, "_BLOCK_ELEMENTS", 3 * 500)  # blocks of 3 queries
    rng = np.random.default_rng(1)
    points = rng.normal(size=(500, 3))
    queries = np.vstack([rng.normal(size=(5, 3)), np.full((2, 3), 40.0), rng.normal(size=(3, 3))])
    got = GaussianKDE(points, bandwidth=0.5).log_density(queries)
    assert np.isfinite(got).all() and got[5] < -5000  # exp of that is 0.0 in float64
    np.testing.assert_allclose(got, reference_log_density(queries, points, 0.5), rtol=1e-12, atol=0)


def test_kernels_that_underflow_beside_ones_that_do_not_equal_the_definition():
    """Two clusters 60 bandwidths apart: for a query at one, every kernel of the other is
    exp(-7200); the subnormal guard raises those terms, and must not move the result."""
    rng = np.random.default_rng(2)
    points = np.vstack([rng.normal(size=(300, 5)), rng.normal(size=(300, 5)) + [30.0, 0, 0, 0, 0]])
    queries = np.vstack([rng.normal(size=(4, 5)), rng.normal(size=(4, 5)) + [30.0, 0, 0, 0, 0]])
    kde = GaussianKDE(points, bandwidth=0.5)
    # The guard is on for these queries: its bound uses the window's radius about its centre
    # (here about 18), and a kernel can fall below exp(-700) once |q - c| + radius > sqrt(700 / s).
    centred = points - points.mean(axis=0)
    radius = np.linalg.norm(centred, axis=1).max()
    assert kde._floor_norm2 == pytest.approx((np.sqrt(700.0 / 2.0) - radius) ** 2, rel=1e-9)
    assert (np.sum((queries - points.mean(axis=0)) ** 2, axis=1) > kde._floor_norm2).all()
    np.testing.assert_allclose(
        kde.log_density(queries), reference_log_density(queries, points, 0.5), rtol=1e-12, atol=0
    )


def test_near_sums_over_the_points_that_matter_and_equals_the_definition():
    """``near``: queries in a small cluster, as one search's candidates are, against a window
    spread widely. Far points are left out (fewer kernels than queries x points), and every
    density is still the definition within RTOL -- also for queries at the cluster's edge,
    queries far from everything (underflow) and a reference far from the queries (nothing
    can be left out then, and nothing may go wrong)."""
    rng = np.random.default_rng(3)
    points = rng.normal(size=(4000, 5)) * 2.0
    kde = GaussianKDE(points, bandwidth=0.5)
    reference = np.array([3.0, 3.0, 0.0, 0.0, 0.0])  # at the window's edge, where novelty is
    view = kde.near(reference)
    assert np.all(np.diff(view._distance) >= 0)
    cluster = reference + rng.uniform(-0.02, 0.02, size=(16, 5))
    got = view.log_density(cluster)
    assert view.kernel_evaluations < 16 * 4000 // 2  # more than half the window left out
    expected = reference_log_density(cluster, points, 0.5)
    # a density within RTOL relative = its log within RTOL (plus the rounding of large logs)
    np.testing.assert_allclose(got, expected, rtol=1e-15, atol=2 * density.RTOL)
    for queries in (
        reference + rng.normal(size=(8, 5)),  # wider than a search's candidates
        np.full((3, 5), 60.0),  # every kernel underflows
        np.vstack([cluster[:4], np.full((1, 5), -9.0)]),
    ):  # one query far from the rest
        np.testing.assert_allclose(
            view.log_density(queries), reference_log_density(queries, points, 0.5), rtol=1e-15, atol=2 * density.RTOL
        )
    far = kde.near(np.full(5, 50.0))  # a useless reference: every point kept
    np.testing.assert_allclose(far.log_density(cluster), expected, rtol=1e-12, atol=0)
    assert far.kernel_evaluations == 16 * 4000


def test_near_leaves_the_instance_it_came_from_alone():
    rng = np.random.default_rng(4)
    points = rng.normal(size=(500, 3))
    kde = GaussianKDE(points, bandwidth=0.5)
    queries = rng.normal(size=(6, 3))
    before = kde.log_density(queries)
    kde.near(points[0]).log_density(queries + 5)
    np.testing.assert_array_equal(kde.log_density(queries), before)
    assert kde._distance is None and kde.kernel_evaluations == 2 * 6 * 500


def test_a_near_copy_is_valid_until_the_next_near():
    """Copies share reused storage: one superseded by a later near() raises rather than sum
    over another reference's order."""
    rng = np.random.default_rng(6)
    points = rng.normal(size=(300, 5))
    kde = GaussianKDE(points, bandwidth=0.5)
    first = kde.near(points[0])
    queries = points[:3] + 0.01
    expected = reference_log_density(queries, points, 0.5)
    np.testing.assert_allclose(first.log_density(queries), expected, rtol=1e-12, atol=2 * density.RTOL)
    second = kde.near(points[100])
    with pytest.raises(RuntimeError, match="superseded"):
        first.log_density(queries)
    np.testing.assert_allclose(second.log_density(queries), expected, rtol=1e-12, atol=2 * density.RTOL)


def test_a_kde_refitted_in_place_as_its_window_slides_equals_the_definition():
    """The novelty search's KDE is refitted in place at every decision step on a window that
    grows, then slides (GaussianKDE.fit, its storage reused): at every step it equals a fresh
    instance on the same window bit for bit, and the brute-force definition; its near() copies
    too; and a copy made before a fit is superseded by it."""
    rng = np.random.default_rng(7)
    stream = rng.normal(size=(320, 5)) * 2.0 + np.linspace(0, 3, 320)[:, None]  # the window drifts
    size = 120
    kde = GaussianKDE(stream[:1], bandwidth=0.5)
    for t in (1, 2, 3, 40, 119, 120, 121, 122, 200, 320, 37):  # grows, slides, then shrinks
        window = stream[max(0, t - size) : t]
        stale = kde.near(window[0])
        kde.fit(window)
        with pytest.raises(RuntimeError, match="superseded"):
            stale.log_density(window[:1])
        fresh = GaussianKDE(window, bandwidth=0.5)
        queries = np.vstack([window[-3:] + 0.05, rng.normal(size=(4, 5)) * 3 + 1.5, np.full((1, 5), 80.0)])
        expected = reference_log_density(queries, window, 0.5)
        np.testing.assert_array_equal(kde.log_density(queries), fresh.log_density(queries))
        np.testing.assert_allclose(kde.log_density(queries), expected, rtol=1e-12, atol=0)
        cluster = window[-1] + rng.uniform(-0.02, 0.02, size=(16, 5))
        view, fresh_view = kde.near(window[-1]), fresh.near(window[-1])
        got = view.log_density(cluster)
        np.testing.assert_array_equal(got, fresh_view.log_density(cluster))
        np.testing.assert_allclose(got, reference_log_density(cluster, window, 0.5), rtol=1e-15, atol=2 * density.RTOL)
        assert kde.n == len(window) and view.kernel_evaluations <= 16 * len(window)


def test_the_mean_density_of_two_points_by_hand():
    # (1/2) sum_i f(x_i) = (1 + e^{-1/(2 h^2)}) / (2 (2 pi h^2)^{d/2}) for two points 1 apart
    kde = GaussianKDE(np.array([[0.0, 0.0], [1.0, 0.0]]), bandwidth=0.5)
    assert kde.mean_self_density() == pytest.approx((1 + math.exp(-2.0)) / (2 * 2 * math.pi * 0.25), rel=1e-15)


@pytest.mark.parametrize("n, d", [(1, 3), (2, 1), (7, 5), (1500, 5), (1100, 8)])
def test_the_mean_density_over_its_own_points_equals_the_definition_on_any_threads(monkeypatch, n, d):
    """Half of the symmetric kernel matrix in column blocks (here of 512, so several), rows
    split among threads: the definition, and the same bits whatever the thread count; a far
    cluster's cross kernels all underflow."""
    monkeypatch.setattr(density, "_SELF_BLOCK", 512)
    rng = np.random.default_rng(n)
    points = rng.normal(size=(n, d)) * 1.5 + 2.0
    points[: n // 3] += 40.0
    expected = float(np.mean(np.exp(reference_log_density(points, points, 0.5))))
    kde = GaussianKDE(points, bandwidth=0.5)
    got = [kde.mean_self_density(threads) for threads in (1, 2, 3)]
    assert got[0] == pytest.approx(expected, rel=1e-12)
    assert got[0] == got[1] == got[2]


@numba.njit(fastmath={"contract"})
def _dot_one_pass_per_entry(a, columns, first, k, out):
    """The dot products as the KDE first summed them: a_0 c_0, then a pass per entry adding a_t c_t
    (contracted to one FMA)."""
    for j in range(k):
        out[j] = a[0] * columns[0, first + j]
    for t in range(1, a.size):
        for j in range(k):
            out[j] += a[t] * columns[t, first + j]


@pytest.mark.parametrize("entries", [1, 2, 7, 8, 9, 17])
def test_the_kernels_dot_products_are_one_fma_per_entry_in_order(entries):
    """Eight entries per pass, the last padded with zero weights: the same bits as one pass per
    entry, for any number of entries and any first column."""
    rng = np.random.default_rng(entries)
    columns, rows = rng.normal(size=(entries, 300)) * 3, rng.normal(size=(5, entries)) * 3
    for a in rows:
        for first in (0, 1, 37):
            got, expected = np.empty(300 - first), np.empty(300 - first)
            kernels._dot_rows(a, columns, first, 300 - first, got)
            _dot_one_pass_per_entry(a, columns, first, 300 - first, expected)
            np.testing.assert_array_equal(got, expected)
