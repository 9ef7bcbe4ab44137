"""Surface reconstruction: normals, screened Poisson (open3d), trimming, cleaning, writing.

The pipeline of ``puup reconstruct`` (and of ``puup upsample --reconstruct``):

1. normals: kept from the file, or estimated by a PCA plane fit over each point's
   ``NORMAL_K`` nearest neighbours within ``NORMAL_RADIUS_SPACINGS`` median spacings,
   then oriented consistently by propagation along a Riemannian graph of ``ORIENT_K``
   neighbours (Hoppe et al. 1992, open3d ``orient_normals_consistent_tangent_plane``),
   the global sign chosen so that normals point away from the centroid on balance
   (sum of n . (p - centroid) > 0). When the
   propagation fails (open3d raises; it does on exactly planar clouds, whose Delaunay
   triangulation is degenerate) the fallback is stated in the result: normals of a flat
   cloud are aligned with its thinnest principal axis, others point away from the centroid.
2. screened Poisson reconstruction (Kazhdan and Hoppe 2013) at octree ``depth``;
3. removal of the vertices whose sample density is below the ``trim_quantile`` quantile
   (where Poisson extrapolated far from the points), then of connected pieces smaller
   than ``MIN_PIECE_FRACTION`` of the largest piece's area;
4. the mesh written as PLY, OBJ or STL by extension, atomically (`puup.io.write_mesh`).

open3d is imported inside the functions that need it (``puup --help`` stays instant).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal, NamedTuple

import numpy as np

from puup import defaults
from puup._open3d import quiet_open3d
from puup.checks import check_mesh, check_points, check_shape
from puup.errors import InputError, PuupError
from puup.io import check_mesh_output, check_point_input, point_format, read_points, write_mesh

NormalsMode = Literal["estimate", "keep"]
NORMALS_MODES = ("estimate", "keep")
# How every step takes a point (or normal) array: finite, as float64.
_POINTS = {"dtype": np.float64, "finite": True}


# ----------------------------------------------------------------------------- checks


def check_surface_points(points: np.ndarray, *, min_points: int = defaults.RECONSTRUCT_MIN_POINTS) -> np.ndarray:
    """Raise InputError when no surface can be fitted through ``points`` (N, 3).

    Too few points (fewer than ``min_points``), all at one location, or all on one line
    (second principal extent below COLLINEAR_TOLERANCE of the first). Returns the
    principal extents: ``(3,) float64`` singular values of the centred points, descending.
    """
    points = check_points(points, **_POINTS)
    n = len(points)
    if n < min_points:
        raise InputError(
            f"the cloud has {n:,} finite points; Poisson reconstruction needs at least {min_points:,}"
            + (" (upsample it first: puup upsample)" if n >= defaults.MIN_POINTS else "")
        )
    if not np.ptp(points, axis=0).max() > 0:
        raise InputError(f"all {n:,} points are at one location; there is no surface to reconstruct")
    centred = points - points.mean(axis=0)
    extents = np.sqrt(np.clip(np.linalg.eigvalsh(centred.T @ centred), 0.0, None))[::-1]
    if extents[1] < defaults.COLLINEAR_TOLERANCE * extents[0]:
        raise InputError(f"all {n:,} points are collinear; a surface needs points spread in two directions")
    return extents


# ----------------------------------------------------------------------------- normals


def _point_cloud(o3d, points: np.ndarray, normals: np.ndarray | None = None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pcd


def median_spacing(points: np.ndarray) -> float:
    """Median distance from each point of ``points`` (N, 3) to its nearest other point,
    ignoring exact duplicates; in point units, not squared. 0.0 when all coincide."""
    from scipy.spatial import cKDTree

    points = check_points(points, **_POINTS)
    if len(points) < 2:
        raise ValueError(f"points must have at least 2 rows to have a spacing, got {len(points)}")
    unique = np.unique(points, axis=0)
    if len(unique) < 2:
        return 0.0
    d, _ = cKDTree(unique).query(unique, k=2)
    return float(np.median(d[:, 1]))


def estimate_normals(
    points: np.ndarray,
    *,
    k: int = defaults.NORMAL_K,
    radius_spacings: float | None = defaults.NORMAL_RADIUS_SPACINGS,
) -> np.ndarray:
    """Unoriented unit normals by a PCA plane fit over each point's neighbourhood.

    points: (N, 3) float array. The neighbourhood is the ``k`` nearest points no farther
    than ``radius_spacings`` x the median nearest-neighbour spacing (open3d's hybrid
    search), so it scales with the cloud's density; ``radius_spacings=None`` takes the
    ``k`` nearest points at any distance (open3d's kNN search; bench/baselines' normals).
    Returns ``(N, 3) float64`` unit normals with arbitrary signs (see `orient_normals`).
    """
    points = check_points(points, **_POINTS)
    if k < 3:
        raise ValueError(f"k must be >= 3 (a plane needs 3 points), got {k}")
    if radius_spacings is not None and not radius_spacings > 0:
        raise ValueError(f"radius_spacings must be > 0 or None, got {radius_spacings}")
    from puup._open3d import import_open3d

    o3d = import_open3d()
    if radius_spacings is None:
        search = o3d.geometry.KDTreeSearchParamKNN(knn=int(k))
    else:
        spacing = median_spacing(points)
        if not spacing > 0:
            raise InputError(f"all {len(points):,} points are at one location; there is no surface to reconstruct")
        search = o3d.geometry.KDTreeSearchParamHybrid(radius=radius_spacings * spacing, max_nn=k)
    pcd = _point_cloud(o3d, points)
    with quiet_open3d(o3d):
        pcd.estimate_normals(search)
    return _unit_rows(np.asarray(pcd.normals, dtype=np.float64))


def _unit_rows(normals: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


# How each fallback orients normals, for the note that says it was taken.
FALLBACK_DESCRIPTIONS = {
    "fallback-axis": "normals point along the flat cloud's thinnest axis",
    "fallback-centroid": "normals point away from the centroid",
}


class OrientedNormals(NamedTuple):
    """``normals (N, 3) float64`` unit, consistently signed; ``method``: "tangent-plane",
    "fallback-axis" or "fallback-centroid"; ``note``: why the fallback was taken, else None."""

    normals: np.ndarray
    method: str
    note: str | None


def orient_normals_fallback(points: np.ndarray, normals: np.ndarray) -> OrientedNormals:
    """Sign each normal without propagation: a cheap orientation that is right for simple shapes.

    points, normals: (N, 3) float arrays. A flat cloud (third principal extent below
    FLAT_TOLERANCE of the first: a wall, a table top) gets every normal on the side of its
    thinnest principal axis (the axis signed so its largest component is positive);
    any other cloud gets normals pointing away from its centroid, which is right for
    star-shaped objects. Returns OrientedNormals with method "fallback-axis" or
    "fallback-centroid".
    """
    points = check_points(points, **_POINTS)
    normals = check_points(normals, name="normals", **_POINTS)
    centred = points - points.mean(axis=0)
    values, vectors = np.linalg.eigh(centred.T @ centred)
    extents = np.sqrt(np.clip(values, 0.0, None))
    if extents[0] < defaults.FLAT_TOLERANCE * extents[2]:
        axis = vectors[:, 0]
        axis = axis * np.sign(axis[np.argmax(np.abs(axis))])
        side = normals @ axis
        method = "fallback-axis"
    else:
        side = np.einsum("ij,ij->i", normals, centred)
        method = "fallback-centroid"
    return OrientedNormals(np.where((side < 0)[:, None], -normals, normals), method, None)


# How orient_normals chooses the global sign after propagation.
OUTWARD_RULES = ("sum", "majority")


def orient_normals(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    k: int = defaults.ORIENT_K,
    outward: Literal["sum", "majority"] = "sum",
) -> OrientedNormals:
    """Sign normals consistently by tangent-plane propagation, with a stated fallback.

    points, normals: (N, 3) float arrays; normals need not be oriented. Propagation runs
    along a Riemannian graph over the ``k`` nearest neighbours (open3d
    ``orient_normals_consistent_tangent_plane``); then all normals are flipped together
    when they point towards the centroid on balance: ``outward="sum"`` when the sum of
    ``n . (p - centroid)`` is negative (puup reconstruct), ``"majority"`` when more than
    half of those products are (bench/baselines). When open3d fails (it raises on exactly
    planar clouds) the result is `orient_normals_fallback`, with ``note`` saying why.
    Returns OrientedNormals (``(N, 3) float64``).
    """
    points = check_points(points, **_POINTS)
    normals = check_points(normals, name="normals", **_POINTS)
    if normals.shape != points.shape:
        raise ValueError(f"normals must have the shape of points {points.shape}, got {normals.shape}")
    if k < 3:
        raise InputError(f"--orient-k must be >= 3, got {k}")
    if outward not in OUTWARD_RULES:
        raise ValueError(f"outward must be one of {', '.join(OUTWARD_RULES)}, got {outward!r}")
    from puup._open3d import import_open3d

    o3d = import_open3d()
    pcd = _point_cloud(o3d, points, normals)
    try:
        with quiet_open3d(o3d):
            pcd.orient_normals_consistent_tangent_plane(int(k))
    except RuntimeError as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0].split(". ")[0][:160]
        fallback = orient_normals_fallback(points, normals)
        how = FALLBACK_DESCRIPTIONS[fallback.method]
        return fallback._replace(note=f"tangent-plane orientation failed ({reason}); {how} instead")
    oriented = _unit_rows(np.asarray(pcd.normals, dtype=np.float64))
    side = np.einsum("ij,ij->i", oriented, points - points.mean(axis=0))
    inward = side.sum() < 0 if outward == "sum" else np.sum(side < 0) > len(points) / 2
    if inward:
        oriented = -oriented
    return OrientedNormals(oriented, "tangent-plane", None)


# ----------------------------------------------------------------------------- Poisson and cleaning


class PoissonSurface(NamedTuple):
    """``vertices (V, 3) float64``, ``faces (F, 3) int64``, ``densities (V,) float64``: the
    octree depth at which each vertex's samples were splatted (higher = more points nearby)."""

    vertices: np.ndarray
    faces: np.ndarray
    densities: np.ndarray


