"""Compiled kernels of the refinement (numba): the per-point loops of `puup.refine`.

The refinement runs on every candidate point (4 M of them for a 1 M-point cloud at x4),
and its numpy form spent most of its time on batches of tiny (6 x 6, 3 x 3) matrices.
These kernels do the same arithmetic one point at a time in float64, compiled on first
use and cached on disk (numba's ``cache=True``: the package's ``__pycache__``, or the
user's cache folder where that is read-only). They release the GIL, so
`puup.refine` runs chunks of queries on threads. `puup.refine` imports this module
lazily and only for steps of ``defaults.KERNEL_MIN_POINTS`` points or more: loading numba
costs a process ~0.6 s, more than the kernels save on a small file.

The numpy form stays in `puup.refine` for the small steps (the two agree to 1e-12), and
the slow, obviously-correct references are `puup.refine`'s ``*_naive`` functions.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from puup import defaults
from puup.checks import check_indices

_MIN_RADIUS = defaults.MIN_PATCH_RADIUS
# Ridge added to the quadric fit's normal equations: a collinear neighbourhood stays solvable
# (the fit's coordinates are O(1), in units of the neighbourhood's radius).
_RIDGE = 1e-9
# A cross product of two rows of cov - lambda I this small (relative to cov's largest entry,
# squared) means a repeated smallest eigenvalue: the frame falls back to numpy's eigh.
_WEAK_CROSS = 1e-6
_SURE = 1.0 - defaults.NEAREST_MARGIN  # `nearest_among`: see defaults.NEAREST_MARGIN


@numba.njit(cache=True, nogil=True)
def _frame(c00, c11, c22, c01, c02, c12, out):  # pragma: no cover - compiled
    """Orthonormal frame of the symmetric 3 x 3 matrix (c00 .. c12) into out (3, 3): column
    0 the eigenvector of its smallest eigenvalue (closed-form eigenvalue, the vector the
    largest cross product of two rows of cov - lambda I), columns 1-2 a tangent pair."""
    q = (c00 + c11 + c22) / 3
    p = math.sqrt(((c00 - q) ** 2 + (c11 - q) ** 2 + (c22 - q) ** 2 + 2 * (c01 * c01 + c02 * c02 + c12 * c12)) / 6)
    ps = p if p > 0 else 1.0
    b00, b11, b22 = (c00 - q) / ps, (c11 - q) / ps, (c22 - q) / ps
    b01, b02, b12 = c01 / ps, c02 / ps, c12 / ps
    half_det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)) / 2
    lam = q + 2 * p * math.cos(math.acos(min(1.0, max(-1.0, half_det))) / 3 + 2 * math.pi / 3)
    s00, s11, s22 = c00 - lam, c11 - lam, c22 - lam
    # rows of cov - lambda I: (s00, c01, c02), (c01, s11, c12), (c02, c12, s22); their pairwise cross products
    x0, y0, z0 = c01 * c12 - c02 * s11, c02 * c01 - s00 * c12, s00 * s11 - c01 * c01
    x1, y1, z1 = c01 * s22 - c02 * c12, c02 * c02 - s00 * s22, s00 * c12 - c01 * c02
    x2, y2, z2 = s11 * s22 - c12 * c12, c12 * c02 - c01 * s22, c01 * c12 - s11 * c02
    n0 = math.sqrt(x0 * x0 + y0 * y0 + z0 * z0)
    n1 = math.sqrt(x1 * x1 + y1 * y1 + z1 * z1)
    n2 = math.sqrt(x2 * x2 + y2 * y2 + z2 * z2)
    if n0 >= n1 and n0 >= n2:
        size, nx, ny, nz = n0, x0, y0, z0
    elif n1 >= n2:
        size, nx, ny, nz = n1, x1, y1, z1
    else:
        size, nx, ny, nz = n2, x2, y2, z2
    scale = max(abs(c00), abs(c11), abs(c22), abs(c01), abs(c02), abs(c12), _MIN_RADIUS)
    if size <= _WEAK_CROSS * scale * scale:
        cov = np.empty((3, 3))
        cov[0, 0], cov[1, 1], cov[2, 2] = c00, c11, c22
        cov[0, 1] = cov[1, 0] = c01
        cov[0, 2] = cov[2, 0] = c02
        cov[1, 2] = cov[2, 1] = c12
        vecs = np.linalg.eigh(cov)[1]
        nx, ny, nz = vecs[0, 0], vecs[1, 0], vecs[2, 0]
    else:
        nx, ny, nz = nx / size, ny / size, nz / size
    # first tangent: normal x the axis least along the normal
    ax, ay, az = abs(nx), abs(ny), abs(nz)
    if ax <= ay and ax <= az:
        tx, ty, tz = 0.0, nz, -ny
    elif ay <= az:
        tx, ty, tz = -nz, 0.0, nx
    else:
        tx, ty, tz = ny, -nx, 0.0
    t = math.sqrt(tx * tx + ty * ty + tz * tz)
    tx, ty, tz = tx / t, ty / t, tz / t
    out[0, 0], out[1, 0], out[2, 0] = nx, ny, nz
    out[0, 1], out[1, 1], out[2, 1] = tx, ty, tz
    out[0, 2], out[1, 2], out[2, 2] = ny * tz - nz * ty, nz * tx - nx * tz, nx * ty - ny * tx


@numba.njit(cache=True, nogil=True)
def _frames(cov, out):  # pragma: no cover - compiled
    for m in range(cov.shape[0]):
        _frame(cov[m, 0, 0], cov[m, 1, 1], cov[m, 2, 2], cov[m, 0, 1], cov[m, 0, 2], cov[m, 1, 2], out[m])


def normal_frames(cov: np.ndarray) -> np.ndarray:
    """Orthonormal frames (M, 3, 3) float64 of symmetric matrices cov (M, 3, 3): column 0 the
    eigenvector of the smallest eigenvalue (the PCA normal of a neighbourhood), columns 1-2
    a tangent pair. Rows with a repeated smallest eigenvalue (collinear or coincident
    neighbours) fall back to numpy's eigh. The frame `project_onto_quadrics` fits in."""
    cov = np.ascontiguousarray(cov, np.float64)
    if cov.ndim != 3 or cov.shape[1:] != (3, 3):
        raise ValueError(f"cov must have shape (M, 3, 3), got {cov.shape}")
    out = np.empty_like(cov)
    _frames(cov, out)
    return out


