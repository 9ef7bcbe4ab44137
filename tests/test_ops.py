import pytest

torch = pytest.importorskip("torch")

from training.ops import (  # noqa: E402
    ball_query,
    ball_query_naive,
    gather_points,
    gather_points_naive,
    group_points,
    square_distance,
    three_interpolate,
    three_interpolate_naive,
)

from conftest import assert_close  # noqa: E402


def random_cloud(b, n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, 3, generator=g) * 2 - 1


@pytest.mark.parametrize("b,s,n", [(1, 4, 7), (2, 16, 33), (3, 64, 64)])
def test_square_distance_matches_direct(b, s, n):
    a, c = random_cloud(b, s, 0), random_cloud(b, n, 1)
    direct = ((a[:, :, None] - c[:, None]) ** 2).sum(-1)
    assert_close(square_distance(a, c), direct, atol=1e-5)


def test_square_distance_never_negative():
    a = torch.full((1, 5, 3), 1000.0)
    assert (square_distance(a, a) >= 0).all()


@pytest.mark.parametrize("b,n,idx_shape", [(1, 5, (3,)), (2, 10, (4, 6)), (3, 32, (8, 2, 5))])
def test_gather_points_matches_naive(b, n, idx_shape):
    x = random_cloud(b, n, 2)
    idx = torch.randint(0, n, (b, *idx_shape), generator=torch.Generator().manual_seed(3))
    assert torch.equal(gather_points(x, idx), gather_points_naive(x, idx))


def test_ball_query_hand_case():
    # points on a line at 0, 0.1, 0.25, 0.5, 1.0; centroid at 0, radius 0.3, k 4
    xyz = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.25, 0, 0], [0.5, 0, 0], [1.0, 0, 0]]])
    idx = ball_query(xyz, xyz[:, :1], 0.3, 4)
    assert idx.tolist() == [[[0, 1, 2, 0]]]  # 0.5 is outside: padded with the nearest


@pytest.mark.parametrize("b,n,s,k,r", [(1, 20, 5, 4, 0.5), (2, 64, 32, 8, 0.3), (2, 128, 16, 32, 0.8)])
def test_ball_query_matches_naive(b, n, s, k, r):
    xyz = random_cloud(b, n, 4)
    centroids = xyz[:, :s]
    assert torch.equal(ball_query(xyz, centroids, r, k), ball_query_naive(xyz, centroids, r, k))


def test_group_points_relative_coordinates_and_features():
    xyz = random_cloud(2, 16, 5)
    feats = random_cloud(2, 16, 6)
    idx = ball_query(xyz, xyz[:, :4], 0.7, 5)
    g = group_points(xyz, feats, xyz[:, :4], idx)
    assert g.shape == (2, 4, 5, 6)
    assert_close(g[..., :3], gather_points_naive(xyz, idx) - xyz[:, :4, None], atol=1e-6)
    assert torch.equal(g[..., 3:], gather_points_naive(feats, idx))


def test_three_interpolate_hand_case():
    src = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0], [5.0, 5, 5]]])
    feats = torch.tensor([[[1.0], [2.0], [4.0], [100.0]]])
    dst = torch.tensor([[[0.5, 0, 0]]])
    # distances 0.5, 0.5, sqrt(4.25); weights 2, 2, 1/2.0616
    w = torch.tensor([2.0, 2.0, 1 / 4.25**0.5])
    want = (w * torch.tensor([1.0, 2.0, 4.0])).sum() / w.sum()
    assert_close(three_interpolate(dst, src, feats)[0, 0, 0], want, atol=1e-6)


def test_three_interpolate_exact_on_source_points():
    src = random_cloud(1, 10, 7)
    feats = random_cloud(1, 10, 8)
    assert_close(three_interpolate(src, src, feats), feats, atol=1e-5)


@pytest.mark.parametrize("b,n,s,c", [(1, 12, 4, 2), (2, 40, 10, 5)])
def test_three_interpolate_matches_naive(b, n, s, c):
    dst, src = random_cloud(b, n, 9), random_cloud(b, s, 10)
    feats = random_cloud(b, s, 11).repeat(1, 1, 2)[..., :c]
    assert_close(three_interpolate(dst, src, feats), three_interpolate_naive(dst, src, feats), atol=1e-5)
