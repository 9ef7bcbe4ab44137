"""Refinement of the network's outputs: surface projection, spreading, clamping.

The network's new points lie near, not on, the surface of the input, and clump where
several patches overlap. Before each pass's FPS merge, `puup.pipeline.upsample_pass`
refines them in this order (``refine=True``, the default):

1. `project_to_surface`: each new point moves onto a quadric fitted to its nearest
   input points (moving least squares of degree 2);
2. `spread_points` (``spread`` iterations, `defaults.SPREAD_ITERS`; 0 skips steps 2-3):
   clumped new points push each other apart towards a spacing set by the local input
   density; the springs move points off the surface, so
3. `project_to_surface` again puts them back on it;
4. `clamp_to_inputs`: no new point may reach past the input's tips, open edges and rims.

`refine_candidates` runs the four with one k-d tree of the input.

Each fast function has a slow, obviously-correct ``*_naive`` reference beside it (tested
one against the other). From ``defaults.KERNEL_MIN_POINTS`` points a step runs its per-point
loops compiled (`puup.kernels`, equal to the numpy form here to 1e-12). Points are float64;
chunks of queries run on threads and the results depend on neither the chunk size nor the
thread count. Defaults and tolerances are in `puup.defaults` (REFINE_*, SPREAD_*,
CLAMP_NEIGHBOURS, KERNEL_MIN_POINTS).
"""

from __future__ import annotations

import functools
import os
from typing import NamedTuple

import numpy as np

from puup import defaults
from puup.checks import check_indices, check_points


def _normal_frames(cov: np.ndarray) -> np.ndarray:
    """Orthonormal frames (M, 3, 3) whose first column is the eigenvector of the smallest
    eigenvalue of each symmetric cov (M, 3, 3) (the PCA normal), the other two any tangent
    pair. The eigenvalue is closed-form (trigonometric solution of the cubic); the vector is
    the largest cross product of two rows of cov - lambda I. 3-4x faster than
    numpy.linalg.eigh here; rows where that cross product vanishes (a repeated smallest
    eigenvalue: collinear or coincident neighbours) fall back to eigh."""
    a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a00 + a11 + a22) / 3
    p = np.sqrt(((a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2 * (a01**2 + a02**2 + a12**2)) / 6)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22, b01, b02, b12 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps, a01 / ps, a02 / ps, a12 / ps
    half_det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)) / 2
    lam = q + 2 * p * np.cos(np.arccos(np.clip(half_det, -1.0, 1.0)) / 3 + 2 * np.pi / 3)
    shifted = cov - lam[:, None, None] * np.eye(3)
    crosses = np.stack([np.cross(shifted[:, 0], shifted[:, 1]), np.cross(shifted[:, 0], shifted[:, 2]),
                        np.cross(shifted[:, 1], shifted[:, 2])], axis=1)  # (M, 3 pairs, 3)
    size = np.linalg.norm(crosses, axis=2)
    best = np.argmax(size, axis=1)
    rows = np.arange(len(cov))
    normal = crosses[rows, best] / np.where(size[rows, best] > 0, size[rows, best], 1.0)[:, None]
    scale = np.maximum(np.abs(cov).reshape(len(cov), -1).max(axis=1), defaults.MIN_PATCH_RADIUS)
    weak = size[rows, best] <= 1e-6 * scale**2
    if weak.any():
        normal[weak] = np.linalg.eigh(cov[weak])[1][:, :, 0]
    helper = np.eye(3)[np.argmin(np.abs(normal), axis=1)]  # the axis least along the normal
    t1 = np.cross(normal, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return np.stack([normal, t1, np.cross(normal, t1)], axis=2)


def _quadric_projection(q: np.ndarray, nb: np.ndarray, d: np.ndarray, max_move: float, max_residual: float,
                        *, move_limit: float | None = None, residual_limit: float | None = None) -> np.ndarray:
    """Vectorised core of project_to_surface for M queries: q (M, 3), nb (M, k, 3), d (M, k).

    max_move and max_residual are relative (units of the nearest and the k-th neighbour's
    distance); move_limit and residual_limit, when given, replace them with absolute
    distances (denoise_points: multiples of the cloud's estimated noise).

    Weighted sums are batched matrix products of sqrt(w)-scaled rows (numpy's matmul is
    3-4x faster here than the equivalent three-operand einsum)."""
    h = np.maximum(d[:, -1:], defaults.MIN_PATCH_RADIUS)
    w = np.exp(-2.0 * (d / h) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    sw = np.sqrt(w)[:, :, None]  # (M, k, 1)
    centre = np.matmul(w[:, None, :], nb)[:, 0]
    rel = (nb - centre[:, None]) / h[:, :, None]  # in units of h, so every fit below is O(1)
    rel_w = rel * sw
    vecs = _normal_frames(np.matmul(rel_w.transpose(0, 2, 1), rel_w))  # columns: normal, two tangents
    local = np.matmul(rel, vecs)  # (M, k, 3): along the normal, then the tangents (the quadric basis
    # spans the same functions in any tangent frame, so the fit does not depend on their choice)
    z, y, x = local[..., 0], local[..., 1], local[..., 2]
    basis = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1) * sw  # (M, k, 6), weighted rows
    basis_t = basis.transpose(0, 2, 1)
    ata = np.matmul(basis_t, basis)
    ata += np.eye(6) * 1e-9  # ridge: a collinear neighbourhood stays solvable (coordinates are O(1) here)
    zw = z[..., None] * sw
    coef = np.linalg.solve(ata, np.matmul(basis_t, zw))
    residual = np.sqrt(((np.matmul(basis, coef) - zw)[..., 0] ** 2).sum(axis=1))  # weighted RMS, units of h
    coef = coef[..., 0]
    qz, qy, qx = np.matmul(((q - centre) / h)[:, None, :], vecs)[:, 0].T
    height = coef[:, 0] * qx * qx + coef[:, 1] * qx * qy + coef[:, 2] * qy * qy + coef[:, 3] * qx + coef[:, 4] * qy + coef[:, 5]
    limit = max_move * d[:, 0] if move_limit is None else move_limit
    rejected = residual > max_residual if residual_limit is None else residual * h[:, 0] > residual_limit
    move = np.where(rejected, 0.0, np.clip((height - qz) * h[:, 0], -limit, limit))
    return q + move[:, None] * vecs[:, :, 0]


def _project_rows(q: np.ndarray, points: np.ndarray, idx: np.ndarray, d: np.ndarray, compiled: bool, *,
                  max_move: float = 0.0, max_residual: float = 0.0, move_limit: float | None = None,
                  residual_limit: float | None = None) -> np.ndarray:
    """The quadric projection of queries q (M, 3) onto their neighbours ``points[idx]`` (idx, d: (M, k)):
    `kernels.project_onto_quadrics` when ``compiled``, else `_quadric_projection` (the same arithmetic
    in numpy: 2e-15 apart on 200,000 network outputs). Callers set ``compiled`` once per call from its total size
    (`use_kernels`), so a result never depends on the chunking."""
    if compiled:
        from puup import kernels

        return kernels.project_onto_quadrics(q, points, idx, d, max_move=max_move, max_residual=max_residual,
                                             move_limit=move_limit, residual_limit=residual_limit)
    return _quadric_projection(q, points[idx], d, max_move, max_residual, move_limit=move_limit, residual_limit=residual_limit)


def use_kernels(n: int) -> bool:
    """Whether a refinement step over ``n`` points runs the compiled kernels (`puup.kernels`): from
    defaults.KERNEL_MIN_POINTS, where their speed pays for loading numba into the process, and
    where numba loads (`kernels_available`). The pipeline asks it too, with a pass's candidate
    count, before ordering that pass's patches with the compiled FPS."""
    return n >= defaults.KERNEL_MIN_POINTS and kernels_available()


@functools.cache
def kernels_available() -> bool:
    """Whether `puup.kernels` loads here. Without numba (no wheel for the platform) or with nowhere
    to cache its compiled code (numba raises RuntimeError at import), every step runs in numpy,
    slower, to the same result within 1e-12. Checked once per process."""
    try:
        import puup.kernels  # noqa: F401
    except (ImportError, RuntimeError):
        return False
    return True


def _run_in_chunks(work, n: int, chunk: int, workers: int) -> None:
    """Call ``work(lo)`` for lo = 0, chunk, 2 chunk, ... < n on ``workers`` threads (-1: one
    per core). numpy and the k-d tree release the GIL; chunks must write disjoint rows, so
    the result does not depend on ``chunk`` or ``workers``."""
    starts = range(0, n, chunk)
    threads = (os.cpu_count() or 1) if workers == -1 else max(1, workers)
    if threads == 1 or len(starts) <= 1:
        for lo in starts:
            work(lo)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(work, starts))