@numba.njit(cache=True, nogil=True)
def _project(q, points, idx, d, max_move, max_residual, move_limit, residual_limit, out):  # pragma: no cover - compiled
    m_count, k = idx.shape
    w = np.empty(k)
    rel = np.empty((k, 3))
    basis = np.empty((k, 6))
    zw = np.empty(k)
    vecs = np.empty((3, 3))
    ata = np.empty((6, 6))
    coef = np.empty(6)
    relative = math.isnan(move_limit)
    for m in range(m_count):
        h = max(d[m, k - 1], _MIN_RADIUS)
        total = 0.0
        for j in range(k):
            t = d[m, j] / h
            w[j] = math.exp(-2.0 * t * t)
            total += w[j]
        cx = cy = cz = 0.0
        for j in range(k):
            w[j] /= total
            p = idx[m, j]
            cx += w[j] * points[p, 0]
            cy += w[j] * points[p, 1]
            cz += w[j] * points[p, 2]
        c00 = c11 = c22 = c01 = c02 = c12 = 0.0
        for j in range(k):  # in units of h, so every fit below is O(1)
            p = idx[m, j]
            rx, ry, rz = (points[p, 0] - cx) / h, (points[p, 1] - cy) / h, (points[p, 2] - cz) / h
            rel[j, 0], rel[j, 1], rel[j, 2] = rx, ry, rz
            c00 += w[j] * rx * rx
            c11 += w[j] * ry * ry
            c22 += w[j] * rz * rz
            c01 += w[j] * rx * ry
            c02 += w[j] * rx * rz
            c12 += w[j] * ry * rz
        _frame(c00, c11, c22, c01, c02, c12, vecs)
        for j in range(k):  # height z along the normal over the tangent coordinates (y, x)
            z = rel[j, 0] * vecs[0, 0] + rel[j, 1] * vecs[1, 0] + rel[j, 2] * vecs[2, 0]
            y = rel[j, 0] * vecs[0, 1] + rel[j, 1] * vecs[1, 1] + rel[j, 2] * vecs[2, 1]
            x = rel[j, 0] * vecs[0, 2] + rel[j, 1] * vecs[1, 2] + rel[j, 2] * vecs[2, 2]
            s = math.sqrt(w[j])
            basis[j, 0], basis[j, 1], basis[j, 2] = x * x * s, x * y * s, y * y * s
            basis[j, 3], basis[j, 4], basis[j, 5] = x * s, y * s, s
            zw[j] = z * s
        for a in range(6):  # normal equations, then a Cholesky solve (ata is positive definite)
            for b in range(a, 6):
                acc = 0.0
                for j in range(k):
                    acc += basis[j, a] * basis[j, b]
                ata[a, b] = ata[b, a] = acc
            ata[a, a] += _RIDGE
            acc = 0.0
            for j in range(k):
                acc += basis[j, a] * zw[j]
            coef[a] = acc
        for a in range(6):
            diag = ata[a, a]
            for b in range(a):
                diag -= ata[a, b] * ata[a, b]
            diag = math.sqrt(diag)
            ata[a, a] = diag
            for c in range(a + 1, 6):
                acc = ata[c, a]
                for b in range(a):
                    acc -= ata[c, b] * ata[a, b]
                ata[c, a] = acc / diag
        for a in range(6):
            acc = coef[a]
            for b in range(a):
                acc -= ata[a, b] * coef[b]
            coef[a] = acc / ata[a, a]
        for a in range(5, -1, -1):
            acc = coef[a]
            for b in range(a + 1, 6):
                acc -= ata[b, a] * coef[b]
            coef[a] = acc / ata[a, a]
        residual = 0.0  # weighted RMS, units of h
        for j in range(k):
            e = zw[j]
            for a in range(6):
                e -= basis[j, a] * coef[a]
            residual += e * e
        residual = math.sqrt(residual)
        ox, oy, oz = (q[m, 0] - cx) / h, (q[m, 1] - cy) / h, (q[m, 2] - cz) / h
        qz = ox * vecs[0, 0] + oy * vecs[1, 0] + oz * vecs[2, 0]
        qy = ox * vecs[0, 1] + oy * vecs[1, 1] + oz * vecs[2, 1]
        qx = ox * vecs[0, 2] + oy * vecs[1, 2] + oz * vecs[2, 2]
        height = coef[0] * qx * qx + coef[1] * qx * qy + coef[2] * qy * qy + coef[3] * qx + coef[4] * qy + coef[5]
        if relative:
            limit = max_move * d[m, 0]
            rejected = residual > max_residual
        else:
            limit = move_limit
            rejected = residual * h > residual_limit
        move = 0.0 if rejected else min(limit, max(-limit, (height - qz) * h))
        out[m, 0] = q[m, 0] + move * vecs[0, 0]
        out[m, 1] = q[m, 1] + move * vecs[1, 0]
        out[m, 2] = q[m, 2] + move * vecs[2, 0]


