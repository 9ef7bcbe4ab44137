"""Baseline upsamplers for bench/upsampling.py: midpoints, Poisson resampling, CGAL's EAR.

Each takes ``points (N, 3)`` float and returns exactly ``n_out`` points ``(n_out, 3)
float64``, so NUC compares clouds of one size. None of them sees the mesh: normals are
estimated from the input points (``estimate_normals``). Same input and seed give the
same output.

- ``midpoint_upsample``: the input pooled with the midpoints to each point's k nearest
  neighbours, reduced to n_out by farthest point sampling.
- ``poisson_resample``: screened Poisson reconstruction (open3d), low-density vertices
  trimmed, then Poisson-disk sampling of the mesh (open3d sample elimination).
- ``ear_upsample``: CGAL's edge-aware upsampling (Huang et al., TOG 2013), trimmed to
  n_out by farthest point sampling.
"""

from __future__ import annotations

import numpy as np

from puup import defaults
from puup._open3d import quiet_open3d
from puup.checks import check_points
from puup.geometry import knn_points, sample_farthest_points
from puup.meshing import estimate_normals as estimate_unoriented_normals
from puup.meshing import orient_normals

# Neighbours each point is joined to by a midpoint: 6 gives 3.2-3.5 N distinct midpoints
# (pairs are shared) on 2048 FPS or 5000 random points, so with the input the pool passes
# 4 N in one round; more neighbours reach further, across thin parts.
MIDPOINT_K = 6
# Neighbours for PCA normals and for the tangent-plane graph that orients them. Thin parts
# (wings, legs, brackets) are a few spacings thick in 2k-5k point clouds: wider
# neighbourhoods mix both sides, orientation flips across them and Poisson wraps the
# part in membranes. Of 6-16 tried on the val meshes, 8 gives the Poisson baseline its
# lowest mean P2S in both protocols (16, a common default: 2.5-4.5x higher). Chosen on
# the benchmark's own shapes, so it can only flatter the baseline.
NORMAL_K = 8
# Octree depth of the Poisson reconstruction: open3d's default 8 (a 256^3 grid at most);
# on a unit sphere of 2048 or 5000 points depths 7, 8 and 9 are within 1 % in offset.
POISSON_DEPTH = 8
# Poisson solver threads: its parallel reduction makes the mesh differ run to run; one
# thread makes the baseline reproducible bit for bit.
POISSON_THREADS = 1
# Mesh vertices with a Poisson density below this quantile are removed: open3d's tutorial
# value, and puup reconstruct's (defaults.TRIM_QUANTILE). 0.05-0.1 trims more of the
# membranes on thin val shapes but cuts real surface off closed ones (ball: CD x3-6).
POISSON_DENSITY_QUANTILE = 0.01
# Uniform candidates per output point for open3d's sample elimination (open3d default).
POISSON_INIT_FACTOR = 5
# EAR, as CGAL's edge_aware_upsample_point_set_example.cpp: normals within this angle
# (degrees) count as one smooth surface; edge_sensitivity 0 inserts points uniformly
# (values up to 1 crowd them at sharp edges, which NUC penalises).
EAR_SHARPNESS_ANGLE = 25.0
EAR_EDGE_SENSITIVITY = 0.0
# EAR's neighbour radius in CGAL average spacings (mean distance to 6 neighbours; CGAL
# replaces any radius below 1 spacing by 3). EAR projects each new point onto the mean of
# its neighbours' tangent planes, which lie off a curved surface the further they are:
# on a unit sphere (2048 FPS or 5000 random points, x4) 2 spacings halves the surface
# offset of CGAL's default 3 and spaces points as evenly; below ~1.5 points clump.
EAR_RADIUS_SPACINGS = 2.0
# Neighbours CGAL's compute_average_spacing uses inside EAR ("1 ring").
EAR_SPACING_NEIGHBOURS = 6
# How every baseline takes its input: at least 4 finite points (a PCA normal needs 3
# neighbours besides the point), as float64.
_POINTS = {"min_points": 4, "dtype": np.float64, "finite": True}


def _check_count(n_out, n_in: int) -> int:
    if isinstance(n_out, bool) or not isinstance(n_out, (int, np.integer)) or n_out < n_in:
        raise ValueError(f"n_out must be an int >= the {n_in} input points, got {n_out!r}")
    return int(n_out)


