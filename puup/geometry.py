"""Pure geometric functions on point sets: FPS, kNN, spatial order, unit-sphere normalisation.

Points are ``(N, 3)`` arrays; float64 unless a docstring says otherwise. Indices are
int64. Distances are Euclidean (not squared) unless stated. Two unit spheres are in use,
each defined once here: about the centroid (`centroid_unit_sphere`: patches, PU-GAN's
point clouds) and about the bounding-box centre (`bbox_unit_sphere`: whole meshes).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from puup import defaults
from puup.checks import check_points, check_shape

# Below this many candidates the exact O(N*M) FPS is cheap enough and bucket FPS
# cannot build its tree (it needs 2**h <= N).
EXACT_FPS_MAX_POINTS = 4096


def sample_farthest_points(
    points: np.ndarray,
    k: int,
    *,
    start: int = 0,
    exact: bool | None = None,
    bucket_height: int | None = None,
    centre: bool = True,
    compiled: bool = False,
) -> np.ndarray:
    """Farthest point sampling: indices of `k` points, each farthest from those before.

    points: (N, 3) float; coordinates are cast to float32 for the search (the choice of
    points, not their values, is returned). start: index of the first point.
    exact: True runs the exact O(N*k) algorithm (returns points in FPS order, so every
    prefix is an FPS set); False uses fpsample's bucket FPS (QuickFPS, O(N log N) in
    practice, an unordered set); None picks exact for N <= EXACT_FPS_MAX_POINTS, and for
    k == N returns every index in order without a search.
    bucket_height: the bucket FPS tree height (2**h <= N); None takes
    min(defaults.FPS_BUCKET_HEIGHT, floor(log2 N)).
    centre: subtract the mean before the float32 cast, so georeferenced coordinates keep
    their precision; False casts the coordinates as they are (training's patches, already
    in the unit sphere, keep the points they were built with).
    compiled: run the exact search as `puup.kernels.farthest_point_order` (the same indices;
    it releases the GIL, so several patches can be ordered at once) instead of fpsample.
    Returns idx: (k,) int64, distinct, into points. Deterministic for a given input.
    """
    import fpsample

    check_points(points)
    n = len(points)
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}], got {k}")
    if not 0 <= start < n:
        raise ValueError(f"start must be in [0, {n}), got {start}")
    if k == n and exact is None:
        return np.arange(n, dtype=np.int64)
    pts = np.ascontiguousarray(points - points.mean(0) if centre else points, dtype=np.float32)
    if exact is None:
        exact = n <= EXACT_FPS_MAX_POINTS
    if exact and compiled:
        from puup import kernels

        idx = kernels.farthest_point_order(pts, k, start)
    elif exact:
        idx = fpsample.fps_sampling(pts, k, start_idx=start)
    else:
        h = bucket_height if bucket_height is not None else int(min(defaults.FPS_BUCKET_HEIGHT, np.floor(np.log2(n))))
        idx = fpsample.bucket_fps_kdline_sampling(pts, k, h=h, start_idx=start)
    return idx.astype(np.int64)


def sample_farthest_points_naive(points: np.ndarray, k: int, *, start: int = 0) -> np.ndarray:
    """Reference FPS: plain numpy loop, O(N*k), ties broken by the lowest index."""
    check_points(points)
    idx = np.empty(k, np.int64)
    idx[0] = start
    d = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(points - points[idx[i]], axis=1))
    return idx


class KNN(NamedTuple):
    """Nearest neighbours: ``dists (Q, k) float64`` Euclidean, ``idx (Q, k) int64``."""

    dists: np.ndarray
    idx: np.ndarray


def knn_points(points: np.ndarray, queries: np.ndarray, k: int, *, workers: int = 1, tree=None) -> KNN:
    """The k nearest points of each query, sorted by distance (cKDTree, exact).

    tree: a ``scipy.spatial.cKDTree`` of ``points`` to reuse (building one over 1M points
    takes ~0.3 s, so callers that query the same points repeatedly pass it).
    """
    from scipy.spatial import cKDTree

    check_points(points)
    check_points(queries, name="queries")
    if not 1 <= k <= len(points):
        raise ValueError(f"k must be in [1, {len(points)}], got {k}")
    if tree is not None and tree.n != len(points):
        raise ValueError(f"tree holds {tree.n} points but points has {len(points)}; build it from points")
    d, i = (tree if tree is not None else cKDTree(points)).query(queries, k=k, workers=workers)
    if k == 1:
        d, i = d[:, None], i[:, None]
    return KNN(d, i.astype(np.int64))


# ----------------------------------------------------------------------------- spatial order

# Bits per axis of the Morton (Z-order) code of `order_points_spatially`: 3 x 21 = 63 bits of a uint64, a grid of
# 2**21 cells per axis, finer than any spacing a cloud of up to ~10**12 points can have.
MORTON_BITS = 21
# (shift, mask) steps that spread the low 21 bits of a uint64 three apart (bit i moves to bit 3 i).
_MORTON_SPREAD = ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F), (4, 0x10C30C30C30C30C3),
                  (2, 0x1249249249249249))


def _morton_cells(points: np.ndarray) -> np.ndarray:
    """Each point's cell (N, 3) uint64 in [0, 2**MORTON_BITS) on the grid over the points' bounding cube
    (finite points; divided by the cube's side first, so that a subnormal side cannot overflow)."""
    lo = points.min(axis=0)
    span = float(np.ptp(points, axis=0).max())
    frac = (points - lo) / span if span > 0 else np.zeros_like(points)
    top = 2**MORTON_BITS - 1
    return np.minimum(frac * top, top).astype(np.uint64)


def morton_codes(points: np.ndarray) -> np.ndarray:
    """Morton (Z-order) codes (N,) uint64 of points (N, 3) float: the bits of each point's
    cell on a 2**MORTON_BITS grid over the points' bounding cube, interleaved x, y, z from
    the lowest bit. Points close in space mostly get close codes. ValueError on non-finite
    coordinates."""
    points = check_points(points, dtype=np.float64, finite=True)
    if len(points) == 0:
        return np.zeros(0, np.uint64)
    cells = _morton_cells(points)
    code = np.zeros(len(cells), np.uint64)
    for axis in range(3):
        v = cells[:, axis].copy()
        for shift, mask in _MORTON_SPREAD:
            v = (v | (v << np.uint64(shift))) & np.uint64(mask)
        code |= v << np.uint64(axis)
    return code


def morton_codes_naive(points: np.ndarray) -> np.ndarray:
    """Reference for morton_codes: bit by bit, one point at a time."""
    cells = _morton_cells(np.asarray(points, np.float64))
    out = np.zeros(len(cells), np.uint64)
    for n, cell in enumerate(cells):
        code = 0
        for bit in range(MORTON_BITS):
            for axis in range(3):
                code |= ((int(cell[axis]) >> bit) & 1) << (3 * bit + axis)
        out[n] = code
    return out


def order_points_spatially(points: np.ndarray) -> np.ndarray:
    """A permutation (N,) int64 of points (N, 3) float that puts them in Morton order (ties in
    index order): in that order, neighbours in space are mostly neighbours in memory, which
    makes k-d tree builds and queries over them faster (1M points: their 11 nearest
    neighbours each in 0.8 s instead of 1.6 s in random order)."""
    return np.argsort(morton_codes(points), kind="stable")


# ----------------------------------------------------------------------------- unit spheres


class UnitSphere(NamedTuple):
    """A similarity taking a shape into the unit sphere: ``x' = (x - centre) / radius``.

    ``centre (..., 3) float64`` and ``radius (...)`` float64 (a float for one shape),
    in the shape's units; leading axes hold one sphere per shape of a batch.
    """

    centre: np.ndarray
    radius: float | np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``points (..., M, 3)`` -> ``(..., M, 3) float64`` in the sphere."""
        return (points - np.asarray(self.centre)[..., None, :]) / np.asarray(self.radius)[..., None, None]


def centroid_unit_sphere(points: np.ndarray) -> UnitSphere:
    """The sphere about the centroid of ``points (..., N, 3)`` float64 through its farthest point.

    PU-GAN/PU-GCN's ``normalize_point_cloud`` and the normalisation of every patch the
    network sees. Returns UnitSphere(``centre (..., 3)``, ``radius (...)``); a radius of 0
    (all points at one location) is left to the caller to refuse.
    """
    centre = points.mean(axis=-2)
    radius = np.linalg.norm(points - centre[..., None, :], axis=-1).max(axis=-1)
    return UnitSphere(centre, radius)


def bbox_unit_sphere(points: np.ndarray) -> UnitSphere:
    """The sphere about the bounding-box centre of ``points (N, 3)`` float64 through its farthest point.

    How whole meshes are brought into the unit sphere (training meshes, benchmark shapes).
    Returns UnitSphere(``centre (3,)``, ``radius`` float); a radius of 0 is left to the caller.
    """
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    return UnitSphere(centre, float(np.linalg.norm(points - centre, axis=1).max()))


class Normalised(NamedTuple):
    """Patches in the unit sphere: ``points (B, P, 3) float32``, ``centres (B, 3)`` and
    ``scales (B,)`` float64 such that original = points * scale + centre."""

    points: np.ndarray
    centres: np.ndarray
    scales: np.ndarray


def normalise_patches(patches: np.ndarray, scale_rows: int | None = None) -> Normalised:
    """Centre each patch on its centroid and scale its farthest point to distance 1.

    patches: (B, P, 3) float64 in input units (`centroid_unit_sphere` of each). The
    subtraction happens in float64, so georeferenced coordinates keep their precision; the
    result is cast to float32. Raises ValueError for a patch whose points all coincide.
    scale_rows: take the centre and scale from the first ``scale_rows`` rows only (a wide
    patch, whose first rows are the model's patch_size points nearest its seed: they fill
    the unit sphere and the rest lie outside it); None: from all rows.
    """
    check_shape(patches, ("B", "P", 3), name="patches")
    sphere = centroid_unit_sphere(patches if scale_rows is None else patches[:, :scale_rows])
    if (sphere.radius <= defaults.MIN_PATCH_RADIUS).any():
        raise ValueError("a patch has all its points at one location; remove duplicate points")
    return Normalised(sphere.apply(patches).astype(np.float32), sphere.centre, sphere.radius)


def denormalise_patches(points: np.ndarray, centres: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Inverse of `normalise_patches`: (B, M, 3) float32 -> (B, M, 3) float64 input units."""
    return points.astype(np.float64) * scales[:, None, None] + centres[:, None]