def _input_tree(points: np.ndarray, tree):
    """``tree`` (a scipy.spatial.cKDTree of exactly ``points``, passed by `refine_candidates` so that
    one tree serves its four steps) after checking its size, or a new one of ``points``."""
    if tree is None:
        from scipy.spatial import cKDTree  # heavy import, only here

        return cKDTree(points)
    if tree.n != len(points):
        raise ValueError(f"tree holds {tree.n} points but points has {len(points)}; build it from points")
    return tree


def _check_given(array: np.ndarray | None, shape: tuple[int, ...], name: str, kind: str) -> None:
    """ValueError unless ``array`` is None or a numpy array of ``shape`` whose dtype is of ``kind``
    ("i": integer, "f": float): a table a step was handed instead of querying it."""
    if array is None:
        return
    if not (isinstance(array, np.ndarray) and array.shape == shape and array.dtype.kind == kind):
        what = {"i": "an integer", "f": "a float"}[kind]
        raise ValueError(f"{name} must be {what} array of shape {shape}, got "
                         f"{getattr(array, 'dtype', type(array).__name__)} {getattr(array, 'shape', '')}")


def _result_array(out: np.ndarray | None, queries: np.ndarray) -> np.ndarray:
    """``out`` after checking that it can hold a step's result for ``queries``, or a new array."""
    if out is None:
        return np.empty(queries.shape, np.float64)
    if not (isinstance(out, np.ndarray) and out.shape == queries.shape and out.dtype == np.float64):
        raise ValueError(f"out must be a float64 array of the queries' shape {queries.shape}, got "
                         f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}")
    return out