def poisson_surface(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    depth: int = defaults.POISSON_DEPTH,
    scale: float = defaults.POISSON_SCALE,
    linear_fit: bool = False,
    threads: int = defaults.POISSON_THREADS,
) -> PoissonSurface:
    """Screened Poisson reconstruction of oriented points (open3d ``create_from_point_cloud_poisson``).

    points, normals: (N, 3) float arrays, normals oriented outwards. depth: octree depth
    (1..POISSON_MAX_DEPTH). scale: reconstruction cube over the points' bounding cube
    (>= 1). linear_fit: place iso-vertices by linear interpolation. threads: solver
    threads (only 1 is bit-reproducible; see defaults.POISSON_THREADS). Returns PoissonSurface.
    Raises PuupError when Poisson returns no faces.
    """
    points = check_points(points, **_POINTS)
    normals = check_points(normals, name="normals", **_POINTS)
    validate_poisson_options(depth=depth, scale=scale, threads=threads)
    from puup._open3d import import_open3d

    o3d = import_open3d()
    pcd = _point_cloud(o3d, points, normals)
    with quiet_open3d(o3d):
        mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(depth), scale=float(scale), linear_fit=bool(linear_fit), n_threads=int(threads)
        )
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    if len(faces) == 0:
        raise PuupError(f"Poisson reconstruction at depth {depth} produced no surface; check the normals")
    return PoissonSurface(vertices, faces, np.asarray(densities, dtype=np.float64))


