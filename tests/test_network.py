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
