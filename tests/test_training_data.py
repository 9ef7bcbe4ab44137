"""Tests for training/data.py: geodesic patches, Poisson-disk sampling, the cache and the batch sampler."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from puup.errors import InputError
from puup.geometry import sample_farthest_points
from training import data
from training.config import DenoisedConfig, PatchConfig, SamplerConfig
from training.data import (
    PairSampler,
    PatchSampler,
    build_mesh_patches,
    build_patches,
    find_geodesic_ball,
    fps_subset_keys,
    has_consistent_winding,
    input_subset_keys,
    normalise_mesh,
    normalise_patch_pair,
    random_rotations,
    refine_triangles,
    sample_surface_points,
)

# Small patches keep every test here quick; the algorithm does not depend on the size.
# Radii fixed here (not the defaults), so the strip below stays narrower than every patch.
SMALL = PatchConfig(gt_points=128, patches_per_mesh=4, radii=(0.15, 0.2, 0.25, 0.3))


def assert_close(actual, expected, *, atol=1e-6, rtol=1e-6):
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, f"shape {actual.shape} != {expected.shape}"
    np.testing.assert_allclose(actual, expected, atol=atol, rtol=rtol)


# --- fixtures: tiny meshes -------------------------------------------------------------------


def grid_mesh(nx: int, ny: int, width: float, height: float):
    """A flat, consistently wound (nx x ny)-cell grid in z = 0, centred at the origin."""
    xs, ys = np.linspace(-width / 2, width / 2, nx + 1), np.linspace(-height / 2, height / 2, ny + 1)
    vertices = np.array([(x, y, 0.0) for y in ys for x in xs])
    faces = []
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            b, c, d = a + 1, a + nx + 2, a + nx + 1
            faces += [(a, b, c), (a, c, d)]
    return vertices, np.array(faces, dtype=np.int64)


def box_mesh(sx: float, sy: float, sz: float):
    """An axis-aligned box centred at the origin, 12 outward-wound triangles."""
    vertices = np.array([(x, y, z) for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2) for z in (-sz / 2, sz / 2)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return vertices, np.array(faces, dtype=np.int64)


def write_off(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    lines = ["OFF", f"{len(vertices)} {len(faces)} 0"]
    lines += [" ".join(f"{v:.9g}" for v in row) for row in vertices]
    lines += ["3 " + " ".join(str(i) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def mesh_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "meshes"
    folder.mkdir()
    write_off(folder / "plane.off", *grid_mesh(4, 4, 2.0, 2.0))
    write_off(folder / "cube.off", *box_mesh(1.0, 1.0, 1.0))
    # A strip much narrower than any patch radius: no ball on it holds enough points.
    write_off(folder / "strip.off", *grid_mesh(8, 1, 2.0, 0.01))
    (folder / "broken.off").write_text("OFF\nthis is not a mesh\n")
    (folder / "notes.txt").write_text("ignored: not a mesh suffix\n")
    return folder


def fps_violation(points: np.ndarray) -> float:
    """Naive FPS check: how far the order of ``points`` falls short of farthest-point order (0 = exact)."""
    points = points.astype(np.float64)
    nearest = np.linalg.norm(points - points[0], axis=1)
    worst = 0.0
    for t in range(1, len(points)):
        worst = max(worst, nearest[t:].max() - nearest[t])
        nearest = np.minimum(nearest, np.linalg.norm(points - points[t], axis=1))
    return worst


# --- geometry -----------------------------------------------------------------------------------


def test_normalise_mesh_hand_case():
    vertices = np.array([[0.0, 0, 0], [2, 0, 0], [2, 4, 0], [0, 4, 0], [1, 1, 0]])
    result = normalise_mesh(vertices)
    assert_close(result.centre, [1.0, 2.0, 0.0])
    assert result.scale == pytest.approx(math.sqrt(5))
    assert_close(np.linalg.norm(result.vertices, axis=1).max(), 1.0)


def test_normalise_mesh_rejects_coincident_vertices():
    with pytest.raises(ValueError, match="all 3 vertices coincide"):
        normalise_mesh(np.ones((3, 3)))


def test_normalise_mesh_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"shape \(N, 3\), got \(4, 2\)"):
        normalise_mesh(np.zeros((4, 2)))


def test_sample_surface_points_is_uniform_by_area():
    # Triangle 0 (area 0.5) at z = 0 and triangle 1 (area 1.5) at z = 1.
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 1, 1]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    sample = sample_surface_points(vertices, faces, 40_000, rng=np.random.default_rng(0))
    assert sample.points.shape == (40_000, 3) and sample.face_index.dtype == np.int64
    assert np.mean(sample.face_index == 0) == pytest.approx(0.25, abs=0.01)
    assert_close(sample.points[:, 2], sample.face_index.astype(float))  # each point lies in its triangle's plane
    x, y = sample.points[:, 0], sample.points[:, 1]
    width = np.where(sample.face_index == 0, 1.0, 3.0)
    assert np.all(x / width + y <= 1 + 1e-12) and np.all(x >= 0) and np.all(y >= 0)


@pytest.mark.parametrize(
    ("n", "faces", "match"),
    [
        (0, np.array([[0, 1, 2]]), "n must be a positive integer, got 0"),
        (5, np.array([[0, 1, 3]]), r"faces index vertices 0\.\.2, got 0\.\.3"),
        (5, np.zeros((0, 3), dtype=np.int64), "faces is empty"),
        (5, np.array([[0, 0, 0]]), "zero surface area"),
    ],
)
def test_sample_surface_points_rejects(n, faces, match):
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(ValueError, match=match):
        sample_surface_points(vertices, faces, n, rng=np.random.default_rng(0))


def test_sample_surface_points_rejects_float_faces():
    with pytest.raises(TypeError, match="faces must hold integer vertex indices, got dtype float64"):
        sample_surface_points(np.eye(3), np.array([[0.0, 1, 2]]), 5, rng=np.random.default_rng(0))


def test_refine_triangles_keeps_area_and_bounds_edges():
    corners = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0.0, 0, 1], [2, 0, 1], [0, 0.001, 1]]])
    refined, parent = refine_triangles(corners, 0.1)
    edges = np.linalg.norm(refined - refined[:, [1, 2, 0]], axis=2)
    assert edges.max() <= 0.1
    area = data._triangle_areas
    assert_close(np.bincount(parent, weights=area(refined)), area(corners), rtol=1e-12)
    # Children stay in their parent's plane.
    assert_close(refined[:, :, 2], np.repeat(parent.astype(float)[:, None], 3, axis=1))
    # Longest-edge bisection keeps slivers cheap: a 1-to-4 split would cut the 2 x 0.001 sliver into 4^5 = 1024.
    assert np.sum(parent == 1) < 256


def test_refine_triangles_rejects_bad_edge():
    with pytest.raises(ValueError, match="max_edge must be > 0, got 0"):
        refine_triangles(np.zeros((1, 3, 3)), 0)


def test_has_consistent_winding():
    assert has_consistent_winding(np.array([[0, 1, 2], [0, 2, 3]]))
    assert not has_consistent_winding(np.array([[0, 1, 2], [0, 3, 2]]))


def test_find_geodesic_ball_hand_case():
    # Points on a line; with one neighbour each the graph is the chain 0-1-2-3-4.
    points = np.array([[0.0, 0, 0], [1, 0, 0], [2.1, 0, 0], [3.3, 0, 0], [4.6, 0, 0]])
    ball = find_geodesic_ball(points, 2.5, neighbours=1)
    assert ball.index.tolist() == [0, 1, 2]
    assert_close(ball.distance, [0.0, 1.0, 2.1])


def test_find_geodesic_ball_on_a_plane_is_close_to_euclidean():
    rng = np.random.default_rng(1)
    points = np.concatenate([[[0.0, 0.0, 0.0]], np.c_[rng.uniform(-1, 1, (20_000, 2)), np.zeros(20_000)]])
    ball = find_geodesic_ball(points, 0.5)
    euclid = np.linalg.norm(points[ball.index], axis=1)
    assert np.all(ball.distance >= euclid - 1e-12)  # a graph path is never shorter than the straight line
    assert np.all(ball.distance <= 1.12 * euclid + 0.02)  # and zig-zags by a few percent only
    inner = np.flatnonzero(np.linalg.norm(points, axis=1) <= 0.85 * 0.5)
    assert np.isin(inner, ball.index).all()


def test_find_geodesic_ball_does_not_cross_a_thin_wall():
    # A 1 x 1 slab 0.004 thick: from the top centre, the bottom is >= 0.5 away along the surface.
    vertices, faces = box_mesh(1.0, 1.0, 0.004)
    sample = sample_surface_points(vertices, faces, 20_000, rng=np.random.default_rng(2))
    seed = np.array([[0.0, 0.0, 0.002]])
    points = np.concatenate([seed, sample.points])
    normals = data._face_normals(vertices[faces])[np.concatenate([[10], sample.face_index])]  # face 10: top
    assert normals[0] @ [0, 0, 1] == pytest.approx(1.0)
    with_normals = find_geodesic_ball(points, 0.3, normals=normals)
    without = find_geodesic_ball(points, 0.3)
    assert np.all(points[with_normals.index, 2] > 0)
    assert np.any(points[without.index, 2] < 0)  # the kNN graph alone does shortcut, so the normal test matters


def test_find_geodesic_ball_rejects():
    with pytest.raises(ValueError, match=r"source must index points \(0..1\), got 5"):
        find_geodesic_ball(np.zeros((2, 3)), 1.0, source=5)
    with pytest.raises(ValueError, match="normals must have the shape of points"):
        find_geodesic_ball(np.zeros((2, 3)), 1.0, normals=np.zeros((3, 3)))


def test_sample_farthest_points_order_and_rejects():
    points = np.random.default_rng(3).random((300, 3))
    # training's call: exact FPS order of uncentred float32 coordinates (puup.geometry's)
    idx = sample_farthest_points(points, 300, start=0, exact=True, centre=False)
    assert idx.dtype == np.int64 and idx[0] == 0 and sorted(idx.tolist()) == list(range(300))
    assert fps_violation(points[idx]) < 1e-6
    with pytest.raises(ValueError, match=r"k must be in \[1, 300\], got 301"):
        sample_farthest_points(points, 301, exact=True, centre=False)


# --- patches ---------------------------------------------------------------------------------------


def test_build_mesh_patches_on_a_plane():
    vertices, faces = grid_mesh(4, 4, 2.0, 2.0)
    settings = PatchConfig(gt_points=256, patches_per_mesh=6)
    patches, radius = build_mesh_patches(vertices, faces, settings, rng=np.random.default_rng(0))
    assert patches.shape == (6, 256, 3) and patches.dtype == np.float32
    assert radius.shape == (6,) and np.isin(radius, np.float32(settings.radii)).all()
    assert_close(patches.mean(axis=1), np.zeros((6, 3)), atol=1e-6)
    assert_close(np.linalg.norm(patches, axis=2).max(axis=1), np.ones(6), atol=1e-6)
    assert np.all(patches[:, :, 2] == 0)  # still on the plane
    # Poisson-disk-like: nearest-neighbour spacing is even (a uniform random subset gives min/mean ~ 0.05, cv ~ 0.5).
    for patch in patches:
        nn = cKDTree(patch).query(patch, k=2)[0][:, 1]
        assert nn.min() / nn.mean() > 0.6 and nn.std() / nn.mean() < 0.25
    again, _ = build_mesh_patches(vertices, faces, settings, rng=np.random.default_rng(0))
    assert np.array_equal(patches, again)


def test_build_mesh_patches_is_geodesic_on_a_thin_slab():
    # On a slab 0.004 thick, a patch seeded farther than its radius from the rim lies on one face only
    # (z constant); without the normal test the kNN graph would pull in the opposite face every time.
    vertices, faces = box_mesh(1.0, 1.0, 0.004)
    single_face = {}
    for turn in (PatchConfig.max_normal_turn_deg, 180.0):
        settings = PatchConfig(gt_points=128, patches_per_mesh=12, radii=(0.15,), max_normal_turn_deg=turn)
        patches, _ = build_mesh_patches(vertices, faces, settings, rng=np.random.default_rng(4))
        assert len(patches) == 12
        single_face[turn] = sum(np.ptp(p[:, 2]) < 1e-6 for p in patches)
    assert single_face[PatchConfig.max_normal_turn_deg] >= 4  # about 60% of seeds are >= 0.15 from the rim
    assert single_face[180.0] == 0


def test_build_mesh_patches_per_area_and_drops_small_parts():
    vertices, faces = grid_mesh(4, 4, 2.0, 2.0)  # area 2 after normalisation (side sqrt 2)
    settings = PatchConfig(gt_points=64, patches_per_mesh=1, patches_per_area=2.0)
    patches, _ = build_mesh_patches(vertices, faces, settings, rng=np.random.default_rng(0))
    assert len(patches) == 4
    strip, strip_faces = grid_mesh(8, 1, 2.0, 0.01)
    patches, radius = build_mesh_patches(strip, strip_faces, SMALL, rng=np.random.default_rng(0))
    assert patches.shape == (0, 128, 3) and radius.shape == (0,)


def test_build_patches_skips_caches_and_reloads(mesh_dir: Path, tmp_path: Path, monkeypatch):
    cache = tmp_path / "cache"
    first = build_patches(mesh_dir, SMALL, cache_dir=cache)
    assert not first.from_cache and first.cache_path.is_file()
    assert first.cache_path.name.startswith("patches-") and first.cache_path.suffix == ".npz"
    assert first.mesh_names == ("cube.off", "plane.off")
    assert first.patches.shape == (8, 128, 3) and first.patches.dtype == np.float32
    assert first.mesh_index.tolist() == [0] * 4 + [1] * 4
    skipped = {s.path.name: s.reason for s in first.skipped}
    assert set(skipped) == {"broken.off", "strip.off"}
    assert "too small" in skipped["strip.off"]

    def fail(*args, **kwargs):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(data, "build_mesh_patches", fail)
    second = build_patches(mesh_dir, SMALL, cache_dir=cache)
    assert second.from_cache and second.cache_path == first.cache_path
    for a, b in zip(first[:3], second[:3]):
        assert np.array_equal(a, b)
    assert second.mesh_names == first.mesh_names and second.skipped == first.skipped
    monkeypatch.undo()

    changed = build_patches(mesh_dir, PatchConfig(gt_points=128, patches_per_mesh=3), cache_dir=cache)
    assert not changed.from_cache and changed.cache_path != first.cache_path
    write_off(mesh_dir / "plane.off", *grid_mesh(5, 5, 2.0, 2.0))
    assert data.patch_cache_key(data._list_mesh_files(mesh_dir), SMALL)[:20] not in first.cache_path.name


def test_build_patches_leaves_no_partial_cache(mesh_dir: Path, tmp_path: Path, monkeypatch):
    def broken_savez(path, **arrays):
        Path(path).write_bytes(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        build_patches(mesh_dir, SMALL, cache_dir=tmp_path / "cache")
    assert list((tmp_path / "cache").iterdir()) == []


def test_build_patches_logs_skipped(mesh_dir: Path, caplog):
    with caplog.at_level("WARNING", logger="training.data"):
        build_patches(mesh_dir, SMALL)
    assert "skipping" in caplog.text and "broken.off" in caplog.text


def test_build_patches_does_not_depend_on_other_files(mesh_dir: Path, tmp_path: Path):
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "plane.off").write_bytes((mesh_dir / "plane.off").read_bytes())
    together = build_patches(mesh_dir, SMALL)
    single = build_patches(alone, SMALL)
    assert np.array_equal(together.patches[together.mesh_index == 1], single.patches)


def test_build_patches_reports_progress(mesh_dir: Path):
    calls = []
    build_patches(mesh_dir, SMALL, progress=lambda done, total, name: calls.append((done, total, name)))
    assert calls == [(1, 4, "broken.off"), (2, 4, "cube.off"), (3, 4, "plane.off"), (4, 4, "strip.off")]


def test_build_patches_rejects_folders(tmp_path: Path):
    with pytest.raises(InputError, match="does not exist"):
        build_patches(tmp_path / "missing", SMALL)
    with pytest.raises(InputError, match="has no .off/.obj/.ply/.stl files"):
        build_patches(tmp_path, SMALL)
    (tmp_path / "bad.obj").write_text("not a mesh")
    with pytest.raises(InputError, match="no mesh in .* gave a patch; 1 skipped"):
        build_patches(tmp_path, SMALL)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gt_points": 1}, "gt_points must be an integer >= 2, got 1"),
        ({"patches_per_mesh": 0}, "patches_per_mesh must be an integer >= 1, got 0"),
        ({"patches_per_area": 0.0}, "patches_per_area must be > 0 or None, got 0.0"),
        ({"radii": ()}, r"radii must be a non-empty tuple of values in \(0, 2\], got \(\)"),
        ({"radii": (0.2, -1)}, "radii must be"),
        ({"candidate_factor": 0.5}, "candidate_factor must be >= 1, got 0.5"),
        ({"graph_neighbours": 1}, "graph_neighbours must be an integer >= 2, got 1"),
        ({"max_normal_turn_deg": 0}, r"max_normal_turn_deg must be in \(0, 180\], got 0"),
        ({"refine_edge_fraction": 2}, r"refine_edge_fraction must be in \(0, 1\], got 2"),
        ({"radius_growth": 1.0}, "radius_growth must be > 1, got 1.0"),
        ({"max_radius_growths": -1}, "max_radius_growths must be an integer >= 0, got -1"),
    ],
)
def test_patch_settings_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PatchConfig(**kwargs)


def test_patch_settings_json_is_canonical():
    assert PatchConfig(radii=[0.2, 0.3]).to_json() == PatchConfig(radii=(0.2, 0.3)).to_json()
    assert PatchConfig().to_json() != PatchConfig(seed=1).to_json()


# --- batches ---------------------------------------------------------------------------------------


def test_normalise_patch_pair_hand_case():
    inputs = np.array([[[0.0, 0, 0], [2, 0, 0]]])
    gts = np.array([[[3.0, 0, 0], [1, 1, 0], [1, 0, 0]]])
    pair = normalise_patch_pair(inputs, gts)
    assert_close(pair.centroid, [[[1.0, 0, 0]]])
    assert_close(pair.radius, [[[1.0]]])
    assert_close(pair.inputs, [[[-1.0, 0, 0], [1, 0, 0]]])
    assert_close(pair.gts, [[[2.0, 0, 0], [0, 1, 0], [0, 0, 0]]])


@pytest.mark.parametrize(
    ("inputs", "gts", "match"),
    [
        (np.zeros((2, 4, 3)), np.zeros((3, 4, 3)), "same batch size, got 2 and 3"),
        (np.zeros((4, 3)), np.zeros((1, 4, 3)), r"inputs must have shape \(B, N, 3\), got \(4, 3\)"),
        (np.zeros((1, 4, 3)), np.zeros((1, 4, 3)), "degenerate"),
    ],
)
def test_normalise_patch_pair_rejects(inputs, gts, match):
    with pytest.raises(ValueError, match=match):
        normalise_patch_pair(inputs, gts)


def test_random_rotations_are_proper_and_spread():
    rot = random_rotations(np.random.default_rng(0), 4000)
    assert_close(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    assert_close(np.linalg.det(rot), np.ones(4000), atol=1e-12)
    assert_close((rot @ [0.0, 0, 1]).mean(axis=0), np.zeros(3), atol=0.05)  # uniform: no preferred direction


@pytest.mark.parametrize(
    ("sigma_range", "floor", "ratio"), [(SamplerConfig.bump_sigma_range, SamplerConfig.bump_floor, 0.9), ((0.5, 0.5), 1e-6, 0.7)]
)
def test_input_subset_keys_bump_concentrates_the_subset(sigma_range, floor, ratio):
    points = np.random.default_rng(0).uniform(-1, 1, (1024, 3))
    spread = {}
    for bump in (False, True):
        rng = np.random.default_rng(1)
        keys = [input_subset_keys(points, rng, bump=bump, sigma_range=sigma_range, floor=floor) for _ in range(20)]
        subsets = [points[np.argsort(-k)[:128]] for k in keys]
        spread[bump] = np.mean([np.linalg.norm(s - s.mean(axis=0), axis=1).mean() for s in subsets])
    assert spread[True] < ratio * spread[False]


def make_patches(count: int, n: int, seed: int = 0) -> np.ndarray:
    """Random caps of a sphere, normalised like stored gt patches: (count, n, 3) float32."""
    rng = np.random.default_rng(seed)
    patches = []
    for _ in range(count):
        p = rng.standard_normal((4 * n, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        cap = p[np.argsort(np.linalg.norm(p - p[0], axis=1))[:n]]
        patches.append(data.normalise_points(cap))
    return np.stack(patches).astype(np.float32)


@pytest.fixture(scope="module")
def patches() -> np.ndarray:
    return make_patches(40, 256)


def nearest_distance(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
    return cKDTree(points).query(queries, k=1)[0]


def test_sample_batch_contract(patches):
    sampler = PatchSampler(patches)
    batch = sampler.sample_batch(np.random.default_rng(0), 6)
    assert batch.inputs.shape == (6, 64, 3) and batch.gts.shape == (6, 256, 3)
    assert batch.inputs.dtype == np.float32 and batch.gts.dtype == np.float32
    assert_close(batch.inputs.mean(axis=1), np.zeros((6, 3)), atol=1e-6)
    assert_close(np.linalg.norm(batch.inputs, axis=2).max(axis=1), np.ones(6), atol=1e-6)
    for inputs, gts in zip(batch.inputs, batch.gts):
        assert nearest_distance(inputs, gts).max() < 1e-5  # each input point is a gt point, moved alike
        assert len(np.unique(inputs, axis=0)) == 64  # drawn without replacement
        assert fps_violation(inputs) < 1e-5  # the first k points are an FPS set of size k


def test_sample_batch_is_reproducible(patches):
    sampler = PatchSampler(patches, SamplerConfig(nonuniform_fraction=0.5, jitter_sigma=0.01))
    a = sampler.sample_batch(np.random.default_rng(7), 5)
    b = sampler.sample_batch(np.random.default_rng(7), 5)
    c = sampler.sample_batch(np.random.default_rng(8), 5)
    assert np.array_equal(a.inputs, b.inputs) and np.array_equal(a.gts, b.gts)
    assert not np.array_equal(a.gts, c.gts)


def test_fps_subset_keys_rank_the_farthest_point_subset_first(patches):
    points = patches[0].astype(np.float64)
    keys = fps_subset_keys(points, 64, np.random.default_rng(3))
    start = int(np.random.default_rng(3).integers(len(points)))
    expected = sample_farthest_points(points, 64, start=start, exact=True, centre=False)
    assert keys.shape == (256,) and np.isneginf(keys).sum() == 256 - 64
    assert np.array_equal(np.argsort(-keys, kind="stable")[:64], expected)
    with pytest.raises(ValueError, match=r"n must be in \[1, 256\], got 0"):
        fps_subset_keys(points, 0, np.random.default_rng(0))


def test_fps_inputs_are_evenly_spaced(patches):
    # Farthest-point subsets keep every pair at least the final FPS spacing apart; random ones clump.
    def min_spacing(settings):
        batch = PatchSampler(patches, settings).sample_batch(np.random.default_rng(0), 8)
        return np.array([cKDTree(x).query(x, k=2)[0][:, 1].min() for x in batch.inputs])

    even, random = min_spacing(SamplerConfig(fps_fraction=1.0)), min_spacing(SamplerConfig())
    assert even.min() > 2 * random.max()
    batch = PatchSampler(patches, SamplerConfig(fps_fraction=1.0)).sample_batch(np.random.default_rng(0), 4)
    for inputs, gts in zip(batch.inputs, batch.gts):
        assert nearest_distance(inputs, gts).max() < 1e-5 and fps_violation(inputs) < 1e-5


def test_sample_batch_augments_by_a_similarity(patches):
    # One patch, drawn twice: gts differ by a rotation + scale only, so pairwise distance ratios agree.
    sampler = PatchSampler(patches[:1])
    a = sampler.sample_batch(np.random.default_rng(1), 1).gts[0].astype(np.float64)
    b = sampler.sample_batch(np.random.default_rng(2), 1).gts[0].astype(np.float64)
    da, db = np.linalg.norm(a - a[0], axis=1), np.linalg.norm(b - b[0], axis=1)
    assert_close(db / db.max(), da / da.max(), atol=1e-5)
    assert not np.allclose(a, b, atol=1e-3)


def test_sample_batch_jitter_moves_inputs_only(patches):
    sigma = 0.01
    sampler = PatchSampler(patches, SamplerConfig(jitter_sigma=sigma))
    batch = sampler.sample_batch(np.random.default_rng(0), 4)
    for inputs, gts in zip(batch.inputs, batch.gts):
        off = nearest_distance(inputs, gts)
        assert off.mean() > 0.2 * sigma
        # Clipped at 3 sigma per axis, in gt units; the input radius (~1) rescales it a little.
        assert off.max() < 3 * sigma * math.sqrt(3) * 1.5


def signature(points: np.ndarray) -> float:
    """A similarity-invariant number that tells patches apart: median over max distance from the centroid."""
    r = np.linalg.norm(points - points.mean(axis=0), axis=1)
    return round(float(np.median(r) / r.max()), 4)


def test_sample_batch_draws_distinct_patches(patches):
    sampler = PatchSampler(patches[:3])
    batch = sampler.sample_batch(np.random.default_rng(0), 3)
    assert {signature(g.astype(np.float64)) for g in batch.gts} == {signature(p) for p in patches[:3]}
    assert sampler.sample_batch(np.random.default_rng(0), 5).gts.shape == (5, 256, 3)  # with replacement beyond P


def test_validation_batches_are_deterministic_and_unaugmented(patches):
    sampler = PatchSampler(patches[:7])
    by3 = list(sampler.validation_batches(3))
    by5 = list(sampler.validation_batches(5))
    assert [len(b.inputs) for b in by3] == [3, 3, 1]
    for field in (0, 1):
        assert np.array_equal(np.concatenate([b[field] for b in by3]), np.concatenate([b[field] for b in by5]))
    inputs, gts = (np.concatenate([b[f] for b in by3]).astype(np.float64) for f in (0, 1))
    for x, g, stored in zip(inputs, gts, patches[:7].astype(np.float64)):
        assert nearest_distance(x, g).max() < 1e-6
        assert fps_violation(x) < 1e-5
        # Not rotated: the gt is the stored patch, point for point, shifted and scaled only.
        g, stored = g - g.mean(axis=0), stored - stored.mean(axis=0)
        scale = np.linalg.norm(stored, axis=1).max() / np.linalg.norm(g, axis=1).max()
        assert_close(g * scale, stored, atol=1e-5)
    other = list(sampler.validation_batches(3, seed=1))
    assert not np.array_equal(other[0].inputs, by3[0].inputs)


@pytest.mark.parametrize(
    ("shape", "settings", "match"),
    [
        ((0, 256, 3), SamplerConfig(), "patches is empty"),
        ((4, 256), SamplerConfig(), r"patches must have shape \(P, N, 3\), got \(4, 256\)"),
        ((4, 250, 3), SamplerConfig(), "gt points per patch .250. must be divisible by rate 4"),
    ],
)
def test_patch_sampler_rejects(shape, settings, match):
    with pytest.raises(ValueError, match=match):
        PatchSampler(np.zeros(shape, np.float32), settings)


def test_patch_sampler_rejects_batch_size(patches):
    sampler = PatchSampler(patches)
    with pytest.raises(ValueError, match="batch_size must be a positive integer, got 0"):
        sampler.sample_batch(np.random.default_rng(0), 0)
    with pytest.raises(ValueError, match="batch_size must be a positive integer, got -1"):
        next(sampler.validation_batches(-1))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rate": 0}, "rate must be an integer >= 1, got 0"),
        ({"scale_range": (1.2, 0.8)}, "scale_range must satisfy 0 < low <= high"),
        ({"jitter_sigma": -0.1}, "shift_max and jitter_sigma must be >= 0"),
        ({"nonuniform_fraction": 1.5}, r"nonuniform_fraction must be in \[0, 1\], got 1.5"),
        ({"fps_fraction": -0.1}, r"fps_fraction must be in \[0, 1 - nonuniform_fraction\], got -0.1"),
        ({"fps_fraction": 0.6, "nonuniform_fraction": 0.5}, "fps_fraction must be in .* with nonuniform_fraction 0.5"),
        ({"bump_sigma_range": (0.0, 0.5)}, "bump_sigma_range must satisfy"),
        ({"bump_floor": 0.0}, r"bump_floor must be in \(0, 1\], got 0.0"),
    ],
)
def test_sampler_settings_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SamplerConfig(**kwargs)


def test_noise_augmentation_moves_a_fraction_of_inputs_by_a_bounded_sigma(patches):
    clean = PatchSampler(patches).sample_batch(np.random.default_rng(0), 8)
    # noise_fraction 0: the extra draws come last, so subsets and poses are those of the clean batch
    none = PatchSampler(patches, SamplerConfig(noise_max=0.05, noise_fraction=0.0)).sample_batch(np.random.default_rng(0), 8)
    assert np.array_equal(none.inputs, clean.inputs) and np.array_equal(none.gts, clean.gts)
    noisy = PatchSampler(patches, SamplerConfig(noise_max=0.05, noise_fraction=1.0)).sample_batch(np.random.default_rng(0), 8)
    offsets = [nearest_distance(i, g).mean() for i, g in zip(noisy.inputs, noisy.gts)]
    assert max(offsets) > 0.01  # sigma drawn in [0, 0.05]: most patches move visibly
    assert max(offsets) < 0.05 * math.sqrt(3) * 1.5  # and none by more than the largest sigma allows


def test_noise_settings_are_checked():
    with pytest.raises(ValueError, match="noise_max must be >= 0 and noise_fraction in"):
        SamplerConfig(noise_max=-0.1)
    with pytest.raises(ValueError, match="noise_fraction in \\[0, 1\\], got 0.0, 1.5"):
        SamplerConfig(noise_fraction=1.5)


# --- denoised pairs (the noise-trained model's inputs) --------------------------------------------

PAIRS = DenoisedConfig(noise=(0.008, 0.012), cloud_points=512, draws=2, patches_per_cloud=3)


def test_denoised_pairs_on_a_plane_are_denoised_inputs_and_clean_gts():
    vertices, faces = grid_mesh(4, 4, 2.0, 2.0)
    inputs, gts, levels, kept = data.mesh_denoised_pairs(vertices, faces, PAIRS, n_in=64, rate=4,
                                                         rng=np.random.default_rng(0))
    assert inputs.shape == (6, 64, 3) and gts.shape == (6, 256, 3) and inputs.dtype == gts.dtype == np.float32
    assert kept.tolist() == [True, True] and np.all((levels >= 0.008) & (levels <= 0.012))
    # Normalised, the square's half-diagonal is 1 and its bounding-box diagonal 2: noise sigma = 2 x level.
    assert np.abs(gts[..., 2]).max() < 1e-6  # the gt is a clean sample of the plane
    sigma = 2 * levels.min()
    assert 0.02 * sigma < np.sqrt(np.mean(inputs[..., 2] ** 2)) < 0.35 * sigma  # denoised, not clean
    for patch, gt in zip(inputs, gts):
        assert fps_violation(patch) < 1e-6  # FPS order from row 0, the patch's seed
        reach_in = np.linalg.norm(patch - patch[0], axis=1).max()
        reach_gt = np.linalg.norm(gt - patch[0], axis=1).max()
        assert 0.8 < reach_gt / reach_in < 1.25  # rate x as many gt points nearest the same seed: the same region


def test_denoise_as_puup_is_the_pipelines_noisy_path():
    from puup import defaults
    from puup.refine import denoise_points, estimate_noise, noisy_denoise_neighbours

    vertices, faces = grid_mesh(4, 4, 2.0, 2.0)
    from puup.sampling import normalise_mesh_vertices, sample_poisson_disk

    clean = sample_poisson_disk(normalise_mesh_vertices(vertices), faces, 512, rng=np.random.default_rng(1))
    noisy = clean + np.random.default_rng(2).normal(0, 0.02, clean.shape)
    noise = estimate_noise(noisy)
    expected = denoise_points(noisy, k=noisy_denoise_neighbours(noise), sigma=noise.sigma,
                              move_sigmas=defaults.NOISY_DENOISE_MOVE_SIGMAS)
    assert np.array_equal(data.denoise_as_puup(noisy), expected)
    assert data.denoise_as_puup(clean) is None  # puup would hand it to the clean model as it is


def test_denoised_pairs_leave_out_clouds_puup_calls_clean(mesh_dir: Path):
    quiet = DenoisedConfig(noise=(1e-6, 2e-6), cloud_points=512, draws=2, patches_per_cloud=3)
    vertices, faces = grid_mesh(4, 4, 2.0, 2.0)
    inputs, gts, levels, kept = data.mesh_denoised_pairs(vertices, faces, quiet, n_in=64, rate=4,
                                                         rng=np.random.default_rng(0))
    assert inputs.shape == (0, 64, 3) and gts.shape == (0, 256, 3) and kept.tolist() == [False, False]
    with pytest.raises(InputError, match="no cloud was noisy enough"):
        data.build_denoised_pairs(mesh_dir, quiet, n_in=64, rate=4)


def test_build_denoised_pairs_caches_reloads_and_skips(mesh_dir: Path, tmp_path: Path):
    built = data.build_denoised_pairs(mesh_dir, PAIRS, n_in=64, rate=4, cache_dir=tmp_path / "cache")
    assert not built.from_cache and built.cache_path.name.startswith("pairs-")
    assert "broken.off" in [s.path.name for s in built.skipped]
    assert set(built.mesh_names) <= {"cube.off", "plane.off", "strip.off"} and "plane.off" in built.mesh_names
    assert len(built.inputs) == len(built.gts) == len(built.mesh_index) == 3 * int(built.kept.sum())
    again = data.build_denoised_pairs(mesh_dir, PAIRS, n_in=64, rate=4, cache_dir=tmp_path / "cache")
    assert again.from_cache and again.cache_path == built.cache_path
    for a, b in zip(built[:6], again[:6]):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    other = data.build_denoised_pairs(mesh_dir, dataclasses.replace(PAIRS, seed=1), n_in=64, rate=4,
                                      cache_dir=tmp_path / "cache")
    assert other.cache_path != built.cache_path and not np.array_equal(other.inputs[:1], built.inputs[:1])
    with pytest.raises(InputError, match="cloud_points .512. must be at least the network's 1024"):
        data.build_denoised_pairs(mesh_dir, PAIRS, n_in=1024, rate=4)
    with pytest.raises(ValueError, match=r"settings.noise is \(\): there is nothing to build"):
        data.build_denoised_pairs(mesh_dir, DenoisedConfig(), n_in=64, rate=4)


def test_pair_sampler_rotates_and_normalises_pairs_by_their_input():
    rng = np.random.default_rng(0)
    inputs = rng.normal(size=(5, 16, 3))
    gts = np.concatenate([inputs] * 4, axis=1) + rng.normal(0, 0.01, (5, 64, 3))
    sampler = PairSampler(inputs, gts, SamplerConfig())
    batch = sampler.sample_batch(np.random.default_rng(3), 4)
    assert batch.inputs.shape == (4, 16, 3) and batch.gts.shape == (4, 64, 3) and len(sampler) == 5
    assert np.abs(batch.inputs.mean(axis=1)).max() < 1e-5
    assert np.allclose(np.linalg.norm(batch.inputs, axis=2).max(axis=1), 1, atol=1e-5)
    again = sampler.sample_batch(np.random.default_rng(3), 4)
    assert np.array_equal(batch.inputs, again.inputs) and np.array_equal(batch.gts, again.gts)
    # One similarity per pair: each gt point keeps its distance to its input point, in the input's scale.
    for x, g in zip(batch.inputs, batch.gts):
        match = [i for i in range(5) if np.allclose(
            np.linalg.norm(x[:, None] - x[None], axis=2) / np.linalg.norm(x[0] - x[1]),
            np.linalg.norm(inputs[i][:, None] - inputs[i][None], axis=2) / np.linalg.norm(inputs[i][0] - inputs[i][1]), atol=1e-4)]
        assert len(match) == 1
        i = match[0]
        scale = np.linalg.norm(x[0] - x[1]) / np.linalg.norm(inputs[i][0] - inputs[i][1])
        assert np.allclose(np.linalg.norm(g[:16] - x, axis=1), np.linalg.norm(gts[i][:16] - inputs[i], axis=1) * scale, atol=1e-4)
    with pytest.raises(ValueError, match="gt points per pair .60. must be rate 4 x the input's 16"):
        PairSampler(inputs, gts[:, :60], SamplerConfig())
    with pytest.raises(ValueError, match="same number of pairs"):
        PairSampler(inputs, gts[:3], SamplerConfig())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"noise": (0.02, 0.01)}, "noise must be"),
        ({"noise": (0.01,)}, "noise must be"),
        ({"noise": (0.0, 0.01)}, "noise must be"),
        ({"draws": 0}, "draws must be an integer >= 1"),
        ({"patches_per_cloud": 0}, "patches_per_cloud must be an integer >= 1"),
        ({"cloud_points": 8}, "cloud_points must be an integer >= 16"),
    ],
)
def test_denoised_settings_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DenoisedConfig(**kwargs)


def test_denoised_clouds_must_hold_a_patch():
    from training.config import FAST

    with pytest.raises(ValueError, match="cloud_points must be at least the network's 256 input points"):
        FAST.with_overrides({"denoised.noise": [0.005, 0.01], "denoised.cloud_points": 128})
    assert FAST.with_overrides({"denoised.cloud_points": 128}).denoised.cloud_points == 128  # off: not used