def validate_poisson_options(
    *, depth: int = defaults.POISSON_DEPTH, scale: float = defaults.POISSON_SCALE,
    trim_quantile: float = defaults.TRIM_QUANTILE, orient_k: int = defaults.ORIENT_K,
    threads: int = defaults.POISSON_THREADS,
) -> None:
    """Raise InputError naming the option when a reconstruction option is out of range."""
    if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)) or not 1 <= depth <= defaults.POISSON_MAX_DEPTH:
        raise InputError(f"--depth must be an integer in 1..{defaults.POISSON_MAX_DEPTH}, got {depth!r}")
    if not (np.isfinite(scale) and scale >= 1.0):
        raise InputError(f"--scale must be a number >= 1 (smaller crops the surface), got {scale!r}")
    if not (np.isfinite(trim_quantile) and 0.0 <= trim_quantile < 1.0):
        raise InputError(f"--trim-quantile must be in [0, 1) (0 disables trimming), got {trim_quantile!r}")
    if isinstance(orient_k, bool) or not isinstance(orient_k, (int, np.integer)) or orient_k < 3:
        raise InputError(f"--orient-k must be an integer >= 3, got {orient_k!r}")
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise InputError(f"--threads must be an integer >= 1, got {threads!r}")


def keep_vertices(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop the vertices where ``keep`` (V,) bool is False, the faces using any of them, and
    the vertices no remaining face uses. Returns ``(vertices (V', 3) float64, faces (F', 3)
    int64)`` with faces re-indexed into the new vertices, in their original order."""
    vertices, faces = check_mesh(vertices, faces, allow_empty=True)
    keep = np.asarray(keep, dtype=bool)
    if keep.shape != (len(vertices),):
        raise ValueError(f"keep must have shape ({len(vertices)},), got {keep.shape}")
    faces = faces[keep[faces].all(axis=1)]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    new_index = np.cumsum(used) - 1
    return vertices[used], new_index[faces].astype(np.int64)


def merge_duplicate_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with identical coordinates and drop the faces that become degenerate
    (two corners on one vertex), as mesh readers do (open3d's remove_duplicated_vertices +
    remove_degenerate_triangles): Poisson's iso-surface can place two vertices on one spot.
    Returns ``(vertices (V', 3) float64, faces (F', 3) int64)``: the first copy of each
    vertex, in first-use order of the unique rows, faces in their original order."""
    vertices, faces = check_mesh(vertices, faces, allow_empty=True)
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    canonical = first[inverse.ravel()]  # each vertex -> index of its first copy
    faces = canonical[faces]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    return keep_vertices(vertices, faces, np.ones(len(vertices), dtype=bool))


def trim_low_density(
    vertices: np.ndarray, faces: np.ndarray, densities: np.ndarray, *, quantile: float = defaults.TRIM_QUANTILE
) -> tuple[np.ndarray, np.ndarray]:
    """Remove the vertices whose density is below the ``quantile`` quantile of ``densities`` (V,).

    quantile 0 keeps everything. Returns ``(vertices, faces)`` as `keep_vertices`.
    """
    vertices, faces = check_mesh(vertices, faces, allow_empty=True)
    densities = np.asarray(densities, dtype=np.float64)
    if densities.shape != (len(vertices),):
        raise ValueError(f"densities must have shape ({len(vertices)},), got {densities.shape}")
    if not 0.0 <= quantile < 1.0:
        raise InputError(f"--trim-quantile must be in [0, 1) (0 disables trimming), got {quantile!r}")
    if quantile == 0 or len(vertices) == 0:
        return vertices, faces
    return keep_vertices(vertices, faces, densities >= np.quantile(densities, quantile))


def mesh_pieces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Connected piece of each face: ``(F,) int64`` labels 0..P-1, faces sharing a vertex
    belong to one piece (scipy ``connected_components`` over the face edges)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    vertices, faces = check_mesh(vertices, faces, allow_empty=True)
    if len(faces) == 0:
        return np.zeros(0, dtype=np.int64)
    rows = faces[:, [0, 1, 2]].ravel()
    cols = faces[:, [1, 2, 0]].ravel()
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(len(vertices),) * 2)
    _, labels = connected_components(graph, directed=False)
    _, piece = np.unique(labels[faces[:, 0]], return_inverse=True)
    return piece.astype(np.int64).reshape(-1)


