"""Every training setting in one place: the network, patch building, batch sampling and
augmentation, losses, schedule and validation, each with what it means and why that value.

A section is a frozen dataclass that checks its own values and raises :class:`ConfigError`
(an InputError, so a ValueError) naming the setting; :class:`TrainConfig` holds one of each, and `CONFIGS`
the named recipes. :class:`TrainOptions` is one invocation of `puup train`: where the data
and the run are, the budget, the device, a recipe and the settings it overrides;
``TrainOptions.resolved()`` is the one full configuration a run uses, written to
``runs/NAME/config.json`` (``to_dict``/``from_dict`` round-trip through JSON).
Distances are in unit-sphere units: a mesh (patch building) or a patch (network, sampler,
losses) centred and scaled so its farthest point is at distance 1.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from puup.errors import InputError

# Reconstruction losses the loop can train with: the paper's EMD, and Chamfer for its ablation.
LOSS_KINDS = ("emd", "chamfer")
# Feature extractors: PU-Net's PointNet++ levels, and the paper's single-level PointNet baseline (Sec. 5).
BACKBONES = ("pointnet++", "pointnet")
# Which levels' features feed the expansion: all (the paper's multi-level aggregation) or only the last one,
# interpolated back to every input point (the paper's "w/o multi-level" ablation).
AGGREGATIONS = ("multi", "last")
# fpsample bucket-FPS tree height when picking gt points from a few thousand to some 10^4 candidates (measured
# fastest here). Not a PatchConfig field, so not in the cache key: changing it must bump data.PATCH_CACHE_VERSION.
PATCH_FPS_BUCKET_HEIGHT = 5
# Squared distances are clamped to this before sqrt in the losses: coincident points get a zero, not NaN,
# gradient (as in PU-Net's code).
MIN_SQUARED_DISTANCE = 1e-12


class ConfigError(InputError):
    """A training setting out of range or inconsistent with another.

    As every InputError, the message writes each setting it names as ``{param}`` and
    lists it in ``params``, the one at fault first: ``str()`` spells them as the dataclass
    fields do (``repulsion_h must be > 0, got -1``), ``render(name_of)`` as a front end
    names them (`puup train`: ``--repulsion-h must be > 0, got -1``).
    """


def _require(ok: bool, param: str, requirement: str, value: Any) -> None:
    """Raise ConfigError "PARAM REQUIREMENT, got VALUE" unless ``ok``."""
    if not ok:
        raise ConfigError(f"{{{param}}} {requirement}, got {value!r}", params=(param,))


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_count(value: Any, low: int) -> bool:
    return _is_int(value) and value >= low


def _tuples(value: Any) -> Any:
    """JSON lists back to the tuples the dataclasses hold (recursively)."""
    return tuple(_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


def _closest(name: str, choices) -> str:
    match = difflib.get_close_matches(name, list(choices), n=1)
    return f"; did you mean {match[0]!r}?" if match else ""


def _check_keys(cls, d: Mapping, where: str) -> None:
    """Raise ConfigError unless ``d`` is a mapping whose keys are all fields of ``cls``."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"{{{where}}} must be a mapping of settings, got {type(d).__name__}", params=(where,))
    names = [f.name for f in dataclasses.fields(cls)]
    for key in d:
        if key not in names:
            raise ConfigError(f"{where} has no setting {key!r}{_closest(key, names)}")


def _section_from_dict(cls, d: Mapping, where: str):
    """``cls(**d)`` with JSON lists as tuples; unknown keys are an error, missing ones take the default."""
    _check_keys(cls, d, where)
    return cls(**{k: _tuples(v) for k, v in d.items()})