def nearest_among(moved: np.ndarray, queries: np.ndarray, points: np.ndarray, idx: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The nearest of ``points`` to each ``moved`` point (M, 3), found among its query's k nearest
    where that is certain, else -1: (M,) int64.

    queries (M, 3) are where the moved points were, idx and dist (M, k) their k nearest points and
    distances, sorted (a k-d tree query). Every point outside those k is at least d_k from the
    query, so at least ``d_k - |moved - query|`` from the moved point: one of the k nearer than that
    (by defaults.NEAREST_MARGIN) is the nearest of all. After a projection (moves of at most the
    nearest input's distance) that holds for nearly every point, and the next step needs no
    k-d tree query of its own. Ties between equally near points may pick another of them than
    the tree would."""
    if moved.shape != queries.shape or moved.ndim != 2 or idx.shape != dist.shape or idx.shape[:1] != moved.shape[:1]:
        raise ValueError(f"moved and queries (M, 3), idx and dist (M, k) expected, got {moved.shape}, {queries.shape}, "
                         f"{idx.shape}, {dist.shape}")
    nb = points[idx] - moved[:, None, :]
    d2 = np.einsum("mkc,mkc->mk", nb, nb)
    col = np.argmin(d2, axis=1)
    rows = np.arange(len(idx))
    slack = (dist[:, -1] - np.sqrt(((moved - queries) ** 2).sum(axis=1))) * (1.0 - defaults.NEAREST_MARGIN)
    return np.where(np.sqrt(d2[rows, col]) < slack, idx[rows, col], -1).astype(np.int64)


def _nearest_after_move(moved: np.ndarray, queries: np.ndarray, points: np.ndarray, idx: np.ndarray, dist: np.ndarray,
                        tree, compiled: bool) -> np.ndarray:
    """`nearest_among`, with the k-d tree's answer where it returns -1: (M,) int64, exact."""
    if compiled:
        from puup import kernels

        found = kernels.nearest_among(moved, queries, points, idx, dist)
    else:
        found = nearest_among(moved, queries, points, idx, dist)
    missed = found < 0
    if missed.any():
        found[missed] = tree.query(moved[missed], k=1, workers=1)[1]
    return found


def _check_table(table: NeighbourTable, n: int, k: int) -> None:
    """ValueError unless ``table`` is a `NeighbourTable` of ``n`` points with rows of at least ``k``
    valid indices: checked once per step, so its chunks' lookups need not check it again."""
    idx, reach = table
    if not (isinstance(idx, np.ndarray) and idx.ndim == 2 and len(idx) == n and idx.shape[1] >= k and idx.dtype.kind == "i"):
        raise ValueError(f"table.idx must be an integer array of shape ({n}, >= {k}), got "
                         f"{getattr(idx, 'dtype', type(idx).__name__)} {getattr(idx, 'shape', '')}")
    _check_given(reach, (n,), "table.reach", "f")
    check_indices(idx, n, "table.idx")


def _index_array(n: int, *shape: int) -> np.ndarray:
    """An empty integer array of indices into ``n`` points: int32 where that holds them (half the memory)."""
    return np.empty(shape, np.int32 if n < 2**31 else np.int64)


class NeighbourTable(NamedTuple):
    """Each input point's nearest input points, itself included (`input_neighbours`), for
    `kernels.nearest_in_table`: ``idx`` (N, w) int32 (int64 past 2^31 points), nearest first;
    ``reach`` (N,) float64, the distance of the last of each row."""

    idx: np.ndarray
    reach: np.ndarray


class InputNeighbours(NamedTuple):
    """What `input_neighbours` finds: ``radii`` (N,) or None, ``around`` (N, around_k), ``table``
    a `NeighbourTable` or None."""

    radii: np.ndarray | None
    around: np.ndarray
    table: NeighbourTable | None


def input_neighbours(points: np.ndarray, tree, *, radius_k: int, around_k: int, table_k: int = 0,
                     chunk: int = defaults.REFINE_CHUNK, workers: int = -1) -> InputNeighbours:
    """From one k-d tree query of ``points`` against their own tree, each point's distance to its
    ``radius_k``-th nearest other point (N,) float64 (None for radius_k 0), the indices of its
    ``around_k`` nearest other points (N, around_k) int32 (int64 past 2^31 points), nearest first
    (a view of the table's columns 1.. when table_k > around_k), and (table_k > 0) the
    `NeighbourTable` of its table_k nearest points, itself included (None for table_k 0). For
    radii and around, the point itself, at distance 0, is not counted. `refine_candidates`
    queries them once for the spreading's density (`spread_points`'s radii), the clamp's regions
    (`clamp_to_inputs`'s around) and the table (`project_to_surface`'s and `spread_points`'s),
    where each step used to query its own."""
    k = max(radius_k, around_k, table_k - 1)
    radii = np.empty(len(points), np.float64) if radius_k > 0 else None
    table = NeighbourTable(_index_array(len(points), len(points), table_k), np.empty(len(points))) if table_k > 0 else None
    shared = table_k > around_k  # around is then columns of the table (a view: 32 MB fewer at 1M points)
    around = table.idx[:, 1 : around_k + 1] if shared else _index_array(len(points), len(points), around_k)

    def work(lo: int) -> None:
        d, i = tree.query(points[lo : lo + chunk], k=k + 1, workers=1)
        if radii is not None:
            radii[lo : lo + chunk] = d[:, radius_k]
        if table is not None:
            table.idx[lo : lo + chunk] = i[:, :table_k]
            table.reach[lo : lo + chunk] = d[:, table_k - 1]
        if not shared:
            around[lo : lo + chunk] = i[:, 1 : around_k + 1]

    _run_in_chunks(work, len(points), chunk, workers)
    return InputNeighbours(radii, around, table)


def project_to_surface(
    queries: np.ndarray,
    points: np.ndarray,
    *,
    k: int = defaults.REFINE_NEIGHBOURS,
    max_move: float = defaults.REFINE_MAX_MOVE,
    max_residual: float = defaults.REFINE_MAX_RESIDUAL,
    chunk: int = defaults.REFINE_CHUNK,
    workers: int = -1,
    tree=None,
    out: np.ndarray | None = None,
    nearest: np.ndarray | None = None,
    seeds: np.ndarray | None = None,
    table: NeighbourTable | None = None,
) -> np.ndarray:
    """Move each query point onto a quadric fitted to its ``k`` nearest ``points``.

    Moving least squares of degree 2 (Levin; Alexa et al. 2003, point set surfaces): the
    neighbours, weighted by ``exp(-2 (d / d_k)^2)`` (d_k: distance of the k-th), give a
    weighted centroid and PCA frame; a height field ``z = f(x, y)`` of degree 2 is fitted
    in that frame by weighted least squares, and the query moves along the frame's normal
    onto it, by at most ``max_move`` times its distance to the nearest point. A query whose
    fit leaves a weighted RMS residual over ``max_residual`` (in units of d_k) stays where it
    is: the neighbours are not one smooth sheet (the two sides of a thin part, a crease).
    queries: (M, 3) float64 points to project (the network's outputs); points: (N, 3)
    float64, N >= k, the surface samples they came from. Chunks of ``chunk`` queries run
    on ``workers`` threads (-1: one per core). tree: a scipy.spatial.cKDTree of ``points`` to
    reuse (None: one is built). out: an (M, 3) float64 array to write the result into, which
    may be ``queries`` itself (each chunk reads its rows before writing them); None: a new
    one. nearest: an (M,) integer array to fill with the index of each result's nearest point
    (`nearest_among`, the tree where that is unsure), for a next step that needs it. seeds and
    table: an (M,) integer array of an input point near each query and the inputs' `NeighbourTable`
    (`refine_candidates`: the points the network's outputs came from, then each one's nearest input
    before the spreading); where the compiled kernels run, the k nearest are looked up in the table
    (`kernels.nearest_in_table`: the tree's distances to the bit) and the tree answers only the
    queries the table cannot make certain (7 % of the 1M cloud's 4M candidates); None: the tree
    answers all. Returns (M, 3) float64 (``out`` when given); the result does not depend on
    ``chunk`` or ``workers``.
    """
    check_points(queries, name="queries")
    check_points(points)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 6 <= k <= len(points):
        raise ValueError(f"k must be an int in [6, {len(points)}] (a quadric has 6 coefficients), got {k!r}")
    if not max_move >= 0:
        raise ValueError(f"max_move must be >= 0, got {max_move!r}")
    if not max_residual >= 0:
        raise ValueError(f"max_residual must be >= 0, got {max_residual!r}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk!r}")
    out = _result_array(out, queries)
    _check_given(nearest, (len(queries),), "nearest", "i")
    _check_given(seeds, (len(queries),), "seeds", "i")
    if (seeds is None) != (table is None):
        raise ValueError("give both seeds and table, or neither")
    if table is not None:
        _check_table(table, len(points), int(k))
        check_indices(seeds, len(points), "seeds")
    tree = _input_tree(points, tree)
    compiled = use_kernels(len(queries))
    if compiled:
        from puup import kernels
    looked_up = compiled and table is not None

    def project_chunk(lo: int) -> None:
        q = np.asarray(queries[lo : lo + chunk], np.float64)
        if looked_up:
            d, i = _nearest_via_table(q, points, seeds[lo : lo + chunk], table, tree, int(k))
        else:
            d, i = tree.query(q, k=int(k), workers=1)
        moved = _project_rows(q, points, i, d, compiled, max_move=max_move, max_residual=max_residual)
        if nearest is not None:  # before the write: q may be a view of out
            nearest[lo : lo + chunk] = _nearest_after_move(moved, q, points, i, d, tree, compiled)
        out[lo : lo + chunk] = moved

    _run_in_chunks(project_chunk, len(queries), chunk, workers)
    return out


def project_to_surface_naive(queries: np.ndarray, points: np.ndarray, *, k: int = defaults.REFINE_NEIGHBOURS,
                             max_move: float = defaults.REFINE_MAX_MOVE,
                             max_residual: float = defaults.REFINE_MAX_RESIDUAL) -> np.ndarray:
    """Reference for project_to_surface: one query at a time, brute-force neighbours,
    numpy.linalg.lstsq on sqrt-weighted rows."""
    out = np.empty(queries.shape, np.float64)
    for m, q in enumerate(np.asarray(queries, np.float64)):
        dist = np.linalg.norm(points - q, axis=1)
        idx = np.argsort(dist, kind="stable")[:k]
        nb, d = points[idx], dist[idx]
        h = max(d[-1], defaults.MIN_PATCH_RADIUS)
        w = np.exp(-2.0 * (d / h) ** 2)
        w /= w.sum()
        centre = w @ nb
        _, vecs = np.linalg.eigh((w[:, None] * (nb - centre)).T @ (nb - centre))
        normal, minor, major = vecs[:, 0], vecs[:, 1], vecs[:, 2]
        x, y, z = (nb - centre) @ major, (nb - centre) @ minor, (nb - centre) @ normal
        basis = np.column_stack([x * x, x * y, y * y, x, y, np.ones(k)])
        coef = np.linalg.lstsq(basis * np.sqrt(w)[:, None], z * np.sqrt(w), rcond=None)[0]
        if np.sqrt(w @ (basis @ coef - z) ** 2) / h > max_residual:
            out[m] = q
            continue
        qx, qy, qz = (q - centre) @ major, (q - centre) @ minor, (q - centre) @ normal
        height = coef @ [qx * qx, qx * qy, qy * qy, qx, qy, 1.0]
        out[m] = q + np.clip(height - qz, -max_move * d[0], max_move * d[0]) * normal
    return out


def _local_spacing(queries: np.ndarray, points: np.ndarray, tree, *, rate: float, spacing: float, k: int,
                   chunk: int = defaults.REFINE_CHUNK, workers: int = -1, radii: np.ndarray | None = None,
                   nearest: np.ndarray | None = None) -> np.ndarray:
    """Target spacing (M,) float64 of `rate` x the input density around each query.

    The density of the input points near query m is ``k / (pi r_k^2)`` at its nearest
    input point (r_k: that point's distance to its k-th neighbour); the output has `rate`
    times as many points, so the target is ``spacing / sqrt(rate * density)``. Queried in
    chunks, so that no (N, k) table is held (176 MB at 1M points and k = 10). radii (N,) r_k
    and nearest (M,) each query's nearest input, when the caller has them (`spread_points`).
    """
    if radii is None:
        radii = np.empty(len(points), np.float64)

        def radius_chunk(lo: int) -> None:
            radii[lo : lo + chunk] = tree.query(points[lo : lo + chunk], k=k + 1, workers=1)[0][:, -1]

        _run_in_chunks(radius_chunk, len(points), chunk, workers)
    if nearest is None:
        nearest = _index_array(len(points), len(queries))

        def nearest_chunk(lo: int) -> None:
            nearest[lo : lo + chunk] = tree.query(queries[lo : lo + chunk], k=1, workers=1)[1]

        _run_in_chunks(nearest_chunk, len(queries), chunk, workers)
    density = k / (np.pi * np.maximum(radii, defaults.MIN_PATCH_RADIUS) ** 2)
    return spacing / np.sqrt(rate * density[nearest])


def _spring_step(queries: np.ndarray, neighbours: np.ndarray, target: np.ndarray, d: np.ndarray, step: float) -> np.ndarray:
    """One spreading step for M points: queries (M, 3), their neighbours (M, k, 3) at
    distances d (M, k), targets (M,). Each point moves away from every neighbour nearer than
    its target by `step` x half the shortfall (the neighbour moves the other half on its own turn)."""
    diff = queries[:, None, :] - neighbours
    push = np.clip(target[:, None] - d, 0.0, None) / np.maximum(d, defaults.MIN_PATCH_RADIUS)
    return queries + step * 0.5 * (diff * push[..., None]).sum(axis=1)


def spread_points(
    queries: np.ndarray,
    points: np.ndarray,
    *,
    rate: float,
    iters: int = defaults.SPREAD_ITERS,
    step: float = defaults.SPREAD_STEP,
    spacing: float = defaults.SPREAD_SPACING,
    k: int = defaults.SPREAD_NEIGHBOURS,
    density_k: int = defaults.SPREAD_DENSITY_NEIGHBOURS,
    refresh: int = defaults.SPREAD_REFRESH,
    chunk: int = defaults.REFINE_CHUNK,
    workers: int = -1,
    tree=None,
    overwrite: bool = False,
    radii: np.ndarray | None = None,
    nearest: np.ndarray | None = None,
    table: NeighbourTable | None = None,
    update_nearest: bool = False,
) -> np.ndarray:
    """Push apart new points that sit closer together than an even sampling would.

    queries: (M, 3) float64 new points (the network's outputs, projected), points: (N, 3) float64 the
    input they came from, with M ~ rate * N. Each point's target spacing is
    ``spacing / sqrt(rate * density)`` (`_local_spacing`, fixed from the start); each of
    `iters` iterations moves every point away from those of its `k` nearest other new
    points that are nearer than its target, in proportion to the shortfall (`_spring_step`);
    the neighbour lists are rebuilt every `refresh` iterations (distances every iteration).
    The moves are not constrained to the surface: project_to_surface afterwards. Chunks
    of `chunk` points run on `workers` threads; the result depends on neither. tree: a
    scipy.spatial.cKDTree of ``points`` to reuse for the density (None: one is built). The
    iterations alternate between two arrays; overwrite: ``queries`` (float64) may be one of
    them, once read (at 4M points each is 96 MB). Returns (M, 3) float64 (with overwrite,
    possibly ``queries`` itself); iters 0 returns a copy. radii: (N,) each input point's
    distance to its ``density_k``-th nearest other input, and nearest: (M,) the index of each
    query's nearest input, when the caller has them (`refine_candidates`: `input_neighbours`,
    and the projection before, ``project_to_surface(nearest=...)``); None: queried here. table: the
    inputs' `NeighbourTable`, with nearest; where the compiled kernels run, each point's new
    neighbours are then found among the points whose nearest inputs are in its nearest input's row
    (`kernels.neighbours_in_buckets`), and a k-d tree of the new points answers only those that
    leaves unsure (21 % of the 1M cloud's 4M candidates); the same neighbours, so the same result.
    update_nearest: ``nearest`` is the caller's to overwrite; with a table it then holds each
    point's nearest input as of the last refresh of the neighbours (instead of a new array).
    """
    check_points(queries, name="queries")
    check_points(points)
    if not (rate > 0 and step > 0 and spacing > 0):
        raise ValueError(f"rate, step and spacing must be > 0, got {rate!r}, {step!r}, {spacing!r}")
    if iters < 0 or chunk < 1 or refresh < 1:
        raise ValueError(f"iters must be >= 0, chunk and refresh >= 1, got {iters!r}, {chunk!r}, {refresh!r}")
    if not 1 <= k < len(queries) or not 1 <= density_k < len(points):
        raise ValueError(f"k must be in [1, {len(queries) - 1}] and density_k in [1, {len(points) - 1}], got {k!r}, {density_k!r}")
    from scipy.spatial import cKDTree

    if iters == 0:
        return np.array(queries, np.float64)
    out = np.asarray(queries, np.float64)
    owned = overwrite or out is not queries  # whether out may be written once it has been read
    spare = None  # an array of ours that the next iteration may write
    compiled = use_kernels(len(out))
    if compiled:
        from puup import kernels
    _check_given(radii, (len(points),), "radii", "f")
    _check_given(nearest, (len(out),), "nearest", "i")
    tree = _input_tree(points, tree)
    bucketed = compiled and table is not None and nearest is not None
    if bucketed:
        _check_table(table, len(points), 1)
        check_indices(nearest, len(points), "nearest")
    target = _local_spacing(out, points, tree, rate=rate, spacing=spacing, k=density_k, chunk=chunk,
                            workers=workers, radii=radii, nearest=nearest)
    idx = _index_array(len(out), len(out), k)  # 96 MB, not 192, at 4M points
    near = nearest  # each point's nearest input, where the neighbours are bucketed: exact for out
    for it in range(iters):
        new = spare if spare is not None else np.empty_like(out)
        among = None
        if it % refresh == 0 and bucketed:
            if it > 0:  # the points have moved: their nearest inputs again, into an array of ours
                near = _nearest_again(out, points, tree, near, near if update_nearest or near is not nearest else None, table,
                                      chunk, workers)
            _neighbours_by_bucket(out, points, near, table, idx, k, new, chunk, workers)
        elif it % refresh == 0:
            # the new points, for their own neighbours; sliding-midpoint splits build in 0.8 s instead of 1.3 s at 4M
            # points, and query as fast
            among = cKDTree(out, balanced_tree=False, leafsize=defaults.SPREAD_TREE_LEAF)

        def step_chunk(lo: int) -> None:
            q = out[lo : lo + chunk]
            if among is not None:
                idx[lo : lo + chunk] = among.query(q, k=k + 1, workers=1)[1][:, 1:]
            if compiled:
                new[lo : lo + chunk] = kernels.spread_step(out, lo, idx[lo : lo + chunk], target[lo : lo + chunk], step)
                return
            neighbours = out[idx[lo : lo + chunk]]
            d = np.sqrt(((q[:, None, :] - neighbours) ** 2).sum(axis=2))
            new[lo : lo + chunk] = _spring_step(q, neighbours, target[lo : lo + chunk], d, step)

        _run_in_chunks(step_chunk, len(out), chunk, workers)
        spare = out if it > 0 or owned else None
        out = new
    return out


def _nearest_via_table(q: np.ndarray, points: np.ndarray, seeds: np.ndarray, table: NeighbourTable, tree,
                       k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest points of queries q (C, 3), exact: `kernels.nearest_in_table` from ``seeds``
    (a table `_check_table` has checked), and the tree for the queries it leaves unsure. Returns
    dist and idx (C, k), sorted."""
    from puup import kernels

    d, i, sure = kernels.nearest_in_table(q, points, seeds, table.idx, table.reach, k, table_checked=True)
    if not sure.all():
        unsure = ~sure
        td, ti = tree.query(q[unsure], k=k, workers=1)
        d[unsure], i[unsure] = td.reshape(-1, k), ti.reshape(-1, k)
    return d, i


def _nearest_again(queries: np.ndarray, points: np.ndarray, tree, seeds: np.ndarray, out: np.ndarray | None,
                   table: NeighbourTable, chunk: int, workers: int) -> np.ndarray:
    """Each query's nearest input (M,), exact, from ``seeds`` (an input near each: where it was
    nearest before a move) through `kernels.nearest_in_table`, and the tree where that is unsure;
    written into ``out`` (may be ``seeds``: each chunk reads its seeds first) or a new array."""
    out = _index_array(len(points), len(queries)) if out is None else out

    def chunk_work(lo: int) -> None:
        _, i = _nearest_via_table(queries[lo : lo + chunk], points, seeds[lo : lo + chunk], table, tree, 1)
        out[lo : lo + chunk] = i[:, 0]

    _run_in_chunks(chunk_work, len(queries), chunk, workers)
    return out


def _neighbours_by_bucket(queries: np.ndarray, points: np.ndarray, nearest: np.ndarray, table: NeighbourTable,
                          idx: np.ndarray, k: int, scratch: np.ndarray, chunk: int, workers: int) -> None:
    """Write each query's ``k`` nearest other queries into ``idx`` (M, k), as a k-d tree of the
    queries would (its k + 1 nearest but the first): `kernels.neighbours_in_buckets` by each
    query's exact ``nearest`` input, and a tree, built only then, for the rows that leaves unsure.
    scratch: an (M, 3) float64 array free to overwrite (the spreading's next iterate), for the
    queries grouped by nearest input."""
    from scipy.spatial import cKDTree

    from puup import kernels

    starts, members = kernels.bucket_by(nearest, len(points))
    np.take(queries, members, axis=0, out=scratch, mode="clip")  # members are valid; "raise" would buffer 96 MB
    unsure: list[np.ndarray] = []
    # chunks of inputs holding about `chunk` queries each
    bounds = np.searchsorted(starts, np.arange(0, len(queries), chunk))
    bounds = np.unique(np.concatenate([bounds, [len(points)]]))

    def chunk_work(i: int) -> None:
        found = kernels.neighbours_in_buckets(scratch, members, starts, points, table.idx, table.reach, int(bounds[i]),
                                              int(bounds[i + 1]), idx)
        if len(found):
            unsure.append(found)

    _run_in_chunks(chunk_work, len(bounds) - 1, 1, workers)
    del starts, members
    if unsure:
        among = cKDTree(queries, balanced_tree=False, leafsize=defaults.SPREAD_TREE_LEAF)

        def tree_work(i: int) -> None:
            for lo in range(0, len(unsure[i]), chunk):
                part = unsure[i][lo : lo + chunk]
                idx[part] = among.query(queries[part], k=k + 1, workers=1)[1][:, 1:]

        _run_in_chunks(tree_work, len(unsure), 1, workers)


def spread_points_naive(queries: np.ndarray, points: np.ndarray, *, rate: float, iters: int = defaults.SPREAD_ITERS,
                        step: float = defaults.SPREAD_STEP, spacing: float = defaults.SPREAD_SPACING,
                        k: int = defaults.SPREAD_NEIGHBOURS, density_k: int = defaults.SPREAD_DENSITY_NEIGHBOURS,
                        refresh: int = defaults.SPREAD_REFRESH) -> np.ndarray:
    """Reference for spread_points: dense distance matrices, one point at a time."""
    pts = np.asarray(points, np.float64)
    out = np.array(queries, np.float64)
    dp = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    r_k = np.sort(dp, axis=1)[:, density_k]
    density = density_k / (np.pi * r_k**2)
    nearest = np.argmin(np.linalg.norm(out[:, None] - pts[None], axis=-1), axis=1)
    target = spacing / np.sqrt(rate * density[nearest])
    lists: list = [None] * len(out)
    for it in range(iters):
        new = out.copy()
        for m in range(len(out)):
            dist = np.linalg.norm(out - out[m], axis=1)
            dist[m] = np.inf
            if it % refresh == 0:
                lists[m] = np.argsort(dist, kind="stable")[:k]
            for j in lists[m]:
                if dist[j] < target[m]:
                    new[m] += step * 0.5 * (target[m] - dist[j]) * (out[m] - out[j]) / dist[j]
        out = new
    return out


def clamp_to_inputs(queries: np.ndarray, points: np.ndarray, *, k: int = defaults.CLAMP_NEIGHBOURS,
                    chunk: int = defaults.REFINE_CHUNK, workers: int = -1, tree=None,
                    out: np.ndarray | None = None, around: np.ndarray | None = None,
                    nearest: np.ndarray | None = None) -> np.ndarray:
    """Keep each new point inside the region its nearest input point's neighbours span.

    queries: (M, 3) float64, points: (N, 3) float64 inputs, N > k. For a query q with
    nearest input p and p's `k` nearest other inputs n_j, q may lie along u = (q - p) / |q - p|
    no further from p than ``max_j (n_j - p) . u`` (at least 0): inside a surface every
    direction has a neighbour and nothing changes; past a tip, an open edge or a scan's rim
    (no neighbour that way) q is pulled back towards p, so new points never extend the cloud.
    Chunks of `chunk` queries run on `workers` threads; the result depends on neither.
    tree: a scipy.spatial.cKDTree of ``points`` to reuse (None: one is built). out: as
    `project_to_surface`'s (``queries`` itself allowed). around: (N, k) integer indices of each
    input's k nearest other inputs, and nearest: (M,) of each query's nearest input, when the
    caller has them (`refine_candidates`); None: queried here. Returns (M, 3) float64 (``out``
    when given).
    """
    check_points(queries, name="queries")
    check_points(points)
    if not 1 <= k < len(points) or chunk < 1:
        raise ValueError(f"k must be in [1, {len(points) - 1}] and chunk >= 1, got {k!r}, {chunk!r}")
    out = _result_array(out, queries)
    _check_given(around, (len(points), k), "around", "i")
    _check_given(nearest, (len(queries),), "nearest", "i")
    tree = _input_tree(points, tree)
    if around is None:
        around = _index_array(len(points), len(points), k)  # 32 MB, not 64, at 1M points

        def around_chunk(lo: int) -> None:
            around[lo : lo + chunk] = tree.query(points[lo : lo + chunk], k=k + 1, workers=1)[1][:, 1:]

        _run_in_chunks(around_chunk, len(points), chunk, workers)
    compiled = use_kernels(len(queries))
    if compiled:
        from puup import kernels

    def clamp_chunk(lo: int) -> None:
        q = np.asarray(queries[lo : lo + chunk], np.float64)
        near = tree.query(q, k=1, workers=1)[1] if nearest is None else nearest[lo : lo + chunk]
        if compiled:
            out[lo : lo + chunk] = kernels.clamp_offsets(q, points, near, around)
            return
        base = points[near]
        offset = q - base
        dist = np.linalg.norm(offset, axis=1)
        u = offset / np.maximum(dist, defaults.MIN_PATCH_RADIUS)[:, None]
        reach = np.einsum("mkc,mc->mk", points[around[near]] - base[:, None], u).max(axis=1)
        limit = np.clip(reach, 0.0, None)
        scale = np.where(dist > limit, limit / np.maximum(dist, defaults.MIN_PATCH_RADIUS), 1.0)
        out[lo : lo + chunk] = base + offset * scale[:, None]

    _run_in_chunks(clamp_chunk, len(queries), chunk, workers)
    return out


def clamp_to_inputs_naive(queries: np.ndarray, points: np.ndarray, *, k: int = defaults.CLAMP_NEIGHBOURS) -> np.ndarray:
    """Reference for clamp_to_inputs: brute-force neighbours, one query at a time."""
    pts = np.asarray(points, np.float64)
    out = np.empty(queries.shape, np.float64)
    for m, q in enumerate(np.asarray(queries, np.float64)):
        p = int(np.argmin(np.linalg.norm(pts - q, axis=1)))
        dist_p = np.linalg.norm(pts - pts[p], axis=1)
        dist_p[p] = np.inf
        around = np.argsort(dist_p, kind="stable")[:k]
        offset = q - pts[p]
        dist = np.linalg.norm(offset)
        if dist == 0:
            out[m] = q
            continue
        limit = max(0.0, float(((pts[around] - pts[p]) @ (offset / dist)).max()))
        out[m] = pts[p] + offset * min(1.0, limit / dist)
    return out


class RefinementInputs(NamedTuple):
    """What the refinement needs of a pass's input alone (`prepare_refinement`): ``order``, the
    input's Morton order; ``points`` (N, 3) float64 in that order; ``tree``, a k-d tree of them;
    and their `input_neighbours` (``radii``, ``around``, ``table``). ``spread`` and ``count`` are
    what they were prepared for."""

    order: np.ndarray
    points: np.ndarray
    tree: object
    radii: np.ndarray | None
    around: np.ndarray
    table: NeighbourTable | None
    spread: int
    count: int


def prepare_refinement(points: np.ndarray, *, count: int, spread: int = defaults.SPREAD_ITERS,
                       workers: int = -1) -> RefinementInputs:
    """The part of `refine_candidates` that reads only the input ``points`` (N, 3), for ``count``
    candidates: its Morton order, one k-d tree, and one query of the inputs' own neighbours. The
    pipeline runs it on a thread of its own while the network runs, since it needs no candidate."""
    from puup.geometry import order_points_spatially

    check_points(points)
    order = order_points_spatially(points)
    ordered = np.ascontiguousarray(np.asarray(points, np.float64)[order])
    tree = _input_tree(ordered, None)
    looked_up = use_kernels(count)  # the table only pays where the kernels run
    # the inputs' own neighbours, queried once for the spreading's density, the clamp's regions and the projections
    radii, around, table = input_neighbours(
        ordered, tree, radius_k=defaults.SPREAD_DENSITY_NEIGHBOURS if spread > 0 else 0, around_k=defaults.CLAMP_NEIGHBOURS,
        table_k=defaults.TABLE_NEIGHBOURS if looked_up else 0, workers=workers)
    return RefinementInputs(order, ordered, tree, radii, around, table, int(spread), int(count))


def refine_candidates(candidates: np.ndarray, points: np.ndarray, *, rate: float, spread: int = defaults.SPREAD_ITERS,
                      workers: int = -1, overwrite: bool = False, sources: np.ndarray | None = None,
                      inputs: RefinementInputs | None = None) -> np.ndarray:
    """The whole refinement of one pass, in the module docstring's order: `project_to_surface`,
    `spread_points` (``spread`` iterations; 0 skips it and the projection before it),
    `project_to_surface`, `clamp_to_inputs`.

    candidates: (M, 3) float64 network outputs, points: (N, 3) float64 the pass's input, rate:
    M / N as the model makes it. One k-d tree of the input serves all four steps, built over
    the input in Morton order (`geometry.order_points_spatially`): each step's result depends
    on the input's positions, not on their order (up to the order of exact ties), and the
    queries run ~1.2x faster over an input whose neighbours are near each other in memory
    (4M candidates from 1M points: 25.4 -> 20.4 s with the spreading's faster trees). The inputs'
    own neighbours are queried once for the spreading's density and the clamp (`input_neighbours`),
    and each projection reports its results' nearest inputs for the step after it (`nearest_among`:
    certain for all but 13 of 2M candidates there, the tree answers those), so neither step queries
    the tree for them: 23.1 -> 18.4 s (medians of three alternating runs), the result identical.
    Each step after the spreading writes into the array before it. overwrite: the first step, too,
    writes into ``candidates``, a float64 array the caller no longer needs (the pipeline's own
    buffer: at 4M candidates one array is 96 MB, and the refinement's peak holds three fewer
    than when every step made a new one); and ``sources``, too, which then holds each candidate's
    nearest input in Morton order (16 MB fewer). sources: (M,) integer, the index in ``points`` of the
    input each candidate came from (the pipeline's: output row j * P + i of a patch comes from its
    point i). Where the compiled kernels run, the inputs' `NeighbourTable` is queried with their
    other neighbours, and each projection looks its candidates' 10 nearest inputs up in it, from
    the sources and then from each candidate's nearest input (`project_to_surface`'s seeds), and the
    spreading finds the candidates' own neighbours through it (`spread_points`'s table), instead of
    querying trees for all of them: the 1M x4 pipeline's refinement 17.3 -> 11.0 s (medians of six
    alternating runs; the result identical). inputs: `prepare_refinement` of these ``points``
    for M candidates and this ``spread``, when the caller prepared it (None: prepared here).
    Returns (M, 3) float64 in the candidates' order (``candidates`` itself when overwrite and
    spread is 0).
    """
    check_points(candidates, name="candidates")
    check_points(points)
    _check_given(sources, (len(candidates),), "sources", "i")
    if sources is not None:
        check_indices(sources, len(points), "sources")
    if inputs is None:
        inputs = prepare_refinement(points, count=len(candidates), spread=spread, workers=workers)
    elif (len(inputs.points) != len(points) or inputs.count != len(candidates) or inputs.spread != spread
          or not np.array_equal(inputs.points, np.asarray(points, np.float64)[inputs.order])):
        raise ValueError(f"inputs were prepared for other points, or for {inputs.count} candidates and spread {inputs.spread} "
                         f"instead of {len(candidates)} and {spread}; pass prepare_refinement() of these")
    order, ordered, tree, radii, around, table = inputs[:6]
    nearest = None  # each step's nearest input, from the projection before it
    seeds = None  # where each candidate came from, in the ordered input
    if table is not None and sources is not None:
        rank = _index_array(len(ordered), len(ordered))
        rank[order] = np.arange(len(ordered))
        if overwrite and sources.dtype == rank.dtype:  # the caller's buffer: seeds, then each step's nearest inputs
            np.take(rank, sources, out=sources)
            seeds = nearest = sources
        else:
            seeds = rank[sources]
        del rank
    if nearest is None:
        nearest = _index_array(len(ordered), len(candidates))
    if spread > 0:  # on the surface first, so that the springs push along it
        candidates = project_to_surface(candidates, ordered, workers=workers, tree=tree, out=candidates if overwrite else None,
                                        nearest=nearest, seeds=seeds, table=table if seeds is not None else None)
        # the projection's result is ours (or, with overwrite, the caller's to give)
        candidates = spread_points(candidates, ordered, rate=rate, iters=spread, workers=workers, tree=tree, overwrite=True,
                                   radii=radii, nearest=nearest, table=table, update_nearest=True)
        # each candidate's nearest input before the last moves of the spreading, a little way from it
        seeds = nearest if table is not None else None
    # from here on each step writes into the array before it: the spreading's own result, or (no
    # spreading, overwrite) the caller's
    own = candidates if spread > 0 or overwrite else None
    # the projection reads each chunk's seeds before it writes that chunk's nearest inputs over them
    candidates = project_to_surface(candidates, ordered, workers=workers, tree=tree, out=own, nearest=nearest, seeds=seeds,
                                    table=table if seeds is not None else None)
    return clamp_to_inputs(candidates, ordered, workers=workers, tree=tree, out=candidates, around=around, nearest=nearest)


# ----------------------------------------------------------------------------- noise


class NoiseEstimate(NamedTuple):
    """How noisy a cloud is, from its own local fits (`estimate_noise`).

    ratio: the ``NOISE_QUANTILE`` quantile of the points' distances to quadrics fitted to
    their neighbours, over the median nearest-neighbour spacing (clean mesh samples:
    0.00-0.03; 0.5 % noise of the bounding-box diagonal on 2,048 points: 0.04-0.12).
    sigma: the noise's standard deviation that quantile implies for Gaussian noise, in
    the cloud's units. spacing: the median nearest-neighbour distance, in its units.
    coherence: for a ratio above ``NOISE_THRESHOLD``, how much neighbouring points' moves
    onto their fits point the same way (median mean cosine, `move_coherence_naive` is its
    reference; 0 below the threshold, where it is not computed): noise moves neighbours
    independently (about 0), while fits that round off the same edge from both sides, which
    also raise the ratio, move them together. Walls thinner than the spacing look like noise
    to both measures.
    """

    ratio: float
    sigma: float
    spacing: float
    coherence: float = 0.0


def _fit_offsets(queries: np.ndarray, points: np.ndarray, tree, k: int) -> tuple[np.ndarray, np.ndarray]:
    """For queries that are rows of points: distance (M,) of each to the quadric fitted to its
    k nearest other points, and its nearest-neighbour distance (M,)."""
    d, i = tree.query(queries, k=k + 1, workers=1)
    fitted = _project_rows(queries, points, i[:, 1:], d[:, 1:], use_kernels(len(queries)), move_limit=np.inf,
                           residual_limit=np.inf)
    return np.linalg.norm(fitted - queries, axis=1), d[:, 1]


def _scaled_neighbours(ratio: float, scale: float, low: int, high: int) -> int:
    """``round(scale x ratio)`` clipped to ``[low, high]``: the denoising schedules' k."""
    return int(np.clip(round(scale * ratio), low, high))


