"""Point samples of triangle meshes: uniform by area, and Poisson-disk-like by FPS.

Used to build evaluation inputs and ground truths (the PU-GAN protocol: 2048 Poisson-disk
points in, 8192 out) for `puup eval`, training validation and the benchmarks.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from puup.checks import check_mesh
from puup.geometry import bbox_unit_sphere, sample_farthest_points

# Dense uniform candidates per Poisson-disk point kept: FPS over 10x as many candidates
# gives a spacing within a few percent of a true maximal Poisson-disk set.
POISSON_CANDIDATE_FACTOR = 10


class SurfaceSample(NamedTuple):
    """``points: (N, 3) float64`` on the surface; ``face_index: (N,) int64`` the triangle each lies on."""

    points: np.ndarray
    face_index: np.ndarray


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
    vertices, faces = check_mesh(vertices, faces)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    corners = vertices[faces]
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
    """Centre on the bounding-box centre and scale the farthest vertex to distance 1
    (`puup.geometry.bbox_unit_sphere`): ``vertices (V, 3)`` float -> ``(V, 3) float64``."""
    v = np.asarray(vertices, np.float64)
    return bbox_unit_sphere(v).apply(v)
