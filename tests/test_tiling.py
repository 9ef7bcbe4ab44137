import math

import numpy as np
import pytest

from puup.tiling import assign_owners, extract_patches, merge_patches, order_patch_fps


def cloud(n, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.mark.parametrize("n,p", [(64, 64), (65, 64), (1000, 64), (5000, 256), (3000, 1024)])
def test_every_point_in_a_patch(n, p):
    t = extract_patches(cloud(n, 1), p)
    assert t.patches.shape[1] == p
    cov = np.bincount(t.patches.ravel(), minlength=n)
    assert (cov >= 1).all()
    assert len(cov) == n


@pytest.mark.parametrize("overlap", [1.0, 2.0])
def test_every_point_lies_in_about_two_patches(overlap):
    # the first round's overlap plus the coverage rounds: ~2 patches per point either way
    t = extract_patches(cloud(20_000, 2), 256, overlap=overlap)
    cov = np.bincount(t.patches.ravel())
    assert 1.9 < cov.mean() < 2.3 and cov.min() >= 1
    assert len(t.patches) >= math.ceil(overlap * 20_000 / 256)


def test_uneven_density_still_covered():
    rng = np.random.default_rng(3)
    dense = rng.normal(scale=0.01, size=(3000, 3))
    sparse = rng.uniform(-5, 5, size=(200, 3))
    pts = np.concatenate([dense, sparse])
    t = extract_patches(pts, 128)
    assert (np.bincount(t.patches.ravel(), minlength=len(pts)) >= 1).all()


def test_patch_starts_at_its_seed():
    pts = cloud(2000, 4)
    t = extract_patches(pts, 128)
    assert np.array_equal(t.patches[:, 0], t.seeds)


def test_small_cloud_is_one_padded_patch():
    t = extract_patches(cloud(20, 5), 64)
    assert t.patches.shape == (1, 64)
    assert set(t.patches[0].tolist()) == set(range(20))


def test_order_patch_fps_is_a_permutation_from_zero():
    p = cloud(256, 6).astype(np.float32)
    order = order_patch_fps(p)
    assert order[0] == 0 and sorted(order.tolist()) == list(range(256))


def test_order_patch_fps_puts_duplicates_last():
    base = cloud(40, 7).astype(np.float32)
    p = np.concatenate([base, base[:24]])
    order = order_patch_fps(p)
    assert len(set(map(tuple, p[order[:40]].tolist()))) == 40


@pytest.mark.parametrize("m,count", [(1000, 1), (1000, 999), (50_000, 12_345)])
def test_merge_returns_exact_count_of_distinct_candidates(m, count):
    cand = np.random.default_rng(8).normal(size=(m, 3))
    out = merge_patches(cand, count)
    assert out.shape == (count, 3)
    assert len(np.unique(out, axis=0)) == count


def test_merge_rejects_too_many():
    with pytest.raises(ValueError, match=r"count must be in \[1, 10\], got 11"):
        merge_patches(np.zeros((10, 3)), 11)


@pytest.mark.parametrize("n,p", [(20, 64), (64, 64), (1000, 64), (5000, 256)])
def test_each_point_owned_exactly_once(n, p):
    t = extract_patches(cloud(n, 9), p)
    owned = assign_owners(t, n)
    assert owned.shape == t.patches.shape
    assert np.array_equal(np.sort(t.patches[owned]), np.arange(n))


def test_owner_is_the_patch_where_the_point_ranks_nearest_the_seed():
    t = extract_patches(cloud(3000, 10), 128)
    owned = assign_owners(t, 3000)
    rank_of = {}
    for s, row in enumerate(t.patches):
        for k, i in enumerate(row):
            rank_of[i] = min(rank_of.get(i, k), k)
    for s, row in enumerate(t.patches[:20]):
        for k in np.flatnonzero(owned[s]):
            assert k == rank_of[row[k]]


def test_fps_order_of_a_patch_with_duplicates_is_a_permutation():
    # fpsample repeats an index once only duplicates are left; the order must still use every row
    distinct = cloud(30, 5).astype(np.float32)
    patch = np.resize(distinct, (64, 3))  # rows 30.. repeat rows 0..
    order = order_patch_fps(patch)
    assert np.array_equal(np.sort(order), np.arange(64))
    assert len(np.unique(patch[order[:30]], axis=0)) == 30  # the 30 distinct points come first
    assert fps_violation_prefix(patch[order], 30) < 1e-6


def fps_violation_prefix(points: np.ndarray, k: int) -> float:
    """How far the first k points fall short of farthest-point order (0 = exact)."""
    worst = 0.0
    d = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, k):
        worst = max(worst, float(d[i:].max() - d[i]))
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return worst


