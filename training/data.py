"""Training data: geodesic surface patches cut from meshes, cached, and sampled into batches.

The pipeline follows PU-Net (Yu et al., CVPR 2018, section 4.1):

1. Each mesh is normalised: centred at its bounding-box centre and scaled so the farthest
   vertex lies at distance 1 (it then fits the unit sphere about that centre; this is not
   the minimal enclosing sphere). Patch radii below are in these units.
2. Seeds are drawn uniformly by area on the surface. Around each seed a patch of geodesic
   radius ``d`` (drawn per patch from ``PatchConfig.radii``) is grown.
3. Geodesic distance is measured on a k-nearest-neighbour graph of a dense, uniform
   surface sample (edge weight = Euclidean length), by Dijkstra from the seed, restricted
   to the Euclidean ball of radius ``d`` (a path of length <= d never leaves that ball, so
   the restriction is exact for the graph). Long triangle edges do not matter because the
   sample is drawn from the triangles themselves, after splitting large triangles so that
   the candidate region hugs the ball. Graph edges whose face normals turn by more than
   ``max_normal_turn_deg`` are dropped, so the walk does not jump between the two sides
   of a thin wall. Graph paths zig-zag, so the graph distance overestimates the true
   geodesic by a few percent: balls come out slightly smaller than ``d``.
4. The ground truth of a patch is ``gt_points`` points picked from the candidates inside
   the ball by farthest point sampling (fpsample). FPS over a random dense candidate set
   (about ``candidate_factor`` times more points than kept) is our Poisson-disk
   approximation: every kept point is at least the final FPS spacing from all others.
5. Each patch is normalised by itself (centroid to the origin, farthest point at radius 1)
   and stored as float32 in ``<cache_dir>/patches-<hash>.npz``; the hash covers the file
   names, their content (sha256) and every patch setting.

At training time :class:`PatchSampler` draws a fresh ``1/rate`` subset of each gt patch
as input, orders it by farthest point sampling (the model contract: the first ``k``
input points are an FPS set of size ``k``), augments input and gt identically and
re-normalises both by the input's centroid and farthest-point radius — the same
normalisation ``puup`` applies to input patches at inference time.

Every setting named here is a field of :class:`training.config.PatchConfig` (patch
building) or :class:`training.config.SamplerConfig` (batches), with its reason.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from puup.checks import check_mesh, check_points, check_shape
from puup.defaults import MIN_PATCH_RADIUS
from puup.errors import InputError
from puup.geometry import bbox_unit_sphere, centroid_unit_sphere, sample_farthest_points
from puup.io import MESH_SUFFIXES
from puup.sampling import SurfaceSample, sample_surface_points  # noqa: F401 - part of this module's API
from puup.sampling import corner_areas as _triangle_areas
from puup.sampling import sample_in_triangles as _sample_in_triangles
from training.config import PATCH_FPS_BUCKET_HEIGHT, DenoisedConfig, PatchConfig, SamplerConfig

logger = logging.getLogger(__name__)

# Bump when the cache layout or the patch algorithm changes, so old caches are not reused.
PATCH_CACHE_VERSION = 1
# The same for the denoised pairs (build_denoised_pairs).
PAIR_CACHE_VERSION = 1


class SkippedFile(NamedTuple):
    """A mesh file that yielded no patches: ``path`` and a one-line ``reason``."""

    path: Path
    reason: str


class PatchSet(NamedTuple):
    """Ground-truth patches of a mesh folder.

    ``patches: (P, gt_points, 3) float32``, each normalised by itself (centroid at the
    origin, farthest point at radius 1); ``mesh_index: (P,) int64`` indices into
    ``mesh_names``; ``radius: (P,) float32`` the geodesic radius used (normalised-mesh
    units, after any growth); ``skipped``: files that gave no patches and why;
    ``cache_path``: the ``.npz`` file (None when not cached); ``from_cache``: whether it
    was loaded rather than built.
    """

    patches: np.ndarray
    mesh_index: np.ndarray
    radius: np.ndarray
    mesh_names: tuple[str, ...]
    skipped: tuple[SkippedFile, ...]
    cache_path: Path | None
    from_cache: bool


class NormalisedMesh(NamedTuple):
    """A mesh normalised to the unit sphere about its bounding-box centre.

    ``vertices: (V, 3) float64`` equal to ``(original - centre) / scale``;
    ``centre: (3,) float64``; ``scale: float``.
    """

    vertices: np.ndarray
    centre: np.ndarray
    scale: float


class GeodesicBall(NamedTuple):
    """Points within a geodesic radius.

    ``index: (K,) int64`` sorted indices of those points; ``distance: (K,) float64`` their
    graph distances from the source (Euclidean edge lengths, not squared).
    """

    index: np.ndarray
    distance: np.ndarray


class Batch(NamedTuple):
    """A training or validation batch, normalised jointly by the inputs' centroid and radius.

    ``inputs: (B, n_in, 3) float32`` FPS-ordered; ``gts: (B, gt_points, 3) float32``.
    """

    inputs: np.ndarray
    gts: np.ndarray


class NormalisedPair(NamedTuple):
    """Input and gt patches normalised jointly, with what undoes it (all float64).

    ``inputs: (B, n, 3)``, ``gts: (B, m, 3)``; the inputs' ``centroid: (B, 1, 3)`` and
    farthest-point ``radius: (B, 1, 1)``, so that ``original = x * radius + centroid``.
    """

    inputs: np.ndarray
    gts: np.ndarray
    centroid: np.ndarray
    radius: np.ndarray


# --- geometry -----------------------------------------------------------------------------


def normalise_mesh(vertices: np.ndarray) -> NormalisedMesh:
    """Centre vertices at their bounding-box centre and scale the farthest vertex to distance 1
    (`puup.geometry.bbox_unit_sphere`).

    ``vertices: (V, 3)`` any float dtype, converted to float64. Raises ValueError when all
    vertices coincide.
    """
    vertices = check_points(vertices, name="vertices", dtype=np.float64)
    sphere = bbox_unit_sphere(vertices)
    if not sphere.radius > MIN_PATCH_RADIUS:
        raise ValueError(f"mesh is degenerate: all {len(vertices)} vertices coincide")
    return NormalisedMesh(sphere.apply(vertices), sphere.centre, sphere.radius)


def _face_normals(corners: np.ndarray) -> np.ndarray:
    """``corners (T, 3, 3)`` → unit normals ``(T, 3) float64`` (zero for degenerate triangles)."""
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    norm = np.linalg.norm(cross, axis=1, keepdims=True)
    return np.divide(cross, norm, out=np.zeros_like(cross), where=norm > 0)


def has_consistent_winding(faces: np.ndarray) -> bool:
    """True when no directed edge is used twice, i.e. neighbouring faces are wound the same way.

    ``faces: (F, 3)`` integer indices. Face normals are only comparable across a mesh
    whose winding is consistent, so the thin-wall normal test is used only then.
    """
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    keys = edges[:, 0] * (int(faces.max()) + 1) + edges[:, 1]
    return len(np.unique(keys)) == len(keys)


def refine_triangles(corners: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Bisect triangles at the midpoint of their longest edge until every edge is at most ``max_edge``.

    ``corners: (T, 3, 3) float64``. Returns the refined soup ``(T', 3, 3) float64`` and
    ``parent: (T',) int64`` the input triangle each came from. Longest-edge bisection
    keeps long, thin triangles from multiplying (a 1-to-4 split would). The result is a
    soup (it may have T-junctions), which is all area sampling needs.
    """
    if not max_edge > 0:
        raise ValueError(f"max_edge must be > 0, got {max_edge!r}")
    parent = np.arange(len(corners), dtype=np.int64)
    done_corners, done_parent = [], []
    while len(corners):
        edges = np.linalg.norm(corners - corners[:, [1, 2, 0]], axis=2)  # edge j runs from corner j to j+1
        longest = edges.argmax(axis=1)
        long = edges[np.arange(len(edges)), longest] > max_edge
        done_corners.append(corners[~long])
        done_parent.append(parent[~long])
        # Rotate each long triangle so its longest edge runs a -> b, then split it at that edge's midpoint.
        roll = (longest[long][:, None] + np.arange(3)) % 3
        a, b, c = np.moveaxis(np.take_along_axis(corners[long], roll[:, :, None], axis=1), 1, 0)
        mid = (a + b) / 2
        corners = np.concatenate([np.stack((a, mid, c), axis=1), np.stack((mid, b, c), axis=1)])
        parent = np.tile(parent[long], 2)
    return np.concatenate(done_corners), np.concatenate(done_parent)


