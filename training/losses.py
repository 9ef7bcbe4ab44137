"""Training losses of PU-Net (Yu et al., CVPR 2018, section 3.3): EMD reconstruction, repulsion, and Chamfer.

Conventions, shared by every function here:

- Point sets are torch tensors ``(B, M, 3)`` in the jointly normalised patch frame
  (input patch centroid at the origin, farthest input point at radius 1).
- EMD uses Euclidean distances, NOT squared, like PU-Net's approxmatch-based EMD:
  ``L_emd = 1/(B M) * sum_b sum_i |pred_bi - gt_b,sigma(i)|`` with ``sigma`` the bijection
  minimising the summed distance. The bijection is found exactly (Hungarian algorithm,
  scipy ``linear_sum_assignment``) on detached coordinates and then held fixed, so the
  gradient is that of the optimal pairing (the EMD's gradient almost everywhere).
- Repulsion follows the paper's formula, averaged rather than summed, as PU-Net's code
  (``tf.reduce_mean``) does, which is what the paper's weight alpha = 0.01 goes with:
  ``L_rep = 1/(B M k) * sum_b sum_i sum_{i' in K(i)} eta(r) w(r)``, ``r = |x_i' - x_i|``,
  ``eta(r) = -r``, ``w(r) = exp(-r^2 / h^2)``, ``K(i)`` the k = 5 nearest other points.
  It is <= 0 and falls as points spread out. (PU-Net's code adds a constant 0.07 and
  keeps 4 neighbours; we keep the paper's k = 5 and no constant.)
- Chamfer (for the ablation) is squared: mean squared nearest distance pred→gt plus gt→pred.
- Neighbours and matchings are found without gradient (scipy on detached float64
  copies); distances are then recomputed differentiably from the tensors.
- Every default (alpha, k, h, EMD threads) is that of :class:`training.config.LossConfig`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from puup.checks import check_shape
from training.config import LOSS_KINDS, MIN_SQUARED_DISTANCE, LossConfig


class LossParts(NamedTuple):
    """``loss``: scalar tensor to backpropagate; ``parts``: each term and the total as floats, for logging."""

    loss: torch.Tensor
    parts: dict[str, float]


def _check_tensor_points(name: str, points) -> None:
    """A (B, M >= 1, 3) torch tensor; the shape rule is puup.checks.check_shape."""
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    check_shape(points, ("B", "M", 3), name=name)
    if points.shape[1] == 0:
        raise ValueError(f"{name} has no points: shape {tuple(points.shape)}")


def _check_pair(pred, gt, *, same_size: bool) -> None:
    _check_tensor_points("pred", pred)
    _check_tensor_points("gt", gt)
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(f"pred and gt must have the same batch size, got {pred.shape[0]} and {gt.shape[0]}")
    if same_size and pred.shape[1] != gt.shape[1]:
        raise ValueError(f"EMD needs as many pred as gt points, got {pred.shape[1]} and {gt.shape[1]}")


def _distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last axis, differentiable at 0 (squared distance clamped first)."""
    return torch.sqrt(torch.clamp(((a - b) ** 2).sum(-1), min=MIN_SQUARED_DISTANCE))


def _to_numpy(points) -> np.ndarray:
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    return np.asarray(points, dtype=np.float64)


# --- EMD ---------------------------------------------------------------------------------------


def emd_matching(pred: np.ndarray, gt: np.ndarray, *, workers: int = LossConfig.emd_workers) -> np.ndarray:
    """The optimal bijection per patch: ``sigma (B, M) int64``, pred[b, i] ↔ gt[b, sigma[b, i]].

    ``pred, gt: (B, M, 3)`` numpy arrays (or tensors, detached), converted to float64.
    Minimises the summed Euclidean (not squared) distance exactly with scipy's
    ``linear_sum_assignment``, one patch per task on ``workers`` threads. Measured here
    at M = 1024: about 10 ms per patch when pred is near gt, 50 ms at 0.05 noise and
    0.1-0.2 s when far (early training).
    """
    from concurrent.futures import ThreadPoolExecutor

    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    pred, gt = _to_numpy(pred), _to_numpy(gt)
    check_shape(pred, ("B", "M", 3), name="pred")
    check_shape(gt, ("B", "M", 3), name="gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape for EMD, got {pred.shape} and {gt.shape}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")

    def match(b: int) -> np.ndarray:
        rows, cols = linear_sum_assignment(cdist(pred[b], gt[b]))
        out = np.empty(len(rows), dtype=np.int64)
        out[rows] = cols
        return out

    if workers == 1 or len(pred) == 1:
        rows = [match(b) for b in range(len(pred))]
    else:
        with ThreadPoolExecutor(min(workers, len(pred))) as pool:
            rows = list(pool.map(match, range(len(pred))))
    return np.stack(rows) if rows else np.empty(pred.shape[:2], dtype=np.int64)


