"""Tests of evaluation.metrics on arrays whose answers can be computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation import metrics
from evaluation.metrics import (
    acceleration_jumps,
    entropy_bits,
    entropy_per_dimension,
    joint_grid_cells,
    joint_grid_cells_over_time,
    knn_entropy,
    mean_kde_density,
    peak_jerk,
    reconstruction_mse,
    workspace_voxels,
)

# --------------------------------------------------------------------------- Eq. 5.1


def test_entropy_uniform_over_all_bins_is_log2_bins_shared_range():
    # One value at the centre of each of the 1000 bins of [0, 1].
    values = (np.arange(1000) + 0.5) / 1000
    h = entropy_bits(values, value_range=(0.0, 1.0))
    assert h == pytest.approx(math.log2(1000), abs=1e-12)
    assert h == pytest.approx(9.966, abs=1e-3)  # the thesis' maximum


def test_entropy_uniform_over_all_bins_is_log2_bins_own_range():
    # 1000 equally spaced values; own range 0..999 -> 1000 bins of width 0.999, one value each.
    assert entropy_bits(np.arange(1000.0)) == pytest.approx(math.log2(1000), abs=1e-12)


def test_entropy_of_repeated_value_is_zero():
    values = np.full(500, 3.25)
    assert entropy_bits(values) == 0.0
    assert entropy_bits(values, value_range=(0.0, 10.0)) == 0.0


def test_entropy_two_equal_clusters_two_bins_is_one_bit():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.uniform(0.0, 0.1, 50), rng.uniform(9.9, 10.0, 50)])
    assert entropy_bits(values, bins=2) == 1.0


def test_entropy_unequal_clusters_matches_hand_value():
    # 1/4 vs 3/4 of the mass: H = -(1/4 log2 1/4 + 3/4 log2 3/4)
    values = np.array([0.0, 10.0, 10.0, 10.0])
    expected = -(0.25 * math.log2(0.25) + 0.75 * math.log2(0.75))
    assert entropy_bits(values, bins=2) == pytest.approx(expected, abs=1e-12)


def test_entropy_shared_range_vs_own_range_for_half_filled_range():
    # 1000 values spread over [0, 0.5): own range -> one value per bin (log2 1000);
    # shared range [0, 1] -> only the first 500 bins used, two values each (log2 500).
    values = (np.arange(1000) + 0.5) / 2000
    own = entropy_bits(values)
    shared = entropy_bits(values, value_range=(0.0, 1.0))
    assert own == pytest.approx(math.log2(1000), abs=1e-12)
    assert shared == pytest.approx(math.log2(500), abs=1e-12)
    assert own > shared


def test_entropy_shared_range_clips_outliers_into_edge_bins():
    # -5 clips into bin [0, 0.5), +7 into bin [0.5, 1]: two equal bins -> 1 bit.
    assert entropy_bits(np.array([-5.0, 0.1, 0.9, 7.0]), bins=2, value_range=(0.0, 1.0)) == 1.0


def test_entropy_per_dimension_columns():
    codes = np.column_stack([np.arange(1000.0), np.full(1000, 2.0), np.repeat([0.0, 1.0], 500)])
    h = entropy_per_dimension(codes)
    np.testing.assert_allclose(h, [math.log2(1000), 0.0, 1.0], atol=1e-12)
    ranges = np.array([[0.0, 2000.0], [0.0, 1.0], [0.0, 1.0]])
    h_shared = entropy_per_dimension(codes, value_ranges=ranges)
    # Column 0 (0..999) now fills half the shared range 0..2000 (bin width 2): two values per bin.
    np.testing.assert_allclose(h_shared, [math.log2(500), 0.0, 1.0], atol=1e-12)
    with pytest.raises(ValueError):
        entropy_per_dimension(codes, value_ranges=ranges[:2])


# --------------------------------------------------------------------------- Eq. 5.2


@pytest.mark.parametrize("d", [1, 2, 5])
@pytest.mark.parametrize("h", [0.5, 1.3])
def test_mean_kde_density_single_point_with_itself(d, h):
    point = np.arange(d, dtype=float)[None, :]
    assert mean_kde_density(point, bandwidth=h) == pytest.approx((2 * math.pi * h * h) ** (-d / 2), rel=1e-12)


def test_mean_kde_density_two_points_by_hand():
    # Two 1-D points at distance 1, h = 0.5: each sees itself (kernel 1) and the other
    # (kernel exp(-0.5 * 1 / 0.25) = exp(-2)), averaged over n = 2 points.
    h = 0.5
    codes = np.array([[0.0], [1.0]])
    expected = (1 + math.exp(-2.0)) / 2 / math.sqrt(2 * math.pi * h * h)
    assert mean_kde_density(codes) == pytest.approx(expected, rel=1e-12)


def test_mean_kde_density_reference_and_spread():
    reference = np.zeros((1, 2))
    query = np.array([[1.0, 0.0]])  # squared distance 1 from the reference point
    h = 0.5
    expected = math.exp(-0.5 / (h * h)) / (2 * math.pi * h * h)
    assert mean_kde_density(query, reference=reference) == pytest.approx(expected, rel=1e-12)
    # A spread-out sample has lower mean density than a clustered one (section 5.2).
    rng = np.random.default_rng(1)
    tight = rng.normal(scale=0.1, size=(200, 2))
    wide = rng.normal(scale=3.0, size=(200, 2))
    assert mean_kde_density(wide) < mean_kde_density(tight)


# --------------------------------------------------------------------------- Eq. 5.3


def test_reconstruction_mse_hand_example():
    x = np.array([[1.0, 2.0], [3.0, 4.0]])
    y = np.array([[1.0, 0.0], [4.0, 4.0]])
    # squared differences 0, 4, 1, 0 -> mean 5/4
    assert reconstruction_mse(x, y) == pytest.approx(1.25, abs=1e-15)
    assert reconstruction_mse(x, x) == 0.0
    with pytest.raises(ValueError):
        reconstruction_mse(x, y[:, :1])


# --------------------------------------------------------------------------- coverage


def test_joint_grid_cells_hand_placed_points():
    lower = np.array([-1.0, 0.0, -2.0])
    upper = np.array([1.0, 4.0, 2.0])
    corners = np.array([lower, upper, [-1.0, 4.0, -2.0]])
    # lower corner -> cell (0,0,0); upper corner -> (3,3,3); mixed -> (0,3,0): 3 cells.
    assert joint_grid_cells(corners, lower, upper) == 3
    # Just below the upper edge and on it share the last bin; out-of-box clips too.
    near_upper = np.array([[0.99, 3.99, 1.99], [1.0, 4.0, 2.0], [5.0, 9.0, 7.0]])
    assert joint_grid_cells(near_upper, lower, upper) == 1
    # One point per bin along joint 0 (bin width 0.5), others fixed.
    along = np.array([[-0.75, 1.0, 0.0], [-0.25, 1.0, 0.0], [0.25, 1.0, 0.0], [0.75, 1.0, 0.0]])
    assert joint_grid_cells(along, lower, upper) == 4
    assert joint_grid_cells(along, lower, upper, bins=2) == 2
    assert joint_grid_cells(along, lower, upper, bins=1) == 1
    assert joint_grid_cells(np.empty((0, 3)), lower, upper) == 0


def test_joint_grid_cells_over_time_counts_each_cell_from_its_first_visit():
    lower, upper = np.zeros(2), np.ones(2)
    # 2 bins a joint: (0,0), (0,0) again, (1,0), (0,0) again, (1,1).
    q = np.array([[0.1, 0.1], [0.2, 0.2], [0.9, 0.1], [0.1, 0.1], [0.9, 0.9]])
    ends = np.array([0, 1, 2, 3, 4, 5])
    assert joint_grid_cells_over_time(q, lower, upper, ends, bins=2).tolist() == [0, 1, 1, 2, 2, 3]
    for e in ends[1:]:  # the same as counting the first e rows afresh
        assert joint_grid_cells_over_time(q, lower, upper, [e], bins=2)[0] == joint_grid_cells(q[:e], lower, upper, 2)
    assert joint_grid_cells_over_time(np.empty((0, 2)), lower, upper, [0, 3]).tolist() == [0, 0]


def test_workspace_voxels_same_and_next_voxel():
    positions = np.array([[0.01, 0.0, 0.0], [0.04, 0.0, 0.0], [0.06, 0.0, 0.0]])
    # 0.01 and 0.04 -> voxel 0, 0.06 -> voxel 1
    assert workspace_voxels(positions) == 2
    assert workspace_voxels(positions[:2]) == 1
    # Anchored at the origin: -0.01 is in voxel -1, a different one from 0.01.
    assert workspace_voxels(np.array([[-0.01, 0.0, 0.0], [0.01, 0.0, 0.0]])) == 2
    # Larger voxels merge all three.
    assert workspace_voxels(positions, voxel_size=0.1) == 1


# --------------------------------------------------------------------------- k-NN entropy

N_KNN = 20_000


def test_knn_entropy_standard_normal_2d():
    rng = np.random.default_rng(0)
    d = 2
    estimate = knn_entropy(rng.standard_normal((N_KNN, d)))
    assert estimate == pytest.approx(0.5 * d * math.log(2 * math.pi * math.e), abs=0.05)


def test_knn_entropy_is_scale_invariant_after_standardisation():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((5000, 2))
    scaled = x * np.array([100.0, 0.01]) + np.array([3.0, -7.0])
    assert knn_entropy(scaled) == pytest.approx(knn_entropy(x), abs=1e-6)


def test_knn_entropy_uniform_2d():
    # A standardised uniform has width sqrt(12) per dimension: H = d * log(sqrt(12)) = log 12 for d=2,
    # below the Gaussian's log(2 pi e) (the Gaussian maximises entropy for a given covariance).
    rng = np.random.default_rng(1)
    estimate = knn_entropy(rng.uniform(size=(N_KNN, 2)))
    assert estimate == pytest.approx(math.log(12.0), abs=0.05)
    assert estimate < math.log(2 * math.pi * math.e) - 0.2


def test_knn_entropy_two_cluster_mixture_differs():
    rng = np.random.default_rng(3)
    n = N_KNN
    centres = np.where(rng.random(n) < 0.5, -5.0, 5.0)
    x = np.column_stack([centres + 0.1 * rng.standard_normal(n), 0.1 * rng.standard_normal(n)])
    estimate = knn_entropy(x)
    # Standardised: column 0 becomes +-1 with sd s = 0.1 / sqrt(25.01); column 1 standard normal.
    # Well-separated equal mixture: H = log 2 + 0.5 log(2 pi e s^2) + 0.5 log(2 pi e).
    s = 0.1 / math.sqrt(25.01)
    expected = math.log(2) + 0.5 * math.log(2 * math.pi * math.e * s * s) + 0.5 * math.log(2 * math.pi * math.e)
    assert estimate == pytest.approx(expected, abs=0.1)
    gaussian = knn_entropy(rng.standard_normal((n, 2)))
    assert estimate < gaussian - 2.0


def test_knn_entropy_duplicates_are_dropped_and_result_finite():
    rng = np.random.default_rng(4)
    x = rng.standard_normal((2000, 3))
    doubled = np.vstack([x, x])  # same mean and std, every row duplicated
    value = knn_entropy(doubled)
    assert math.isfinite(value)
    assert value == pytest.approx(knn_entropy(x), abs=1e-12)


def test_knn_entropy_constant_column_is_finite_and_too_few_points_raise():
    rng = np.random.default_rng(5)
    x = np.column_stack([rng.standard_normal(500), np.full(500, 4.0)])
    assert math.isfinite(knn_entropy(x))
    with pytest.raises(ValueError):
        knn_entropy(np.ones((10, 2)))  # one distinct row, needs more than k


# --------------------------------------------------------------------------- smoothness


def test_acceleration_jumps_constant_velocity_is_zero():
    v = np.tile(np.linspace(-0.3, 0.3, 7), (60, 1))
    assert acceleration_jumps(v) == 0.0


def test_acceleration_jumps_single_decision_step_is_zero():
    v = np.zeros((20, 7))
    v[10:, 2] = 1.0  # a step inside the only decision step is not a boundary jump
    assert acceleration_jumps(v) == 0.0


def test_acceleration_jumps_step_at_boundary_by_hand():
    # Joint 3 steps from 0 to 0.1 rad/s at the first boundary (t = 20), dt = 0.05:
    # a_19 = 0.1 / 0.05 = 2 (last difference of decision 0), a_20 = 0 -> jump 2.
    v = np.zeros((40, 7))
    v[20:, 3] = 0.1
    assert acceleration_jumps(v) == pytest.approx(2.0, rel=1e-12)


def test_acceleration_jumps_ignores_changes_inside_a_decision_step():
    # S = 2, dt = 1: v = 0, 5 | 5, 6 -> a = 5, 0, 1. The boundary (into t = 2) compares
    # a_2 = 1 with a_1 = 0 -> 1; the change 5 -> 0 inside decision 0 does not count.
    v = np.array([0.0, 5.0, 5.0, 6.0])[:, None]
    assert acceleration_jumps(v, dt=1.0, steps_per_decision=2) == pytest.approx(1.0)
    # Mid-step velocity step with defaults: accelerations at every boundary are 0.
    v = np.zeros((60, 7))
    v[30:, 0] = 0.2
    assert acceleration_jumps(v) == 0.0
    with pytest.raises(ValueError):
        acceleration_jumps(np.zeros((30, 7)))  # not a multiple of 20


def test_peak_jerk_hand_example():
    # v = 0, 0, 1, 1 with dt = 0.5: second differences 1, -1 -> 1 / 0.25 = 4.
    v = np.array([[0.0, 0.0], [0.0, 0.5], [1.0, 1.0], [1.0, 1.5]])
    # column 1 is linear (zero jerk); max over joints comes from column 0
    assert peak_jerk(v, dt=0.5) == pytest.approx(4.0)
    # Defaults dt = 0.05: a single 0.1 step gives 0.1 / 0.0025 = 40.
    w = np.zeros((10, 7))
    w[5:, 6] = 0.1
    assert peak_jerk(w) == pytest.approx(40.0)
    assert peak_jerk(np.tile(np.arange(7.0), (10, 1))) == 0.0


@pytest.mark.parametrize("shape", [(1300, 21), (900, 3), (7, 2)])
def test_kth_neighbour_distances_are_the_brute_force_ones_in_blocks_on_threads(monkeypatch, shape):
    """Gram tiles of 100 rows x 256 columns (several per thread, partial ones at the ends; a
    row's candidates merged over its tiles), float32 candidates measured in float64."""
    monkeypatch.setattr(metrics, "KNN_BLOCK", 100)
    monkeypatch.setattr(metrics, "KNN_TILE", 256)
    rng = np.random.default_rng(shape[0])
    x = rng.standard_normal(shape) + 3.0  # off the origin: the expansion's rounding grows with |x|
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=-1)
    np.fill_diagonal(d2, np.inf)
    for k in (1, 3):
        expected = np.sqrt(np.sort(d2, axis=1)[:, k - 1])
        np.testing.assert_allclose(metrics.kth_neighbour_distances(x, k), expected, rtol=1e-13, atol=0)


def test_kth_neighbour_distances_of_ties_at_the_edge_are_measured_against_every_row(monkeypatch):
    """A lattice: every row has more equidistant neighbours than candidates, so its k-th
    distance equals the edge and the row is measured against all."""
    measured = []
    partition = np.partition
    monkeypatch.setattr(metrics.np, "partition", lambda *a, **kw: measured.append(1) or partition(*a, **kw))
    monkeypatch.setattr(metrics, "KNN_SPARE", 0)
    x = np.stack(np.meshgrid(*[np.arange(5.0)] * 3), axis=-1).reshape(-1, 3)
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=-1)
    np.fill_diagonal(d2, np.inf)
    expected = np.sqrt(np.sort(d2, axis=1)[:, 2])
    np.testing.assert_array_equal(metrics.kth_neighbour_distances(x, 3), expected)
    assert len(measured) > 0
