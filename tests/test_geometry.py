import numpy as np
import pytest

from puup.geometry import (
    UnitSphere,
    bbox_unit_sphere,
    centroid_unit_sphere,
    denormalise_patches,
    knn_points,
    morton_codes,
    morton_codes_naive,
    normalise_patches,
    order_points_spatially,
    sample_farthest_points,
    sample_farthest_points_naive,
)

from conftest import assert_close


def cloud(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3))


def test_fps_hand_case():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [10, 0, 0], [5, 0, 0]])
    assert sample_farthest_points(pts, 3, start=0, exact=True).tolist() == [0, 2, 3]


@pytest.mark.parametrize("n,k,start", [(10, 4, 0), (200, 50, 7), (1000, 1000, 3)])
def test_exact_fps_matches_naive(n, k, start):
    pts = cloud(n, 1)
    assert_close(sample_farthest_points(pts, k, start=start, exact=True), sample_farthest_points_naive(pts, k, start=start))


@pytest.mark.parametrize("n,k,start", [(10, 4, 0), (200, 50, 7), (1000, 1000, 3)])
def test_compiled_fps_matches_naive(n, k, start):
    pts = cloud(n, 1)
    assert_close(sample_farthest_points(pts, k, start=start, exact=True, compiled=True), sample_farthest_points_naive(pts, k, start=start))


def test_compiled_fps_picks_what_fpsample_picks_ties_and_duplicates_included():
    import fpsample

    from puup import kernels

    rng = np.random.default_rng(5)
    for t in range(60):
        if t % 2:  # duplicates, some on a coarse grid: exact ties, and zero distances once only twins are left
            base = rng.normal(size=(int(rng.integers(5, 300)), 3))
            p = (np.round(base, 1) if t % 4 == 1 else base)[rng.integers(0, len(base), 1024)].astype(np.float32)
        else:
            p = rng.normal(size=(1024, 3)).astype(np.float32)
        assert np.array_equal(kernels.farthest_point_order(p, 512, 0), fpsample.fps_sampling(p, 512, start_idx=0).astype(np.int64))
    with pytest.raises(ValueError, match=r"1 <= k <= N and 0 <= start < N expected, got \(10, 3\), k=11, start=0"):
        kernels.farthest_point_order(np.zeros((10, 3), np.float32), 11)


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


def test_fps_rejects_bad_start():
    with pytest.raises(ValueError, match=r"start must be in \[0, 10\), got 10"):
        sample_farthest_points(cloud(10), 3, start=10)


def test_fps_bucket_height_defaults_to_the_capped_log2():
    pts = cloud(10_000, 7)  # floor(log2 10000) = 13, capped at defaults.FPS_BUCKET_HEIGHT = 7
    default = sample_farthest_points(pts, 2000, exact=False)
    assert np.array_equal(default, sample_farthest_points(pts, 2000, exact=False, bucket_height=7))
    low = sample_farthest_points(pts, 2000, exact=False, bucket_height=3)
    assert len(np.unique(low)) == 2000 and low.dtype == np.int64


def test_fps_centres_georeferenced_coordinates_before_float32():
    # 0.5 m of spread 5,000 km from the origin: float32 steps are 0.25-0.5 m out there, so
    # only the centred search finds the float64 FPS order
    pts = np.array([512_345.678, 5_403_210.123, 250.0]) + cloud(300, 8) * 0.5
    assert np.array_equal(sample_farthest_points(pts, 40, exact=True), sample_farthest_points_naive(pts, 40))
    unit = cloud(300, 8)  # near the origin, the uncentred search gives the same order
    assert np.array_equal(sample_farthest_points(unit, 40, exact=True, centre=False), sample_farthest_points_naive(unit, 40))


def test_fps_of_every_point():
    pts = cloud(50, 9)
    assert np.array_equal(sample_farthest_points(pts, 50), np.arange(50))  # no search: every index
    order = sample_farthest_points(pts, 50, exact=True)
    assert np.array_equal(order, sample_farthest_points_naive(pts, 50)) and order[0] == 0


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
    back = denormalise_patches(norm.points, norm.centres, norm.scales)
    # float32 in a unit sphere of radius ~1.5 m: well under a millimetre
    assert np.abs(back - patches).max() < 1e-6


def test_centroid_unit_sphere_hand_case_and_batches():
    pts = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0]])
    sphere = centroid_unit_sphere(pts)
    assert_close(sphere.centre, [1.0, 1.0, 0.0])
    assert sphere.radius == pytest.approx(np.sqrt(2))
    assert_close(sphere.apply(pts), (pts - [1.0, 1.0, 0.0]) / np.sqrt(2))
    batch = cloud(60, 10).reshape(3, 20, 3)
    together = centroid_unit_sphere(batch)
    for b in range(3):  # one sphere per patch, bit for bit the same as alone
        alone = centroid_unit_sphere(batch[b])
        assert np.array_equal(together.centre[b], alone.centre) and together.radius[b] == alone.radius
        assert np.array_equal(together.apply(batch)[b], alone.apply(batch[b]))


