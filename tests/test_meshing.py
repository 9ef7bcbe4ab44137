"""puup.meshing: normals, orientation and its fallback, Poisson, trimming, pieces, writing."""

from __future__ import annotations

import numpy as np
import pytest

from puup import meshing as rc
from puup.errors import InputError, PuupError
from puup.io import read_mesh, write_points
from conftest import assert_close

# Octree depth of the tests: 6 resolves a unit sphere to ~3 % and runs in a fraction of a second.
DEPTH = 6


def sphere_points(n: int = 3000, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def plane_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    """Exactly planar (z = 0): open3d's tangent-plane orientation raises on these."""
    xy = np.random.default_rng(seed).random((n, 2))
    return np.c_[xy, np.zeros(n)]


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed mesh, positive when its faces wind outwards."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)


@pytest.fixture(scope="module")
def sphere_mesh():
    """The sphere reconstructed with estimated normals and no trimming (shared by tests)."""
    return rc.reconstruct_points(sphere_points(), depth=DEPTH, trim_quantile=0)


# ----------------------------------------------------------------------------- the pipeline


def test_sphere_gives_a_closed_outward_mesh_near_the_sphere(sphere_mesh):
    r = sphere_mesh
    assert len(r.vertices) > 500 and len(r.faces) > 1000
    assert r.watertight
    assert (r.normals, r.orientation, r.orientation_note) == ("estimated", "tangent-plane", None)
    assert r.trimmed_vertices == 0 and r.poisson_vertices == len(r.vertices)
    radius = np.linalg.norm(r.vertices, axis=1)
    assert np.abs(radius - 1).max() < 0.05
    assert signed_volume(r.vertices, r.faces) == pytest.approx(4 / 3 * np.pi, rel=0.05)
    assert set(r.seconds) == {"normals", "orient", "poisson", "trim", "clean"}


def test_trim_quantile_removes_that_fraction_of_vertices(sphere_mesh):
    trimmed = rc.reconstruct_points(sphere_points(), depth=DEPTH, trim_quantile=0.1)
    assert trimmed.poisson_vertices == sphere_mesh.poisson_vertices  # same Poisson surface (1 thread)
    assert len(trimmed.vertices) < len(sphere_mesh.vertices)
    assert trimmed.trimmed_vertices == pytest.approx(0.1 * trimmed.poisson_vertices, rel=0.1)
    assert not trimmed.watertight  # trimming a closed surface opens holes


def test_kept_normals_are_used_as_given():
    points = sphere_points()
    outward = rc.reconstruct_points(points, normals=points, depth=DEPTH, trim_quantile=0)
    inward = rc.reconstruct_points(points, normals=-points, depth=DEPTH, trim_quantile=0)
    assert (outward.normals, outward.orientation) == ("file", "file")
    assert "normals" not in outward.seconds and "orient" not in outward.seconds
    assert signed_volume(outward.vertices, outward.faces) > 0
    assert signed_volume(inward.vertices, inward.faces) < 0  # kept, not re-oriented


def test_val_mesh_reconstruction_lies_on_the_true_surface(shared_data):
    from puup.metrics import point_to_surface
    from puup.sampling import normalise_mesh_vertices, sample_poisson_disk

    mesh = read_mesh(shared_data / "meshes" / "val" / "knight.off")
    vertices = normalise_mesh_vertices(mesh.vertices)
    points = sample_poisson_disk(vertices, mesh.faces, 3000, rng=np.random.default_rng(0))
    # orient_k 15: with 100 the graph bridges the knight's thin parts and the head flips
    # inside out (a bubble 0.2 off the surface); see the report of issue 5.
    r = rc.reconstruct_points(points, depth=7, orient_k=15)
    assert len(r.faces) > 1000
    distance = point_to_surface(r.vertices, (vertices, mesh.faces))
    assert np.median(distance) < 0.005 and np.percentile(distance, 99) < 0.05


def test_reconstruct_points_is_bit_reproducible():
    a = rc.reconstruct_points(sphere_points(), depth=DEPTH)
    b = rc.reconstruct_points(sphere_points(), depth=DEPTH)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_on_stage_announces_every_stage():
    stages = []
    rc.reconstruct_points(sphere_points(), depth=DEPTH, on_stage=stages.append)
    assert [s.split(" ")[0] for s in stages] == ["estimating", "orienting", "Poisson", "trimming", "removing"]


def test_trimming_everything_is_a_runtime_error(monkeypatch):
    # Real densities tie at their maximum, so no quantile < 1 empties a sphere: fake it.
    monkeypatch.setattr(rc, "trim_low_density", lambda v, f, d, quantile: (v[:0], f[:0]))
    with pytest.raises(PuupError, match="--trim-quantile 0.5 removed the whole surface; lower it or pass 0"):
        rc.reconstruct_points(sphere_points(), depth=DEPTH, trim_quantile=0.5)


# ----------------------------------------------------------------------------- input checks


@pytest.mark.parametrize(
    ("points", "match"),
    [
        (sphere_points(50), "has 50 finite points; Poisson reconstruction needs at least 100"),
        (np.ones((500, 3)), "all 500 points are at one location"),
        (np.outer(np.linspace(0, 1, 500), [1.0, 2.0, 3.0]) + 1, "all 500 points are collinear"),
    ],
)
def test_clouds_without_a_surface_are_rejected(points, match):
    with pytest.raises(InputError, match=match):
        rc.check_surface_points(points)
    with pytest.raises(InputError, match=match):
        rc.reconstruct_points(points, depth=DEPTH)


def test_planar_points_are_a_surface():
    extents = rc.check_surface_points(plane_points())
    assert extents.shape == (3,) and extents[2] < 1e-9 < extents[1]


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"depth": 0}, "--depth must be an integer in 1..12, got 0"),
        ({"depth": 13}, "--depth must be an integer in 1..12, got 13"),
        ({"depth": 7.5}, "--depth must be an integer"),
        ({"scale": 0.9}, r"--scale must be a number >= 1"),
        ({"trim_quantile": 1.0}, r"--trim-quantile must be in \[0, 1\)"),
        ({"trim_quantile": -0.1}, r"--trim-quantile must be in \[0, 1\)"),
        ({"orient_k": 2}, "--orient-k must be an integer >= 3, got 2"),
        ({"threads": 0}, "--threads must be an integer >= 1, got 0"),
    ],
)
def test_bad_options_name_the_option(options, match):
    with pytest.raises(InputError, match=match):
        rc.validate_poisson_options(**options)
    with pytest.raises(InputError, match=match):
        rc.reconstruct_points(sphere_points(), **options)