def _coherence_fit_k(ratio: float, n: int) -> int:
    """Neighbours of the fits whose moves the coherence compares: the clean denoising's k for
    this ratio (at least NOISE_NEIGHBOURS), and fewer than the cloud's ``n`` points."""
    k = _scaled_neighbours(ratio, defaults.DENOISE_SCALE, defaults.DENOISE_MIN_NEIGHBOURS, defaults.DENOISE_MAX_NEIGHBOURS)
    return min(max(k, defaults.NOISE_NEIGHBOURS), n - 1)


def _move_coherence(points: np.ndarray, rows: np.ndarray, tree, k: int, neighbours: int) -> float:
    """Median over ``rows`` of the mean cosine between a point's move onto the quadric of
    its ``k`` nearest other points (no move or residual limit) and the moves of its
    ``neighbours`` nearest other points; zero moves count as cosine 0."""
    near = tree.query(points[rows], k=neighbours + 1, workers=1)[1][:, 1:]  # (S, neighbours)
    needed, where = np.unique(np.concatenate([rows, near.ravel()]), return_inverse=True)
    d, i = tree.query(points[needed], k=k + 1, workers=1)
    moved = _project_rows(points[needed], points, i[:, 1:], d[:, 1:], use_kernels(len(needed)), move_limit=np.inf,
                          residual_limit=np.inf) - points[needed]
    length = np.linalg.norm(moved, axis=1, keepdims=True)
    unit = np.divide(moved, length, out=np.zeros_like(moved), where=length > 0)
    own, others = unit[where[: len(rows)]], unit[where[len(rows):]].reshape(len(rows), neighbours, 3)
    return float(np.median(np.einsum("sc,snc->sn", own, others).mean(axis=1)))