def remove_small_pieces(
    vertices: np.ndarray, faces: np.ndarray, *, min_fraction: float = defaults.MIN_PIECE_FRACTION
) -> tuple[np.ndarray, np.ndarray, int]:
    """Remove connected pieces with less than ``min_fraction`` of the largest piece's area.

    Returns ``(vertices (V', 3) float64, faces (F', 3) int64, pieces removed)``.
    """
    vertices, faces = check_mesh(vertices, faces, allow_empty=True)
    if not 0.0 <= min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in [0, 1], got {min_fraction!r}")
    if len(faces) == 0:
        return vertices, faces, 0
    piece = mesh_pieces(vertices, faces)
    corners = vertices[faces]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    piece_area = np.bincount(piece, weights=areas)
    small = piece_area < min_fraction * piece_area.max()
    if not small.any():
        return vertices, faces, 0
    faces = faces[~small[piece]]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    v, f = keep_vertices(vertices, faces, used)
    return v, f, int(small.sum())


def is_watertight(faces: np.ndarray) -> bool:
    """True when the mesh is closed: every undirected edge borders exactly two faces.

    faces: (F, 3) int indices. This is trimesh's ``is_watertight`` (closed and
    edge-manifold); self-intersections are not checked. An empty mesh is not watertight.
    """
    faces = np.asarray(faces)
    check_shape(faces, ("F", 3), name="faces")
    if len(faces) == 0:
        return False
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


