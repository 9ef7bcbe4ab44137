"""Point samples of triangle meshes: uniform by area, and Poisson-disk-like by FPS.

Used to build evaluation inputs and ground truths (the PU-GAN protocol: 2048 Poisson-disk
points in, 8192 out) for `puup eval`, training validation and the benchmarks.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from puup.geometry import sample_farthest_points

# Dense uniform candidates per Poisson-disk point kept: FPS over 10x as many candidates
# gives a spacing within a few percent of a true maximal Poisson-disk set.
POISSON_CANDIDATE_FACTOR = 10


class SurfaceSample(NamedTuple):
    """``points: (N, 3) float64`` on the surface; ``face_index: (N,) int64`` the triangle each lies on."""

    points: np.ndarray
    face_index: np.ndarray


def check_mesh_arrays(vertices: np.ndarray, faces: np.ndarray) -> None:
    """Raise ValueError/TypeError unless ``vertices (V, 3)`` and ``faces (F >= 1, 3)`` integer indices match."""
    if not isinstance(vertices, np.ndarray) or vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be an array of shape (V, 3), got {getattr(vertices, 'shape', type(vertices))}")
    if not isinstance(faces, np.ndarray) or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be an array of shape (F, 3), got {getattr(faces, 'shape', type(faces))}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise TypeError(f"faces must hold integer vertex indices, got dtype {faces.dtype}")
    if len(faces) == 0:
        raise ValueError("faces is empty; a mesh needs at least one triangle")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"faces index outside [0, {len(vertices)}): min {faces.min()}, max {faces.max()}")


def corner_areas(corners: np.ndarray) -> np.ndarray:
    """``corners: (T, 3, 3)`` triangle soup -> ``(T,) float64`` areas."""
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return 0.5 * np.linalg.norm(cross, axis=1)


def sample_in_triangles(corners: np.ndarray, cumulative_area: np.ndarray, n: int, rng: np.random.Generator):
    """Area-uniform samples in a triangle soup.

    ``corners: (T, 3, 3) float64``, ``cumulative_area: (T,) float64`` -> points
    ``(n, 3) float64`` and the ``(n,) int64`` triangle each lies in.
    """
    tri = np.searchsorted(cumulative_area, rng.random(n) * cumulative_area[-1], side="right")
    tri = np.minimum(tri, len(corners) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a = corners[tri, 0]
    points = a + u[:, None] * (corners[tri, 1] - a) + v[:, None] * (corners[tri, 2] - a)
    return points, tri.astype(np.int64)


def sample_surface_points(vertices: np.ndarray, faces: np.ndarray, n: int, *, rng: np.random.Generator) -> SurfaceSample:
    """Draw ``n`` points uniformly by area on a triangle mesh.

    ``vertices: (V, 3)`` float (converted to float64), ``faces: (F, 3)`` integer indices.
    Returns points ``(n, 3) float64`` and the ``(n,) int64`` face each lies on.
    """
    check_mesh_arrays(np.asarray(vertices), faces)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    corners = np.asarray(vertices, dtype=np.float64)[faces]
    cumulative = np.cumsum(corner_areas(corners))
    if not cumulative[-1] > 0:
        raise ValueError("mesh has zero surface area")
    points, tri = sample_in_triangles(corners, cumulative, int(n), rng)
    return SurfaceSample(points, tri)


def sample_poisson_disk(vertices: np.ndarray, faces: np.ndarray, n: int, *, rng: np.random.Generator) -> np.ndarray:
    """``n`` evenly spaced surface points: FPS over POISSON_CANDIDATE_FACTOR * n uniform
    candidates (every kept point is at least the final FPS spacing from the others).
    Returns ``(n, 3) float64``."""
    dense = sample_surface_points(vertices, faces, POISSON_CANDIDATE_FACTOR * n, rng=rng).points
    return dense[sample_farthest_points(dense, n, start=0, exact=False)]


def normalise_mesh_vertices(vertices: np.ndarray) -> np.ndarray:
    """Centre on the bounding-box centre and scale the farthest vertex to distance 1."""
    v = np.asarray(vertices, np.float64)
    v = v - (v.min(0) + v.max(0)) / 2
    return v / np.linalg.norm(v, axis=1).max()