def emd_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    matching: np.ndarray | torch.Tensor | None = None,
    *,
    workers: int = LossConfig.emd_workers,
) -> torch.Tensor:
    """Earth mover's distance: mean Euclidean distance (not squared) over the optimal pairing.

    ``pred, gt: (B, M, 3)`` float tensors; ``matching: (B, M)`` integer indices into gt
    (from :func:`emd_matching`), computed from detached ``pred``/``gt`` on ``workers``
    threads when None.
    Returns a scalar tensor, averaged over the B * M pairs; gradients flow into pred
    (and gt, if it requires them) through the fixed pairing.
    """
    _check_pair(pred, gt, same_size=True)
    if matching is None:
        matching = emd_matching(pred, gt, workers=workers)
    matching = torch.as_tensor(matching)
    if tuple(matching.shape) != tuple(pred.shape[:2]):
        raise ValueError(f"matching must have shape {tuple(pred.shape[:2])}, got {tuple(matching.shape)}")
    index = matching.to(device=gt.device, dtype=torch.int64)
    matched = torch.gather(gt, 1, index[:, :, None].expand(-1, -1, 3))
    return _distance(pred, matched).mean()


def emd_cost_naive(pred: np.ndarray, gt: np.ndarray) -> float:
    """Reference: the optimal assignment's mean Euclidean cost over all B * M pairs, straight from scipy."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    pred, gt = _to_numpy(pred), _to_numpy(gt)
    total = 0.0
    for p, g in zip(pred, gt):
        cost = cdist(p, g)
        rows, cols = linear_sum_assignment(cost)
        total += cost[rows, cols].sum()
    return total / (pred.shape[0] * pred.shape[1])


# --- repulsion ---------------------------------------------------------------------------------


def knn_indices(points, k: int, *, exclude_self: bool = True) -> np.ndarray:
    """``(B, M, k) int64`` indices of each point's k nearest neighbours within its own set, nearest first.

    ``points: (B, M, 3)`` tensor or array, detached to float64; scipy cKDTree. With
    ``exclude_self`` the point itself is left out (with duplicates, a coincident twin may
    still appear, at distance 0).
    """
    from scipy.spatial import cKDTree

    pts = _to_numpy(points)
    extra = 1 if exclude_self else 0
    if not 1 <= k <= pts.shape[1] - extra:
        raise ValueError(f"k must be in [1, {pts.shape[1] - extra}] for {pts.shape[1]} points, got {k}")
    out = np.empty((pts.shape[0], pts.shape[1], k), dtype=np.int64)
    for b, p in enumerate(pts):
        _, idx = cKDTree(p).query(p, k=k + extra)
        idx = idx.reshape(len(p), k + extra)
        if exclude_self:
            # cKDTree returns the point itself first unless a duplicate ties with it; drop self wherever it sits.
            is_self = idx == np.arange(len(p))[:, None]
            has_self = is_self.any(axis=1)
            is_self[~has_self, -1] = True
            idx = idx[~is_self].reshape(len(p), k)
        out[b] = idx
    return out


def _gather_neighbours(points: torch.Tensor, index: np.ndarray) -> torch.Tensor:
    """``points (B, M, 3)``, ``index (B, M, k)`` → ``(B, M, k, 3)`` neighbour coordinates (differentiable)."""
    b, m, k = index.shape
    idx = torch.as_tensor(index, device=points.device).reshape(b, m * k, 1).expand(-1, -1, 3)
    return torch.gather(points, 1, idx).reshape(b, m, k, 3)


def repulsion_loss(pred: torch.Tensor, *, k: int = LossConfig.repulsion_neighbours, h: float = LossConfig.repulsion_h) -> torch.Tensor:
    """The paper's repulsion term, averaged: ``-mean_{b,i,i' in K(i)} r exp(-r^2 / h^2)``, ``r = |x_i' - x_i|``.

    ``pred: (B, M, 3)`` float tensor; ``k`` nearest other points per point (found without
    gradient); ``h`` in the units of pred. Returns a scalar tensor <= 0.
    """
    _check_tensor_points("pred", pred)
    if not h > 0:
        raise ValueError(f"h must be > 0, got {h!r}")
    neighbours = _gather_neighbours(pred, knn_indices(pred, k))
    r = _distance(neighbours, pred[:, :, None, :])
    return -(r * torch.exp(-(r**2) / h**2)).mean()


def repulsion_loss_naive(pred: torch.Tensor, *, k: int = LossConfig.repulsion_neighbours, h: float = LossConfig.repulsion_h) -> torch.Tensor:
    """Reference for :func:`repulsion_loss`: dense pairwise distances and torch.topk (O(M^2) memory)."""
    _check_tensor_points("pred", pred)
    r2 = ((pred[:, :, None, :] - pred[:, None, :, :]) ** 2).sum(-1)
    eye = torch.eye(pred.shape[1], dtype=torch.bool, device=pred.device)
    r2 = r2.masked_fill(eye, float("inf"))
    r2 = torch.topk(r2, k, dim=2, largest=False).values
    r = torch.sqrt(torch.clamp(r2, min=MIN_SQUARED_DISTANCE))
    return -(r * torch.exp(-(r**2) / h**2)).mean()


# --- Chamfer ---------------------------------------------------------------------------------


def _nearest_indices(query, reference) -> np.ndarray:
    """``(B, Q) int64`` index in ``reference[b]`` of the point nearest each ``query[b]`` point.

    Found with scipy cKDTree on detached float64 copies, so without gradient.
    """
    from scipy.spatial import cKDTree

    q, r = _to_numpy(query), _to_numpy(reference)
    return np.stack([cKDTree(rb).query(qb, k=1)[1] for qb, rb in zip(q, r)]).astype(np.int64)


def chamfer_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Squared Chamfer distance: ``mean_i min_j |p_i - g_j|^2 + mean_j min_i |p_i - g_j|^2``, averaged over the batch.

    ``pred: (B, M, 3)``, ``gt: (B, N, 3)`` float tensors (M and N may differ). Nearest
    neighbours come from scipy cKDTree on detached copies; the squared distances to them
    are recomputed differentiably. Returns a scalar tensor.
    """
    _check_pair(pred, gt, same_size=False)
    to_gt = torch.as_tensor(_nearest_indices(pred, gt), device=gt.device)
    to_pred = torch.as_tensor(_nearest_indices(gt, pred), device=pred.device)
    nearest_gt = torch.gather(gt, 1, to_gt[:, :, None].expand(-1, -1, 3))
    nearest_pred = torch.gather(pred, 1, to_pred[:, :, None].expand(-1, -1, 3))
    return ((pred - nearest_gt) ** 2).sum(-1).mean() + ((gt - nearest_pred) ** 2).sum(-1).mean()


