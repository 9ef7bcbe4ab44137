"""PU-Net (Yu et al., CVPR 2018): hierarchical feature learning, multi-level feature
aggregation, feature expansion and coordinate reconstruction.

Input contract: ``xyz: (B, N, 3) float32``, each patch normalised to the unit sphere and
ordered by farthest point sampling, so the first N / d points are the FPS set of size
N / d that set-abstraction level with divisor d uses as centroids.

N is `config.num_points` in training, but nothing in the network fixes it: the centroid
counts are taken from the input's size, and the xyz channel of the expansion is divided
by the patch's extent (1 for a unit-sphere patch, so training is unchanged). A patch
wider than the training patches, scaled so that its `num_points` points nearest the
centre fill the unit sphere, is therefore read at the scale the network was trained at,
with each point's position in it as the network knows it (puup/tiling.py, "cells").
Output: ``(B, r * N, 3) float32`` in the same normalised frame; output row ``j * N + i``
comes from expansion branch j applied to input point i.
"""

from __future__ import annotations

import torch
from torch import nn

from training.config import NetworkConfig
from training.ops import ball_query, gather_points, group_points, nearest_k, square_distance, three_interpolate, within_radius

# Smallest patch extent the xyz channel is divided by (a patch of coincident points).
MIN_EXTENT = 1e-6
# The list of distinct ball slots a level runs its MLP on is padded to a multiple of this
# many rows (copies of its first slot, never read back), so batches repeat a few shapes
# (SetAbstraction.forward): OpenVINO builds its primitives per shape, and with one shape per
# batch it held 483 instead of 253 MiB after 300 cell batches, at 38.8 instead of 32.6 ms.
DISTINCT_ROWS_MULTIPLE = 256


def _he_init(layer: nn.Linear) -> nn.Linear:
    """He (Kaiming) init for ReLU layers: default init gives near-constant outputs."""
    nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
    nn.init.zeros_(layer.bias)
    return layer


def _mlp(widths: list[int]) -> nn.Sequential:
    """Shared 1x1 convolutions (channels-last Linear layers), each followed by ReLU."""
    layers: list[nn.Module] = []
    for cin, cout in zip(widths[:-1], widths[1:]):
        layers += [_he_init(nn.Linear(cin, cout)), nn.ReLU()]
    return nn.Sequential(*layers)