@pytest.mark.parametrize(
    ("points", "error", "match"),
    [
        ([[0.0, 0.0, 0.0]], TypeError, "points must be a numpy array, got list"),
        (np.zeros((10, 2)), ValueError, r"points must have shape \(N, 3\), got \(10, 2\)"),
        (np.array([[0, 0, np.nan]] * 200), ValueError, "points must be finite, got non-finite coordinates in 200 of 200 points"),
        (np.zeros((10, 3), dtype=bool), TypeError, "points must be a float array, got dtype bool"),
    ],
)
def test_bad_arrays_raise(points, error, match):
    with pytest.raises(error, match=match):
        rc.reconstruct_points(points)


def test_kept_normals_must_match_points():
    with pytest.raises(ValueError, match=r"normals must have the shape of points \(3000, 3\), got \(10, 3\)"):
        rc.reconstruct_points(sphere_points(), normals=np.ones((10, 3)))


# ----------------------------------------------------------------------------- normals


def test_median_spacing_of_a_grid_is_its_step():
    grid = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), [0.0]), axis=-1).reshape(-1, 3) * 0.5
    assert rc.median_spacing(grid) == pytest.approx(0.5)
    assert rc.median_spacing(np.vstack([grid, grid])) == pytest.approx(0.5)  # duplicates ignored
    assert rc.median_spacing(np.ones((4, 3))) == 0.0
    with pytest.raises(ValueError, match="at least 2 rows"):
        rc.median_spacing(np.ones((1, 3)))


def test_estimated_normals_are_perpendicular_to_the_surface():
    points = sphere_points()
    normals = rc.estimate_normals(points)
    assert normals.shape == (3000, 3) and normals.dtype == np.float64
    assert_close(np.linalg.norm(normals, axis=1), np.ones(3000), atol=1e-9)
    assert np.abs(np.einsum("ij,ij->i", normals, points)).min() > 0.98
    flat = rc.estimate_normals(plane_points())
    assert np.abs(flat[:, 2]).min() > 0.999