@dataclass(frozen=True)
class NetworkConfig:
    """PU-Net architecture (Yu et al. 2018, Sec. 3); the defaults are the paper's.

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
    # feature extractor: "pointnet++" (PU-Net) or "pointnet", the paper's baseline: one shared MLP per point
    # (widths `pointnet_mlp`) whose max-pooled global feature is concatenated to every point's first-layer
    # feature, sized so the expansion sees the same 4 C + 3 channels as PU-Net's
    backbone: str = "pointnet++"
    # "multi": concatenate every level's features (the paper); "last": only the last level's, interpolated
    aggregation: str = "multi"
    # shared MLP widths of the PointNet backbone: the second layer's output is the per-point feature (C wide), the
    # last one's is max-pooled over the patch into the global feature
    pointnet_mlp: tuple[int, ...] = (32, 64, 128, 256, 512)

    def __post_init__(self):
        object.__setattr__(self, "pointnet_mlp", tuple(self.pointnet_mlp))
        _require(self.backbone in BACKBONES, "backbone", f"must be one of {', '.join(BACKBONES)}", self.backbone)
        _require(self.aggregation in AGGREGATIONS, "aggregation", f"must be one of {', '.join(AGGREGATIONS)}",
                 self.aggregation)
        if self.backbone == "pointnet":
            _require(len(self.pointnet_mlp) >= 3 and self.pointnet_mlp[1] == self.feature_channels, "pointnet_mlp",
                     f"must have at least 3 widths, the second equal to feature_channels ({self.feature_channels})",
                     self.pointnet_mlp)
        n = len(self.level_divisors)
        if not (len(self.radii) == len(self.nsample) == len(self.mlps) == n):
            raise ConfigError(
                "{level_divisors}, {radii}, {nsample} and {mlps} need one entry per level, got "
                f"{n}, {len(self.radii)}, {len(self.nsample)}, {len(self.mlps)}",
                params=("level_divisors", "radii", "nsample", "mlps"),
            )
        _require(all(d >= 1 for d in self.level_divisors)
                 and all(b % a == 0 for a, b in zip(self.level_divisors[:-1], self.level_divisors[1:])),
                 "level_divisors", "must be positive, each dividing the next (each level keeps a fraction of the "
                 "previous level's points)", self.level_divisors)
        if self.num_points % self.level_divisors[-1]:
            raise ConfigError(f"{{num_points}} {self.num_points} must be divisible by {self.level_divisors[-1]}",
                              params=("num_points",))
        _require(self.reconstruction[-1] == 3, "reconstruction", "must end with width 3 (xyz)", self.reconstruction)

    @property
    def level_points(self) -> tuple[int, ...]:
        """Number of centroids at each level."""
        return tuple(self.num_points // d for d in self.level_divisors)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> NetworkConfig:
        return _section_from_dict(cls, d, "network")


@dataclass(frozen=True)
class PatchConfig:
    """Everything that decides which ground-truth patches a mesh folder yields (training/data.py).

    All of it is hashed into the patch cache key (``to_json``), so a field added here
    changes every key: give it a default and expect caches to be rebuilt.
    ``patches_per_area``: when set, a mesh yields ``max(1, round(patches_per_area * area))``
    patches, area measured after normalisation to the unit sphere; otherwise
    ``patches_per_mesh`` each.
    """

    # Ground-truth points per patch: 1024 for our fast recipe; the paper uses 4096.
    gt_points: int = 1024
    # Patches per mesh when not scaled by area: PU-Net cuts 100 patches from each of its 40 meshes.
    patches_per_mesh: int = 100
    # Patches per unit of normalised surface area instead (None: patches_per_mesh per mesh, as the paper).
    patches_per_area: float | None = None
    # Geodesic patch radii in normalised-mesh units (mesh in the unit sphere); one drawn per patch, so scales vary.
    # They span the patches puup upsample cuts: a 256-point patch of a 2048-point shape covers 1/8 of its area,
    # a flat-disk radius of 0.30-0.59 (10th-90th percentile) on the train meshes, and of a 5000-point one
    # 0.19-0.37. (Version 1 used 0.15-0.3; the model then met more curvature per patch at inference than in training.)
    radii: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5, 0.6)
    # Dense candidates per kept gt point for a flat disk of the patch radius: 4 leaves FPS room to space points evenly.
    candidate_factor: float = 4.0
    # Neighbours per node of the geodesic graph: 10 keeps the graph connected and the path overestimate at a few percent.
    graph_neighbours: int = 10
    # Largest turn (degrees) between face normals across a graph edge: 150 keeps sharp CAD edges, cuts thin-wall shortcuts.
    max_normal_turn_deg: float = 150.0
    # Triangles are split until every edge is at most this fraction of the smallest radius: tight candidate regions.
    refine_edge_fraction: float = 0.25
    # When a ball holds fewer than gt_points candidates its radius is multiplied by this factor and the patch retried.
    radius_growth: float = 1.25
    # How many times a patch radius may grow before the patch is dropped.
    max_radius_growths: int = 2
    # Seed of every random choice in patch building.
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "radii", tuple(float(r) for r in self.radii))
        _require(_is_count(self.gt_points, 2), "gt_points", "must be an integer >= 2", self.gt_points)
        _require(_is_count(self.patches_per_mesh, 1), "patches_per_mesh", "must be an integer >= 1", self.patches_per_mesh)
        _require(self.patches_per_area is None or self.patches_per_area > 0, "patches_per_area", "must be > 0 or None",
                 self.patches_per_area)
        _require(bool(self.radii) and all(0 < r <= 2 for r in self.radii), "radii",
                 "must be a non-empty tuple of values in (0, 2]", self.radii)
        _require(self.candidate_factor >= 1, "candidate_factor", "must be >= 1", self.candidate_factor)
        _require(_is_count(self.graph_neighbours, 2), "graph_neighbours", "must be an integer >= 2", self.graph_neighbours)
        _require(0 < self.max_normal_turn_deg <= 180, "max_normal_turn_deg", "must be in (0, 180]", self.max_normal_turn_deg)
        _require(0 < self.refine_edge_fraction <= 1, "refine_edge_fraction", "must be in (0, 1]", self.refine_edge_fraction)
        _require(self.radius_growth > 1, "radius_growth", "must be > 1", self.radius_growth)
        _require(_is_count(self.max_radius_growths, 0), "max_radius_growths", "must be an integer >= 0", self.max_radius_growths)
        _require(_is_count(self.seed, 0), "seed", "must be an integer >= 0", self.seed)

    def to_json(self) -> str:
        """The settings as canonical JSON (sorted keys), as hashed into the cache key."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


