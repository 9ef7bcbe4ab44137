"""Cut a cloud into overlapping patches of the model's size, and merge patch outputs.

Tiling rule: ceil(overlap * N / P) seeds by farthest point sampling; each patch is the P
nearest points of its seed. Any point no patch contains becomes a seed of a further round
(seeds chosen by FPS among the uncovered points), until every point is in a patch. With
overlap = 2 each point lies in about two patches on average.

Merge rule: each input point is *owned* by the patch in which it ranks nearest to the
seed (deepest inside), and only the owner's r outputs of that point are kept, so every
point contributes exactly r candidates, all from a patch that saw it from the inside.
The pooled candidates are then reduced by farthest point sampling to the exact count.
Pooling every patch's outputs instead lets FPS, which always picks the most isolated
candidates first, collect the strays that patches produce at their rims: on the val
meshes that doubled the Chamfer distance (docs/benchmarks.md).

Cell tiling (`extract_cells`, for models that take wide patches): the ball rule above runs
each point through the network about twice (coverage 2: FPS balls cannot cover a surface
with less, and the coverage rounds add a patch at every gap). Here the cloud is cut into
cells of equal size by recursive bisection, each point is owned by its own cell, and each
patch is its cell plus a halo of the points nearest the cell, up to the patch width: with
cells of 800 and patches of 1,024 points, 78 % of the network's work is kept. The patch is
scaled by its model-patch_size points nearest the seed (`normalise_patches(scale_rows=)`),
so the network sees its training scale, and the halo gives owned points as much context on
every side as a ball patch gives its owned points (docs/benchmarks.md, "Cell tiling").
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from puup import defaults
from puup.geometry import knn_points, sample_farthest_points


class Tiling(NamedTuple):
    """``seeds (S,) int64`` and ``patches (S, P) int64``, both indices into the points;
    each patch row starts with its seed and is sorted by distance from it."""

    seeds: np.ndarray
    patches: np.ndarray

    @property
    def coverage(self) -> np.ndarray:
        """(N,) int64: how many patches contain each point (N inferred from the indices)."""
        return np.bincount(self.patches.ravel())


def extract_patches(points: np.ndarray, patch_size: int, *, overlap: float = defaults.PATCH_OVERLAP, start: int = 0) -> Tiling:
    """Tile `points` (N, 3) float64 into patches of `patch_size` points covering every point.

    A cloud smaller than one patch becomes one patch with its points repeated cyclically
    (duplicates sort last in the FPS order, so every FPS prefix is still spread out).
    start: index of the first FPS seed.
    """
    n = len(points)
    if patch_size < 1:
        raise ValueError(f"patch_size must be >= 1, got {patch_size}")
    if overlap < 1:
        raise ValueError(f"overlap must be >= 1, got {overlap}")
    if n <= patch_size:
        order = np.argsort(np.linalg.norm(points - points[start], axis=1), kind="stable")
        return Tiling(np.array([start], np.int64), np.resize(order, patch_size)[None].astype(np.int64))
    from scipy.spatial import cKDTree

    tree = cKDTree(points)  # one tree for the first round and every coverage round
    count = min(n, math.ceil(overlap * n / patch_size))
    seeds = sample_farthest_points(points, count, start=start)
    patches = knn_points(points, points[seeds], patch_size, workers=-1, tree=tree).idx
    covered = np.zeros(n, bool)
    covered[patches.ravel()] = True
    all_seeds, all_patches = [seeds], [patches]
    while not covered.all():
        left = np.flatnonzero(~covered)
        extra = left[sample_farthest_points(points[left], max(1, math.ceil(len(left) / patch_size)))]
        more = knn_points(points, points[extra], patch_size, workers=-1, tree=tree).idx
        covered[more.ravel()] = True
        all_seeds.append(extra)
        all_patches.append(more)
    return Tiling(np.concatenate(all_seeds), np.concatenate(all_patches))


class CellTiling(NamedTuple):
    """``seeds (S,)``, ``patches (S, P)`` int64 indices into the points, and ``owned (S, P)
    bool``: exactly one True per point, in its cell's patch. Each patch row starts with its
    seed, then its cell's points by distance from the seed, then the halo."""

    seeds: np.ndarray
    patches: np.ndarray
    owned: np.ndarray

    @property
    def coverage(self) -> np.ndarray:
        """(N,) int64: how many patches contain each point."""
        return np.bincount(self.patches.ravel())