def chamfer_loss_naive(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Reference for :func:`chamfer_loss` via dense ``torch.cdist`` (O(M N) memory)."""
    _check_pair(pred, gt, same_size=False)
    d2 = torch.cdist(pred, gt) ** 2
    return d2.min(dim=2).values.mean() + d2.min(dim=1).values.mean()


# --- total ---------------------------------------------------------------------------------------


def total_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    *,
    alpha: float = LossConfig.alpha,
    kind: str = LossConfig.kind,
    matching: np.ndarray | None = None,
    workers: int = LossConfig.emd_workers,
    k: int = LossConfig.repulsion_neighbours,
    h: float = LossConfig.repulsion_h,
) -> LossParts:
    """PU-Net's joint loss ``L_rec + alpha * L_rep`` (weight decay is the optimiser's job).

    ``pred, gt: (B, M, 3)`` float tensors; ``kind``: ``"emd"`` (the paper) or
    ``"chamfer"`` (ablation); ``matching`` and ``workers`` go to :func:`emd_loss`;
    ``k`` and ``h`` to :func:`repulsion_loss`. Returns the
    scalar loss and ``parts`` with keys ``kind`` (i.e. "emd" or "chamfer"), ``"repulsion"``
    and ``"total"`` as floats.
    """
    if kind not in LOSS_KINDS:
        raise ValueError(f"kind must be one of {LOSS_KINDS}, got {kind!r}")
    if not alpha >= 0:
        raise ValueError(f"alpha must be >= 0, got {alpha!r}")
    if kind == "emd":
        reconstruction = emd_loss(pred, gt, matching, workers=workers)
    else:
        if matching is not None:
            raise ValueError("matching is only used with kind='emd'")
        reconstruction = chamfer_loss(pred, gt)
    repulsion = repulsion_loss(pred, k=k, h=h)
    loss = reconstruction + alpha * repulsion
    parts = {
        kind: float(reconstruction.detach()),
        "repulsion": float(repulsion.detach()),
        "total": float(loss.detach()),
    }
    return LossParts(loss, parts)
