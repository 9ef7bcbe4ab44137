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
    """``points (n, 3) float64`` on the mesh and the ``faces (n,) int64`` they lie on."""

    points: np.ndarray
    faces: np.ndarray


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Areas of the faces: ``(F,) float64``."""
    c = np.asarray(vertices, np.float64)[faces]
    return 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)


def sample_surface_points(vertices: np.ndarray, faces: np.ndarray, n: int, *, rng: np.random.Generator) -> SurfaceSample:
    """``n`` points uniformly by area on a mesh (``vertices (V, 3)``, ``faces (F, 3)`` int)."""
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {faces.shape}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    corners = np.asarray(vertices, np.float64)[faces]
    cumulative = np.cumsum(triangle_areas(vertices, faces))
    if not cumulative[-1] > 0:
        raise ValueError("mesh has zero surface area")
    tri = np.minimum(np.searchsorted(cumulative, rng.random(n) * cumulative[-1], side="right"), len(faces) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a = corners[tri, 0]
    pts = a + u[:, None] * (corners[tri, 1] - a) + v[:, None] * (corners[tri, 2] - a)
    return SurfaceSample(pts, tri.astype(np.int64))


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
