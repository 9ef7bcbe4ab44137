"""Geometric operators of PU-Net written with ONNX-friendly ops.

Everything here exports to stock ONNX (MatMul, TopK, Gather, Where, arithmetic), so the
model runs in onnxruntime with no custom domain. Each fast op has a slow, obviously
correct `*_naive` reference next to it; tests compare them.

Conventions: batches first, channels last. ``xyz: (B, N, 3) float32``; index tensors are
int64 and index the point axis of the tensor they are used with.
"""

from __future__ import annotations

import torch

# Smallest distance used as an inverse-distance weight denominator. clamp_min, not
# "+ eps": the dynamo exporter's optimiser folds an added epsilon away (NaN at d = 0).
MIN_INTERP_DISTANCE = 1e-8


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared Euclidean distances.

    a: (B, S, 3), b: (B, N, 3) float32 -> (B, S, N) float32, squared, clamped at 0
    (the |a|^2 + |b|^2 - 2ab expansion can round slightly below zero).
    """
    d = (a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(1) - 2.0 * torch.matmul(a, b.transpose(1, 2))
    return d.clamp_min(0.0)


def gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Pick rows of `x` per batch: out[b, ...] = x[b, idx[b, ...]].

    x: (B, N, C), idx: (B, *S) int64 in [0, N) -> (B, *S, C). Exports to a single Gather
    on the flattened points (cheaper than GatherElements on an expanded index).
    """
    b, n, c = x.shape
    offset = (torch.arange(b, device=idx.device, dtype=idx.dtype) * n).view(b, *([1] * (idx.dim() - 1)))
    flat = (idx + offset).reshape(-1)
    out = x.reshape(b * n, c).index_select(0, flat)
    return out.reshape(*idx.shape, c)


def gather_points_naive(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Reference for `gather_points`: a Python loop over the batch."""
    return torch.stack([x[i][idx[i]] for i in range(x.shape[0])])


def ball_query(xyz: torch.Tensor, centroids: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """The k nearest points of each centroid within `radius`, padded with the nearest.

    xyz: (B, N, 3) points to group, centroids: (B, S, 3), k <= N.
    Returns idx: (B, S, k) int64 into xyz, neighbours sorted by distance; slots whose
    neighbour lies farther than `radius` repeat the nearest point (PointNet++ pads with
    the first point found; here the first is the nearest, so a centroid that is itself
    a point of xyz always groups at least itself).
    """
    return within_radius(*nearest_k(square_distance(centroids, xyz), k), radius)


def nearest_k(d2: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k smallest of squared distances ``d2 (B, S, N)`` along the last axis, nearest
    first: ``(B, S, k)`` float32 distances and int64 indices (`ball_query`'s first half).
    The first k' columns are the k' nearest, so one call serves every level that groups
    the same rows of ``d2`` with k' <= k neighbours (PUNet.features)."""
    return torch.topk(d2, k, dim=-1, largest=False, sorted=True)


def within_radius(d2: torch.Tensor, idx: torch.Tensor, radius: float) -> torch.Tensor:
    """`ball_query`'s second half: of the sorted neighbours ``idx`` at squared distances
    ``d2`` (`nearest_k`), those farther than ``radius`` replaced by the nearest."""
    return torch.where(d2 > radius * radius, idx[..., :1], idx)


def ball_query_naive(xyz: torch.Tensor, centroids: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Reference for `ball_query`: loops over batch and centroids, stable sort by distance."""
    b, s, _ = centroids.shape
    out = torch.empty(b, s, k, dtype=torch.int64)
    for i in range(b):
        for j in range(s):
            d = ((xyz[i] - centroids[i, j]) ** 2).sum(-1)
            order = torch.sort(d, stable=True).indices[:k]
            inside = d[order] <= radius * radius
            out[i, j] = torch.where(inside, order, order[0])
    return out


def group_points(xyz: torch.Tensor, features: torch.Tensor | None, centroids: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather each centroid's neighbourhood: relative xyz, then the point features.

    xyz: (B, N, 3), features: (B, N, C) or None, centroids: (B, S, 3), idx: (B, S, K).
    Returns (B, S, K, 3 + C) float32; xyz relative to the centroid, not rescaled.
    """
    grouped = gather_points(xyz, idx) - centroids.unsqueeze(2)
    if features is None:
        return grouped
    return torch.cat([grouped, gather_points(features, idx)], dim=-1)


def three_interpolate(dst: torch.Tensor | None, src: torch.Tensor, features: torch.Tensor,
                      d2: torch.Tensor | None = None) -> torch.Tensor:
    """Inverse-distance interpolation from the 3 nearest source points.

    dst: (B, N, 3) where to interpolate (None when d2 is given), src: (B, S, 3) with S >= 3, features: (B, S, C).
    Weights are 1 / Euclidean distance (clamped at MIN_INTERP_DISTANCE), normalised to
    sum to 1. d2: ``square_distance(dst, src)`` when the caller has it (None: computed
    here). Returns (B, N, C) float32.
    """
    if d2 is None:
        d2 = square_distance(dst, src)
    d2, idx = nearest_k(d2, 3)
    w = 1.0 / torch.sqrt(d2).clamp_min(MIN_INTERP_DISTANCE)
    w = w / w.sum(-1, keepdim=True)
    return (gather_points(features, idx) * w.unsqueeze(-1)).sum(2)


def three_interpolate_naive(dst: torch.Tensor, src: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """Reference for `three_interpolate`: loops over batch and destination points."""
    b, n, _ = dst.shape
    out = torch.zeros(b, n, features.shape[-1], dtype=features.dtype)
    for i in range(b):
        for j in range(n):
            d = torch.sqrt(((src[i] - dst[i, j]) ** 2).sum(-1))
            order = torch.sort(d, stable=True).indices[:3]
            w = 1.0 / d[order].clamp_min(MIN_INTERP_DISTANCE)
            out[i, j] = (features[i, order] * (w / w.sum()).unsqueeze(-1)).sum(0)
    return out