def test_knn_normals_take_the_k_nearest_at_any_distance():
    from puup._open3d import import_open3d

    o3d = import_open3d()
    points = sphere_points()
    normals = rc.estimate_normals(points, k=8, radius_spacings=None)
    assert np.abs(np.einsum("ij,ij->i", normals, points)).min() > 0.98
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=8))  # the reference: open3d's kNN search
    assert_close(normals, np.asarray(pcd.normals), atol=1e-15)
    # where the cloud is sparse the radius (in median spacings) leaves fewer than k neighbours
    uneven = points[(points[:, 2] < 0) | (np.arange(len(points)) % 20 == 0)]
    sparse = uneven[:, 2] >= 0
    knn = rc.estimate_normals(uneven, k=8, radius_spacings=None)
    hybrid = rc.estimate_normals(uneven, k=8)
    assert_close(knn[~sparse], hybrid[~sparse], atol=1e-12)  # dense side: the same 8 neighbours
    assert np.abs(np.einsum("ij,ij->i", knn[sparse], hybrid[sparse])).min() < 0.99


@pytest.mark.parametrize(
    ("options", "match"),
    [({"k": 2}, "k must be >= 3"), ({"radius_spacings": 0}, "radius_spacings must be > 0 or None, got 0")],
)
def test_estimate_normals_options(options, match):
    with pytest.raises(ValueError, match=match):
        rc.estimate_normals(sphere_points(), **options)


def test_orientation_propagates_outwards_on_a_sphere():
    points = sphere_points()
    flips = np.where(np.random.default_rng(1).random(3000) < 0.5, -1.0, 1.0)[:, None]
    oriented = rc.orient_normals(points, points * flips)
    assert oriented.method == "tangent-plane" and oriented.note is None
    assert (np.einsum("ij,ij->i", oriented.normals, points) > 0).all()


def test_orientation_falls_back_to_the_thin_axis_on_a_planar_cloud():
    points = plane_points()
    flips = np.where(np.random.default_rng(1).random(len(points)) < 0.5, -1.0, 1.0)[:, None]
    oriented = rc.orient_normals(points, np.array([[0.0, 0.0, 1.0]]) * flips)
    assert oriented.method == "fallback-axis"
    assert oriented.note.startswith("tangent-plane orientation failed (")
    assert oriented.note.endswith("normals point along the flat cloud's thinnest axis instead")
    assert_close(oriented.normals, np.tile([0.0, 0.0, 1.0], (len(points), 1)))


def test_fallback_points_away_from_the_centroid_for_solid_clouds():
    points = sphere_points() * 2 + 5
    flips = np.where(np.random.default_rng(2).random(3000) < 0.5, -1.0, 1.0)[:, None]
    oriented = rc.orient_normals_fallback(points, (points - 5) / 2 * flips)
    assert oriented.method == "fallback-centroid" and oriented.note is None
    assert_close(oriented.normals, (points - 5) / 2, atol=1e-12)


def test_orient_k_is_checked():
    with pytest.raises(InputError, match="--orient-k must be >= 3, got 1"):
        rc.orient_normals(sphere_points(), sphere_points(), k=1)
    with pytest.raises(ValueError, match="outward must be one of sum, majority, got 'most'"):
        rc.orient_normals(sphere_points(), sphere_points(), outward="most")


def test_outward_rules_differ_where_most_points_face_the_centroid():
    # A torus (R 1, r 0.5) sampled with 65 % of its points on the inner side, where outward
    # normals point towards the centroid: n . (p - c) sums to +316 but is negative for 65 %
    # of the points, so "sum" keeps the normals outward and "majority" turns them inward.
    rng = np.random.default_rng(0)
    inner = rng.random(3000) < 0.65
    theta = np.where(inner, rng.uniform(2 * np.pi / 3, 4 * np.pi / 3, 3000), rng.uniform(-2 * np.pi / 3, 2 * np.pi / 3, 3000))
    phi = rng.uniform(0, 2 * np.pi, 3000)
    ring = 1.0 + 0.5 * np.cos(theta)
    points = np.column_stack([ring * np.cos(phi), ring * np.sin(phi), 0.5 * np.sin(theta)])
    outward = np.column_stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)])
    flips = np.where(rng.random(3000) < 0.5, -1.0, 1.0)[:, None]
    by_sum = rc.orient_normals(points, outward * flips)
    by_majority = rc.orient_normals(points, outward * flips, outward="majority")
    assert by_sum.method == by_majority.method == "tangent-plane"
    assert (np.einsum("ij,ij->i", by_sum.normals, outward) > 0.99).all()
    assert (np.einsum("ij,ij->i", by_majority.normals, outward) < -0.99).all()