def test_bbox_unit_sphere_hand_case():
    vertices = np.array([[0.0, 0, 0], [2, 0, 0], [2, 4, 0], [0, 4, 0], [1, 1, 0]])
    sphere = bbox_unit_sphere(vertices)  # the centroid would be (1, 1.8, 0)
    assert_close(sphere.centre, [1.0, 2.0, 0.0])
    assert sphere.radius == pytest.approx(np.sqrt(5)) and isinstance(sphere.radius, float)
    assert_close(np.linalg.norm(sphere.apply(vertices), axis=1).max(), 1.0, atol=1e-15)
    assert_close(UnitSphere(np.zeros(3), 2.0).apply(vertices), vertices / 2)


def test_normalise_rejects_degenerate_patch():
    with pytest.raises(ValueError, match="all its points at one location"):
        normalise_patches(np.ones((1, 8, 3)))
    with pytest.raises(ValueError, match=r"patches must have shape \(B, P, 3\), got \(8, 3\)"):
        normalise_patches(np.ones((8, 3)))


def _sphere(n: int, seed: int) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_knn_points_reuses_a_tree_of_the_same_points():
    from scipy.spatial import cKDTree

    points, queries = _sphere(500, 0), _sphere(20, 1)
    a = knn_points(points, queries, 7)
    b = knn_points(points, queries, 7, tree=cKDTree(points), workers=-1)
    assert np.array_equal(a.idx, b.idx) and np.array_equal(a.dists, b.dists)
    with pytest.raises(ValueError, match="tree holds 400 points but points has 500"):
        knn_points(points, queries, 7, tree=cKDTree(points[:400]))


def test_morton_codes_hand_case():
    # the bounding cube is [0, 1]^3: a coordinate of 1 is the top cell, all 21 bits set, which
    # interleave to every third bit from its axis's own
    x_bits = sum(1 << (3 * b) for b in range(21))
    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [0.5, 0, 0]], float)
    codes = morton_codes(corners)
    assert codes.dtype == np.uint64
    # 0.5 of the top cell 2**21 - 1 is cell 2**20 - 1 (truncated): the low 20 of x's bits
    assert codes.tolist() == [0, x_bits, x_bits << 1, x_bits << 2, 2**63 - 1, x_bits & ((1 << 60) - 1)]


@pytest.mark.parametrize("make", [
    lambda: cloud(300, 4) * 1000 + 5e5,  # georeferenced
    lambda: np.c_[cloud(200, 5)[:, :2], np.zeros(200)],  # flat: no extent in z
    lambda: np.repeat(cloud(20, 6), 5, axis=0),  # duplicates
    lambda: np.ones((7, 3)),  # a single position: no extent at all
])
def test_morton_codes_match_naive(make):
    points = make()
    assert np.array_equal(morton_codes(points), morton_codes_naive(points))


def test_order_points_spatially_puts_neighbours_next_to_each_other():
    points = _sphere(20000, 7)
    order = order_points_spatially(points)
    assert order.dtype == np.int64 and np.array_equal(np.sort(order), np.arange(20000))
    step = np.linalg.norm(np.diff(points[order], axis=0), axis=1)
    shuffled = np.linalg.norm(np.diff(points, axis=0), axis=1)  # random order: ~1.3 apart on the unit sphere
    assert np.median(step) < 0.02 * np.median(shuffled)
    # ties (equal codes: the same point twice) keep their index order
    twins = np.concatenate([points[:3], points[:3]])
    assert order_points_spatially(twins).reshape(3, 2).tolist() == [[i, i + 3] for i in order_points_spatially(points[:3])]
    assert len(order_points_spatially(np.zeros((0, 3)))) == 0


def test_morton_codes_reject_bad_shapes_and_non_finite_points():
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        morton_codes(np.zeros((4, 2)))
    bad = cloud(10)
    bad[3, 1] = np.nan
    bad[7, 0] = np.inf
    with pytest.raises(ValueError, match="points must be finite, got non-finite coordinates in 2 of 10 points"):
        morton_codes(bad)


def test_morton_codes_of_a_subnormal_cube_stay_on_the_grid():
    # a side of 1e-310: top / side would overflow to inf; the cells must still span the grid
    points = np.array([[0.0, 0.0, 0.0], [1e-310, 0.0, 0.0], [5e-311, 0.0, 0.0]])
    with np.errstate(all="raise"):
        codes = morton_codes(points)
    x_bits = sum(1 << (3 * b) for b in range(21))
    assert codes[0] == 0 and codes[1] == x_bits and 0 < codes[2] < codes[1]
    assert np.array_equal(codes, morton_codes_naive(points))