@dataclass(frozen=True)
class SamplerConfig:
    """How :class:`training.data.PatchSampler` turns gt patches into (input, gt) pairs.

    Defaults are the paper's plain on-the-fly sampling (uniform random subsets, no noise);
    the recipes below set what the bundled model was trained with.
    """

    # Upsampling rate: an input patch has gt_points / rate points (equal to the network's rate in a TrainConfig).
    rate: int = 4
    # Rotate each (input, gt) pair by a uniform random rotation: the model must not depend on a scan's pose.
    rotate: bool = True
    # Range of the random isotropic scale (a no-op after joint normalisation, kept for unnormalised use).
    scale_range: tuple[float, float] = (0.8, 1.2)
    # Largest random shift per axis, in gt-patch units (a no-op after joint normalisation, like the scale).
    shift_max: float = 0.1
    # Gaussian jitter sigma on input points only, in gt-patch units (patch radius 1); 0 = none, as in the paper.
    jitter_sigma: float = 0.0
    # Jitter and noise are clipped at this many sigmas so no input point flies off the surface.
    jitter_clip_sigmas: float = 3.0
    # Largest per-patch noise sigma (gt-patch units) of the noise augmentation; 0 = off. Each noisy patch draws its
    # sigma uniformly in [0, noise_max], so one model sees clean and noisy inputs at every level in between.
    noise_max: float = 0.0
    # Fraction of patches per batch that get the noise augmentation (the others stay clean): half keeps clean
    # inputs as common as noisy ones.
    noise_fraction: float = 0.5
    # Fraction of patches per batch whose input subset is drawn non-uniformly (0 = the paper's uniform subsets).
    nonuniform_fraction: float = 0.0
    # Fraction of patches per batch whose input is a farthest-point (Poisson-disk-like) subset of the gt from a
    # random start instead of a uniform random one (0 = the paper); the recipes use 0.5, see _SHIPPED_SAMPLER.
    fps_fraction: float = 0.0
    # Range of the Gaussian density bump's sigma for non-uniform subsets, in gt-patch units.
    bump_sigma_range: tuple[float, float] = (0.3, 0.8)
    # Relative density floor of a non-uniform subset, so no part of the patch is left empty.
    bump_floor: float = 0.05
    # Seed of PatchSampler.validation_batches' deterministic inputs (the loop validates on meshes instead).
    validation_seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale_range", tuple(self.scale_range))
        object.__setattr__(self, "bump_sigma_range", tuple(self.bump_sigma_range))
        _require(_is_count(self.rate, 1), "rate", "must be an integer >= 1", self.rate)
        _require(0 < self.scale_range[0] <= self.scale_range[1], "scale_range", "must satisfy 0 < low <= high", self.scale_range)
        if not (self.shift_max >= 0 and self.jitter_sigma >= 0 and self.jitter_clip_sigmas > 0):
            names = ("shift_max", "jitter_sigma", "jitter_clip_sigmas")
            ok = (self.shift_max >= 0, self.jitter_sigma >= 0, self.jitter_clip_sigmas > 0)
            raise ConfigError(
                "{shift_max} and {jitter_sigma} must be >= 0 and {jitter_clip_sigmas} > 0, got "
                f"{self.shift_max!r}, {self.jitter_sigma!r}, {self.jitter_clip_sigmas!r}",
                params=sorted(names, key=lambda n: ok[names.index(n)]),
            )
        if not (self.noise_max >= 0 and 0 <= self.noise_fraction <= 1):
            raise ConfigError(
                f"{{noise_max}} must be >= 0 and {{noise_fraction}} in [0, 1], got {self.noise_max!r}, {self.noise_fraction!r}",
                params=("noise_max", "noise_fraction") if not self.noise_max >= 0 else ("noise_fraction", "noise_max"),
            )
        _require(0 <= self.nonuniform_fraction <= 1, "nonuniform_fraction", "must be in [0, 1]", self.nonuniform_fraction)
        if not (0 <= self.fps_fraction <= 1 and self.nonuniform_fraction + self.fps_fraction <= 1):
            raise ConfigError(
                f"{{fps_fraction}} must be in [0, 1 - {{nonuniform_fraction}}], got {self.fps_fraction!r} with "
                f"{{nonuniform_fraction}} {self.nonuniform_fraction!r} (the two fractions must sum to at most 1)",
                params=("fps_fraction", "nonuniform_fraction"),
            )
        _require(0 < self.bump_sigma_range[0] <= self.bump_sigma_range[1], "bump_sigma_range", "must satisfy 0 < low <= high",
                 self.bump_sigma_range)
        _require(0 < self.bump_floor <= 1, "bump_floor", "must be in (0, 1]", self.bump_floor)
        _require(_is_count(self.validation_seed, 0), "validation_seed", "must be an integer >= 0", self.validation_seed)


