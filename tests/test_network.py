import pytest

torch = pytest.importorskip("torch")

from training.config import CONFIGS, FAST, PAPER, NetworkConfig, TrainConfig  # noqa: E402
from training.network import PUNet, count_parameters  # noqa: E402

from conftest import tiny_network_config  # noqa: E402


def test_paper_network_has_the_papers_size():
    # 4 SA levels + 3 reducers + 4 expansion branches + reconstruction: 814,307 weights
    assert count_parameters(PUNet(PAPER.network)) == 814_307


def test_fast_recipe_has_the_same_weights_as_the_paper():
    assert count_parameters(PUNet(FAST.network)) == count_parameters(PUNet(PAPER.network))


def test_set_abstraction_runs_its_first_layer_per_point_as_the_grouped_form_does(monkeypatch):
    from training.network import SetAbstraction

    torch.manual_seed(0)
    model = PUNet(FAST.network).eval()
    x = torch.randn(2, 256, 3)
    x = x / x.norm(dim=2).max()
    with torch.no_grad():
        level_xyz, features = x, None
        for level in model.levels:  # every level, the first one without features
            got, want = level(level_xyz, features), level.forward_grouped(level_xyz, features)
            assert torch.equal(got[0], want[0])
            torch.testing.assert_close(got[1], want[1], rtol=0, atol=1e-5 * float(want[1].abs().max()))
            level_xyz, features = want
        fast = model(x)
        monkeypatch.setattr(SetAbstraction, "forward", SetAbstraction.forward_grouped)
        torch.testing.assert_close(fast, model(x), rtol=0, atol=1e-5)  # measured 1.2e-7 on the bundled weights


def test_set_abstraction_pools_only_distinct_slots_as_the_grouped_form_pools_all():
    """Balls with every slot padded (isolated points), none padded (a tight cluster) and a mix:
    values and gradients equal the grouped form's, which runs the MLP on every slot (in float64,
    where the two orders of summation agree to 1e-14; float32 gradients of ~40 differ by 3e-5)."""
    from training.network import SetAbstraction
    from training.ops import ball_query

    torch.manual_seed(2)
    level = SetAbstraction(divisor=2, radius=0.1, nsample=8, in_channels=5, widths=(16, 32)).double()
    far = torch.linspace(-1, 1, 24).unsqueeze(1) * torch.tensor([[1.0, 0.3, -0.5]])  # spacing > radius: padding only
    tight = 0.01 * torch.randn(24, 3) + torch.tensor([0.5, -0.5, 0.2])  # 24 within 0.1 of each other: no padding
    xyz = torch.stack([torch.cat([far, tight])[torch.randperm(48)], torch.cat([far[:12], tight, 0.01 * torch.randn(12, 3)])])
    xyz, features = xyz.double(), torch.randn(2, 48, 5, dtype=torch.float64)
    idx = ball_query(xyz, xyz[:, :24], 0.1, 8)
    padded = (idx[..., 1:] == idx[..., :1]).float().mean()
    assert 0.2 < float(padded) < 0.8  # both kinds of ball are there
    inputs = [t.clone().requires_grad_() for t in (xyz, features)]
    got = level(*inputs)[1]
    got.square().sum().backward()
    grads = [t.grad for t in inputs]
    inputs = [t.clone().requires_grad_() for t in (xyz, features)]
    want = level.forward_grouped(*inputs)[1]
    want.square().sum().backward()
    assert got.shape == want.shape == (2, 24, 32)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    for g, w in zip(grads, (t.grad for t in inputs)):
        assert float(w.abs().max()) > 1
        torch.testing.assert_close(g, w, rtol=0, atol=1e-11)


@pytest.mark.parametrize("change", [{}, {"nsample": (16, 32, 8, 16)}, {"level_divisors": (2, 4, 8, 16)}, {"aggregation": "last"}])
def test_features_from_one_distance_matrix_equal_each_levels_own_queries(change):
    import dataclasses

    from training.network import _pointwise
    from training.ops import three_interpolate

    torch.manual_seed(1)
    model = PUNet(dataclasses.replace(FAST.network, **change)).eval()
    x = torch.randn(2, 256, 3)
    x = x / x.norm(dim=2).max()
    with torch.no_grad():
        got = model.features(x)
        level_xyz, features, want = x, None, []
        for i, level in enumerate(model.levels):
            level_xyz, features = level(level_xyz, features)  # its own ball query
            if model.config.aggregation == "last":
                if i == len(model.levels) - 1:
                    want.append(torch.relu(three_interpolate(x, level_xyz, _pointwise(model.reducers[0], features))))
            elif i == 0:
                want.append(features)
            else:
                want.append(torch.relu(three_interpolate(x, level_xyz, _pointwise(model.reducers[i - 1], features))))
    assert len(got) == len(want) == (1 if change.get("aggregation") == "last" else 4)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=0, atol=1e-6 * float(w.abs().max()))


def test_ball_slots_counts_the_fullest_ball_of_the_batch():
    from training.network import _ball_slots

    d2 = torch.full((2, 3, 40), 4.0)
    d2[0, 1, :5] = 0.01  # 5 points within 0.2 of one centroid
    d2[1, 2, :3] = 0.04  # 3 at exactly the radius (a ball query keeps them: d2 <= r^2)
    assert _ball_slots(d2, 0.2, 32) == 5
    assert _ball_slots(d2[1:], 0.2, 32) == 3
    assert _ball_slots(d2, 0.2, 4) == 4  # never more than nsample
    assert _ball_slots(d2, 0.05, 32) == 1  # empty balls still keep their nearest point
    d2[0, 0] = 0.0
    assert _ball_slots(d2, 0.2, 32) == 32