def is_watertight_naive(faces) -> bool:
    """Reference for `is_watertight`: count each edge in a dict."""
    counts: dict[tuple[int, int], int] = {}
    for a, b, c in np.asarray(faces).tolist():
        for u, v in ((a, b), (b, c), (c, a)):
            key = (min(u, v), max(u, v))
            counts[key] = counts.get(key, 0) + 1
    return bool(counts) and all(n == 2 for n in counts.values())


# ----------------------------------------------------------------------------- the pipeline


@dataclass
class Reconstruction:
    """A reconstructed mesh and how it was made.

    vertices: (V, 3) float64 in the input's units; faces: (F, 3) int64 indices.
    watertight: every edge borders exactly two faces (see `is_watertight`).
    normals: "file" (kept) or "estimated"; orientation: "file", "tangent-plane",
    "fallback-axis" or "fallback-centroid"; orientation_note: why a fallback was taken.
    poisson_vertices: vertices before trimming; trimmed_vertices: removed by density;
    removed_pieces: small pieces removed. seconds: wall time of each stage.
    """

    vertices: np.ndarray
    faces: np.ndarray
    watertight: bool
    normals: str
    orientation: str
    orientation_note: str | None = None
    poisson_vertices: int = 0
    trimmed_vertices: int = 0
    removed_pieces: int = 0
    seconds: dict[str, float] = field(default_factory=dict)


