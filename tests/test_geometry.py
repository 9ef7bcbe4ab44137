import numpy as np
import pytest

from puup.geometry import (
    denormalise_patches,
    knn_points,
    normalise_patches,
    sample_farthest_points,
    sample_farthest_points_naive,
)

from conftest import assert_close
from puup import geometry as G


def cloud(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3))


def test_fps_hand_case():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [10, 0, 0], [5, 0, 0]])
    assert sample_farthest_points(pts, 3, start=0, exact=True).tolist() == [0, 2, 3]


@pytest.mark.parametrize("n,k,start", [(10, 4, 0), (200, 50, 7), (1000, 1000, 3)])
def test_exact_fps_matches_naive(n, k, start):
    pts = cloud(n, 1)
    assert_close(sample_farthest_points(pts, k, start=start, exact=True), sample_farthest_points_naive(pts, k, start=start))


def test_exact_fps_prefix_is_fps_set():
    pts = cloud(500, 2)
    full = sample_farthest_points(pts, 500, exact=True)
    assert_close(full[:37], sample_farthest_points(pts, 37, exact=True))


@pytest.mark.parametrize("n,k", [(10_000, 3000), (50_000, 20_000)])
def test_bucket_fps_distinct_deterministic(n, k):
    pts = cloud(n, 3)
    a = sample_farthest_points(pts, k, exact=False, start=5)
    b = sample_farthest_points(pts, k, exact=False, start=5)
    assert a.dtype == np.int64 and len(np.unique(a)) == k
    assert np.array_equal(a, b)


def test_bucket_fps_spreads_points_like_exact():
    # FPS leaves no large hole: the covering radius is close to the exact algorithm's
    pts = np.random.default_rng(4).uniform(size=(20_000, 3))
    from scipy.spatial import cKDTree

    def cover(idx):
        return cKDTree(pts[idx]).query(pts)[0].max()

    exact = cover(sample_farthest_points(pts, 500, exact=True))
    bucket = cover(sample_farthest_points(pts, 500, exact=False))
    assert bucket < 1.25 * exact


def test_fps_rejects_bad_k():
    with pytest.raises(ValueError, match=r"k must be in \[1, 10\], got 11"):
        sample_farthest_points(cloud(10), 11)


def test_fps_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\), got \(10, 2\)"):
        sample_farthest_points(np.zeros((10, 2)), 3)


def test_knn_sorted_and_self_first():
    pts = cloud(100, 5)
    res = knn_points(pts, pts[:10], 4)
    assert res.idx.shape == (10, 4) and res.idx.dtype == np.int64
    assert_close(res.idx[:, 0], np.arange(10))
    assert (np.diff(res.dists, axis=1) >= 0).all()


def test_normalise_round_trip_keeps_georeferenced_precision():
    base = np.array([512_345.678, 5_403_210.123, 250.0])
    patches = base + cloud(64, 6).reshape(2, 32, 3) * 0.5
    norm = normalise_patches(patches)
    assert norm.points.dtype == np.float32
    assert_close(np.linalg.norm(norm.points, axis=2).max(axis=1), [1.0, 1.0], atol=1e-6)
    back = denormalise_patches(norm.points, norm.centers, norm.scales)
    # float32 in a unit sphere of radius ~1.5 m: well under a millimetre
    assert np.abs(back - patches).max() < 1e-6


def test_normalise_rejects_degenerate_patch():
    with pytest.raises(ValueError, match="all its points at one location"):
        normalise_patches(np.ones((1, 8, 3)))


# --- project_to_surface ----------------------------------------------------------------


def _sphere(n: int, seed: int) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_project_to_surface_matches_naive_reference():
    points, queries = _sphere(2000, 0), _sphere(300, 1) * np.random.default_rng(2).uniform(0.98, 1.02, (300, 1))
    fast = G.project_to_surface(queries, points)
    naive = G.project_to_surface_naive(queries, points)
    np.testing.assert_allclose(fast, naive, atol=1e-7)


def test_project_to_surface_lands_on_a_plane_exactly():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.zeros(500)])
    queries = np.column_stack([rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(-0.01, 0.01, 50)])
    out = G.project_to_surface(queries, points)
    assert np.abs(out[:, 2]).max() < 1e-12
    np.testing.assert_allclose(out[:, :2], queries[:, :2], atol=1e-12)  # moves along the normal only


def test_project_to_surface_pulls_noisy_points_onto_a_sphere():
    points = _sphere(3000, 0)
    queries = _sphere(500, 1) * np.random.default_rng(2).uniform(0.98, 1.02, (500, 1))
    before = np.abs(np.linalg.norm(queries, axis=1) - 1).mean()
    after = np.abs(np.linalg.norm(G.project_to_surface(queries, points), axis=1) - 1).mean()
    assert before > 5e-3 and after < 1e-4  # measured 9.8e-3 -> 3.6e-6


def test_project_to_surface_clamps_the_move():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.zeros(500)])
    queries = np.array([[0.0, 0.0, 0.5]])
    nearest = np.linalg.norm(points - queries[0], axis=1).min()
    out = G.project_to_surface(queries, points, max_move=0.1)
    assert out[0, 2] == pytest.approx(0.5 - 0.1 * nearest, abs=1e-12)
    assert np.array_equal(G.project_to_surface(queries, points, max_move=0.0), queries)


def test_project_to_surface_is_independent_of_chunk_and_workers():
    points, queries = _sphere(1000, 0), _sphere(257, 1) * 1.01
    a = G.project_to_surface(queries, points)
    assert np.array_equal(a, G.project_to_surface(queries, points, chunk=10, workers=1))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"k": 5}, r"k must be an int in \[6, 100\] \(a quadric has 6 coefficients\), got 5"),
        ({"k": 101}, r"k must be an int in \[6, 100\]"),
        ({"max_move": -1.0}, "max_move must be >= 0, got -1.0"),
        ({"chunk": 0}, "chunk must be >= 1, got 0"),
    ],
)
def test_project_to_surface_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        G.project_to_surface(_sphere(10, 1), _sphere(100, 0), **kwargs)


def test_project_to_surface_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"queries must have shape \(N, 3\), got \(4, 2\)"):
        G.project_to_surface(np.zeros((4, 2)), _sphere(100, 0))


def test_knn_points_reuses_a_tree_of_the_same_points():
    from scipy.spatial import cKDTree

    points, queries = _sphere(500, 0), _sphere(20, 1)
    a = knn_points(points, queries, 7)
    b = knn_points(points, queries, 7, tree=cKDTree(points), workers=-1)
    assert np.array_equal(a.idx, b.idx) and np.array_equal(a.dists, b.dists)
    with pytest.raises(ValueError, match="tree holds 400 points but points has 500"):
        knn_points(points, queries, 7, tree=cKDTree(points[:400]))