def test_inference_groups_only_the_slots_the_batch_needs_with_the_training_output():
    """In eval mode each level's top-k takes as many neighbours as the batch's fullest ball holds
    (`_ball_slots`); the slots it drops are padding, copies of slot 0 that change no max-pool.
    The output equals training mode's (every level's nsample), in float64, where a sparse patch
    holds at most 7 points in a first-level ball and a dense one fills all 32."""
    from training.network import _ball_slots, _block

    torch.manual_seed(3)
    model = PUNet(FAST.network).double()
    sparse = torch.randn(1, 256, 3, dtype=torch.float64)
    dense = 0.05 * torch.randn(1, 256, 3, dtype=torch.float64)
    sparse = sparse / sparse.norm(dim=2).max()
    for x, most in ((sparse, 7), (torch.cat([sparse, dense]), 32)):
        d2 = ((x.unsqueeze(2) - x.unsqueeze(1)) ** 2).sum(-1)
        assert _ball_slots(_block(d2, 1, 1), model.levels[0].radius, 32) == most
        with torch.no_grad():
            got = model.eval()(x)
            want = model.train()(x)
        assert float(want.abs().max()) > 0.5
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("rate", [2, 4])
def test_output_shape(rate):
    cfg = NetworkConfig(**{**tiny_network_config().to_dict(), "rate": rate})
    y = PUNet(cfg)(torch.rand(3, 64, 3))
    assert y.shape == (3, rate * 64, 3)


def test_residual_outputs_start_near_inputs():
    cfg = NetworkConfig(**{**tiny_network_config().to_dict(), "residual": True})
    torch.manual_seed(0)
    x = torch.rand(2, 64, 3)
    y = PUNet(cfg)(x)
    # output row j * N + i comes from input point i
    assert (y - x.repeat(1, 4, 1)).abs().max() < 0.05


def test_he_init_outputs_are_not_constant():
    torch.manual_seed(0)
    y = PUNet(tiny_network_config())(torch.rand(2, 64, 3) * 2 - 1)
    assert y.std(dim=1).min() > 1e-3


def test_config_round_trips_through_dict():
    for cfg in CONFIGS.values():
        assert TrainConfig.from_dict(cfg.to_dict()) == cfg


def test_config_rejects_mismatched_levels():
    with pytest.raises(ValueError, match="one entry per level"):
        NetworkConfig(radii=(0.1, 0.2))


def test_config_rejects_indivisible_patch():
    with pytest.raises(ValueError, match="divisible by 8"):
        NetworkConfig(num_points=100)


def _net(**kw):
    import dataclasses

    return PUNet(dataclasses.replace(FAST.network, **kw))


def test_last_level_aggregation_feeds_one_level_and_xyz():
    torch.manual_seed(0)
    multi, last = _net(), _net(aggregation="last")
    # the expansion sees C + 3 channels instead of L C + 3, and only the last level's reducer exists
    assert last.expand1.in_features == 64 + 3 and multi.expand1.in_features == 4 * 64 + 3
    assert len(last.reducers) == 1 and last.reducers[0].in_features == 512
    x = torch.rand(2, 256, 3) * 2 - 1
    assert last(x).shape == (2, 1024, 3)
    assert [f.shape[-1] for f in last.features(x)] == [64]
    assert count_parameters(multi) - count_parameters(last) == 221312  # 3 reducers' and 192 x 1024 expansion weights


def test_pointnet_baseline_is_permutation_equivariant():
    torch.manual_seed(0)
    net = _net(backbone="pointnet", residual=False).eval()
    x = torch.rand(1, 256, 3) * 2 - 1
    perm = torch.randperm(256)
    with torch.no_grad():
        out, out_perm = net(x), net(x[:, perm])
    # output row j * N + i comes from branch j of input point i, so permuting inputs permutes each branch's block
    expected = out.reshape(1, 4, 256, 3)[:, :, perm].reshape(1, 1024, 3)
    assert torch.allclose(out_perm, expected, atol=1e-5)
    assert net.expand1.in_features == 4 * 64 + 3 and [f.shape[-1] for f in net.features(x)] == [64, 192]
    assert not hasattr(net, "levels")


@pytest.mark.parametrize("kw", [{}, {"aggregation": "last"}, {"backbone": "pointnet", "residual": False}])
def test_rows_give_exactly_those_rows_of_the_whole_output(kw):
    """forward(rows=...) runs the interpolation, expansion and reconstruction on the asked rows
    only: the same values as the whole output's rows j * N + rows[b, m], to the bit."""
    torch.manual_seed(0)
    net = _net(**kw).eval()
    x = torch.rand(2, 256, 3) * 2 - 1
    gen = torch.Generator().manual_seed(1)
    rows = torch.stack([torch.randperm(256, generator=gen)[:150].sort().values for _ in range(2)])
    rows[1, -5:] = rows[1, 0]  # a patch's rows may repeat (the pipeline pads with its first)
    with torch.no_grad():
        whole, some = net(x), net(x, rows)
    assert some.shape == (2, 4 * 150, 3)
    want = torch.stack([whole[b].reshape(4, 256, 3)[:, rows[b]].reshape(-1, 3) for b in range(2)])
    assert torch.equal(some, want)