def move_coherence_naive(points: np.ndarray, *, k: int, neighbours: int = defaults.COHERENCE_NEIGHBOURS) -> float:
    """Reference for `NoiseEstimate.coherence` over every point: brute-force neighbours and
    project_to_surface_naive's fit without limits."""
    points = np.asarray(points, np.float64)
    unit = np.zeros_like(points)
    order = [np.argsort(np.linalg.norm(points - q, axis=1), kind="stable")[1:] for q in points]
    for m, q in enumerate(points):
        move = project_to_surface_naive(q[None], points[order[m][:k]], k=k, max_move=np.inf, max_residual=np.inf)[0] - q
        size = np.linalg.norm(move)
        unit[m] = move / size if size > 0 else 0.0
    cosines = [float(np.mean(unit[order[m][:neighbours]] @ unit[m])) for m in range(len(points))]
    return float(np.median(cosines))


def estimate_noise(points: np.ndarray, *, k: int = defaults.NOISE_NEIGHBOURS, sample: int = defaults.NOISE_SAMPLE,
                   seed: int = defaults.SEED) -> NoiseEstimate:
    """Estimate the noise of a cloud from its own local quadric fits.

    Each of ``sample`` points (drawn without replacement by ``default_rng(seed)``; all of
    them for smaller clouds) is compared with the quadric fitted to its ``k`` nearest
    other points. Noise moves every point, so even the best-fitting tenth of the points
    sits off its fit; on a clean sample that tenth fits almost exactly, while thin parts
    and creases (which also leave large offsets) touch only some points. points: (N, 3)
    float64, N > k. Returns a `NoiseEstimate`.
    """
    points = check_points(points, dtype=np.float64, finite=True)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 6 <= k < len(points):
        raise ValueError(f"k must be an int in [6, {len(points) - 1}] (a quadric has 6 coefficients), got {k!r}")
    if isinstance(sample, bool) or not isinstance(sample, (int, np.integer)) or sample < 1:
        raise ValueError(f"sample must be an int >= 1, got {sample!r}")
    from scipy.spatial import cKDTree

    rows = np.arange(len(points)) if len(points) <= sample else np.sort(
        np.random.default_rng(seed).choice(len(points), size=sample, replace=False))
    tree = cKDTree(points)
    offsets, nearest = _fit_offsets(points[rows], points, tree, int(k))
    spacing = float(np.median(nearest))
    low = float(np.quantile(offsets, defaults.NOISE_QUANTILE))
    estimate = NoiseEstimate(low / spacing if spacing > 0 else 0.0, low / defaults.NOISE_QUANTILE_PER_SIGMA, spacing)
    if not estimate.ratio > defaults.NOISE_THRESHOLD:
        return estimate
    fit_k = _coherence_fit_k(estimate.ratio, len(points))
    return estimate._replace(coherence=_move_coherence(points, rows, tree, fit_k, defaults.COHERENCE_NEIGHBOURS))