def project_onto_quadrics(queries: np.ndarray, points: np.ndarray, idx: np.ndarray, dist: np.ndarray, *,
                          max_move: float = 0.0, max_residual: float = 0.0, move_limit: float | None = None,
                          residual_limit: float | None = None) -> np.ndarray:
    """Move each query along the normal onto the quadric fitted to its neighbours.

    queries: (M, 3) float64; points: (N, 3) float64; idx: (M, k) integer indices into
    points of each query's k >= 6 nearest, sorted by distance; dist: (M, k) float64 their
    (not squared) distances. The neighbours, weighted by ``exp(-2 (d / d_k)^2)``, give a
    weighted centroid and PCA frame (`normal_frames`); a height field of degree 2 is fitted
    in that frame by weighted least squares, and the query moves along the normal onto it.
    max_move and max_residual are relative: the move is at most ``max_move`` x the nearest
    neighbour's distance, and a query whose fit leaves a weighted RMS residual over
    ``max_residual`` x d_k stays. move_limit and residual_limit, when given, replace them
    with absolute distances. Returns (M, 3) float64.
    """
    if (move_limit is None) != (residual_limit is None):
        raise ValueError("give both move_limit and residual_limit, or neither")
    q = np.ascontiguousarray(queries, np.float64)
    idx = np.ascontiguousarray(idx, np.int64)
    dist = np.ascontiguousarray(dist, np.float64)
    if q.ndim != 2 or q.shape[1] != 3 or idx.shape != dist.shape or idx.ndim != 2 or idx.shape[0] != len(q) or idx.shape[1] < 6:
        raise ValueError(f"queries (M, 3), idx and dist (M, k >= 6) expected, got {q.shape}, {idx.shape}, {dist.shape}")
    points = np.ascontiguousarray(points, np.float64)
    check_indices(idx, len(points), "idx")
    out = np.empty_like(q)
    if len(q):
        _project(q, points, idx, dist, float(max_move), float(max_residual),
                 np.nan if move_limit is None else float(move_limit),
                 np.nan if residual_limit is None else float(residual_limit), out)
    return out