# ----------------------------------------------------------------------------- cell tiling

from puup.tiling import bisect_cells, extract_cells  # noqa: E402


@pytest.mark.parametrize("n,cell", [(5000, 800), (5001, 800), (20_000, 777), (1600, 800)])
def test_bisection_gives_cells_of_equal_size(n, cell):
    labels = bisect_cells(cloud(n, 3), cell)
    sizes = np.bincount(labels)
    s = math.ceil(n / cell)
    assert len(sizes) == s and sizes.sum() == n
    assert sizes.max() - sizes.min() <= 1 and sizes.max() <= cell


def test_bisection_cells_are_compact():
    # on the unit sphere, a cell of 1/25 of the area spans far less than the sphere
    p = cloud(20_000, 4)
    labels = bisect_cells(p, 800)
    spans = [np.ptp(p[labels == c], axis=0).max() for c in range(labels.max() + 1)]
    # the sphere is 2 across and a cap of 4 % of it ~0.8: cells are caps, not rings or bands
    assert np.median(spans) < 0.85 and max(spans) < 1.2


def test_cells_own_every_point_once_and_keep_over_three_quarters():
    p = cloud(30_000, 5)
    t = extract_cells(p, 1024, 800)
    assert t.patches.shape == (38, 1024) and t.owned.shape == t.patches.shape
    assert (np.bincount(t.patches[t.owned], minlength=len(p)) == 1).all()
    assert len(p) / t.patches.size == pytest.approx(30_000 / (38 * 1024))  # 0.771 kept per evaluation
    assert all(len(set(row)) == 1024 for row in t.patches)  # no point twice in a patch


def test_a_cell_patch_is_its_cell_from_the_seed_out_then_its_nearest_halo():
    p = cloud(10_000, 6)
    t = extract_cells(p, 1024, 800)
    labels = bisect_cells(p, 800)
    for c in (0, 5, 12):
        rows, own = t.patches[c], t.owned[c]
        assert rows[0] == t.seeds[c] and own[0]
        members = np.flatnonzero(labels == labels[t.seeds[c]])
        assert set(rows[own]) == set(members) and own[: len(members)].all() and not own[len(members):].any()
        d_seed = np.linalg.norm(p[rows[own]] - p[t.seeds[c]], axis=1)
        assert (np.diff(d_seed) >= 0).all()
        # the halo is (up to the reach of each point's 24 nearest) the points nearest the cell
        d_cell = np.sqrt(((p[:, None] - p[members][None]) ** 2).sum(-1)).min(axis=1)
        d_cell[members] = np.inf
        halo = rows[~own]
        nearest = np.argsort(d_cell)[: len(halo)]
        assert len(np.intersect1d(nearest, halo)) >= 0.95 * len(halo)
        assert d_cell[halo].max() < 2 * d_cell[nearest].max()


def test_cells_refuse_sizes_that_cannot_tile():
    with pytest.raises(ValueError, match="need 0 < cell_points < patch_points < N"):
        extract_cells(cloud(1000), 1024, 800)
    with pytest.raises(ValueError, match="need 0 < cell_points < patch_points < N"):
        extract_cells(cloud(5000), 1024, 1024)


def test_cells_come_out_the_same_whatever_the_block_of_neighbour_lists(monkeypatch):
    from puup import defaults

    p = cloud(12_000, 7)
    whole = extract_cells(p, 1024, 800)
    monkeypatch.setattr(defaults, "CELL_BLOCK_POINTS", 2000)  # two cells per block
    blocks = extract_cells(p, 1024, 800)
    np.testing.assert_array_equal(whole.patches, blocks.patches)
    np.testing.assert_array_equal(whole.owned, blocks.owned)


def test_a_prefix_fps_order_is_the_full_order_cut_short():
    p = cloud(1024, 8).astype(np.float32)
    full, half = order_patch_fps(p), order_patch_fps(p, 512)
    np.testing.assert_array_equal(half[:512], full[:512])
    assert sorted(half) == list(range(1024))
    np.testing.assert_array_equal(half[512:], np.sort(full[512:]))  # the rest in index order