def estimate_noise_naive(points: np.ndarray, *, k: int = defaults.NOISE_NEIGHBOURS) -> NoiseEstimate:
    """Reference for estimate_noise on every point (sample >= N): brute-force neighbours,
    the projection of project_to_surface_naive with no move or residual limit."""
    points = np.asarray(points, np.float64)
    offsets, nearest = np.empty(len(points)), np.empty(len(points))
    for m, q in enumerate(points):
        dist = np.linalg.norm(points - q, axis=1)
        order = np.argsort(dist, kind="stable")[1 : k + 1]
        nearest[m] = dist[order[0]]
        fitted = project_to_surface_naive(q[None], points[order], k=k, max_move=np.inf, max_residual=np.inf)[0]
        offsets[m] = np.linalg.norm(fitted - q)
    spacing = float(np.median(nearest))
    low = float(np.quantile(offsets, defaults.NOISE_QUANTILE))
    estimate = NoiseEstimate(low / spacing, low / defaults.NOISE_QUANTILE_PER_SIGMA, spacing)
    if not estimate.ratio > defaults.NOISE_THRESHOLD:
        return estimate
    return estimate._replace(coherence=move_coherence_naive(points, k=_coherence_fit_k(estimate.ratio, len(points))))


def is_noisy(noise: NoiseEstimate) -> bool:
    """Whether `puup upsample` treats a cloud as noisy: its ratio is above
    ``NOISE_THRESHOLD`` and its coherence is at most ``NOISE_MAX_COHERENCE`` (above it the
    large offsets are the shape's own edges, which a denoising would round off)."""
    return noise.ratio > defaults.NOISE_THRESHOLD and not noise.coherence > defaults.NOISE_MAX_COHERENCE