@numba.njit(cache=True, nogil=True)
def _spring(out, lo, idx, target, step, new):  # pragma: no cover - compiled
    for r in range(len(idx)):
        m = lo + r
        qx, qy, qz = out[m, 0], out[m, 1], out[m, 2]
        sx = sy = sz = 0.0
        for j in range(idx.shape[1]):
            n = idx[r, j]
            dx, dy, dz = qx - out[n, 0], qy - out[n, 1], qz - out[n, 2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            push = max(target[r] - d, 0.0) / max(d, _MIN_RADIUS)
            sx += dx * push
            sy += dy * push
            sz += dz * push
        new[r, 0] = qx + step * 0.5 * sx
        new[r, 1] = qy + step * 0.5 * sy
        new[r, 2] = qz + step * 0.5 * sz


def spread_step(points: np.ndarray, lo: int, idx: np.ndarray, target: np.ndarray, step: float) -> np.ndarray:
    """One spreading step for rows ``lo .. lo + len(idx)`` of points (M, 3) float64: each
    moves away from every neighbour ``points[idx[r]]`` (idx: (R, k) integer) nearer than its
    target (R,) float64, by ``step`` x half the shortfall along the line between them (the
    neighbour moves the other half on its own turn). Returns the R moved rows (R, 3) float64."""
    points = np.ascontiguousarray(points, np.float64)
    idx, target = np.ascontiguousarray(idx), np.ascontiguousarray(target, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or idx.ndim != 2 or target.shape != (len(idx),) or not 0 <= lo <= len(points) - len(idx):
        raise ValueError(f"points (M, 3), idx (R, k), target (R,) with lo + R <= M expected, got {points.shape}, "
                         f"{idx.shape}, {target.shape}, lo={lo}")
    check_indices(idx, len(points), "idx")
    new = np.empty((len(idx), 3), np.float64)
    _spring(points, int(lo), idx, target, float(step), new)
    return new


@numba.njit(cache=True, nogil=True)
def _bucket(keys, n, starts, members):  # pragma: no cover - compiled
    for m in range(len(keys)):
        starts[keys[m] + 1] += 1
    for p in range(n):
        starts[p + 1] += starts[p]
    fill = starts[:-1].copy()
    for m in range(len(keys)):
        members[fill[keys[m]]] = m
        fill[keys[m]] += 1


def bucket_by(keys: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows grouped by key: keys (M,) integers in [0, n) -> starts (n + 1,) and members (M,),
    int32 (int64 past 2^31 rows), so that the rows with key p are
    ``members[starts[p] : starts[p + 1]]``, in increasing order (a counting sort)."""
    keys = np.ascontiguousarray(keys)
    if keys.ndim != 1:
        raise ValueError(f"keys must be (M,), got {keys.shape}")
    check_indices(keys, n, "keys")
    small = len(keys) < 2**31
    starts = np.zeros(n + 1, np.int32 if small else np.int64)
    members = np.empty(len(keys), np.int32 if small else np.int64)
    _bucket(keys, int(n), starts, members)
    return starts, members


@numba.njit(cache=True, nogil=True)
def _neighbours_in_buckets(grouped, members, starts, inputs, table, reach, first, last, idx, unsure):  # pragma: no cover
    k = idx.shape[1]
    d2s = np.empty(k)
    rows = np.empty(k, np.int64)
    count = 0
    for s in range(first, last):
        bx, by, bz = inputs[s, 0], inputs[s, 1], inputs[s, 2]
        for tq in range(starts[s], starts[s + 1]):
            qx, qy, qz = grouped[tq, 0], grouped[tq, 1], grouped[tq, 2]
            n = 0
            for j in range(table.shape[1]):
                p = table[s, j]
                for t in range(starts[p], starts[p + 1]):
                    if t == tq:
                        continue
                    dx, dy, dz = grouped[t, 0] - qx, grouped[t, 1] - qy, grouped[t, 2] - qz
                    n = _keep_nearest(d2s, rows, n, dx * dx + dy * dy + dz * dz, members[t])
            m = members[tq]
            for j in range(n):
                idx[m, j] = rows[j]
            dx, dy, dz = bx - qx, by - qy, bz - qz
            if not (n == k and 2.0 * (math.sqrt(d2s[k - 1]) + math.sqrt(dx * dx + dy * dy + dz * dz)) < reach[s] * _SURE):
                unsure[count] = m
                count += 1
    return count


def neighbours_in_buckets(grouped: np.ndarray, members: np.ndarray, starts: np.ndarray, inputs: np.ndarray, table: np.ndarray,
                          reach: np.ndarray, first: int, last: int, idx: np.ndarray) -> np.ndarray:
    """The k nearest other queries of every query whose nearest input is one of ``first .. last``,
    found through those inputs' rows of the table instead of a k-d tree of the queries, where
    that is certain; written into rows of ``idx`` (M, k) integer. Returns the rows it could not
    make certain (members' dtype), for the caller's tree.

    The M queries are grouped by nearest input (`bucket_by`: starts (N + 1,), members (M,)), and
    grouped (M, 3) float64 holds their positions in that order, ``queries[members]``, so that
    each bucket is read from one run of memory. inputs (N, 3) float64; table (N, w) and reach
    (N,): the inputs' `nearest_in_table` table. A query q of input s looks at the queries of the
    inputs in s's row. Any query q' within d_k of q is nearer to its own nearest input than to s,
    so that input lies within 2 (d_k + |q - s|) of s: when that is under reach[s] (by
    defaults.NEAREST_MARGIN), it is in s's row and q' was seen. The neighbours are sorted by
    distance (equal distances in the order seen). Only the shapes are checked: the buckets and
    table are the caller's to make valid (`refine.spread_points` makes them).
    """
    m, n = len(members), len(inputs)
    if (grouped.shape != (m, 3) or grouped.dtype != np.float64 or not grouped.flags.c_contiguous or starts.shape != (n + 1,)
            or inputs.shape != (n, 3) or table.ndim != 2 or len(table) != n or reach.shape != (n,) or idx.ndim != 2
            or len(idx) != m or not 0 <= first <= last <= n):
        raise ValueError(f"grouped (M, 3) float64 C-ordered, members (M,), starts (N + 1,), inputs (N, 3), table (N, w), "
                         f"reach (N,), idx (M, k) and 0 <= first <= last <= N expected, got {grouped.shape}, "
                         f"{members.shape}, {starts.shape}, {inputs.shape}, {table.shape}, {reach.shape}, {idx.shape}, "
                         f"first={first}, last={last}")
    unsure = np.empty(int(starts[last] - starts[first]), members.dtype)
    count = _neighbours_in_buckets(grouped, members, starts, np.ascontiguousarray(inputs, np.float64), table,
                                   np.ascontiguousarray(reach, np.float64), int(first), int(last), idx, unsure)
    return unsure[:count]


@numba.njit(cache=True, nogil=True)
def _clamp(q, points, nearest, around, out):  # pragma: no cover - compiled
    for m in range(len(q)):
        p = nearest[m]
        bx, by, bz = points[p, 0], points[p, 1], points[p, 2]
        ox, oy, oz = q[m, 0] - bx, q[m, 1] - by, q[m, 2] - bz
        dist = math.sqrt(ox * ox + oy * oy + oz * oz)
        safe = max(dist, _MIN_RADIUS)
        ux, uy, uz = ox / safe, oy / safe, oz / safe
        reach = -math.inf
        for j in range(around.shape[1]):
            n = around[p, j]
            reach = max(reach, (points[n, 0] - bx) * ux + (points[n, 1] - by) * uy + (points[n, 2] - bz) * uz)
        limit = max(reach, 0.0)
        scale = limit / safe if dist > limit else 1.0
        out[m, 0] = bx + ox * scale
        out[m, 1] = by + oy * scale
        out[m, 2] = bz + oz * scale


def clamp_offsets(queries: np.ndarray, points: np.ndarray, nearest: np.ndarray, around: np.ndarray) -> np.ndarray:
    """Pull each query back towards its nearest point no further than that point's
    neighbours reach its way: queries (M, 3) float64, points (N, 3) float64, nearest (M,)
    integer index of each query's nearest point, around (N, k) integer indices of each
    point's k nearest other points. Query q with nearest p and u = (q - p) / |q - p| keeps at
    most ``max(0, max_j (points[around[p, j]] - p) . u)`` of its distance from p. Returns
    (M, 3) float64."""
    q = np.ascontiguousarray(queries, np.float64)
    # around may be columns of a wider table (`refine.input_neighbours`): read in place, not copied per chunk
    points, nearest, around = np.ascontiguousarray(points, np.float64), np.ascontiguousarray(nearest), np.asarray(around)
    if q.ndim != 2 or q.shape[1] != 3 or nearest.shape != (len(q),) or around.ndim != 2 or len(around) != len(points):
        raise ValueError(f"queries (M, 3), nearest (M,), around (N, k) for points (N, 3) expected, got {q.shape}, "
                         f"{nearest.shape}, {around.shape}, {points.shape}")
    check_indices(nearest, len(points), "nearest")
    check_indices(around[nearest], len(points), "around")  # the rows this call reads: O(M k), not O(N k) per chunk
    out = np.empty_like(q)
    _clamp(q, points, nearest, around, out)
    return out


@numba.njit(cache=True, nogil=True)
def _nearest_among(moved, queries, points, idx, d, out):  # pragma: no cover - compiled
    m_count, k = idx.shape
    for m in range(m_count):
        best, best_d2 = -1, math.inf
        for j in range(k):
            p = idx[m, j]
            dx, dy, dz = points[p, 0] - moved[m, 0], points[p, 1] - moved[m, 1], points[p, 2] - moved[m, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best_d2:
                best, best_d2 = p, d2
        sx, sy, sz = moved[m, 0] - queries[m, 0], moved[m, 1] - queries[m, 1], moved[m, 2] - queries[m, 2]
        slack = (d[m, k - 1] - math.sqrt(sx * sx + sy * sy + sz * sz)) * _SURE
        out[m] = best if math.sqrt(best_d2) < slack else -1


def nearest_among(moved: np.ndarray, queries: np.ndarray, points: np.ndarray, idx: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """`puup.refine.nearest_among`'s loop, compiled: the same arguments and result."""
    moved, queries = np.ascontiguousarray(moved, np.float64), np.ascontiguousarray(queries, np.float64)
    idx, dist = np.ascontiguousarray(idx), np.ascontiguousarray(dist, np.float64)
    if moved.shape != queries.shape or moved.ndim != 2 or idx.shape != dist.shape or idx.shape[:1] != moved.shape[:1]:
        raise ValueError(f"moved and queries (M, 3), idx and dist (M, k) expected, got {moved.shape}, {queries.shape}, "
                         f"{idx.shape}, {dist.shape}")
    points = np.ascontiguousarray(points, np.float64)
    check_indices(idx, len(points), "idx")
    out = np.empty(len(moved), np.int64)
    _nearest_among(moved, queries, points, idx, dist, out)
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _keep_nearest(d2s, rows, n, d2, row):  # pragma: no cover - compiled
    """Insert (d2, row) into the n nearest kept so far in d2s and rows (sorted, at most len(d2s)),
    after those at an equal distance; returns how many are kept now."""
    k = len(d2s)
    if n == k and d2 >= d2s[k - 1]:
        return n
    pos = min(n, k - 1)
    while pos > 0 and d2s[pos - 1] > d2:
        d2s[pos] = d2s[pos - 1]
        rows[pos] = rows[pos - 1]
        pos -= 1
    d2s[pos] = d2
    rows[pos] = row
    return min(n + 1, k)


@numba.njit(cache=True, nogil=True)
def _nearest_in_table(q, points, seeds, table, reach, hops, out_d, out_i, sure):  # pragma: no cover - compiled
    m_count, k = out_d.shape
    width = table.shape[1]
    d2s = np.empty(width)
    for m in range(m_count):
        s = seeds[m]
        qx, qy, qz = q[m, 0], q[m, 1], q[m, 2]
        for hop in range(hops + 1):
            best, best_d2 = -1, math.inf
            for j in range(width):
                p = table[s, j]
                dx, dy, dz = points[p, 0] - qx, points[p, 1] - qy, points[p, 2] - qz
                d2 = dx * dx + dy * dy + dz * dz
                d2s[j] = d2
                if d2 < best_d2:
                    best, best_d2 = p, d2
            if best == s or hop == hops:
                break
            dx, dy, dz = points[s, 0] - qx, points[s, 1] - qy, points[s, 2] - qz
            if best_d2 >= dx * dx + dy * dy + dz * dz:
                break
            s = best  # a nearer point than the seed: its row holds the query's neighbours more surely
        n = 0  # the k smallest of d2s, in the row's order where equal
        for j in range(width):
            n = _keep_nearest(out_d[m], out_i[m], n, d2s[j], table[s, j])
        for j in range(k):
            out_d[m, j] = math.sqrt(out_d[m, j])
        dx, dy, dz = points[s, 0] - qx, points[s, 1] - qy, points[s, 2] - qz
        sure[m] = math.sqrt(dx * dx + dy * dy + dz * dz) + out_d[m, k - 1] < reach[s] * _SURE


def nearest_in_table(queries: np.ndarray, points: np.ndarray, seeds: np.ndarray, table: np.ndarray, reach: np.ndarray,
                     k: int, *, hops: int = defaults.TABLE_HOPS, table_checked: bool = False,
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``k`` nearest ``points`` of each query, found in a table of the points' own neighbours
    instead of a k-d tree, where that is certain.

    queries (M, 3) float64; seeds (M,) integer: an input point near each query (where it came
    from); table (N, w) integer: row p holds the w nearest points of point p, itself included
    (a k-d tree query of the points against themselves, k = w); reach (N,) float64: the
    distance of the last of them. From its seed a query moves to the nearest point of the
    seed's row while that is nearer than the seed (at most ``hops`` times), and takes the k
    nearest of the last row. Every point nearer to seed s than reach[s] is in s's row, so when
    ``|q - s| + d_k < reach[s]`` (by defaults.NEAREST_MARGIN) those k are the k nearest of all.
    Returns dist (M, k) float64 sorted, idx (M, k) int64, and sure (M,) bool; where sure is
    False the k are only the row's nearest (the caller asks the tree). The distances are the
    k-d tree's to the bit (the same sums, in the same order); equally distant points may come
    in another order than the tree's. table_checked: the caller made the table from a k-d tree
    of ``points`` (`refine.input_neighbours`) and calls this once per chunk of queries, so the
    table's N x w indices are not bounds-checked on every call (the seeds always are).
    """
    q = np.ascontiguousarray(queries, np.float64)
    points, reach = np.ascontiguousarray(points, np.float64), np.ascontiguousarray(reach, np.float64)
    seeds, table = np.ascontiguousarray(seeds), np.ascontiguousarray(table)
    if (q.ndim != 2 or q.shape[1] != 3 or seeds.shape != (len(q),) or table.ndim != 2 or len(table) != len(points)
            or reach.shape != (len(points),) or not 1 <= k <= table.shape[1]):
        raise ValueError(f"queries (M, 3), seeds (M,), table (N, w >= k), reach (N,) for points (N, 3) and k >= 1 expected, "
                         f"got {q.shape}, {seeds.shape}, {table.shape}, {reach.shape}, {points.shape}, k={k}")
    check_indices(seeds, len(points), "seeds")
    if not table_checked:
        check_indices(table, len(points), "table")
    dist = np.empty((len(q), k), np.float64)
    idx = np.empty((len(q), k), np.int64)
    sure = np.empty(len(q), np.bool_)
    if len(q):
        _nearest_in_table(q, points, seeds, table, reach, int(hops), dist, idx, sure)
    return dist, idx, sure


@numba.njit(cache=True, nogil=True)
def _farthest(p, k, start, out):  # pragma: no cover - compiled
    n = p.shape[0]
    d = np.empty(n, np.float32)
    x, y, z = p[start, 0], p[start, 1], p[start, 2]
    for i in range(n):
        dx, dy, dz = p[i, 0] - x, p[i, 1] - y, p[i, 2] - z
        d[i] = dx * dx + dy * dy + dz * dz
    out[0] = start
    for s in range(1, k):
        best, far = 0, np.float32(-1.0)
        for i in range(n):
            if d[i] >= far:  # ties to the last index, as fpsample's
                far, best = d[i], i
        out[s] = best
        x, y, z = p[best, 0], p[best, 1], p[best, 2]
        for i in range(n):
            dx, dy, dz = p[i, 0] - x, p[i, 1] - y, p[i, 2] - z
            e = dx * dx + dy * dy + dz * dz
            if e < d[i]:
                d[i] = e


def farthest_point_order(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Exact farthest point sampling of points (N, 3) float32 from row ``start``: (k,) int64,
    each row farthest (squared distances in float32) from those before it, ties to the last
    row, as ``fpsample.fps_sampling`` picks them (the same indices on 2,000 random patches and
    300 with duplicates; tested). It releases the GIL, so patches can be ordered on threads
    (`puup.pipeline.prepare_patches`), where fpsample holds it."""
    p = np.ascontiguousarray(points, np.float32)
    if p.ndim != 2 or p.shape[1] != 3 or not 1 <= k <= len(p) or not 0 <= start < len(p):
        raise ValueError(f"points (N, 3), 1 <= k <= N and 0 <= start < N expected, got {p.shape}, k={k}, start={start}")
    out = np.empty(k, np.int64)
    _farthest(p, int(k), int(start), out)
    return out