@dataclass(frozen=True)
class LossConfig:
    """PU-Net's joint loss ``L_rec + alpha * L_rep`` (training/losses.py); defaults are the paper's."""

    # Reconstruction loss: 'emd' (the paper) or 'chamfer' (its ablation).
    kind: str = "emd"
    # Weight of the repulsion term: the paper's alpha.
    alpha: float = 0.01
    # Neighbours per point in the repulsion term: the paper's k.
    repulsion_neighbours: int = 5
    # Repulsion kernel width h in w(r) = exp(-r^2 / h^2), in normalised patch units: the paper's 0.03, about the
    # point spacing of 4096 points in a unit patch (the fast recipe keeps it, see FAST).
    repulsion_h: float = 0.03
    # Threads for the per-patch EMD matchings; scipy's linear_sum_assignment releases the GIL (2 on 2 cores: 1.8x).
    # The matching is exact, so the loss does not depend on it.
    emd_workers: int = 2

    def __post_init__(self) -> None:
        _require(self.kind in LOSS_KINDS, "kind", f"must be one of {', '.join(LOSS_KINDS)}", self.kind)
        _require(self.alpha >= 0, "alpha", "must be >= 0", self.alpha)
        _require(_is_count(self.repulsion_neighbours, 1), "repulsion_neighbours", "must be an integer >= 1",
                 self.repulsion_neighbours)
        _require(self.repulsion_h > 0, "repulsion_h", "must be > 0", self.repulsion_h)
        _require(_is_count(self.emd_workers, 1), "emd_workers", "must be an integer >= 1", self.emd_workers)