def find_geodesic_ball(
    points: np.ndarray,
    radius: float,
    *,
    normals: np.ndarray | None = None,
    neighbours: int = PatchConfig.graph_neighbours,
    max_normal_turn_deg: float = PatchConfig.max_normal_turn_deg,
    source: int = 0,
) -> GeodesicBall:
    """Points within graph-geodesic ``radius`` of ``points[source]`` on a kNN graph.

    ``points: (N, 3)`` float, a dense surface sample (converted to float64); ``normals:
    (N, 3)`` unit face normals or None. The graph links each point to its ``neighbours``
    nearest points, weighted by Euclidean length (not squared); with normals, links whose
    normals turn by more than ``max_normal_turn_deg`` are dropped. Distances are exact
    Dijkstra distances on that graph, so they are >= the Euclidean distance.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    check_points(points)
    if normals is not None and normals.shape != points.shape:
        raise ValueError(f"normals must have the shape of points {points.shape}, got {normals.shape}")
    if not 0 <= source < len(points):
        raise ValueError(f"source must index points (0..{len(points) - 1}), got {source}")
    points = np.asarray(points, dtype=np.float64)
    k = min(neighbours, len(points) - 1)
    if k < 1:
        return GeodesicBall(np.array([source], dtype=np.int64), np.zeros(1))
    dist, nbr = cKDTree(points).query(points, k=k + 1)
    rows = np.repeat(np.arange(len(points)), k)
    cols, weight = nbr[:, 1:].ravel(), dist[:, 1:].ravel()
    keep = np.isfinite(weight)
    if normals is not None:
        keep &= np.einsum("ij,ij->i", normals[rows], normals[cols]) >= math.cos(math.radians(max_normal_turn_deg))
    # Coincident points give zero-weight edges, which csgraph reads as "no edge"; keep them tiny instead.
    weight = np.maximum(weight[keep], 1e-15)
    graph = csr_matrix((weight, (rows[keep], cols[keep])), shape=(len(points), len(points)))
    geodesic = dijkstra(graph, directed=False, indices=source, limit=radius)
    inside = np.flatnonzero(geodesic <= radius)
    return GeodesicBall(inside.astype(np.int64), geodesic[inside])


def normalise_points(points: np.ndarray) -> np.ndarray:
    """``points (N, 3)`` → float64 copy with centroid at the origin and farthest point at radius 1
    (`puup.geometry.centroid_unit_sphere`)."""
    points = check_points(points, dtype=np.float64)
    sphere = centroid_unit_sphere(points)
    if not sphere.radius > MIN_PATCH_RADIUS:
        raise ValueError(f"points are degenerate: all {len(points)} coincide")
    return sphere.apply(points)


# --- patch building -------------------------------------------------------------------------


class _PreparedMesh(NamedTuple):
    corners: np.ndarray  # (T, 3, 3) float64 refined soup, normalised mesh
    normals: np.ndarray | None  # (T, 3) float64 unit normals, or None when winding is inconsistent
    cumulative_area: np.ndarray  # (T,) float64
    centroids_tree: object  # cKDTree over the (T, 3) soup centroids
    max_corner_distance: float  # largest centroid-to-corner distance in the soup
    area: float


def _prepare_mesh(vertices: np.ndarray, faces: np.ndarray, settings: PatchConfig) -> _PreparedMesh:
    from scipy.spatial import cKDTree

    check_mesh(vertices, faces)
    normalised = normalise_mesh(vertices)
    corners = normalised.vertices[faces]
    areas = _triangle_areas(corners)
    if not areas.sum() > 0:
        raise ValueError("mesh has zero surface area")
    corners, corners_normals = corners[areas > 0], _face_normals(corners[areas > 0])
    corners, parent = refine_triangles(corners, settings.refine_edge_fraction * min(settings.radii))
    normals = corners_normals[parent] if has_consistent_winding(faces) else None
    if normals is None:
        logger.info("mesh winding is inconsistent; the geodesic graph will not test normals")
    centroids = corners.mean(axis=1)
    reach = float(np.linalg.norm(corners - centroids[:, None], axis=2).max())
    cumulative = np.cumsum(_triangle_areas(corners))
    return _PreparedMesh(corners, normals, cumulative, cKDTree(centroids), reach, float(cumulative[-1]))


def _extract_patch(mesh: _PreparedMesh, seed: np.ndarray, seed_tri: int, radius: float, settings, rng):
    """One patch around ``seed``: (gt_points, 3) float64 in mesh units, or None when the ball is too small."""
    near = np.asarray(mesh.centroids_tree.query_ball_point(seed, radius + mesh.max_corner_distance), dtype=np.int64)
    near = np.union1d(near, [seed_tri])
    corners = mesh.corners[near]
    cumulative = np.cumsum(_triangle_areas(corners))
    density = settings.candidate_factor * settings.gt_points / (math.pi * radius**2)
    n_raw = max(int(math.ceil(density * cumulative[-1])), settings.gt_points)
    points, tri = _sample_in_triangles(corners, cumulative, n_raw, rng)
    keep = np.linalg.norm(points - seed, axis=1) <= radius
    points = np.concatenate([seed[None], points[keep]])
    if len(points) <= settings.gt_points:
        return None
    normals = None
    if mesh.normals is not None:
        normals = np.concatenate([mesh.normals[[seed_tri]], mesh.normals[near[tri[keep]]]])
    ball = find_geodesic_ball(
        points,
        radius,
        normals=normals,
        neighbours=settings.graph_neighbours,
        max_normal_turn_deg=settings.max_normal_turn_deg,
        source=0,
    )
    if len(ball.index) < settings.gt_points:
        return None
    candidates = points[ball.index]  # ball.index is sorted, so the seed stays first
    picked = sample_farthest_points(
        candidates, settings.gt_points, start=0, exact=False, bucket_height=PATCH_FPS_BUCKET_HEIGHT, centre=False
    )
    return candidates[picked]


def build_mesh_patches(
    vertices: np.ndarray,
    faces: np.ndarray,
    settings: PatchConfig = PatchConfig(),
    *,
    rng: np.random.Generator,
    name: str = "mesh",
) -> tuple[np.ndarray, np.ndarray]:
    """Cut geodesic patches from one mesh (see the module docstring for the method).

    ``vertices: (V, 3)`` float (converted to float64), ``faces: (F, 3)`` integer indices.
    Returns ``patches: (P, gt_points, 3) float32``, each normalised by itself, and
    ``radius: (P,) float32`` the geodesic radius each was grown to (normalised-mesh
    units). P may be less than asked (down to 0) where balls stay too small even after
    growing, e.g. on tiny disconnected parts or narrow strips; ``name`` is for the log.
    """
    mesh = _prepare_mesh(vertices, faces, settings)
    if settings.patches_per_area is not None:
        count = max(1, round(settings.patches_per_area * mesh.area))
    else:
        count = settings.patches_per_mesh
    seeds, seed_tris = _sample_in_triangles(mesh.corners, mesh.cumulative_area, count, rng)
    radii = rng.choice(np.asarray(settings.radii), size=count)
    patches, used = [], []
    for seed, seed_tri, radius in zip(seeds, seed_tris, radii):
        for _ in range(settings.max_radius_growths + 1):
            patch = _extract_patch(mesh, seed, int(seed_tri), float(radius), settings, rng)
            if patch is not None:
                patches.append(normalise_points(patch).astype(np.float32))
                used.append(radius)
                break
            radius *= settings.radius_growth
    if len(patches) < count:
        logger.info("%s: %d of %d patches dropped, too little surface within the radius", name, count - len(patches), count)
    if not patches:
        return np.zeros((0, settings.gt_points, 3), np.float32), np.zeros(0, np.float32)
    return np.stack(patches), np.asarray(used, dtype=np.float32)


def _list_mesh_files(mesh_dir: Path) -> list[Path]:
    if not mesh_dir.is_dir():
        raise InputError(f"mesh folder {mesh_dir} does not exist; give a folder of OFF/OBJ/PLY/STL meshes")
    files = sorted(p for p in mesh_dir.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise InputError(f"mesh folder {mesh_dir} has no {'/'.join(MESH_SUFFIXES)} files")
    return files


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def patch_cache_key(files: list[Path], settings: PatchConfig, *, digests: list[str] | None = None) -> str:
    """sha256 hex digest over the cache version, the settings and each file's name and content sha256.

    ``digests``: the files' content sha256 hex digests when already computed.
    """
    if digests is None:
        digests = [_file_digest(p) for p in files]
    record = {
        "version": PATCH_CACHE_VERSION,
        "settings": json.loads(settings.to_json()),
        "files": [[p.name, d] for p, d in zip(files, digests)],
    }
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def _mesh_rng(seed: int, digest: str) -> np.random.Generator:
    # Seeded by the mesh's own content, so its patches do not depend on the other files in the folder.
    return np.random.default_rng([seed, int(digest[:16], 16)])


def _skipped_arrays(skipped) -> dict[str, np.ndarray]:
    """The skipped files as the two string arrays a cache file stores."""
    return {"skipped_paths": np.array([str(s.path) for s in skipped], dtype=str),
            "skipped_reasons": np.array([s.reason for s in skipped], dtype=str)}


def _skipped_from(data) -> tuple[SkippedFile, ...]:
    """The inverse of `_skipped_arrays` on a loaded cache file."""
    return tuple(SkippedFile(Path(p), r) for p, r in zip(data["skipped_paths"], data["skipped_reasons"]))


def _for_each_mesh(files: list[Path], digests: list[str], work, progress) -> tuple[list, list[SkippedFile]]:
    """``work(path, mesh, digest)`` on every mesh file, in order: a file that cannot be read, or
    whose work raises InputError or ValueError, is skipped, logged and listed.
    Returns the ``(path, result)`` of the others and the skipped files."""
    from puup.io import read_mesh

    done, skipped = [], []
    for i, (path, digest) in enumerate(zip(files, digests)):
        try:
            result = work(path, read_mesh(path), digest)
        except (InputError, ValueError) as exc:
            logger.warning("skipping %s: %s", path, exc)
            skipped.append(SkippedFile(path, str(exc)))
        else:
            done.append((path, result))
        if progress is not None:
            progress(i + 1, len(files), path.name)
    return done, skipped


def _load_cache(path: Path) -> PatchSet:
    with np.load(path, allow_pickle=False) as data:
        skipped = _skipped_from(data)
        return PatchSet(
            data["patches"],
            data["mesh_index"],
            data["radius"],
            tuple(str(n) for n in data["mesh_names"]),
            skipped,
            path,
            True,
        )


def _save_cache(path: Path, result: PatchSet, settings: PatchConfig) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    from puup.io import atomic_path

    # Written next to the target, then renamed, so a reader never sees half a file (.npz: savez adds none then).
    with atomic_path(path, suffix=".tmp.npz") as tmp:
        np.savez(
            tmp,
            patches=result.patches,
            mesh_index=result.mesh_index,
            radius=result.radius,
            mesh_names=np.array(result.mesh_names, dtype=str),
            **_skipped_arrays(result.skipped),
            settings=np.array(settings.to_json()),
        )


def build_patches(
    mesh_dir: str | Path,
    settings: PatchConfig = PatchConfig(),
    *,
    cache_dir: str | Path | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> PatchSet:
    """Cut geodesic ground-truth patches from every mesh in ``mesh_dir``, or load them from the cache.

    Files ending in .off/.obj/.ply/.stl (any case) directly in ``mesh_dir`` are used, in
    name order; others are ignored. A file that cannot be read, or yields no patch, is
    skipped, logged and listed in ``PatchSet.skipped``. With ``cache_dir`` the result is
    stored as ``<cache_dir>/patches-<key>.npz`` (key: :func:`patch_cache_key`) and loaded
    from there when the same files and settings come again. ``progress(done, total,
    name)`` is called after each mesh. Raises InputError when the folder has no mesh
    files or none of them gives a patch.
    """
    mesh_dir = Path(mesh_dir)
    files = _list_mesh_files(mesh_dir)
    digests = [_file_digest(p) for p in files]
    cache_path = None
    if cache_dir is not None:
        key = patch_cache_key(files, settings, digests=digests)
        cache_path = Path(cache_dir) / f"patches-{key[:20]}.npz"
        if cache_path.is_file():
            logger.info("loading %s", cache_path)
            return _load_cache(cache_path)

    def work(path: Path, mesh, digest: str):
        mesh_patches, mesh_radius = build_mesh_patches(mesh.vertices, mesh.faces, settings,
                                                       rng=_mesh_rng(settings.seed, digest), name=path.name)
        if len(mesh_patches) == 0:
            raise InputError(f"mesh file {path} gave no patch of {settings.gt_points} points; it is too small")
        logger.debug("%s: %d patches", path.name, len(mesh_patches))
        return mesh_patches, mesh_radius

    done, skipped = _for_each_mesh(files, digests, work, progress)
    patches, mesh_index, radius, names = [], [], [], []
    for path, (mesh_patches, mesh_radius) in done:
        patches.append(mesh_patches)
        radius.append(mesh_radius)
        mesh_index.append(np.full(len(mesh_patches), len(names), dtype=np.int64))
        names.append(path.name)
    if not patches:
        raise InputError(f"no mesh in {mesh_dir} gave a patch; {len(skipped)} skipped, see the log")
    result = PatchSet(
        np.concatenate(patches),
        np.concatenate(mesh_index),
        np.concatenate(radius),
        tuple(names),
        tuple(skipped),
        cache_path,
        False,
    )
    if cache_path is not None:
        _save_cache(cache_path, result, settings)
        logger.info("wrote %s (%d patches)", cache_path, len(result.patches))
    return result


class PairSet(NamedTuple):
    """Input and gt patches built together (`build_denoised_pairs`).

    ``inputs: (P, n_in, 3)`` and ``gts: (P, gt_points, 3)`` float32 in normalised-mesh
    units (each pair still to be normalised by its input, as at inference), ``mesh_index:
    (P,) int64`` into ``mesh_names``; ``noise: (C,)`` the noise level of every cloud drawn
    (fraction of the bounding-box diagonal) and ``kept: (C,) bool`` whether puup called it
    noisy (only those give pairs); ``skipped``, ``cache_path``, ``from_cache`` as in PatchSet.
    """

    inputs: np.ndarray
    gts: np.ndarray
    mesh_index: np.ndarray
    mesh_names: tuple[str, ...]
    noise: np.ndarray
    kept: np.ndarray
    skipped: tuple[SkippedFile, ...]
    cache_path: Path | None
    from_cache: bool


def _denoising_settings() -> dict:
    """The puup defaults the noisy path's denoising depends on: part of the pair cache key."""
    from puup import defaults

    names = ("NOISE_NEIGHBOURS", "NOISE_SAMPLE", "NOISE_QUANTILE", "NOISE_QUANTILE_PER_SIGMA", "NOISE_THRESHOLD",
             "COHERENCE_NEIGHBOURS", "NOISE_MAX_COHERENCE", "NOISY_DENOISE_SCALE", "NOISY_DENOISE_MIN_NEIGHBOURS",
             "NOISY_DENOISE_MAX_NEIGHBOURS", "NOISY_DENOISE_MOVE_SIGMAS", "DENOISE_RESIDUAL_SIGMAS", "SEED")
    return {n: getattr(defaults, n) for n in names}