def denoise_neighbours(noise: NoiseEstimate) -> int:
    """How many neighbours `denoise_points` fits to for a cloud of this noise: 0 (leave the
    cloud as it is) unless `is_noisy`, then ``DENOISE_SCALE x ratio`` within
    ``[DENOISE_MIN_NEIGHBOURS, DENOISE_MAX_NEIGHBOURS]``: more noise, wider fits."""
    if not is_noisy(noise):
        return 0
    return _scaled_neighbours(noise.ratio, defaults.DENOISE_SCALE, defaults.DENOISE_MIN_NEIGHBOURS,
                              defaults.DENOISE_MAX_NEIGHBOURS)


def noisy_denoise_neighbours(noise: NoiseEstimate) -> int:
    """How many neighbours `denoise_points` fits to before the noise-trained model
    (defaults.NOISY_MODEL_NAME) sees a noisy cloud: 0 unless `is_noisy`, then
    ``NOISY_DENOISE_SCALE x ratio`` within ``[NOISY_DENOISE_MIN_NEIGHBOURS,
    NOISY_DENOISE_MAX_NEIGHBOURS]``; its moves are capped at ``NOISY_DENOISE_MOVE_SIGMAS``."""
    if not is_noisy(noise):
        return 0
    return _scaled_neighbours(noise.ratio, defaults.NOISY_DENOISE_SCALE, defaults.NOISY_DENOISE_MIN_NEIGHBOURS,
                              defaults.NOISY_DENOISE_MAX_NEIGHBOURS)