@dataclass(frozen=True)
class ScheduleConfig:
    """Optimiser and schedule: Adam, cosine decay over the budget; defaults are the paper's (Sec. 4)."""

    # Initial learning rate: the paper's 0.001.
    learning_rate: float = 1e-3
    # Fraction of the initial learning rate the cosine schedule decays to at the end of a budget.
    lr_floor: float = 0.05
    # Weight decay beta (Adam's weight_decay): the paper's 1e-5.
    weight_decay: float = 1e-5
    # Patches per step: the paper's 28.
    batch_size: int = 28
    # Passes over the patch set when neither steps nor minutes bound a run: the paper's 120.
    epochs: int = 120
    # Steps between log lines (loss averaged over them).
    log_every: int = 10

    def __post_init__(self) -> None:
        _require(0 < self.learning_rate < math.inf, "learning_rate", "must be a finite number > 0", self.learning_rate)
        _require(0 <= self.lr_floor <= 1, "lr_floor", "must be in [0, 1]", self.lr_floor)
        _require(self.weight_decay >= 0, "weight_decay", "must be >= 0", self.weight_decay)
        for name in ("batch_size", "epochs", "log_every"):
            _require(_is_count(getattr(self, name), 1), name, "must be an integer >= 1", getattr(self, name))


@dataclass(frozen=True)
class ValidationConfig:
    """Validation during training: the product pipeline on held-out meshes (training/loop.py)."""

    # Validate (and checkpoint) every this many steps; 0 = only at the end.
    val_every: int = 200
    # Points per validation input; outputs rate x as many: the PU-GAN test protocol (2048 -> 8192).
    val_input_points: int = 2048
    # Seed of the validation inputs and ground truths (fixed, so scores compare across runs).
    val_seed: int = 1234
    # Noise levels (sigma as a fraction of the bounding-box diagonal) of extra noisy validation inputs; () = none.
    val_noise: tuple[float, ...] = ()
    # Geodesic disks per val mesh for a validation NUC at 0.2 % of the area (PU-Net's smallest disk); 0 = no NUC.
    # It costs a few seconds per mesh, inside the budget, so only runs that plot uniformity curves turn it on.
    val_nuc_disks: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "val_noise", tuple(self.val_noise))
        _require(_is_count(self.val_every, 0), "val_every", "must be an integer >= 0", self.val_every)
        _require(_is_count(self.val_input_points, 16), "val_input_points", "must be an integer >= 16", self.val_input_points)
        _require(_is_count(self.val_seed, 0), "val_seed", "must be an integer >= 0", self.val_seed)
        _require(all(isinstance(p, (int, float)) and 0 <= p < math.inf for p in self.val_noise), "val_noise",
                 "must hold finite levels >= 0", self.val_noise)
        _require(_is_count(self.val_nuc_disks, 0), "val_nuc_disks", "must be an integer >= 0", self.val_nuc_disks)


