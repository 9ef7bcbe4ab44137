"""bench/baselines.py (midpoint, Poisson-resample, EAR upsamplers) and the report helpers
of bench/upsampling.py. Small spheres only: every test runs in well under a second."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import assert_close

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import baselines  # noqa: E402

from puup import defaults  # noqa: E402
from puup.geometry import sample_farthest_points  # noqa: E402


def sphere(n: int, seed: int = 0) -> np.ndarray:
    """``n`` evenly spread points on the unit sphere (FPS of 10 n random ones)."""
    x = np.random.default_rng(seed).normal(size=(10 * n, 3))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x[sample_farthest_points(x, n, exact=True)]


needs_cgal = pytest.mark.skipif(not baselines.cgal_available(), reason="the cgal package is not installed")

UPSAMPLERS = [
    pytest.param(baselines.midpoint_upsample, id="midpoint"),
    pytest.param(baselines.poisson_resample, id="poisson"),
    pytest.param(baselines.ear_upsample, id="ear", marks=needs_cgal),
]


@pytest.mark.parametrize("upsample", UPSAMPLERS)
@pytest.mark.parametrize("n,n_out", [(300, 1200), (400, 1000)])
def test_exact_count_on_the_sphere(upsample, n, n_out):
    out = upsample(sphere(n), n_out)
    assert out.shape == (n_out, 3) and out.dtype == np.float64
    assert np.isfinite(out).all()
    assert len(np.unique(out, axis=0)) == n_out
    # every method stays near the unit sphere: 300 points are ~0.2 apart, so a midpoint
    # sits ~0.005 inside; EAR's new points, on neighbours' tangent planes, ~0.02 outside
    assert np.abs(np.linalg.norm(out, axis=1) - 1).mean() < 0.03


@pytest.mark.parametrize("upsample", UPSAMPLERS)
def test_same_seed_same_output(upsample):
    pts = sphere(300, seed=1)
    assert_close(upsample(pts, 1200, seed=3), upsample(pts, 1200, seed=3))


def test_pair_midpoints_hand_case():
    # on a line at 0, 1, 3, 7 the nearest other points are 1, 0, 1, 3: pairs {0,1}, {1,3}, {3,7}
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [3, 0, 0], [7, 0, 0]])
    mids = baselines.pair_midpoints(pts, 1)
    assert_close(mids[np.argsort(mids[:, 0])], np.array([[0.5, 0, 0], [2, 0, 0], [5, 0, 0]]))


def test_midpoints_lie_between_neighbours():
    pts = np.random.default_rng(2).normal(size=(60, 3))
    k = 3
    out = baselines.midpoint_upsample(pts, 150, k=k)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    np.fill_diagonal(d, np.inf)
    near = np.argsort(d, axis=1)[:, :k]  # naive k nearest neighbours
    allowed = {tuple(p) for p in pts}
    allowed |= {tuple(0.5 * (pts[i] + pts[j])) for i in range(len(pts)) for j in near[i]}
    assert all(tuple(p) in allowed for p in out)
    assert len(out) == 150


def test_midpoint_repeats_rounds_when_one_is_too_few():
    pts = sphere(100)
    out = baselines.midpoint_upsample(pts, 800, k=1)  # one round gives at most 200 points
    assert out.shape == (800, 3)
    assert (np.linalg.norm(out, axis=1) <= 1 + 1e-12).all()  # midpoints of a convex set stay inside


def test_reduce_to_count_keeps_fps_subset():
    pts = sphere(200)
    out = baselines.reduce_to_count(pts, 50, seed=4)
    assert out.shape == (50, 3)
    assert {tuple(p) for p in out} <= {tuple(p) for p in pts}
    assert baselines.reduce_to_count(pts, 200) is pts


def test_estimate_normals_point_outward_on_the_sphere():
    pts = sphere(400)
    normals = baselines.estimate_normals(pts)
    assert_close(np.linalg.norm(normals, axis=1), np.ones(len(pts)), atol=1e-9)
    assert (np.einsum("ij,ij->i", normals, pts) > 0.98).all()


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize("upsample", UPSAMPLERS)
def test_bad_points_raise(upsample):
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\), got \(10, 2\)"):
        upsample(np.zeros((10, 2)), 40)
    with pytest.raises(TypeError, match="points must be a numpy array, got list"):
        upsample([[0.0, 0, 0]] * 10, 40)
    with pytest.raises(ValueError, match="points must be finite, got non-finite coordinates in 10 of 10 points"):
        upsample(np.full((10, 3), np.nan), 40)
    with pytest.raises(ValueError, match="points needs at least 4 points, got 3"):
        upsample(np.eye(3), 40)


@pytest.mark.parametrize("upsample", UPSAMPLERS)
def test_too_few_outputs_raise(upsample):
    with pytest.raises(ValueError, match="n_out must be an int >= the 50 input points, got 20"):
        upsample(sphere(50), 20)


def test_option_errors():
    pts = sphere(50)
    with pytest.raises(ValueError, match=r"k must be an int in \[1, 49\], got 0"):
        baselines.midpoint_upsample(pts, 100, k=0)
    with pytest.raises(ValueError, match=r"k must be an int in \[3, 49\], got 2"):
        baselines.estimate_normals(pts, k=2)
    with pytest.raises(ValueError, match=r"density_quantile must be in \[0, 1\), got 1.0"):
        baselines.poisson_resample(pts, 100, density_quantile=1.0)
    with pytest.raises(ValueError, match="cannot reduce 50 points to 60: too few points"):
        baselines.reduce_to_count(pts, 60)


@needs_cgal
def test_ear_option_errors():
    pts = sphere(50)
    with pytest.raises(ValueError, match=r"radius_spacings must be > 1 average spacing, got 1.0"):
        baselines.ear_upsample(pts, 100, radius_spacings=1.0)
    with pytest.raises(ValueError, match=r"sharpness_angle must be in \[0, 90\] degrees, got 91"):
        baselines.ear_upsample(pts, 100, sharpness_angle=91)
    with pytest.raises(ValueError, match=r"edge_sensitivity must be in \[0, 1\], got 2"):
        baselines.ear_upsample(pts, 100, edge_sensitivity=2)


# ----------------------------------------------------------------------------- bench/upsampling.py report


def fake_result(puup_cd: float) -> dict:
    def pooled(cd, p2s, nuc):
        nucs = {f"{q * 100:g}%": nuc * (1 - q * 10) for q in defaults.NUC_P_VALUES}
        return {"cd": cd, "hd": 1e-3, "p2s_mean": p2s, "p2s_std": p2s / 2, "nuc": nucs, "seconds": 0.5}

    return {
        "title": "t",
        "n_in": 10,
        "methods": {
            "input": {"pooled": pooled(2e-3, 0.0, 0.3)},
            "midpoint": {"pooled": pooled(1e-3, 2e-3, 0.2)},
            "EAR": {"unavailable": "the cgal package is not installed"},
            "puup": {"pooled": pooled(puup_cd, 1e-3, 0.1)},
        },
    }


def test_report_claims_and_table():
    import upsampling

    assert upsampling.claims(fake_result(0.5e-3)) == [("CD < midpoint's", True), ("NUC < midpoint's at every disk size", True)]
    assert upsampling.claims(fake_result(1.5e-3))[0] == ("CD < midpoint's", False)
    table = upsampling.markdown_table(fake_result(0.5e-3)).splitlines()
    assert table[0].startswith("| method | CD ×10⁻³ | HD ×10⁻³ | P2S mean ×10⁻³")
    assert table[2].startswith("| input (10 pts, reference) | 2.000 |")  # the input is never bold
    assert table[4].startswith("| EAR (n/a: the cgal package is not installed) | n/a |")
    assert table[5].startswith("| puup | **0.500** |")


# ----------------------------------------------------------------------------- bench/noise_stages.py


def test_noise_stages_variants_on_a_noisy_sphere():
    """The stage variants return what they name, every variant is the default on an input that was
    not denoised (k = 0), and denoising the output brings it nearer the true sphere."""
    import noise_stages

    raw = sphere(400) + np.random.default_rng(1).normal(0, 0.02, (400, 3))
    points = raw * (1 / np.linalg.norm(raw, axis=1, keepdims=True)) * 0.5 + raw * 0.5  # half-way denoised
    candidates = np.repeat(points, 4, axis=0) + np.random.default_rng(2).normal(0, 0.03, (1600, 3))
    assert noise_stages.refine("raw", raw, points, candidates, 0.02, 20) is raw
    assert noise_stages.refine("denoised", raw, points, candidates, 0.02, 20) is points
    assert noise_stages.refine("network", raw, points, candidates, 0.02, 20) is candidates
    default = noise_stages.refine("default", raw, points, candidates, 0.02, 20)
    assert default.shape == (1600, 3)
    for variant in noise_stages.VARIANTS:
        np.testing.assert_array_equal(noise_stages.refine(variant, raw, points, candidates, 0.02, 0), default)
    off = {v: np.abs(np.linalg.norm(noise_stages.refine(v, raw, points, candidates, 0.02, 20), axis=1) - 1).mean()
           for v in ("default", "post", "tangent4")}
    assert off["post"] < 0.9 * off["default"], off
    assert off["tangent4"] < 1.5 * off["default"], off
    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        noise_stages.refine("nope", raw, points, candidates, 0.02, 20)


def test_noise_stages_density_gate_refuses_moves_into_the_gap_between_two_sheets():
    import noise_stages

    g = np.stack(np.meshgrid(np.linspace(0, 1, 25), np.linspace(0, 1, 25)), -1).reshape(-1, 2)
    rng = np.random.default_rng(3)
    one = np.column_stack([g, rng.normal(0, 0.01, len(g))])  # one noisy sheet
    kept = noise_stages.density_gate(one, one * [1, 1, 0], 0.03)
    assert (kept[:, 2] == 0).mean() > 0.6  # most moves onto the sheet climb the density
    two = np.vstack([np.column_stack([g, np.full(len(g), z)]) for z in (-0.1, 0.1)])  # a thin part, 5 spacings thick
    kept = noise_stages.density_gate(two, two * [1, 1, 0], 0.03)
    assert (kept[:, 2] == 0).mean() < 0.05  # the gap between them is refused
    np.testing.assert_array_equal(kept[kept[:, 2] != 0], two[kept[:, 2] != 0])


def test_noise_stages_coherence_gate_tells_a_thin_part_from_noise():
    import noise_stages

    g = np.stack(np.meshgrid(np.linspace(0, 1, 25), np.linspace(0, 1, 25)), -1).reshape(-1, 2)
    one = np.column_stack([g, np.random.default_rng(4).normal(0, 0.01, len(g))])  # noise: moves of random sign
    kept = noise_stages.coherence_gate(one, one * [1, 1, 0], 0.5)
    assert (kept[:, 2] == 0).mean() > 0.75
    two = np.vstack([np.column_stack([g, np.full(len(g), z)]) for z in (-0.1, 0.1)])  # a thin part, 5 spacings thick
    kept = noise_stages.coherence_gate(two, two * [1, 1, 0], 0.5)
    np.testing.assert_array_equal(kept, two)  # each sheet's points all move one way: every move refused
    two = np.vstack([np.column_stack([g, np.full(len(g), z)]) for z in (-0.02, 0.02)])  # thinner than one spacing:
    kept = noise_stages.coherence_gate(two, two * [1, 1, 0], 0.5)  # each point's nearest is across, like noise
    assert (kept[:, 2] == 0).all()
    two = np.vstack([np.column_stack([g, np.full(len(g), z)]) for z in (-0.1, 0.1)])
    cut = noise_stages.coherence_gate(two, two * [1, 1, 0], 0.5, k=12, clip=0.03)  # refused moves cut to 0.03
    np.testing.assert_allclose(np.abs(cut[:, 2]), 0.07)


def test_noise_stages_default_is_puups_pipeline():
    """The script's default stage, from its own denoising and network run, is what
    `upsample_points` returns for the same noisy input: the stages it reports are puup's."""
    import argparse

    import noise_stages
    from puup.model import Model, default_model_path
    from puup.pipeline import upsample_points

    raw = sphere(2000) + np.random.default_rng(5).normal(0, 0.02, (2000, 3))
    model = Model(default_model_path())
    args = argparse.Namespace(gate=0.0, coherence=None, coherence_k=6, coherent_move=0.0, denoise=True)
    estimate, k, points, candidates = noise_stages.pipeline_inputs(raw, model, args)
    assert k > 0 and not np.array_equal(points, raw)  # the denoising ran
    want = upsample_points(raw, model, rate=4)
    assert want.denoise_k == k
    np.testing.assert_array_equal(noise_stages.refine("default", raw, points, candidates, estimate.sigma, k), want.points)
