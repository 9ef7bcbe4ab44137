"""Network and training configurations: the paper's, and the CPU recipe.

A config is a frozen dataclass; `CONFIGS` holds the named ones. Everything the exported
model file must describe (patch size, rate, radii, normalisation) comes from here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class NetworkConfig:
    """PU-Net architecture (Yu et al. 2018, Sec. 3).

    Distances (`radii`) are in unit-sphere patch units: each patch is centred on its
    centroid and scaled so that its farthest point is at distance 1.
    """

    # input points per patch (N); outputs rate * N
    num_points: int = 1024
    # upsampling rate r: number of feature-expansion branches
    rate: int = 4
    # set-abstraction levels: centroids taken as the first num_points / divisor points
    # of the FPS-ordered patch
    level_divisors: tuple[int, ...] = (1, 2, 4, 8)
    # ball-query radius of each level
    radii: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3)
    # neighbours grouped per centroid at each level
    nsample: tuple[int, ...] = (32, 32, 32, 32)
    # shared MLP widths of each level
    mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512))
    # channels each level is reduced to after interpolation (C)
    feature_channels: int = 64
    # widths of the two 1x1 convs of each feature-expansion branch
    expansion: tuple[int, int] = (256, 128)
    # widths of the coordinate-reconstruction layers (the last is xyz)
    reconstruction: tuple[int, ...] = (64, 3)
    # add each input point's xyz to its r outputs (False = the paper: regress xyz directly)
    residual: bool = False

    def __post_init__(self):
        n = len(self.level_divisors)
        if not (len(self.radii) == len(self.nsample) == len(self.mlps) == n):
            raise ValueError(
                f"level_divisors, radii, nsample and mlps need one entry per level, got "
                f"{len(self.level_divisors)}, {len(self.radii)}, {len(self.nsample)}, {len(self.mlps)}"
            )
        if self.num_points % self.level_divisors[-1]:
            raise ValueError(f"num_points {self.num_points} must be divisible by {self.level_divisors[-1]}")
        if self.reconstruction[-1] != 3:
            raise ValueError(f"the last reconstruction width must be 3 (xyz), got {self.reconstruction}")

    @property
    def level_points(self) -> tuple[int, ...]:
        """Number of centroids at each level."""
        return tuple(self.num_points // d for d in self.level_divisors)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, (list, tuple)) else v

        return cls(**{k: tup(v) for k, v in d.items()})


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings; defaults are the paper's (Sec. 4)."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    # ground-truth points per patch (N-hat)
    gt_points: int = 4096
    # repulsion weight alpha
    alpha: float = 0.01
    # repulsion kernel width h (patch units): the paper's 0.03 is about the point spacing of
    # 4096 points in a unit patch (--repulsion-h to scale it for sparser patches)
    repulsion_h: float = 0.03
    # weight decay beta
    weight_decay: float = 1e-5
    learning_rate: float = 1e-3
    batch_size: int = 28
    epochs: int = 120
    # reconstruction loss: 'emd' (the paper) or 'chamfer' (its ablation)
    loss: str = "emd"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        net = NetworkConfig.from_dict(d.pop("network"))
        return cls(network=net, **d)


# The paper's exact setting: 1024 -> 4096 points, radii 0.05..0.3, batch 28, 120 epochs.
PAPER = TrainConfig()

# The CPU recipe: 256 -> 1024 points as PU-GAN and later work use. A patch of a quarter of
# the points has twice the point spacing, so the ball radii are doubled to keep the same
# number of neighbours per ball; outputs are offsets from the input points (residual),
# which trains far faster than absolute coordinates on a CPU budget. The repulsion width h
# stays the paper's 0.03 although the spacing doubles (~0.053, where the kernel is 0.04): a
# fine-tune of the bundled model at h = 0.06 (docs/training.md) scored worse on the train and
# val meshes, and puup upsample's spreading step evens out the clumps instead.
FAST = TrainConfig(
    network=NetworkConfig(num_points=256, radii=(0.1, 0.2, 0.4, 0.6), residual=True),
    gt_points=1024,
    batch_size=28,
    epochs=120,
)

CONFIGS: dict[str, TrainConfig] = {"paper": PAPER, "fast": FAST}