def reduce_to_count(points: np.ndarray, n_out: int, *, seed: int = defaults.SEED) -> np.ndarray:
    """The ``n_out`` points of ``points (M, 3)`` chosen by farthest point sampling from a
    seeded random start (puup.geometry.sample_farthest_points); ``(n_out, 3) float64``.
    Raises ValueError when there are fewer than ``n_out`` points."""
    if len(points) < n_out:
        raise ValueError(f"cannot reduce {len(points)} points to {n_out}: too few points")
    if len(points) == n_out:
        return points
    start = int(np.random.default_rng(seed).integers(len(points)))
    return points[np.sort(sample_farthest_points(points, n_out, start=start))]


# ----------------------------------------------------------------------------- midpoints


def pair_midpoints(points: np.ndarray, k: int) -> np.ndarray:
    """Midpoints of each point and each of its ``k`` nearest other points, every unordered
    pair once: ``(P, 3) float64``, k N / 2 <= P <= k N."""
    knn = knn_points(points, points, k + 1)
    i = np.repeat(np.arange(len(points)), k)
    j = knn.idx[:, 1:].ravel()  # column 0 is the point itself (duplicates aside)
    pairs = np.unique(np.sort(np.stack([i, j], axis=1), axis=1), axis=0)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return 0.5 * (points[pairs[:, 0]] + points[pairs[:, 1]])


def midpoint_upsample(points: np.ndarray, n_out: int, *, k: int = MIDPOINT_K, seed: int = defaults.SEED) -> np.ndarray:
    """Midpoint interpolation between nearest neighbours, reduced to exactly ``n_out``.

    The input is pooled with the midpoints to each point's ``k`` nearest neighbours
    (``pair_midpoints``); while the pool has fewer than ``n_out`` distinct points, the
    midpoints of the whole pool are added to it. Farthest point sampling (``reduce_to_count``, start
    drawn with ``seed``) then keeps ``n_out`` of them. points: ``(N, 3)`` float;
    returns ``(n_out, 3) float64``.
    """
    points = check_points(points, **_POINTS)
    n_out = _check_count(n_out, len(points))
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k < len(points):
        raise ValueError(f"k must be an int in [1, {len(points) - 1}], got {k!r}")
    pool = points
    while len(pool) < n_out:
        grown = np.unique(np.concatenate([pool, pair_midpoints(pool, k)]), axis=0)
        if len(grown) == len(pool):  # cannot happen for distinct points; guards the loop
            raise RuntimeError(f"midpoints stopped adding points at {len(pool)}, asked for {n_out}")
        pool = grown
    return reduce_to_count(pool, n_out, seed=seed)


# ----------------------------------------------------------------------------- normals


def estimate_normals(points: np.ndarray, *, k: int = NORMAL_K) -> np.ndarray:
    """Unit normals estimated from the points alone: ``(N, 3) float64``.

    puup reconstruct's pipeline with the baselines' settings: PCA over the ``k`` nearest
    neighbours at any distance (``puup.reconstruct.estimate_normals`` with
    ``radius_spacings=None``), oriented consistently by propagation over the
    ``k``-neighbour tangent-plane graph, then all flipped if most point towards the
    centroid (``orient_normals(..., outward="majority")``; outward for closed shapes).
    """
    points = check_points(points, **_POINTS)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 3 <= k < len(points):
        raise ValueError(f"k must be an int in [3, {len(points) - 1}], got {k!r}")
    raw = estimate_unoriented_normals(points, k=int(k), radius_spacings=None)
    return orient_normals(points, raw, k=int(k), outward="majority").normals


# ----------------------------------------------------------------------------- Poisson


