import numpy as np
import pytest

from conftest import assert_close
from puup import kernels, refine as R


# normal_frames against eigh, degenerate cases included: tests/test_refine.py, for both forms


def test_normal_frames_of_a_diagonal_matrix_by_hand():
    frames = kernels.normal_frames(np.diag([3.0, 1.0, 2.0])[None])
    assert_close(np.abs(frames[0, :, 0]), np.array([0.0, 1.0, 0.0]), atol=1e-12)  # smallest eigenvalue: y


def _neighbours(queries, points, k):
    d = np.linalg.norm(queries[:, None] - points[None], axis=2)
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    return idx, np.take_along_axis(d, idx, axis=1)


# k = 6 interpolates six points exactly: there the ridge moves ill-conditioned fits by up to 3e-4
@pytest.mark.parametrize("k", [8, 10, 24])
def test_project_onto_quadrics_matches_the_naive_projection(k):
    rng = np.random.default_rng(k)
    p = rng.normal(size=(800, 3))
    points = p / np.linalg.norm(p, axis=1, keepdims=True) * [1.0, 0.7, 0.4]  # an ellipsoid: curved both ways
    queries = points[:200] + rng.normal(0, 0.01, (200, 3))
    idx, dist = _neighbours(queries, points, k)
    fast = kernels.project_onto_quadrics(queries, points, idx, dist, max_move=1.0, max_residual=0.2)
    naive = R.project_to_surface_naive(queries, points, k=k, max_move=1.0, max_residual=0.2)
    assert_close(fast, naive, atol=1e-7)  # the ridge on the fast fit: 1.5e-9 measured
    assert np.abs(fast - queries).max() > 1e-3  # they moved


def test_project_onto_quadrics_lands_on_a_plane_and_clamps_absolute_moves():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (400, 2)), np.zeros(400)])
    queries = np.array([[0.1, -0.2, 0.03], [0.0, 0.3, -0.5]])
    idx, dist = _neighbours(queries, points, 10)
    out = kernels.project_onto_quadrics(queries, points, idx, dist, max_move=np.inf, max_residual=1.0)
    assert_close(out, queries * [1, 1, 0], atol=1e-12)
    capped = kernels.project_onto_quadrics(queries, points, idx, dist, move_limit=0.1, residual_limit=1.0)
    assert_close(capped[:, 2], np.array([0.0, -0.4]), atol=1e-12)  # 0.03 reaches the plane; -0.5 moves 0.1
    # a residual limit of 0 rejects every fit that is not exact to rounding: nothing moves off a curved sheet
    curved = points.copy()
    curved[:, 2] = curved[:, 0] ** 3
    idx, dist = _neighbours(queries, curved, 10)
    assert np.array_equal(kernels.project_onto_quadrics(queries, curved, idx, dist, move_limit=1.0, residual_limit=0.0),
                          queries)


def test_project_onto_quadrics_of_no_queries():
    out = kernels.project_onto_quadrics(np.zeros((0, 3)), np.zeros((10, 3)), np.zeros((0, 6), np.int64), np.zeros((0, 6)))
    assert out.shape == (0, 3)


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (((4, 3), (4, 5), (4, 5)), {}, r"queries \(M, 3\), idx and dist \(M, k >= 6\) expected, got \(4, 3\), \(4, 5\), \(4, 5\)"),
        (((4, 2), (4, 6), (4, 6)), {}, r"got \(4, 2\), \(4, 6\), \(4, 6\)"),
        (((4, 3), (4, 6), (3, 6)), {}, r"got \(4, 3\), \(4, 6\), \(3, 6\)"),
        (((4, 3), (4, 6), (4, 6)), {"move_limit": 1.0}, "give both move_limit and residual_limit, or neither"),
    ],
)
def test_project_onto_quadrics_rejects(args, kwargs, match):
    q, i, d = args
    with pytest.raises(ValueError, match=match):
        kernels.project_onto_quadrics(np.zeros(q), np.zeros((10, 3)), np.zeros(i, np.int64), np.ones(d), **kwargs)


def test_normal_frames_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"cov must have shape \(M, 3, 3\), got \(2, 3\)"):
        kernels.normal_frames(np.zeros((2, 3)))


