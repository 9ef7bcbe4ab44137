"""Pure geometric functions on point sets: FPS, kNN, unit-sphere normalisation.

Points are ``(N, 3)`` arrays; float64 unless a docstring says otherwise. Indices are
int64. Distances are Euclidean (not squared) unless stated.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from puup import defaults

# Below this many candidates the exact O(N*M) FPS is cheap enough and bucket FPS
# cannot build its tree (it needs 2**h <= N).
EXACT_FPS_MAX_POINTS = 4096


def _check_points(points: np.ndarray, name: str = "points") -> None:
    if not isinstance(points, np.ndarray) or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {getattr(points, 'shape', type(points))}")


def sample_farthest_points(points: np.ndarray, k: int, *, start: int = 0, exact: bool | None = None) -> np.ndarray:
    """Farthest point sampling: indices of `k` points, each farthest from those before.

    points: (N, 3) float; coordinates are centred and cast to float32 for the search (the
    choice of points, not their values, is returned). start: index of the first point.
    exact: True runs the exact O(N*k) algorithm (returns points in FPS order, so every
    prefix is an FPS set); False uses fpsample's bucket FPS (QuickFPS, O(N log N) in
    practice, an unordered set); None picks exact for N <= EXACT_FPS_MAX_POINTS.
    Returns idx: (k,) int64, distinct, into points. Deterministic for a given input.
    """
    import fpsample

    _check_points(points)
    n = len(points)
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}], got {k}")
    if not 0 <= start < n:
        raise ValueError(f"start must be in [0, {n}), got {start}")
    if k == n and exact is not True:
        return np.arange(n, dtype=np.int64)
    pts = np.ascontiguousarray(points - points.mean(0), dtype=np.float32)
    if exact is None:
        exact = n <= EXACT_FPS_MAX_POINTS
    if exact:
        idx = fpsample.fps_sampling(pts, k, start_idx=start)
    else:
        h = int(min(defaults.FPS_BUCKET_HEIGHT, np.floor(np.log2(n))))
        idx = fpsample.bucket_fps_kdline_sampling(pts, k, h=h, start_idx=start)
    return idx.astype(np.int64)


def sample_farthest_points_naive(points: np.ndarray, k: int, *, start: int = 0) -> np.ndarray:
    """Reference FPS: plain numpy loop, O(N*k), ties broken by the lowest index."""
    _check_points(points)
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


def knn_points(points: np.ndarray, queries: np.ndarray, k: int, *, workers: int = 1) -> KNN:
    """The k nearest points of each query, sorted by distance (cKDTree, exact)."""
    from scipy.spatial import cKDTree

    _check_points(points)
    _check_points(queries, "queries")
    if not 1 <= k <= len(points):
        raise ValueError(f"k must be in [1, {len(points)}], got {k}")
    d, i = cKDTree(points).query(queries, k=k, workers=workers)
    if k == 1:
        d, i = d[:, None], i[:, None]
    return KNN(d, i.astype(np.int64))


class Normalised(NamedTuple):
    """Patches in the unit sphere: ``points (B, P, 3) float32``, ``centers (B, 3)`` and
    ``scales (B,)`` float64 such that original = points * scale + center."""

    points: np.ndarray
    centers: np.ndarray
    scales: np.ndarray


def normalise_patches(patches: np.ndarray) -> Normalised:
    """Centre each patch on its centroid and scale its farthest point to distance 1.

    patches: (B, P, 3) float64 in input units. The subtraction happens in float64, so
    georeferenced coordinates keep their precision; the result is cast to float32.
    Raises ValueError for a patch whose points all coincide.
    """
    if patches.ndim != 3 or patches.shape[2] != 3:
        raise ValueError(f"patches must have shape (B, P, 3), got {patches.shape}")
    centers = patches.mean(axis=1)
    rel = patches - centers[:, None]
    scales = np.linalg.norm(rel, axis=2).max(axis=1)
    if (scales <= defaults.MIN_PATCH_RADIUS).any():
        raise ValueError("a patch has all its points at one location; remove duplicate points")
    return Normalised((rel / scales[:, None, None]).astype(np.float32), centers, scales)


def denormalise_patches(points: np.ndarray, centers: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Inverse of `normalise_patches`: (B, M, 3) float32 -> (B, M, 3) float64 input units."""
    return points.astype(np.float64) * scales[:, None, None] + centers[:, None]