def pair_cache_key(files: list[Path], settings: DenoisedConfig, n_in: int, gt_points: int, digests: list[str]) -> str:
    """sha256 hex digest over the pair cache version, the settings, the patch sizes, the
    noisy path's denoising defaults and each file's name and content sha256."""
    record = {
        "version": PAIR_CACHE_VERSION, "settings": json.loads(settings.to_json()), "n_in": n_in, "gt_points": gt_points,
        "denoising": _denoising_settings(), "files": [[p.name, d] for p, d in zip(files, digests)],
    }
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def denoise_as_puup(points: np.ndarray) -> np.ndarray | None:
    """``points`` as `puup.pipeline.upsample_points` (``denoise="auto"``) gives them to the
    noise-trained model: denoised with the noisy path's neighbours and move limit; None when
    puup would not call them noisy (they would go to the clean model as they are)."""
    from puup import defaults
    from puup.refine import denoise_points, estimate_noise, is_noisy, noisy_denoise_neighbours

    noise = estimate_noise(points)
    if not is_noisy(noise):
        return None
    k = noisy_denoise_neighbours(noise)
    return denoise_points(points, k=min(k, len(points) - 1), sigma=noise.sigma, move_sigmas=defaults.NOISY_DENOISE_MOVE_SIGMAS)


