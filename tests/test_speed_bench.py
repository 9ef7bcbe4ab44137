"""bench/speed.py's work counts: the multiply-adds the exported graph runs and the share of
ball slots it runs its MLPs on."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import speed  # noqa: E402

# the bundled model's network (metadata "network"), at its training width
NET = {"num_points": 256, "rate": 4, "level_divisors": [1, 2, 4, 8], "radii": [0.1, 0.2, 0.4, 0.6],
       "nsample": [32, 32, 32, 32], "mlps": [[32, 32, 64], [64, 64, 128], [128, 128, 256], [256, 256, 512]],
       "feature_channels": 64, "expansion": [256, 128], "reconstruction": [64, 3]}


def test_every_slot_kept_is_the_dense_count_and_each_share_scales_only_its_levels_mlp():
    dense = speed.count_macs(NET)
    assert abs(2 * dense / 1e9 - 1.0026) < 1e-4  # the docstring's 1.00 GFLOP per 256-point patch
    assert speed.count_macs(NET, [1.0] * 4) == dense
    # level 4 alone at half its slots: its 32 centroids x 16 slots fewer rows of 3 -> 256 -> 256 -> 512
    half = speed.count_macs(NET, [1.0, 1.0, 1.0, 0.5])
    assert dense - half == 32 * 16 * (3 * 256 + 256 * 256 + 256 * 512)


def test_distinct_shares_count_each_ball_once_per_point_within_its_radius():
    rng = np.random.default_rng(0)
    far = np.arange(64, dtype=np.float64)[:, None] * np.array([[1.0, 0.0, 0.0]])  # 1 apart: every ball is its centre
    shares = speed.distinct_fractions(far[None], {**NET, "num_points": 64})
    np.testing.assert_allclose(shares, [1 / 32] * 4)
    together = np.repeat(rng.normal(size=(1, 3)) * 1e-3, 64, axis=0)  # one spot: every ball holds all it searches
    shares = speed.distinct_fractions(together[None], {**NET, "num_points": 64})
    # level 1 searches 64 points, 2 the first 64, 3 the first 32, 4 the first 16: capped at 32 slots
    np.testing.assert_allclose(shares, [1.0, 1.0, 1.0, 16 / 32])