def reconstruct_points(
    points: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    depth: int = defaults.POISSON_DEPTH,
    scale: float = defaults.POISSON_SCALE,
    linear_fit: bool = False,
    trim_quantile: float = defaults.TRIM_QUANTILE,
    orient_k: int = defaults.ORIENT_K,
    min_piece_fraction: float = defaults.MIN_PIECE_FRACTION,
    threads: int = defaults.POISSON_THREADS,
    on_stage: Callable[[str], None] | None = None,
) -> Reconstruction:
    """Reconstruct a triangle mesh from points (N, 3): normals, Poisson, trim, clean.

    normals: (N, 3) oriented normals to use as they are (unit length not required), or
    None to estimate and orient them (`estimate_normals`, `orient_normals` with
    ``orient_k``). depth, scale, linear_fit, threads: `poisson_surface`. trim_quantile:
    `trim_low_density` (0 disables). min_piece_fraction: `remove_small_pieces`.
    on_stage(name) is called as each stage starts (for progress display).
    A cloud far from the origin for its size (defaults.RECONSTRUCT_CENTRE_DIAGONALS:
    georeferenced scans) is moved to the origin for normals and Poisson; the vertices come
    back in its own coordinates.
    Raises InputError for clouds with no surface (`check_surface_points`) or bad options,
    PuupError when Poisson or trimming leaves no faces.
    """
    points = check_points(points, **_POINTS)
    validate_poisson_options(depth=depth, scale=scale, trim_quantile=trim_quantile, orient_k=orient_k, threads=threads)
    check_surface_points(points)
    # Georeferenced clouds are meshed at the origin (see defaults.RECONSTRUCT_CENTRE_DIAGONALS).
    low, high = points.min(axis=0), points.max(axis=0)
    centre = (low + high) / 2
    far = np.linalg.norm(centre) > defaults.RECONSTRUCT_CENTRE_DIAGONALS * np.linalg.norm(high - low)
    if far:
        points = points - centre
    marks: list[tuple[str, float]] = []  # (stage key, start time)

    def stage(name: str, key: str) -> None:
        marks.append((key, time.perf_counter()))
        if on_stage is not None:
            on_stage(name)

    if normals is None:
        stage("estimating normals", "normals")
        raw = estimate_normals(points)
        stage(f"orienting normals (k={orient_k})", "orient")
        oriented = orient_normals(points, raw, k=orient_k)
        normals_used, source, method, note = oriented.normals, "estimated", oriented.method, oriented.note
    else:
        normals_used = check_points(normals, name="normals", **_POINTS)
        if normals_used.shape != points.shape:
            raise ValueError(f"normals must have the shape of points {points.shape}, got {normals_used.shape}")
        source, method, note = "file", "file", None
    stage(f"Poisson reconstruction (depth {depth})", "poisson")
    surface = poisson_surface(points, normals_used, depth=depth, scale=scale, linear_fit=linear_fit, threads=threads)
    stage(f"trimming low-density vertices (quantile {trim_quantile:g})", "trim")
    vertices, faces = trim_low_density(surface.vertices, surface.faces, surface.densities, quantile=trim_quantile)
    if len(faces) == 0:
        raise PuupError(f"--trim-quantile {trim_quantile:g} removed the whole surface; lower it or pass 0")
    trimmed = len(surface.vertices) - len(vertices)
    stage("removing small pieces", "clean")
    vertices, faces, removed = remove_small_pieces(vertices, faces, min_fraction=min_piece_fraction)
    vertices, faces = merge_duplicate_vertices(vertices, faces)
    if far:
        vertices = vertices + centre
    watertight = is_watertight(faces)
    marks.append(("end", time.perf_counter()))
    seconds = {key: end - start for (key, start), (_, end) in zip(marks, marks[1:])}
    return Reconstruction(
        vertices, faces, watertight, source, method, note,
        poisson_vertices=len(surface.vertices), trimmed_vertices=trimmed, removed_pieces=removed, seconds=seconds,
    )  # fmt: skip


# ----------------------------------------------------------------------------- files


def default_mesh_path(input_path: str | Path) -> Path:
    """``scan.pcd`` -> ``scan_mesh.ply`` beside it."""
    input_path = Path(input_path)
    return input_path.with_name(f"{input_path.stem}_mesh.ply")