def _pointwise(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply ``layer`` (Linear layers and ReLUs) to the last axis of ``x (..., C)``.

    The rows are flattened to 2-D first: a Linear on a 2-D tensor exports as one ONNX
    Gemm with its bias and ReLU fused by onnxruntime, where a 4-D one exports as MatMul,
    Add and Relu nodes that each pass over memory (the Add alone was 10% of the run time).
    """
    return layer(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], -1)


def _block(d2: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """The distances ``d2 (B, R, N)`` from the first R // rows points to the first N // cols
    (a divisor of 1: the whole axis, no slice)."""
    if rows > 1:
        d2 = d2[:, : d2.shape[1] // rows]
    if cols > 1:
        d2 = d2[:, :, : d2.shape[2] // cols]
    return d2


def _ball_slots(d2: torch.Tensor, radius: float, nsample: int) -> int:
    """The slots a batch's ball query needs: the most points any centroid of the batch holds
    within ``radius`` (rows of ``d2 (B, S, N)``), at least 1 and at most ``nsample``. Counted
    in float32: in int64 the cast and the sum were 12 % of a cell patch's time."""
    count = (d2 <= radius * radius).to(d2.dtype).sum(-1).reshape(-1).amax(0).to(torch.int64).clamp(1, nsample)
    k = int(count.item())  # data-dependent: the exported graph computes it per batch
    torch._check(k >= 1)
    torch._check(k <= nsample)
    torch._check(k <= d2.shape[-1])
    return k


class SetAbstraction(nn.Module):
    """One PointNet++ level: ball query around the prefix centroids, MLP, max-pool.

    divisor: this level keeps the first 1 / divisor of the previous level's points (of
    the patch, for the first level) as its centroids, so any input size divisible by the
    product of the divisors works.
    """

    def __init__(self, divisor: int, radius: float, nsample: int, in_channels: int, widths: tuple[int, ...]):
        super().__init__()
        self.divisor = divisor
        self.radius = radius
        self.nsample = nsample
        self.mlp = _mlp([in_channels + 3, *widths])

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None, idx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz: (B, N, 3), features: (B, N, C) or None -> (B, S, 3) centroids, (B, S, C') features.
        idx: the (B, S, nsample) ball query of the centroids in xyz when the caller has it
        (PUNet.features, from one distance matrix for every level); None: computed here.

        The same function as `forward_grouped` (the textbook form), computed on fewer rows:

        - **Only the distinct points of each ball go through the MLP.** A ball query pads the
          slots past its last point within the radius with its nearest point (`within_radius`),
          so a padded slot is a copy of slot 0, and a copy changes no max-pool. Each centroid's
          distinct slots (slot 0 and every slot whose point differs from slot 0's) are gathered
          into one list, the MLP runs on it, and each slot then reads its row of the list (a
          padded one, slot 0's row) before the max-pool. Any ``idx`` works: a repeated point
          other than slot 0's is simply listed twice. On the bundled model's 1,024-point cell
          patches (the example scan's 18) 91 %, 67 %, 38 % and 36 % of the four levels' slots
          are padding; onnxruntime runs a patch 1.35-1.39x faster (53.8 -> 39.9 ms, 47.2 ->
          34.6) and OpenVINO 1.21x (44.0 -> 36.3 ms), with outputs equal to the bit
          (docs/benchmarks.md, "Each ball's MLP on its distinct points only"). Scattering the
          rows with a max (ScatterElements) instead of gathering them back was slower in
          onnxruntime than even the dense form (64.8 against 56.6 and 40.8 ms).
        - **The first layer's feature part runs once per point.** The MLP's first layer on a
          grouped row ``[x_j - c, f_j]`` is ``W_f f_j + b + W_xyz (x_j - c)``. Its feature part
          runs on the N points and the list gathers it; at the paper's sizes that was 18 % fewer
          multiply-adds, and 1.16x (1,024 points) to 1.25x (256) faster in onnxruntime. The xyz
          part stays on the relative offsets, added in the same Gemm: computed on absolute xyz
          (the whole layer per point, minus ``W_xyz c`` per centroid; 1.21x) the bf16 copy rounds
          two large terms whose difference is the offset, and its errors tripled (mean
          0.0005-0.0011 against 0.00016, patch radius 1). The first level has no features: its
          MLP runs on the offsets.
        """
        centroids = xyz[:, : xyz.shape[1] // self.divisor]
        if idx is None:
            idx = ball_query(xyz, centroids, self.radius, self.nsample)
        b, s, k = idx.shape
        # slot ids into the flattened (B * S * K) slots, and point ids into the flattened (B * N) points
        points = idx + (torch.arange(b, device=idx.device, dtype=idx.dtype) * xyz.shape[1]).view(b, 1, 1)
        distinct = torch.cat([torch.ones_like(points[..., :1], dtype=torch.bool), points[..., 1:] != points[..., :1]], dim=-1)
        distinct = distinct.reshape(-1)
        slots = torch.nonzero(distinct).squeeze(1)  # (M,), sorted: each centroid's distinct slots in a run
        pad = (DISTINCT_ROWS_MULTIPLE - slots.shape[0] % DISTINCT_ROWS_MULTIPLE) % DISTINCT_ROWS_MULTIPLE
        slots = torch.cat([slots, slots[:1].repeat(pad)])  # rows past M: copies of the first, never gathered
        points = points.reshape(-1).index_select(0, slots)
        owners = torch.div(slots, k, rounding_mode="floor")  # the centroid (of B * S) of each listed slot
        offsets = xyz.reshape(-1, 3).index_select(0, points) - centroids.reshape(-1, 3).index_select(0, owners)
        if features is None:
            rows = _pointwise(self.mlp, offsets)
        else:
            first = self.mlp[0]
            # (B, N, W): W_f f_j + b, through the whole weight (zeros in the xyz columns): a slice of it would be
            # folded into a new constant by the exporter, and the file would lose `levels.N.mlp.0.weight`
            # (read back by `python -m export --from-onnx` and `puup train --init`)
            per_point = _pointwise(first, torch.cat([torch.zeros_like(xyz), features], dim=-1))
            gathered = per_point.reshape(-1, per_point.shape[-1]).index_select(0, points)  # (M, W)
            # one Gemm with the gathered rows as its C operand: the add happens inside it, not as a pass of its own
            rows = _pointwise(self.mlp[1:], torch.addmm(gathered, offsets, first.weight[:, :3].transpose(0, 1)))
        # each slot's row in the list (of the first M): its own if distinct, else its slot 0's
        row = (torch.cumsum(distinct.to(torch.int64), 0) - 1).reshape(b, s, k)
        row = torch.where(distinct.reshape(b, s, k), row, row[..., :1])
        return centroids, rows.index_select(0, row.reshape(-1)).reshape(b, s, k, -1).amax(dim=2)

    def forward_grouped(self, xyz: torch.Tensor, features: torch.Tensor | None,
                        idx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference for `forward`: group ``[x_j - c, f_j]`` first, then the whole MLP on every row."""
        centroids = xyz[:, : xyz.shape[1] // self.divisor]
        if idx is None:
            idx = ball_query(xyz, centroids, self.radius, self.nsample)
        grouped = group_points(xyz, features, centroids, idx)
        return centroids, _pointwise(self.mlp, grouped).amax(dim=2)


class PointNetFeatures(nn.Module):
    """The paper's PointNet baseline (Sec. 5): one shared MLP on each point's xyz, its last
    layer max-pooled over the patch into a global feature. Returns, per point, the second
    layer's feature (C channels) and the global feature reduced to (L - 1) C channels, so the
    expansion sees as many channels as PU-Net's L levels give it."""

    def __init__(self, config: NetworkConfig):
        super().__init__()
        widths = config.pointnet_mlp
        self.local = _mlp([3, *widths[:2]])
        self.deep = _mlp(list(widths[1:]))
        self.to_global = _he_init(nn.Linear(widths[-1], config.feature_channels * (len(config.mlps) - 1)))

    def forward(self, xyz: torch.Tensor) -> list[torch.Tensor]:
        local = _pointwise(self.local, xyz)  # (B, N, C)
        pooled = _pointwise(self.deep, local).amax(dim=1, keepdim=True)  # (B, 1, W)
        glob = torch.relu(_pointwise(self.to_global, pooled))  # (B, 1, (L - 1) C)
        return [local, glob.expand(-1, xyz.shape[1], -1)]


class PUNet(nn.Module):
    """PU-Net with the sizes of `config`; about 0.81 M parameters at the paper's sizes.

    ``config.aggregation == "last"`` keeps only the last level's features (the paper's
    "without multi-level aggregation" ablation); ``config.backbone == "pointnet"`` swaps the
    PointNet++ levels for the paper's PointNet baseline (:class:`PointNetFeatures`).
    """

    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.config = config
        c = config.feature_channels
        if config.backbone == "pointnet":
            self.pointnet = PointNetFeatures(config)
            concat = c * len(config.mlps) + 3
        else:
            levels = []
            in_channels = 0
            previous = 1
            for d, radius, k, widths in zip(config.level_divisors, config.radii, config.nsample, config.mlps):
                levels.append(SetAbstraction(d // previous, radius, k, in_channels, widths))
                in_channels, previous = widths[-1], d
            self.levels = nn.ModuleList(levels)
            # Levels 2..L: a 1x1 conv to C channels. It is applied before interpolating, which
            # is exact: the weights sum to one, so conv and weighted average commute, and the
            # ReLU follows the interpolation. Level 1 already has a feature per point.
            reduced = config.mlps[1:] if config.aggregation == "multi" else config.mlps[-1:]
            self.reducers = nn.ModuleList(_he_init(nn.Linear(w[-1], c)) for w in reduced)
            if config.aggregation == "multi" and config.mlps[0][-1] != c:
                raise ValueError(f"level 1 must output feature_channels={c} channels, got {config.mlps[0][-1]}")
            concat = (c * len(config.mlps) if config.aggregation == "multi" else c) + 3
        r = config.rate
        e1, e2 = config.expansion
        # r separate branches of two 1x1 convs; the first layers of all branches are one
        # Linear (same parameters), the second a batched matmul over branches.
        self.expand1 = _he_init(nn.Linear(concat, r * e1))
        w2 = torch.empty(r, e1, e2)
        for j in range(r):
            nn.init.kaiming_normal_(w2[j].T, nonlinearity="relu")
        self.expand2_weight = nn.Parameter(w2)
        self.expand2_bias = nn.Parameter(torch.zeros(r, 1, e2))
        recon = [e2, *config.reconstruction]
        layers: list[nn.Module] = []
        for i, (cin, cout) in enumerate(zip(recon[:-1], recon[1:])):
            layer = _he_init(nn.Linear(cin, cout))
            layers.append(layer)
            if i < len(recon) - 2:
                layers.append(nn.ReLU())
        if config.residual:
            # start close to "copy the input" so early steps refine rather than search
            nn.init.normal_(layers[-1].weight, std=1e-3)
        self.reconstruct = nn.Sequential(*layers)

    def features(self, xyz: torch.Tensor, rows: torch.Tensor | None = None) -> list[torch.Tensor]:
        """The per-point features the expansion concatenates (without xyz), each (B, N, C_i);
        with ``rows`` (B, K) int64, only those rows of each patch, each (B, K, C_i): the levels
        still group every point, and only the interpolation to the points and what follows
        it are narrowed (`forward`)."""
        if self.config.backbone == "pointnet":
            return [gather_points(f, rows) if rows is not None else f for f in self.pointnet(xyz)]
        # Every level's points are a prefix of the patch (the input is in FPS order), so every
        # ball query and 3-NN interpolation reads a block of one (B, N, N) distance matrix,
        # computed once instead of seven times. The same function as per-level queries
        # (`SetAbstraction.forward` computes its own without ``idx``); OpenVINO runs a 1,024-point
        # patch 1.13x (f32) and 1.16x (mixed bf16) faster, onnxruntime as fast as before.
        # Levels that group the same points share top-ks, each as wide as needed (`_ball_queries`).
        d2 = square_distance(xyz, xyz)
        # the interpolations read the distances from the wanted rows only (a Gather of K rows)
        to_rows = d2 if rows is None else gather_points(d2, rows)
        level_xyz, features = xyz, None
        aggregated = []
        last = len(self.levels) - 1
        searched = 1  # the points a level groups: the first N // searched of the patch
        for i, (level, (dist, idx)) in enumerate(zip(self.levels, self._ball_queries(d2))):
            kept = searched * level.divisor  # its centroids: the first N // kept
            level_xyz, features = level(level_xyz, features, within_radius(dist, idx, level.radius))
            searched = kept
            if self.config.aggregation == "last":
                if i == last:
                    reduced = _pointwise(self.reducers[0], features)
                    aggregated.append(self._at_rows(reduced, rows) if i == 0 else
                                      torch.relu(self._interpolate(level_xyz, reduced, to_rows, kept)))
            elif i == 0:
                aggregated.append(self._at_rows(features, rows))
            else:
                reduced = _pointwise(self.reducers[i - 1], features)
                aggregated.append(torch.relu(self._interpolate(level_xyz, reduced, to_rows, kept)))
        return aggregated

    @staticmethod
    def _at_rows(features: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        """``features (B, N, C)`` at ``rows (B, K)`` (all of them for None)."""
        return features if rows is None else gather_points(features, rows)

    def _ball_queries(self, d2: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each level's sorted nearest neighbours (`nearest_k`'s distances and indices) for its
        ball query, from the distance matrix ``d2 (B, N, N)``. In training each takes its level's
        nsample; in eval mode (and so in every exported file) only as many as the batch's fullest
        ball holds (`_ball_slots`, counted in the graph per batch). The slots left out are padding
        (copies of slot 0, which change no max-pool), so the output is the same to the bit.

        Levels that group the same points (the first two: all N points, around N and N / 2
        centroids) split the rows into bands: the first N / 2 rows, centroids of both, take one
        top-k as wide as the wider of the two levels needs, each level reading its first columns,
        and the other N / 2 rows one as wide as the first level needs.
        On the 1M cloud's cell patches the batches' fullest balls hold a median of 11, 24, 30 and
        30 of the 32 slots (on the example scan's 5-9 at the first level); onnxruntime runs the
        cell patches 1.03-1.07x faster (1M and the scan), one top-k per level 1.01-1.07x,
        and counts summed as int64 instead of float32 made it slower than before (a cast and a sum
        over the matrix were 12 % of the time): docs/benchmarks.md, "Ball queries as wide as the
        batch's fullest ball".
        """
        n = d2.shape[1]
        plan, searched = [], 1  # per level: the points it groups (the first N // searched), its centroids' divisor
        for level in self.levels:
            plan.append((searched, searched * level.divisor, level))
            searched *= level.divisor
        groups: dict[int, list[int]] = {}
        for i, (searched, _, _) in enumerate(plan):
            groups.setdefault(searched, []).append(i)
        out: list = [None] * len(plan)
        for searched, members in groups.items():
            cols = _block(d2, 1, searched)
            members = sorted(members, key=lambda i: plan[i][1])  # most centroids first
            rows = [n // plan[i][1] for i in members]
            levels = [plan[i][2] for i in members]
            slots = [lv.nsample if self.training else _ball_slots(cols[:, :r], lv.radius, lv.nsample)
                     for lv, r in zip(levels, rows)]
            # band b: rows [rows[b + 1], rows[b]), centroids of members 0..b, so as wide as the widest of them
            bands = []
            for b in range(len(members)):
                k = slots[0] if b == 0 else torch.sym_max(k, slots[b])
                lo = rows[b + 1] if b + 1 < len(members) else 0
                bands.append(nearest_k(cols[:, lo : rows[b]], k))
            for m, i in enumerate(members):
                parts = [bands[b] for b in reversed(range(m, len(members)))]  # rows from 0 on
                out[i] = tuple(torch.cat([part[t][..., : slots[m]] for part in parts], dim=1) for t in (0, 1))
        return out

    @staticmethod
    def _interpolate(level_xyz: torch.Tensor, features: torch.Tensor, d2: torch.Tensor, kept: int) -> torch.Tensor:
        """`three_interpolate` of a level's features (its points: the first N // kept of the
        patch) to the rows of ``d2 (B, R, N)``, the distances from each wanted point to the patch's."""
        return three_interpolate(None, level_xyz, features, _block(d2, 1, kept))

    def forward(self, xyz: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """xyz: (B, N, 3) FPS-ordered unit-sphere patches -> (B, r * N, 3).

        rows: (B, K) int64 in [0, N), or None for all N: the outputs of those rows of each
        patch only, (B, r * K, 3), row j * K + m from branch j of input row rows[b, m]. Every
        level still groups the whole patch; the interpolation, the expansion and the
        reconstruction run on the K rows, whose outputs equal the full patch's at those rows
        (the same operations on each row). `puup upsample` asks for the rows a patch owns.
        """
        r = self.config.rate
        # each point's position in its patch, in units of the patch's extent: the unit-sphere
        # xyz itself for a training patch, and the same reading for a wider patch
        extent = torch.sqrt((xyz * xyz).sum(-1)).amax(dim=1, keepdim=True).clamp_min(MIN_EXTENT).unsqueeze(-1)
        features = self.features(xyz, rows)
        xyz = self._at_rows(xyz, rows)
        b, n, _ = xyz.shape
        f = torch.cat([*features, xyz / extent], dim=-1)  # (B, N, 4 C + 3): 259 at the paper's sizes
        h = torch.relu(_pointwise(self.expand1, f))  # (B, N, r * e1)
        h = h.reshape(b, n, r, -1).transpose(1, 2)  # (B, r, N, e1)
        h = torch.relu(torch.matmul(h, self.expand2_weight.unsqueeze(0)) + self.expand2_bias)  # (B, r, N, e2)
        out = _pointwise(self.reconstruct, h.reshape(b, r * n, -1))  # (B, r * N, 3)
        if self.config.residual:
            out = out + xyz.repeat(1, r, 1)
        return out


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