@dataclass(frozen=True)
class DenoisedConfig:
    """Training pairs whose inputs are what `puup upsample` hands the noise-trained model
    (training/data.py, ``build_denoised_pairs``): a Poisson-disk sample of each mesh plus
    Gaussian noise, denoised as ``puup.pipeline.upsample_points`` does on its noisy path, cut
    into the nearest-neighbour patches of the ball tiling; the gt is an independent clean
    sample of the same mesh. Off (``noise = ()``) in both recipes: a run then trains on the
    gt patches of ``patches`` as before.
    """

    # (low, high): each cloud's noise sigma is drawn uniformly in [low, high] x the mesh's bounding-box diagonal
    # (the noise protocol of bench/upsampling.py); () = off. Clouds puup would not call noisy are left out.
    noise: tuple[float, ...] = ()
    # Points per noisy cloud: the 2,048 of the benchmark's protocol, whose 256-point patches cover 1/8 of a shape.
    cloud_points: int = 2048
    # Noisy clouds drawn per mesh (each its own sample, noise level and draw).
    draws: int = 8
    # Patches cut from each cloud around random seeds (a cloud of 2,048 points holds 8 disjoint ones).
    patches_per_cloud: int = 20
    # Seed of the samples, the noise and the patch seeds.
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "noise", tuple(self.noise))
        _require(self.noise == () or (len(self.noise) == 2 and all(isinstance(p, (int, float)) for p in self.noise)
                                      and 0 < self.noise[0] <= self.noise[1] < math.inf),
                 "noise", "must be () or (low, high) with 0 < low <= high", self.noise)
        _require(_is_count(self.cloud_points, 16), "cloud_points", "must be an integer >= 16", self.cloud_points)
        _require(_is_count(self.draws, 1), "draws", "must be an integer >= 1", self.draws)
        _require(_is_count(self.patches_per_cloud, 1), "patches_per_cloud", "must be an integer >= 1", self.patches_per_cloud)
        _require(_is_count(self.seed, 0), "seed", "must be an integer >= 0", self.seed)

    def to_json(self) -> str:
        """The settings as canonical JSON (sorted keys), as hashed into the pair cache key."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


# TrainConfig fields that are sections, and their classes.
_SECTIONS = {
    "network": NetworkConfig,
    "patches": PatchConfig,
    "sampler": SamplerConfig,
    "loss": LossConfig,
    "schedule": ScheduleConfig,
    "validation": ValidationConfig,
    "denoised": DenoisedConfig,
}


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a training run: one section each, and the run's seed.

    Settings are addressed as ``"section.field"`` (``"loss.repulsion_h"``) or ``"seed"``
    in :meth:`get` and :meth:`with_overrides`. Raises ConfigError when the sections do not
    fit together (the sampler's and network's rate, gt points = rate x input points).
    """

    network: NetworkConfig
    patches: PatchConfig
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    denoised: DenoisedConfig = field(default_factory=DenoisedConfig)
    # Seed of the network's initialisation, the batches and the augmentation.
    seed: int = 0

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            _require(isinstance(getattr(self, name), cls), name, f"must be a {cls.__name__}", getattr(self, name))
        _require(_is_count(self.seed, 0), "seed", "must be an integer >= 0", self.seed)
        net = self.network
        _require(self.sampler.rate == net.rate, "rate", f"must equal the network's rate {net.rate}", self.sampler.rate)
        _require(self.patches.gt_points == net.rate * net.num_points, "gt_points",
                 f"must be the network's rate x num_points = {net.rate} x {net.num_points} = {net.rate * net.num_points}",
                 self.patches.gt_points)
        _require(not self.denoised.noise or self.denoised.cloud_points >= net.num_points, "cloud_points",
                 f"must be at least the network's {net.num_points} input points", self.denoised.cloud_points)

    def to_dict(self) -> dict:
        """Every setting as plain JSON types (tuples as lists once dumped)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> TrainConfig:
        """The inverse of :meth:`to_dict` (also of its JSON); unknown keys raise ConfigError."""
        _check_keys(cls, d, "config")
        return cls(**{k: _section_from_dict(_SECTIONS[k], v, k) if k in _SECTIONS else v for k, v in d.items()})

    def _split(self, key: str) -> tuple[str | None, str]:
        section, _, name = key.rpartition(".")
        if section:
            if section not in _SECTIONS:
                raise ConfigError(f"unknown setting {key!r}: no section {section!r}{_closest(section, _SECTIONS)}")
            names = [f.name for f in dataclasses.fields(_SECTIONS[section])]
        else:
            names = [f.name for f in dataclasses.fields(self) if f.name not in _SECTIONS]
        if name not in names:
            raise ConfigError(f"unknown setting {key!r}{_closest(name, names)}")
        return section or None, name

    def get(self, key: str) -> Any:
        """The value of setting ``"section.field"`` or ``"seed"``."""
        section, name = self._split(key)
        return getattr(getattr(self, section) if section else self, name)

    def with_overrides(self, overrides: Mapping[str, Any]) -> TrainConfig:
        """A copy with the settings in ``{"section.field": value}`` replaced, every value checked."""
        top: dict[str, Any] = {}
        sections: dict[str, dict[str, Any]] = {}
        for key, value in overrides.items():
            section, name = self._split(key)
            (sections.setdefault(section, {}) if section else top)[name] = _tuples(value)
        changed = {s: dataclasses.replace(getattr(self, s), **kw) for s, kw in sections.items()}
        return dataclasses.replace(self, **top, **changed)


# What the bundled model (v2, puup/models/README.md) was trained with: half of the inputs farthest-point
# subsets, half uniform random ones. Evenly spaced inputs (Poisson-disk tests, resampled scans) and random ones
# (raw scans) both occur, so both are trained; every `puup train` run so far used it (it was the CLI's default).
_SHIPPED_SAMPLER = SamplerConfig(fps_fraction=0.5)

# The paper's setting: 1024 -> 4096 points, radii 0.05..0.3, batch 28, 120 epochs (with the shipped input mix;
# overriding sampler.fps_fraction with 0 gives the paper's uniform subsets).
PAPER = TrainConfig(network=NetworkConfig(), patches=PatchConfig(gt_points=4096), sampler=_SHIPPED_SAMPLER)

# The CPU recipe: 256 -> 1024 points as PU-GAN and later work use. A patch of a quarter of
# the points has twice the point spacing, so the ball radii are doubled to keep the same
# number of neighbours per ball; outputs are offsets from the input points (residual),
# which trains far faster than absolute coordinates on a CPU budget. The repulsion width h
# stays the paper's 0.03 although the spacing doubles (~0.053, where the kernel is 0.04): a
# fine-tune of the bundled model at h = 0.06 (docs/training.md) scored worse on the train and
# val meshes, and puup upsample's spreading step evens out the clumps instead.
FAST = TrainConfig(
    network=NetworkConfig(num_points=256, radii=(0.1, 0.2, 0.4, 0.6), residual=True),
    patches=PatchConfig(gt_points=1024),
    sampler=_SHIPPED_SAMPLER,
)

CONFIGS: dict[str, TrainConfig] = {"paper": PAPER, "fast": FAST}

# torch device strings a run accepts.
_DEVICE = re.compile(r"cpu|cuda(:\d+)?|mps")


@dataclass(frozen=True)
class TrainOptions:
    """One `puup train` invocation: data and run folders, budget, device, and the recipe.

    ``recipe`` names an entry of `CONFIGS`; ``overrides`` replaces settings of it
    (``{"loss.repulsion_h": 0.05}``, see :meth:`TrainConfig.with_overrides`). The budget
    is ``steps`` total steps, ``max_minutes`` of wall time and/or ``max_cpu_minutes`` of
    this process's CPU time (all threads, validation included: a budget that other work on
    the machine does not shrink) in this invocation, whichever ends first (none: the
    schedule's epochs). ``init``: a ``.pt`` checkpoint or ``.onnx``
    model whose weights start a new run.
    """

    data_dir: Path
    name: str = "default"
    runs_dir: Path = Path("runs")
    recipe: str = "fast"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    max_minutes: float | None = None
    max_cpu_minutes: float | None = None
    steps: int | None = None
    resume: bool = False
    device: str = "cpu"
    val_dir: Path | None = None
    init: Path | None = None
    cache_dir: Path | None = None
    threads: int | None = None
    export: bool = True

    @property
    def run_dir(self) -> Path:
        return Path(self.runs_dir) / self.name

    def validate(self) -> None:
        """Raise ConfigError naming the first option that cannot work (folders and files included)."""
        if not Path(self.data_dir).is_dir():
            raise ConfigError(f"{{data_dir}} {self.data_dir} is not a folder; give a folder of meshes", params=("data_dir",))
        if self.recipe not in CONFIGS:
            raise ConfigError(f"{{recipe}} must be one of {', '.join(CONFIGS)}: unknown config {self.recipe!r}"
                              f"{_closest(self.recipe, CONFIGS)}", params=("recipe",))
        _require(bool(self.name) and self.name not in (".", "..") and not re.search(r"[/\\]", self.name), "name",
                 "must be a folder name (no path separators)", self.name)
        _require(self.max_minutes is None or 0 < self.max_minutes < math.inf, "max_minutes", "must be a finite number > 0",
                 self.max_minutes)
        _require(self.max_cpu_minutes is None or 0 < self.max_cpu_minutes < math.inf, "max_cpu_minutes",
                 "must be a finite number > 0", self.max_cpu_minutes)
        _require(self.steps is None or _is_count(self.steps, 0), "steps", "must be an integer >= 0", self.steps)
        _require(self.threads is None or _is_count(self.threads, 1), "threads", "must be an integer >= 1", self.threads)
        _require(bool(_DEVICE.fullmatch(self.device)), "device", "must be cpu, cuda, cuda:N or mps", self.device)
        if self.val_dir is not None and not Path(self.val_dir).is_dir():
            raise ConfigError(f"{{val_dir}} {self.val_dir} is not a folder", params=("val_dir",))
        if self.init is not None and not Path(self.init).is_file():
            raise ConfigError(f"{{init}} {self.init} is not a file; give a checkpoint such as runs/NAME/best.pt or a model .onnx",
                              params=("init",))
        run_dir = self.run_dir
        if not self.resume and run_dir.exists() and any(run_dir.iterdir()):
            raise ConfigError(f"run folder {run_dir} exists; pass {{resume}} to continue it or choose another {{name}}",
                              params=("name", "resume"))
        if self.resume and not (run_dir / "last.pt").is_file():
            raise ConfigError(f"{{resume}} needs {run_dir / 'last.pt'}, which does not exist; drop {{resume}} to start a new run",
                              params=("resume",))

    def resolved(self) -> TrainConfig:
        """The recipe with the overrides applied: the one full configuration of this run.

        Validates the options first; raises ConfigError naming the setting at fault.
        """
        self.validate()
        return CONFIGS[self.recipe].with_overrides(self.overrides)

    def to_dict(self) -> dict:
        """The options as plain JSON types (paths as strings)."""
        return {
            k: str(v) if isinstance(v, Path) else dict(v) if isinstance(v, Mapping) else v
            for k, v in ((f.name, getattr(self, f.name)) for f in dataclasses.fields(self))
        }