def test_the_kernels_refuse_indices_outside_the_points():
    points, q = np.zeros((10, 3)), np.zeros((2, 3))
    idx = np.tile(np.arange(6), (2, 1))
    with pytest.raises(ValueError, match=r"idx must index the 10 points, got values in \[0, 10\]"):
        kernels.project_onto_quadrics(q, points, idx + np.array([[0, 0, 0, 0, 0, 5], [0] * 6]), np.ones((2, 6)))
    with pytest.raises(ValueError, match=r"idx must index the 10 points, got values in \[-1, 5\]"):
        kernels.spread_step(points, 0, idx - np.eye(2, 6, dtype=int), np.ones(2), 0.5)
    with pytest.raises(ValueError, match=r"nearest must index the 10 points"):
        kernels.clamp_offsets(q, points, np.array([0, 10]), np.zeros((10, 8), np.int64))
    with pytest.raises(ValueError, match=r"around must index the 10 points"):
        kernels.clamp_offsets(q, points, np.array([0, 1]), np.full((10, 8), 12))


def test_spread_step_and_clamp_offsets_by_hand():
    # two points 0.1 apart with targets 0.3: each moves 0.7 x half the 0.2 shortfall away from the other
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    new = kernels.spread_step(points, 0, np.array([[1], [0]]), np.array([0.3, 0.3]), 0.7)
    assert_close(new, np.array([[-0.07, 0.0, 0.0], [0.17, 0.0, 0.0]]), atol=1e-12)
    # a point past the end of a row of inputs is pulled back to the last input's reach; one beside it stays
    row = np.column_stack([np.arange(5.0), np.zeros(5), np.zeros(5)])
    around = np.array([[1, 2], [0, 2], [1, 3], [2, 4], [3, 2]])
    out = kernels.clamp_offsets(np.array([[5.5, 0.0, 0.0], [2.0, 0.5, 0.0]]), row, np.array([4, 2]), around)
    assert_close(out, np.array([[4.0, 0.0, 0.0], [2.0, 0.0, 0.0]]), atol=1e-12)


def test_nearest_in_table_is_the_trees_k_nearest_where_it_says_it_is_sure():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(5)
    points = rng.normal(size=(4000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    points[3000:3100] = points[2000:2100]  # exact duplicates: rows whose first entry is another point
    tree = cKDTree(points)
    reach_d, table = tree.query(points, k=25)
    table = table.astype(np.int32)
    sources = rng.integers(0, 4000, 20000)
    queries = points[sources] + rng.normal(0, 0.01, (20000, 3))
    dist, idx, sure = kernels.nearest_in_table(queries, points, sources, table, reach_d[:, -1], 10)
    assert dist.shape == idx.shape == (20000, 10) and idx.dtype == np.int64 and sure.dtype == bool
    assert 0.9 < sure.mean() < 1.0  # most queries, not all: some sit near the edge of their row's ball
    td, ti = tree.query(queries, k=11)
    assert np.array_equal(dist[sure], td[sure, :10])  # the tree's own sums, to the bit
    unique = sure & np.all(np.diff(td, axis=1) > 0, axis=1)  # equally near points may come in either order
    assert 0 < unique.sum() < sure.sum() and np.array_equal(idx[unique], ti[unique, :10])
    # a seed far from its query (another random point) makes it unsure, and is right where it is sure
    far_d, _, far = kernels.nearest_in_table(queries, points, (sources + 2000) % 4000, table, reach_d[:, -1], 10, hops=0)
    assert far.mean() < 0.02 and np.array_equal(far_d[far], td[far, :10])
    assert not np.array_equal(far_d[~far], td[~far, :10])
    # hops move to a nearer point of the row first: from a neighbour of the source, as sure
    _, _, hopped = kernels.nearest_in_table(queries, points, table[sources, 3], table, reach_d[:, -1], 10, hops=2)
    assert hopped.mean() > 0.9 * sure.mean()


def test_nearest_in_table_rejects():
    points = np.zeros((10, 3))
    table, reach = np.tile(np.arange(6), (10, 1)), np.ones(10)
    with pytest.raises(ValueError, match=r"queries \(M, 3\), seeds \(M,\), table \(N, w >= k\)"):
        kernels.nearest_in_table(np.zeros((2, 3)), points, np.zeros(2, int), table, reach, 7)
    with pytest.raises(ValueError, match=r"seeds must index the 10 points, got values in \[0, 10\]"):
        kernels.nearest_in_table(np.zeros((2, 3)), points, np.array([0, 10]), table, reach, 3)
    with pytest.raises(ValueError, match=r"table must index the 10 points, got values in \[0, 11\]"):
        kernels.nearest_in_table(np.zeros((2, 3)), points, np.array([0, 1]), np.where(np.eye(10, 6) > 0, 11, table), reach, 3)