def poisson_resample(
    points: np.ndarray,
    n_out: int,
    *,
    depth: int = POISSON_DEPTH,
    density_quantile: float = POISSON_DENSITY_QUANTILE,
    normal_k: int = NORMAL_K,
    seed: int = defaults.SEED,
) -> np.ndarray:
    """Poisson reconstruction, then Poisson-disk resampling to exactly ``n_out`` points.

    Normals from ``estimate_normals(points, k=normal_k)``; open3d's screened Poisson
    (``create_from_point_cloud_poisson``, octree ``depth``, one thread) with the vertices
    whose density is below the ``density_quantile`` quantile removed; then open3d's
    ``sample_points_poisson_disk(n_out)`` (sample elimination, random state seeded with
    ``seed``). points: ``(N, 3)`` float; returns ``(n_out, 3) float64``.
    """
    from puup._open3d import import_open3d

    o3d = import_open3d()
    points = check_points(points, **_POINTS)
    n_out = _check_count(n_out, len(points))
    if not 0.0 <= density_quantile < 1.0:
        raise ValueError(f"density_quantile must be in [0, 1), got {density_quantile!r}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(estimate_normals(points, k=normal_k))
    with quiet_open3d(o3d):
        mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(depth), n_threads=POISSON_THREADS
        )
    densities = np.asarray(densities)
    if density_quantile > 0:
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, density_quantile))
    if len(mesh.triangles) == 0:
        raise RuntimeError("Poisson reconstruction produced no triangles")
    o3d.utility.random.seed(int(seed))
    sampled = mesh.sample_points_poisson_disk(int(n_out), init_factor=POISSON_INIT_FACTOR)
    out = np.asarray(sampled.points, dtype=np.float64)
    if len(out) != n_out:  # sample elimination returns exactly n_out; guard the contract
        raise RuntimeError(f"open3d Poisson-disk sampling returned {len(out)} points, asked for {n_out}")
    return out


# ----------------------------------------------------------------------------- EAR


def cgal_available() -> bool:
    """Whether the ``cgal`` package (CGAL's SWIG bindings) is importable."""
    try:
        from CGAL import CGAL_Point_set_processing_3  # noqa: F401
    except ImportError:
        return False
    return True


def ear_upsample(
    points: np.ndarray,
    n_out: int,
    *,
    sharpness_angle: float = EAR_SHARPNESS_ANGLE,
    edge_sensitivity: float = EAR_EDGE_SENSITIVITY,
    radius_spacings: float = EAR_RADIUS_SPACINGS,
    normal_k: int = NORMAL_K,
    seed: int = defaults.SEED,
) -> np.ndarray:
    """CGAL's edge-aware upsampling (``edge_aware_upsample_point_set``) to exactly ``n_out``.

    Normals from ``estimate_normals(points, k=normal_k)``, never from a mesh. EAR is
    asked for ``n_out`` points (input included); it may stop a few past that, and the
    extra ones are removed by farthest point sampling (``reduce_to_count``); when it
    stops short, it is asked again for the shortfall (then RuntimeError). sharpness_angle
    in degrees, edge_sensitivity in [0, 1]; the neighbour radius is ``radius_spacings``
    (> 1) times CGAL's average spacing of the input (``compute_average_spacing``, 6
    neighbours). points: ``(N, 3)`` float; returns ``(n_out, 3) float64``.
    Raises ImportError without the ``cgal`` package.
    """
    from CGAL.CGAL_Kernel import Point_3, Vector_3
    from CGAL.CGAL_Point_set_3 import Point_set_3
    from CGAL.CGAL_Point_set_processing_3 import compute_average_spacing, edge_aware_upsample_point_set

    points = check_points(points, **_POINTS)
    n_out = _check_count(n_out, len(points))
    if not 0.0 <= sharpness_angle <= 90.0:
        raise ValueError(f"sharpness_angle must be in [0, 90] degrees, got {sharpness_angle!r}")
    if not 0.0 <= edge_sensitivity <= 1.0:
        raise ValueError(f"edge_sensitivity must be in [0, 1], got {edge_sensitivity!r}")
    if not radius_spacings > 1.0:  # CGAL silently swaps a radius under 1 spacing for 3
        raise ValueError(f"radius_spacings must be > 1 average spacing, got {radius_spacings!r}")
    normals = estimate_normals(points, k=normal_k)
    cloud = Point_set_3()
    cloud.add_normal_map()
    for p, n in zip(points.tolist(), normals.tolist()):
        cloud.insert(Point_3(*p), Vector_3(*n))
    radius = float(radius_spacings) * compute_average_spacing(cloud, EAR_SPACING_NEIGHBOURS)
    target = n_out
    for _ in range(2):
        edge_aware_upsample_point_set(cloud, float(sharpness_angle), float(edge_sensitivity), radius, int(target))
        if cloud.size() >= n_out:
            break
        target = cloud.size() + (n_out - cloud.size()) * 2  # EAR stopped short: ask past it
    else:
        raise RuntimeError(f"CGAL EAR stopped at {cloud.size()} points, asked for {n_out}")
    out = np.array([(p.x(), p.y(), p.z()) for p in cloud.points()], dtype=np.float64)
    return reduce_to_count(out, n_out, seed=seed)