def denoise_points(
    points: np.ndarray,
    *,
    k: int,
    sigma: float,
    move_sigmas: float = defaults.DENOISE_MOVE_SIGMAS,
    residual_sigmas: float = defaults.DENOISE_RESIDUAL_SIGMAS,
    chunk: int = defaults.REFINE_CHUNK,
    workers: int = -1,
) -> np.ndarray:
    """Move each point onto the quadric fitted to its ``k`` nearest other points.

    The moving-least-squares projection of `project_to_surface`, applied to the cloud
    itself before the network sees it: with ``k`` well above the 10 of the refinement the
    fits average the noise out. Each move is at most ``move_sigmas x sigma``, and a point
    whose fit leaves a weighted RMS residual above ``residual_sigmas x sigma`` stays (its
    neighbours are more than noise: a thin part, a crease). points: (N, 3) float64, N > k;
    sigma: the noise's standard deviation in the points' units (`estimate_noise`).
    Returns (N, 3) float64; the result does not depend on ``chunk`` or ``workers``.
    """
    points = check_points(points, dtype=np.float64, finite=True)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 6 <= k < len(points):
        raise ValueError(f"k must be an int in [6, {len(points) - 1}] (a quadric has 6 coefficients), got {k!r}")
    if not sigma >= 0 or not move_sigmas >= 0 or not residual_sigmas >= 0:
        raise ValueError(f"sigma, move_sigmas and residual_sigmas must be >= 0, got {sigma!r}, {move_sigmas!r}, {residual_sigmas!r}")
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    out = np.empty(points.shape, np.float64)
    compiled = use_kernels(len(points))

    def denoise_chunk(lo: int) -> None:
        q = points[lo : lo + chunk]
        d, i = tree.query(q, k=int(k) + 1, workers=1)
        out[lo : lo + chunk] = _project_rows(q, points, i[:, 1:], d[:, 1:], compiled, move_limit=move_sigmas * sigma,
                                             residual_limit=residual_sigmas * sigma)

    _run_in_chunks(denoise_chunk, len(points), chunk, workers)
    return out