# ----------------------------------------------------------------------------- mesh operations


def test_keep_vertices_drops_faces_and_reindexes():
    vertices = np.arange(15, dtype=np.float64).reshape(5, 3)
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    v, f = rc.keep_vertices(vertices, faces, np.array([True, True, True, True, False]))
    assert_close(v, vertices[:4])
    assert_close(f, np.array([[0, 1, 2], [1, 3, 2]]))
    v, f = rc.keep_vertices(vertices, faces, np.array([False, True, True, True, True]))
    assert_close(v, vertices[1:])  # vertex 0 gone, the rest shift down
    assert_close(f, np.array([[0, 2, 1], [1, 2, 3]]))
    with pytest.raises(ValueError, match=r"keep must have shape \(5,\), got \(4,\)"):
        rc.keep_vertices(vertices, faces, np.ones(4, bool))


def test_merge_duplicate_vertices_drops_the_faces_that_collapse():
    # vertex 3 is a copy of vertex 1: face (1, 3, 2) collapses, (2, 3, 4) now uses vertex 1
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0]])
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    v, f = rc.merge_duplicate_vertices(vertices, faces)
    assert_close(v, vertices[[0, 1, 2, 4]])
    assert_close(f, np.array([[0, 1, 2], [2, 1, 3]]))
    same_v, same_f = rc.merge_duplicate_vertices(v, f)  # nothing left to merge
    assert_close(same_v, v) and assert_close(same_f, f)


def test_trim_low_density_removes_the_lowest_quantile():
    vertices = np.arange(15, dtype=np.float64).reshape(5, 3)
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    densities = np.array([5.0, 6, 7, 8, 1])
    v, f = rc.trim_low_density(vertices, faces, densities, quantile=0.2)
    assert len(v) == 4 and len(f) == 2
    v, f = rc.trim_low_density(vertices, faces, densities, quantile=0)
    assert len(v) == 5 and len(f) == 3
    with pytest.raises(ValueError, match=r"densities must have shape \(5,\)"):
        rc.trim_low_density(vertices, faces, densities[:3], quantile=0.2)
    with pytest.raises(InputError, match="--trim-quantile must be in"):
        rc.trim_low_density(vertices, faces, densities, quantile=1.5)


def test_small_pieces_are_removed_by_area():
    big = (TETRA_V * 10, TETRA_F)
    small = (TETRA_V + 20, TETRA_F + 4)
    vertices = np.vstack([big[0], small[0]])
    faces = np.vstack([big[1], small[1]])
    assert_close(rc.mesh_pieces(vertices, faces), np.array([0, 0, 0, 0, 1, 1, 1, 1]))
    v, f, removed = rc.remove_small_pieces(vertices, faces, min_fraction=0.5)
    assert removed == 1
    assert_close(v, TETRA_V * 10)
    assert_close(f, TETRA_F)
    v, f, removed = rc.remove_small_pieces(vertices, faces, min_fraction=0.001)
    assert removed == 0 and len(f) == 8
    with pytest.raises(ValueError, match="min_fraction must be in"):
        rc.remove_small_pieces(vertices, faces, min_fraction=2)


def test_watertight_hand_cases():
    assert rc.is_watertight(TETRA_F) and rc.is_watertight_naive(TETRA_F)
    assert not rc.is_watertight(TETRA_F[:3]) and not rc.is_watertight_naive(TETRA_F[:3])
    doubled = np.vstack([TETRA_F, TETRA_F[:1]])  # one edge shared by three faces
    assert not rc.is_watertight(doubled) and not rc.is_watertight_naive(doubled)
    assert not rc.is_watertight(np.zeros((0, 3), int)) and not rc.is_watertight_naive(np.zeros((0, 3), int))
    with pytest.raises(ValueError, match=r"faces must have shape \(F, 3\)"):
        rc.is_watertight(np.zeros((4, 4), int))


