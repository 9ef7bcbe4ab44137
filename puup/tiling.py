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


def order_patch_fps(patch: np.ndarray) -> np.ndarray:
    """FPS order of one normalised patch (P, 3) float32, from index 0: (P,) int64, a
    permutation of the patch's rows.

    Once only exact duplicates are left, every distance is 0 and fpsample repeats an
    index it has already picked; the rows it never reached (duplicates of chosen points)
    are appended in index order, so every prefix is still an FPS set and no row is lost.
    """
    idx = sample_farthest_points(patch, len(patch), start=0, exact=True)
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