@dataclass
class FileReconstruction:
    """What `reconstruct_file` did: the written ``path``, the points it read
    (``input_points``, ``dropped_nonfinite``), the `Reconstruction` and total ``seconds``."""

    path: Path
    input_points: int
    dropped_nonfinite: int
    reconstruction: Reconstruction
    seconds: float

    def summary(self) -> str:
        """``Wrote x.ply (12,345 vertices, 24,680 faces, watertight, 3.2 s)``."""
        r = self.reconstruction
        tight = "watertight" if r.watertight else "not watertight"
        return f"Wrote {self.path} ({len(r.vertices):,} vertices, {len(r.faces):,} faces, {tight}, {self.seconds:.1f} s)"

    def as_dict(self) -> dict:
        """JSON-ready summary (no arrays)."""
        r = self.reconstruction
        return {
            "output": str(self.path), "input_points": self.input_points, "dropped_nonfinite": self.dropped_nonfinite,
            "vertices": len(r.vertices), "faces": len(r.faces), "watertight": r.watertight, "normals": r.normals,
            "orientation": r.orientation, "orientation_note": r.orientation_note,
            "poisson_vertices": r.poisson_vertices, "trimmed_vertices": r.trimmed_vertices,
            "removed_pieces": r.removed_pieces, "stage_seconds": r.seconds, "seconds": self.seconds,
        }  # fmt: skip


def reconstruct_file(
    input_path: str | Path,
    output_path: str | Path | None = None,
    *,
    force: bool = False,
    normals: NormalsMode = "estimate",
    depth: int = defaults.POISSON_DEPTH,
    scale: float = defaults.POISSON_SCALE,
    linear_fit: bool = False,
    trim_quantile: float = defaults.TRIM_QUANTILE,
    orient_k: int = defaults.ORIENT_K,
    threads: int = defaults.POISSON_THREADS,
    on_stage: Callable[[str], None] | None = None,
) -> FileReconstruction:
    """Read a point file, reconstruct a mesh (`reconstruct_points`) and write it.

    output_path: .ply, .obj or .stl [default: `default_mesh_path`]. normals: "estimate"
    (and orient) or "keep" the file's. Everything that can be checked before the work is
    checked first, so bad options or files (InputError, exit 2) never leave an output file.
    """
    input_path = Path(input_path)
    if normals not in NORMALS_MODES:
        import difflib

        close = difflib.get_close_matches(str(normals), NORMALS_MODES, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise InputError(f"--normals must be one of {', '.join(NORMALS_MODES)}, got {normals!r}{hint}")
    validate_poisson_options(depth=depth, scale=scale, trim_quantile=trim_quantile, orient_k=orient_k, threads=threads)
    out = Path(output_path) if output_path is not None else default_mesh_path(input_path)
    check_mesh_output(out, force=force)
    if out.exists() and input_path.exists() and out.resolve() == input_path.resolve():
        raise InputError(f"output {out} is the input file; choose another -o")
    t0 = time.perf_counter()
    check_point_input(input_path)
    point_format(input_path)
    if on_stage is not None:
        on_stage(f"reading {input_path.name}")
    cloud = read_points(input_path)
    file_normals = None
    if normals == "keep":
        file_normals = cloud.attributes.get("normals")
        if file_normals is None:
            raise InputError(f"{input_path} has no normals; use --normals estimate")
        file_normals = file_normals.astype(np.float64)
        bad = ~(np.isfinite(file_normals).all(axis=1) & (np.linalg.norm(file_normals, axis=1) > 0))
        if bad.any():
            raise InputError(
                f"{input_path} has {int(bad.sum()):,} zero or non-finite normals; use --normals estimate"
            )
    result = reconstruct_points(
        cloud.points, normals=file_normals, depth=depth, scale=scale, linear_fit=linear_fit,
        trim_quantile=trim_quantile, orient_k=orient_k, threads=threads, on_stage=on_stage,
    )  # fmt: skip
    if on_stage is not None:
        on_stage(f"writing {out.name}")
    t_write = time.perf_counter()
    written = write_mesh(out, result.vertices, result.faces, force=force)
    result.seconds["write"] = time.perf_counter() - t_write
    return FileReconstruction(written, len(cloud.points), cloud.n_dropped, result, time.perf_counter() - t0)