def bisect_cells(points: np.ndarray, cell_points: int) -> np.ndarray:
    """Cut ``points (N, 3)`` into S = ceil(N / cell_points) cells of floor or ceil(N / S)
    points: ``(N,) int64`` cell labels in [0, S).

    Recursive bisection: a node that must hold k cells is cut across the longest side of
    its bounding box at the count that gives its two halves k // 2 and k - k // 2 cells,
    so every cell gets the same share of points (± 1) and stays compact.
    """
    n = len(points)
    labels = np.empty(n, np.int64)
    stack = [(np.arange(n), max(1, math.ceil(n / cell_points)))]
    count = 0
    while stack:
        idx, k = stack.pop()
        if k == 1:
            labels[idx] = count
            count += 1
            continue
        p = points[idx]
        axis = int(np.argmax(p.max(axis=0) - p.min(axis=0)))
        cut = round(len(idx) * (k // 2) / k)
        part = np.argpartition(p[:, axis], cut)
        stack.append((idx[part[cut:]], k - k // 2))
        stack.append((idx[part[:cut]], k // 2))
    return labels


def extract_cells(
    points: np.ndarray, patch_points: int, cell_points: int, *, halo_neighbours: int = defaults.CELL_HALO_NEIGHBOURS,
) -> CellTiling:
    """Tile `points` (N, 3) float64, N > patch_points, into patches of `patch_points` rows
    around cells of at most `cell_points` < patch_points points (`bisect_cells`).

    A cell's seed is its point nearest the cell's centroid. Its halo is the points of other
    cells in order of their distance to the cell (over each point's `halo_neighbours`
    nearest points); when that gives fewer than patch_points - cell rows, the seed's nearest
    points outside the patch fill the rest.
    """
    n = len(points)
    if not 0 < cell_points < patch_points < n:
        raise ValueError(f"need 0 < cell_points < patch_points < N, got {cell_points}, {patch_points}, {n}")
    from scipy.spatial import cKDTree

    labels = bisect_cells(points, cell_points)
    s = int(labels.max()) + 1
    counts = np.bincount(labels, minlength=s)
    centroids = np.stack([np.bincount(labels, weights=points[:, d], minlength=s) for d in range(3)], axis=1)
    centroids /= counts[:, None]
    to_centroid = np.linalg.norm(points - centroids[labels], axis=1)
    by_cell = np.lexsort((np.arange(n), to_centroid, labels))
    starts = np.searchsorted(labels[by_cell], np.arange(s + 1))
    seeds = by_cell[starts[:-1]]
    to_seed = np.linalg.norm(points - points[seeds[labels]], axis=1)
    members = np.lexsort((np.arange(n), to_seed, labels))  # cell by cell, seed first
    tree = cKDTree(points)
    k = min(halo_neighbours, n)
    patches = np.empty((s, patch_points), np.int64)
    owned = np.zeros((s, patch_points), bool)
    # CELL_BLOCK_POINTS member points at a time, so the neighbour lists never hold the whole cloud
    block = max(1, defaults.CELL_BLOCK_POINTS // max(1, int(counts.max())))
    for lo in range(0, s, block):
        hi = min(s, lo + block)
        rows = members[starts[lo] : starts[hi]]
        dist, near = tree.query(points[rows], k=k, workers=-1)
        # point near[q, j] lies at dist[q, j] from cell labels[rows[q]]: a halo candidate of that cell
        cell = np.repeat(labels[rows], k)
        cand, cand_d = near.ravel(), dist.ravel()
        other = labels[cand] != cell
        cell, cand, cand_d = cell[other], cand[other], cand_d[other]
        order = np.lexsort((cand_d, cand, cell))  # nearest occurrence of each (cell, point) first
        cell, cand, cand_d = cell[order], cand[order], cand_d[order]
        first = np.ones(len(cell), bool)
        first[1:] = (cell[1:] != cell[:-1]) | (cand[1:] != cand[:-1])
        cell, cand, cand_d = cell[first], cand[first], cand_d[first]
        order = np.lexsort((cand, cand_d, cell))
        cell, cand = cell[order], cand[order]
        halo_starts = np.searchsorted(cell, np.arange(lo, hi + 1))
        for c in range(lo, hi):
            own = members[starts[c] : starts[c + 1]]
            halo = cand[halo_starts[c - lo] : halo_starts[c - lo + 1]][: patch_points - len(own)]
            row = np.concatenate([own, halo])
            if len(row) < patch_points:
                _, nearest = tree.query(points[seeds[c]], k=min(n, 2 * patch_points))
                row = np.concatenate([row, nearest[~np.isin(nearest, row)][: patch_points - len(row)]])
            patches[c] = row
            owned[c, : len(own)] = True
    return CellTiling(seeds, patches, owned)


def assign_owners(tiling: Tiling, n: int) -> np.ndarray:
    """Which patch row owns each point: ``(S, P) bool``, exactly one True per point.

    A point's owner is the patch where its rank (distance order from the seed) is lowest;
    ties go to the earlier patch. Repeated entries of a padded patch are owned once.
    """
    s, p = tiling.patches.shape
    idx = tiling.patches.ravel()
    rank = np.tile(np.arange(p), s)
    order = np.lexsort((np.arange(s * p), rank, idx))
    first = np.ones(len(order), bool)
    first[1:] = idx[order][1:] != idx[order][:-1]
    owned = np.zeros(s * p, bool)
    owned[order[first]] = True
    if first.sum() != n:
        raise ValueError(f"tiling covers {first.sum()} of {n} points")
    return owned.reshape(s, p)


def order_patch_fps(patch: np.ndarray, prefix: int | None = None, *, compiled: bool = False) -> np.ndarray:
    """FPS order of one normalised patch (P, 3) float32, from index 0: (P,) int64, a
    permutation of the patch's rows.

    Once only exact duplicates are left, every distance is 0 and fpsample repeats an
    index it has already picked; the rows it never reached (duplicates of chosen points)
    are appended in index order, so every prefix is still an FPS set and no row is lost.
    prefix: order only the first ``prefix`` rows by FPS (the network's centroid sets are
    prefixes of at most P / 2 rows; exact FPS is O(P x prefix)) and append the others in
    index order; None: all P. compiled: `sample_farthest_points`'s (the same order).
    """
    idx = sample_farthest_points(patch, len(patch) if prefix is None else min(prefix, len(patch)), start=0, exact=True,
                                 compiled=compiled)
    _, first = np.unique(idx, return_index=True)
    if len(first) == len(patch):
        return idx
    seen = idx[np.sort(first)]
    return np.concatenate([seen, np.setdiff1d(np.arange(len(patch)), seen)])


def merge_patches(candidates: np.ndarray, count: int, *, start: int = 0) -> np.ndarray:
    """Reduce the pooled patch outputs (M, 3) float64 to exactly `count` points by FPS.

    Returns (count, 3) float64. Uses bucket FPS above geometry.EXACT_FPS_MAX_POINTS.
    """
    if not 1 <= count <= len(candidates):
        raise ValueError(f"count must be in [1, {len(candidates)}], got {count}")
    return candidates[sample_farthest_points(candidates, count, start=start)]