def mesh_denoised_pairs(vertices: np.ndarray, faces: np.ndarray, settings: DenoisedConfig, *, n_in: int, rate: int,
                        rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One mesh's pairs: ``settings.draws`` clouds of ``cloud_points`` Poisson-disk points of
    the normalised mesh, each with Gaussian noise of sigma p x its bounding-box diagonal (p
    uniform in ``settings.noise``), passed through `denoise_as_puup`; around
    ``patches_per_cloud`` random seeds of a cloud the input is its ``n_in`` denoised points
    nearest the seed in FPS order from the seed (a ball patch of the tiling), the gt the
    ``rate x n_in`` points of an independent clean ``rate x cloud_points`` sample nearest
    the same seed. Returns inputs, gts (float32), the clouds' levels and whether each was kept.
    """
    from scipy.spatial import cKDTree

    from puup.sampling import normalise_mesh_vertices, sample_poisson_disk

    v = normalise_mesh_vertices(vertices)
    diagonal = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    n = settings.cloud_points
    per = min(settings.patches_per_cloud, n)
    inputs, gts, levels, kept = [], [], [], []
    for _ in range(settings.draws):
        clean = sample_poisson_disk(v, faces, n, rng=rng)
        dense = sample_poisson_disk(v, faces, rate * n, rng=rng)
        level = float(rng.uniform(*settings.noise))
        levels.append(level)
        noisy = clean + rng.normal(0.0, level * diagonal, clean.shape)
        seeds = rng.choice(n, per, replace=False)
        denoised = denoise_as_puup(noisy)
        kept.append(denoised is not None)
        if denoised is None:
            continue
        _, near_in = cKDTree(denoised).query(denoised[seeds], n_in)
        _, near_gt = cKDTree(dense).query(denoised[seeds], rate * n_in)
        for rows_in, rows_gt in zip(near_in, near_gt):
            patch = denoised[rows_in]
            inputs.append(patch[sample_farthest_points(patch, n_in, start=0, exact=True)])
            gts.append(dense[rows_gt])
    return (np.asarray(inputs, np.float32).reshape(-1, n_in, 3), np.asarray(gts, np.float32).reshape(-1, rate * n_in, 3),
            np.asarray(levels, np.float64), np.asarray(kept, bool))


def build_denoised_pairs(
    mesh_dir: str | Path,
    settings: DenoisedConfig,
    *,
    n_in: int,
    rate: int,
    cache_dir: str | Path | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> PairSet:
    """`mesh_denoised_pairs` of every mesh in ``mesh_dir`` (as `build_patches` lists them,
    each seeded by its own content), cached as ``<cache_dir>/pairs-<key>.npz`` (key:
    `pair_cache_key`). Raises InputError when no mesh gives a pair (none readable, or no
    cloud noisy enough for puup's noisy path: raise ``settings.noise``)."""
    if settings.noise == ():
        raise ValueError("settings.noise is (): there is nothing to build")
    if settings.cloud_points < n_in:
        raise InputError(f"denoised.cloud_points ({settings.cloud_points}) must be at least the network's {n_in} input points")
    mesh_dir = Path(mesh_dir)
    files = _list_mesh_files(mesh_dir)
    digests = [_file_digest(p) for p in files]
    cache_path = None
    if cache_dir is not None:
        cache_path = Path(cache_dir) / f"pairs-{pair_cache_key(files, settings, n_in, rate * n_in, digests)[:20]}.npz"
        if cache_path.is_file():
            with np.load(cache_path, allow_pickle=False) as data:
                return PairSet(data["inputs"], data["gts"], data["mesh_index"], tuple(str(n) for n in data["mesh_names"]),
                               data["noise"], data["kept"], _skipped_from(data), cache_path, True)
    done, skipped = _for_each_mesh(files, digests, lambda path, mesh, digest: mesh_denoised_pairs(
        mesh.vertices, mesh.faces, settings, n_in=n_in, rate=rate, rng=_mesh_rng(settings.seed, digest)), progress)
    inputs, gts, index, names, noise, kept = [], [], [], [], [], []
    for path, (x, g, levels, ok) in done:
        noise.append(levels)
        kept.append(ok)
        if len(x):
            inputs.append(x)
            gts.append(g)
            index.append(np.full(len(x), len(names), np.int64))
            names.append(path.name)
    if not inputs:
        raise InputError(f"no mesh in {mesh_dir} gave a pair; {len(skipped)} skipped, and no cloud was noisy enough for "
                         "puup's noisy path (raise the denoised noise levels)")
    result = PairSet(np.concatenate(inputs), np.concatenate(gts), np.concatenate(index), tuple(names),
                     np.concatenate(noise), np.concatenate(kept), tuple(skipped), cache_path, False)
    if cache_path is not None:
        cache_path.parent.mkdir(parents=True, exist_ok=True)
        from puup.io import atomic_path

        with atomic_path(cache_path, suffix=".tmp.npz") as tmp:
            np.savez(tmp, inputs=result.inputs, gts=result.gts, mesh_index=result.mesh_index,
                     mesh_names=np.array(result.mesh_names, dtype=str), noise=result.noise, kept=result.kept,
                     **_skipped_arrays(skipped), settings=np.array(settings.to_json()))
    return result


# --- batches ------------------------------------------------------------------------------------


def normalise_patch_pair(inputs: np.ndarray, gts: np.ndarray) -> NormalisedPair:
    """Normalise input and gt patches jointly by the inputs' centroid and farthest-point radius.

    ``inputs: (B, n, 3)``, ``gts: (B, m, 3)`` float (computed in float64). This is the
    normalisation ``puup`` applies to each input patch at inference, so training sees
    the same frame. Returns float64 arrays plus ``centroid (B, 1, 3)`` and ``radius (B, 1, 1)``
    to undo it (``x * radius + centroid``).
    """
    check_shape(inputs, ("B", "N", 3), name="inputs")
    check_shape(gts, ("B", "N", 3), name="gts")
    if inputs.shape[0] != gts.shape[0]:
        raise ValueError(f"inputs and gts must have the same batch size, got {inputs.shape[0]} and {gts.shape[0]}")
    inputs = np.asarray(inputs, dtype=np.float64)
    gts = np.asarray(gts, dtype=np.float64)
    sphere = centroid_unit_sphere(inputs)
    if not np.all(sphere.radius > MIN_PATCH_RADIUS):
        raise ValueError("an input patch is degenerate: all its points coincide")
    return NormalisedPair(sphere.apply(inputs), sphere.apply(gts), sphere.centre[:, None, :], sphere.radius[:, None, None])


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """``(n, 3, 3) float64`` rotation matrices uniform on SO(3) (from normalised Gaussian quaternions)."""
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


def input_subset_keys(
    points: np.ndarray, rng: np.random.Generator, *, bump: bool = False, sigma_range=SamplerConfig.bump_sigma_range, floor=SamplerConfig.bump_floor
) -> np.ndarray:
    """Random keys whose descending order is a weighted draw without replacement of ``points (N, 3)``.

    Gumbel top-k: key = log(weight) + Gumbel noise, so the first n points by key are a
    sample of n points drawn one by one with probability proportional to weight. With
    ``bump=False`` all weights are equal (a uniform random subset); with ``bump=True`` the
    weight is ``max(exp(-|x - c|^2 / (2 s^2)), floor)`` for a random centre ``c`` among the
    points and ``s`` uniform in ``sigma_range`` (units of the points). Returns ``(N,) float64``.
    """
    keys = rng.gumbel(size=len(points))
    if bump:
        centre = points[rng.integers(len(points))]
        sigma = rng.uniform(*sigma_range)
        log_weight = -np.sum((points - centre) ** 2, axis=1) / (2 * sigma**2)
        keys += np.maximum(log_weight, math.log(floor))
    return keys


def fps_subset_keys(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Keys whose descending order starts with the farthest-point subset of size ``n`` of
    ``points (N, 3)`` grown from a random start, in FPS order; the other points get -inf.
    Returns ``(N,) float64``."""
    if not 1 <= n <= len(points):
        raise ValueError(f"n must be in [1, {len(points)}], got {n!r}")
    keys = np.full(len(points), -np.inf)
    order = sample_farthest_points(points, n, start=int(rng.integers(len(points))), exact=True, centre=False)
    keys[order] = np.arange(n, 0, -1, dtype=np.float64)
    return keys


class PatchSampler:
    """Draws training and validation batches from gt patches; numpy only, no torch.

    ``patches: (P, gt_points, 3)`` float (kept as float32), e.g. ``PatchSet.patches``;
    ``gt_points`` must be divisible by ``settings.rate``. Inputs have
    ``n_in = gt_points // rate`` points.
    """

    def __init__(self, patches: np.ndarray, settings: SamplerConfig = SamplerConfig()):
        check_shape(patches, ("P", "N", 3), name="patches")
        if len(patches) == 0:
            raise ValueError("patches is empty; build patches from at least one mesh first")
        if patches.shape[1] % settings.rate:
            raise ValueError(f"gt points per patch ({patches.shape[1]}) must be divisible by rate {settings.rate}")
        self.patches = np.ascontiguousarray(patches, dtype=np.float32)
        self.settings = settings
        self.n_in = patches.shape[1] // settings.rate

    def __len__(self) -> int:
        return len(self.patches)

    def _inputs_from_keys(self, gts: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """First n_in points of each patch by descending key, reordered by FPS from the first: (B, n_in, 3)."""
        order = np.argsort(-keys, axis=1, kind="stable")[:, : self.n_in]
        subsets = np.take_along_axis(gts, order[:, :, None], axis=1)
        for b in range(len(subsets)):
            subsets[b] = subsets[b][sample_farthest_points(subsets[b], self.n_in, start=0, exact=True, centre=False)]
        return subsets

    def sample_batch(self, rng: np.random.Generator, batch_size: int) -> Batch:
        """A random, augmented training batch; the same ``rng`` state gives the same batch bit for bit.

        Patches are drawn without replacement (with replacement when ``batch_size`` > P).
        Per patch: a random ``n_in`` subset (non-uniform for a ``nonuniform_fraction`` of
        patches, the farthest-point subset from a random start for an ``fps_fraction``),
        FPS-ordered from its first point; then one random rotation (uniform on
        SO(3)), scale and shift applied to input and gt alike; Gaussian jitter on the input
        only, and per-patch noise of a random sigma in [0, noise_max] on a noise_fraction of the
        patches; finally joint normalisation by the input's centroid and radius.
        """
        if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        s = self.settings
        index = rng.choice(len(self.patches), size=batch_size, replace=batch_size > len(self.patches))
        gts = self.patches[index]
        kind = rng.random(batch_size)
        bump = kind < s.nonuniform_fraction
        fps = (kind >= s.nonuniform_fraction) & (kind < s.nonuniform_fraction + s.fps_fraction)
        keys = np.stack(
            [
                fps_subset_keys(g, self.n_in, rng)
                if f
                else input_subset_keys(g, rng, bump=bool(m), sigma_range=s.bump_sigma_range, floor=s.bump_floor)
                for g, m, f in zip(gts, bump, fps)
            ]
        )
        inputs = self._inputs_from_keys(gts, keys).astype(np.float64)
        gts = gts.astype(np.float64)
        if s.rotate:
            rot = random_rotations(rng, batch_size)
            inputs, gts = inputs @ rot.transpose(0, 2, 1), gts @ rot.transpose(0, 2, 1)
        scale = rng.uniform(*s.scale_range, size=(batch_size, 1, 1))
        shift = rng.uniform(-s.shift_max, s.shift_max, size=(batch_size, 1, 3))
        inputs, gts = inputs * scale + shift, gts * scale + shift
        if s.jitter_sigma > 0:
            clip = s.jitter_clip_sigmas * s.jitter_sigma
            inputs = inputs + np.clip(rng.normal(0, s.jitter_sigma, inputs.shape), -clip, clip)
        if s.noise_max > 0:
            sigma = rng.uniform(0, s.noise_max, size=(batch_size, 1, 1)) * (rng.random((batch_size, 1, 1)) < s.noise_fraction)
            unit = np.clip(rng.normal(0, 1, inputs.shape), -s.jitter_clip_sigmas, s.jitter_clip_sigmas)
            inputs = inputs + sigma * unit
        pair = normalise_patch_pair(inputs, gts)
        return Batch(pair.inputs.astype(np.float32), pair.gts.astype(np.float32))

    def validation_batches(self, batch_size: int, *, seed: int | None = None) -> Iterator[Batch]:
        """Every patch once, in order, without augmentation: deterministic for a given ``seed``.

        Patch i's input is the uniform subset drawn by ``default_rng([seed, i])`` (``seed``:
        ``settings.validation_seed`` when None), so it does not depend on ``batch_size``;
        the last batch may be smaller.
        """
        if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        if seed is None:
            seed = self.settings.validation_seed
        for start in range(0, len(self.patches), batch_size):
            gts = self.patches[start : start + batch_size]
            keys = np.stack(
                [input_subset_keys(g, np.random.default_rng([seed, start + i])) for i, g in enumerate(gts)]
            )
            pair = normalise_patch_pair(self._inputs_from_keys(gts, keys), gts)
            yield Batch(pair.inputs.astype(np.float32), pair.gts.astype(np.float32))


class PairSampler:
    """Draws training batches from pairs built together (`build_denoised_pairs`): numpy only.

    ``inputs: (P, n, 3)``, ``gts: (P, rate x n, 3)``. Per pair: one random rotation
    (``settings.rotate``), then the joint normalisation by the input's centroid and radius.
    The inputs already are what the model meets, so the sampler's subsets, jitter and noise
    augmentation do not apply.
    """

    def __init__(self, inputs: np.ndarray, gts: np.ndarray, settings: SamplerConfig = SamplerConfig()):
        check_shape(inputs, ("P", "N", 3), name="inputs")
        check_shape(gts, ("P", "M", 3), name="gts")
        if len(inputs) == 0 or len(inputs) != len(gts):
            raise ValueError(f"inputs and gts must hold the same number of pairs (at least 1), got {len(inputs)} and {len(gts)}")
        if gts.shape[1] != settings.rate * inputs.shape[1]:
            raise ValueError(f"gt points per pair ({gts.shape[1]}) must be rate {settings.rate} x the input's {inputs.shape[1]}")
        self.inputs = np.ascontiguousarray(inputs, dtype=np.float32)
        self.gts = np.ascontiguousarray(gts, dtype=np.float32)
        self.settings = settings
        self.n_in = inputs.shape[1]

    def __len__(self) -> int:
        return len(self.inputs)

    def sample_batch(self, rng: np.random.Generator, batch_size: int) -> Batch:
        """A random batch (without replacement while ``batch_size`` <= P); the same ``rng``
        state gives the same batch bit for bit."""
        if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        index = rng.choice(len(self.inputs), size=batch_size, replace=batch_size > len(self.inputs))
        inputs, gts = self.inputs[index].astype(np.float64), self.gts[index].astype(np.float64)
        if self.settings.rotate:
            rot = random_rotations(rng, batch_size)
            inputs, gts = inputs @ rot.transpose(0, 2, 1), gts @ rot.transpose(0, 2, 1)
        pair = normalise_patch_pair(inputs, gts)
        return Batch(pair.inputs.astype(np.float32), pair.gts.astype(np.float32))