@pytest.mark.parametrize("quantile", [0.0, 0.02, 0.2])
def test_watertight_matches_the_naive_reference(sphere_mesh, quantile):
    r = sphere_mesh
    densities = np.random.default_rng(0).random(len(r.vertices))
    _, faces = rc.trim_low_density(r.vertices, r.faces, densities, quantile=quantile)
    assert rc.is_watertight(faces) == rc.is_watertight_naive(faces) == (quantile == 0)


# ----------------------------------------------------------------------------- files


def test_default_mesh_path():
    assert rc.default_mesh_path("a/scan_x4.pcd").as_posix() == "a/scan_x4_mesh.ply"


def test_reconstruct_file_is_bit_reproducible_and_summarises(tmp_path):
    src = write_points(tmp_path / "s.xyz", sphere_points())
    one = rc.reconstruct_file(src, tmp_path / "one.ply", depth=DEPTH)
    two = rc.reconstruct_file(src, tmp_path / "two.ply", depth=DEPTH)
    assert (tmp_path / "one.ply").read_bytes() == (tmp_path / "two.ply").read_bytes()
    assert one.input_points == 3000 and one.dropped_nonfinite == 0
    assert one.summary().startswith(f"Wrote {tmp_path / 'one.ply'} (")
    assert one.summary().endswith(" s)") and "not watertight" in one.summary()
    info = two.as_dict()
    assert info["faces"] == len(two.reconstruction.faces) and set(info["stage_seconds"]) >= {"poisson", "write"}


def test_reconstruct_file_keeps_file_normals(tmp_path):
    points = sphere_points()
    src = write_points(tmp_path / "n.ply", points, attributes={"normals": points})
    result = rc.reconstruct_file(src, tmp_path / "n_mesh.ply", normals="keep", depth=DEPTH, trim_quantile=0)
    assert result.reconstruction.normals == "file" and result.reconstruction.watertight
    with pytest.raises(InputError, match="has no normals; use --normals estimate"):
        rc.reconstruct_file(write_points(tmp_path / "p.xyz", points), tmp_path / "p.ply", normals="keep")
    bad = points.copy()
    bad[:7] = 0
    src = write_points(tmp_path / "z.ply", points, attributes={"normals": bad})
    with pytest.raises(InputError, match="has 7 zero or non-finite normals"):
        rc.reconstruct_file(src, tmp_path / "z_mesh.ply", normals="keep")


def test_reconstruct_file_suggests_the_normals_mode(tmp_path):
    with pytest.raises(InputError, match="--normals must be one of estimate, keep, got 'kep'; did you mean 'keep'"):
        rc.reconstruct_file(tmp_path / "x.xyz", normals="kep")



@pytest.mark.parametrize("offset", [(1e6, 2e6, 3e5), (5e5, 4.2e6, 100.0)])
def test_georeferenced_cloud_meshes_as_well_as_at_the_origin(offset):
    """A unit sphere far from the origin is meshed at the origin and moved back (issue 15:
    radius errors of 0.72-1.26 in place, 0.997-1.006 at the origin)."""
    far = rc.reconstruct_points(sphere_points(2000) + offset, depth=DEPTH, trim_quantile=0)
    radius = np.linalg.norm(far.vertices - offset, axis=1)
    assert far.orientation == "tangent-plane" and far.watertight
    assert 0.98 < radius.min() and radius.max() < 1.02


def test_only_clouds_far_from_the_origin_are_moved(monkeypatch):
    """Within RECONSTRUCT_CENTRE_DIAGONALS bounding-box diagonals of the origin Poisson gets
    the points as given (meshes stay bit for bit what they were); farther, centred ones."""
    seen = []
    real = rc.poisson_surface

    def spy(points, normals, **options):
        seen.append(points.copy())
        return real(points, normals, **options)

    monkeypatch.setattr(rc, "poisson_surface", spy)
    near = sphere_points(1500) * 0.1 + 0.5  # 0.87 from the origin, 2.5 diagonals
    rc.reconstruct_points(near, depth=DEPTH)
    assert np.array_equal(seen[-1], near)
    far = near + 1e4  # ~50,000 diagonals
    mesh = rc.reconstruct_points(far, depth=DEPTH)
    centre = (far.min(axis=0) + far.max(axis=0)) / 2
    assert np.array_equal(seen[-1], far - centre)
    assert np.abs(mesh.vertices.mean(axis=0) - centre).max() < 0.01
