"""Tests for training/losses.py: EMD, repulsion, Chamfer and their sum, against hand values and naive references."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from training.losses import (
    chamfer_loss,
    chamfer_loss_naive,
    emd_cost_naive,
    emd_loss,
    emd_matching,
    knn_indices,
    repulsion_loss,
    repulsion_loss_naive,
    total_loss,
)


def assert_close(actual, expected, *, atol=1e-6, rtol=1e-6):
    actual = actual.detach().numpy() if isinstance(actual, torch.Tensor) else np.asarray(actual)
    expected = expected.detach().numpy() if isinstance(expected, torch.Tensor) else np.asarray(expected)
    assert actual.shape == expected.shape, f"shape {actual.shape} != {expected.shape}"
    np.testing.assert_allclose(actual, expected, atol=atol, rtol=rtol)


def random_points(b: int, m: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(-1, 1, (b, m, 3))).to(dtype)


# --- EMD ----------------------------------------------------------------------------------------


def test_emd_hand_case():
    # Pairing p0-g1 (distance 2) and p1-g0 (0) beats p0-g0 (1) and p1-g1 (sqrt 5): EMD = (2 + 0) / 2.
    pred = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]])
    gt = torch.tensor([[[1.0, 0, 0], [0, 0, 2]]])
    assert emd_matching(pred, gt).tolist() == [[1, 0]]
    assert emd_loss(pred, gt).item() == pytest.approx(1.0, abs=1e-6)


def test_emd_matches_brute_force_on_six_points():
    pred, gt = random_points(1, 6, 0, torch.float64), random_points(1, 6, 1, torch.float64)
    p, g = pred[0].numpy(), gt[0].numpy()
    best = min(sum(np.linalg.norm(p[i] - g[s[i]]) for i in range(6)) for s in itertools.permutations(range(6)))
    assert emd_loss(pred, gt).item() == pytest.approx(best / 6, rel=1e-12)


@pytest.mark.parametrize("m", [64, 256])
def test_emd_equals_optimal_assignment(m):
    pred, gt = random_points(2, m, 2), random_points(2, m, 3)
    matching = emd_matching(pred, gt)
    assert matching.shape == (2, m) and matching.dtype == np.int64
    assert all(sorted(row) == list(range(m)) for row in matching.tolist())  # a bijection
    assert emd_loss(pred, gt, matching).item() == pytest.approx(emd_cost_naive(pred, gt), rel=1e-6)
    assert emd_loss(pred, gt).item() == pytest.approx(emd_cost_naive(pred, gt), rel=1e-6)


def test_emd_matching_threads_give_the_same_pairing():
    pred, gt = random_points(5, 128, 14), random_points(5, 128, 15)
    assert np.array_equal(emd_matching(pred, gt, workers=2), emd_matching(pred, gt))
    with pytest.raises(ValueError, match="workers must be a positive integer, got 0"):
        emd_matching(pred, gt, workers=0)


def test_emd_of_a_permutation_is_zero():
    gt = random_points(2, 128, 4)
    pred = gt[:, torch.randperm(128, generator=torch.Generator().manual_seed(0))]
    assert emd_loss(pred, gt).item() < 1e-5


def test_emd_gradient_is_the_unit_pairing_direction():
    pred = random_points(2, 32, 5, torch.float64).requires_grad_(True)
    gt = random_points(2, 32, 6, torch.float64)
    matching = emd_matching(pred, gt)
    emd_loss(pred, gt, matching).backward()
    matched = gt[torch.arange(2)[:, None], torch.as_tensor(matching)]
    diff = pred.detach() - matched
    expected = diff / diff.norm(dim=2, keepdim=True) / (2 * 32)
    assert_close(pred.grad, expected, atol=1e-12)
    assert torch.autograd.gradcheck(lambda p: emd_loss(p, gt, matching), (pred.detach().clone().requires_grad_(True),))


@pytest.mark.parametrize(
    ("pred_shape", "gt_shape", "error", "match"),
    [
        ((2, 8, 3), (2, 9, 3), ValueError, "EMD needs as many pred as gt points, got 8 and 9"),
        ((2, 8, 3), (3, 8, 3), ValueError, "same batch size, got 2 and 3"),
        ((8, 3), (2, 8, 3), ValueError, r"pred must have shape \(B, M, 3\), got \(8, 3\)"),
    ],
)
def test_emd_loss_rejects(pred_shape, gt_shape, error, match):
    with pytest.raises(error, match=match):
        emd_loss(torch.zeros(pred_shape), torch.zeros(gt_shape))


def test_emd_rejects_bad_matching_and_types():
    with pytest.raises(ValueError, match=r"matching must have shape \(2, 8\), got \(2, 7\)"):
        emd_loss(torch.zeros(2, 8, 3), torch.zeros(2, 8, 3), np.zeros((2, 7), np.int64))
    with pytest.raises(TypeError, match="pred must be a torch.Tensor, got ndarray"):
        emd_loss(np.zeros((2, 8, 3)), torch.zeros(2, 8, 3))
    with pytest.raises(ValueError, match=r"same shape for EMD, got \(1, 4, 3\) and \(1, 5, 3\)"):
        emd_matching(np.zeros((1, 4, 3)), np.zeros((1, 5, 3)))


# --- repulsion ------------------------------------------------------------------------------------


def line(xs) -> torch.Tensor:
    return torch.tensor([[[x, 0.0, 0.0] for x in xs]], dtype=torch.float64)


def f(r: float, h: float = 0.03) -> float:
    """eta(r) w(r) with the sign folded out: r exp(-r^2 / h^2)."""
    return r * math.exp(-(r**2) / h**2)


def test_repulsion_hand_case_k2_even_line():
    # Six points 0.01 apart, k = 2: the two ends see 0.01 and 0.02, the four inner points see 0.01 twice.
    value = repulsion_loss(line([0.01 * i for i in range(6)]), k=2)
    expected = -(10 * f(0.01) + 2 * f(0.02)) / (6 * 2)
    assert value.item() == pytest.approx(expected, rel=1e-12)


def test_repulsion_hand_case_k5_uneven_line():
    # With k = 5 of 6 points every point sees all others: the mean over all ordered pairs.
    xs = np.cumsum([0.0, 0.01, 0.02, 0.01, 0.03, 0.015])
    pairs = [abs(a - b) for a, b in itertools.permutations(xs, 2)]
    expected = -sum(f(r) for r in pairs) / (6 * 5)
    assert repulsion_loss(line(xs)).item() == pytest.approx(expected, rel=1e-12)


def test_repulsion_matches_naive_values_and_gradients():
    pred = (0.05 * random_points(2, 300, 7, torch.float64)).requires_grad_(True)
    fast = repulsion_loss(pred)
    (grad_fast,) = torch.autograd.grad(fast, pred)
    naive = repulsion_loss_naive(pred)
    (grad_naive,) = torch.autograd.grad(naive, pred)
    assert fast.item() == pytest.approx(naive.item(), rel=1e-10)
    assert_close(grad_fast, grad_naive, atol=1e-12)


def test_repulsion_pushes_close_points_apart():
    pred = line([0.0, 0.01, 0.2, 0.4, 0.6, 0.8, 1.0]).requires_grad_(True)
    repulsion_loss(pred, k=1).backward()
    assert pred.grad[0, 0, 0] > 0 and pred.grad[0, 1, 0] < 0  # descent moves point 0 left, point 1 right


def test_repulsion_survives_duplicate_points():
    pred = torch.zeros(1, 8, 3, dtype=torch.float64, requires_grad=True)
    repulsion_loss(pred).backward()
    assert torch.isfinite(pred.grad).all()


def test_knn_indices_exclude_self():
    idx = knn_indices(line([0.0, 1.0, 3.0, 7.0]), 2)
    assert idx.tolist() == [[[1, 2], [0, 2], [1, 0], [2, 1]]]
    assert knn_indices(line([0.0, 1.0, 3.0]), 1, exclude_self=False).tolist() == [[[0], [1], [2]]]


@pytest.mark.parametrize(
    ("k", "h", "match"), [(8, 0.03, r"k must be in \[1, 7\] for 8 points, got 8"), (5, 0.0, "h must be > 0, got 0.0")]
)
def test_repulsion_rejects(k, h, match):
    with pytest.raises(ValueError, match=match):
        repulsion_loss(torch.rand(1, 8, 3), k=k, h=h)


# --- Chamfer ---------------------------------------------------------------------------------------


def test_chamfer_hand_case():
    # pred -> gt: 1; gt -> pred: (1 + 4) / 2.
    pred = torch.tensor([[[0.0, 0, 0]]])
    gt = torch.tensor([[[1.0, 0, 0], [0, 2, 0]]])
    assert chamfer_loss(pred, gt).item() == pytest.approx(3.5)


@pytest.mark.parametrize(("m", "n"), [(100, 150), (256, 256)])
def test_chamfer_matches_cdist(m, n):
    pred = random_points(3, m, 8, torch.float64).requires_grad_(True)
    gt = random_points(3, n, 9, torch.float64)
    fast = chamfer_loss(pred, gt)
    (grad_fast,) = torch.autograd.grad(fast, pred)
    naive = chamfer_loss_naive(pred, gt)
    (grad_naive,) = torch.autograd.grad(naive, pred)
    assert fast.item() == pytest.approx(naive.item(), rel=1e-10)
    assert_close(grad_fast, grad_naive, atol=1e-10)


def test_chamfer_rejects():
    with pytest.raises(ValueError, match="same batch size, got 1 and 2"):
        chamfer_loss(torch.zeros(1, 4, 3), torch.zeros(2, 4, 3))


# --- total --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["emd", "chamfer"])
def test_total_loss_sums_the_parts(kind):
    pred = (0.1 * random_points(2, 64, 10)).requires_grad_(True)
    gt = 0.1 * random_points(2, 64, 11)
    result = total_loss(pred, gt, alpha=0.5, kind=kind)
    assert set(result.parts) == {kind, "repulsion", "total"}
    reconstruction = emd_loss(pred, gt) if kind == "emd" else chamfer_loss(pred, gt)
    assert result.parts[kind] == pytest.approx(reconstruction.item(), rel=1e-6)
    assert result.parts["repulsion"] == pytest.approx(repulsion_loss(pred).item(), rel=1e-6)
    assert result.loss.item() == pytest.approx(result.parts[kind] + 0.5 * result.parts["repulsion"], rel=1e-6)
    result.loss.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


def test_total_loss_default_alpha_is_the_papers():
    pred, gt = 0.1 * random_points(1, 32, 12), 0.1 * random_points(1, 32, 13)
    parts = total_loss(pred, gt).parts
    assert parts["total"] == pytest.approx(parts["emd"] + 0.01 * parts["repulsion"], rel=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "l2"}, r"kind must be one of \('emd', 'chamfer'\), got 'l2'"),
        ({"alpha": -1.0}, "alpha must be >= 0, got -1.0"),
        ({"kind": "chamfer", "matching": np.zeros((1, 8), np.int64)}, "matching is only used with kind='emd'"),
    ],
)
def test_total_loss_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        total_loss(torch.rand(1, 8, 3), torch.rand(1, 8, 3), **kwargs)
