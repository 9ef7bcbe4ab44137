import numpy as np
import pytest

from conftest import assert_close
from puup import refine as R
from puup.geometry import knn_points


# --- project_to_surface ----------------------------------------------------------------


def _sphere(n: int, seed: int) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_project_to_surface_matches_naive_reference(refine_form):
    points, queries = _sphere(2000, 0), _sphere(300, 1) * np.random.default_rng(2).uniform(0.98, 1.02, (300, 1))
    fast = R.project_to_surface(queries, points)
    naive = R.project_to_surface_naive(queries, points)
    np.testing.assert_allclose(fast, naive, atol=1e-7)


def test_project_to_surface_lands_on_a_plane_exactly(refine_form):
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.zeros(500)])
    queries = np.column_stack([rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(-0.01, 0.01, 50)])
    out = R.project_to_surface(queries, points)
    assert np.abs(out[:, 2]).max() < 1e-12
    np.testing.assert_allclose(out[:, :2], queries[:, :2], atol=1e-12)  # moves along the normal only


def test_project_to_surface_pulls_noisy_points_onto_a_sphere():
    points = _sphere(3000, 0)
    queries = _sphere(500, 1) * np.random.default_rng(2).uniform(0.98, 1.02, (500, 1))
    before = np.abs(np.linalg.norm(queries, axis=1) - 1).mean()
    after = np.abs(np.linalg.norm(R.project_to_surface(queries, points), axis=1) - 1).mean()
    assert before > 5e-3 and after < 1e-4  # measured 9.8e-3 -> 3.6e-6


def test_project_to_surface_clamps_the_move(refine_form):
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.zeros(500)])
    queries = np.array([[0.0, 0.0, 0.5]])
    nearest = np.linalg.norm(points - queries[0], axis=1).min()
    out = R.project_to_surface(queries, points, max_move=0.1)
    assert out[0, 2] == pytest.approx(0.5 - 0.1 * nearest, abs=1e-12)
    assert np.array_equal(R.project_to_surface(queries, points, max_move=0.0), queries)


def test_project_to_surface_is_independent_of_chunk_and_workers():
    points, queries = _sphere(1000, 0), _sphere(257, 1) * 1.01
    a = R.project_to_surface(queries, points)
    assert np.array_equal(a, R.project_to_surface(queries, points, chunk=10, workers=1))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"k": 5}, r"k must be an int in \[6, 100\] \(a quadric has 6 coefficients\), got 5"),
        ({"k": 101}, r"k must be an int in \[6, 100\]"),
        ({"max_move": -1.0}, "max_move must be >= 0, got -1.0"),
        ({"max_residual": -0.5}, "max_residual must be >= 0, got -0.5"),
        ({"chunk": 0}, "chunk must be >= 1, got 0"),
    ],
)
def test_project_to_surface_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        R.project_to_surface(_sphere(10, 1), _sphere(100, 0), **kwargs)


def test_project_to_surface_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"queries must have shape \(N, 3\), got \(4, 2\)"):
        R.project_to_surface(np.zeros((4, 2)), _sphere(100, 0))


def _grid_plane(n_side: int) -> np.ndarray:
    """(n_side^2, 3) points of a unit-spaced square grid on z = 0."""
    x, y = np.meshgrid(np.arange(n_side, dtype=np.float64), np.arange(n_side, dtype=np.float64))
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def test_spread_points_matches_naive_reference(refine_form):
    rng = np.random.default_rng(0)
    points = _sphere(300, 0)
    queries = np.repeat(points, 4, axis=0) + rng.normal(scale=0.02, size=(1200, 3))
    fast = R.spread_points(queries, points, rate=4, iters=3)  # lists rebuilt at iterations 0 and 2
    naive = R.spread_points_naive(queries, points, rate=4, iters=3)
    np.testing.assert_allclose(fast, naive, atol=1e-12)
    every = R.spread_points(queries, points, rate=4, iters=3, refresh=1)
    np.testing.assert_allclose(every, R.spread_points_naive(queries, points, rate=4, iters=3, refresh=1), atol=1e-12)
    assert not np.array_equal(every, fast)  # the refresh interval matters, and both are checked
    assert np.abs(fast - queries).max() > 1e-3  # it did move points


def test_spread_points_hand_case_pushes_a_close_pair_apart(refine_form):
    # Grid spacing 1, density_k 4: r_4 = 1 at interior points, density 4 / pi; rate 1 and
    # spacing 1 give target sqrt(pi / 4) = 0.886. Two new points 0.2 apart, far from the
    # others, each move by step * 0.5 * (0.886 - 0.2) away from the other.
    points = _grid_plane(9)
    pair = np.array([[4.4, 4.5, 0.0], [4.6, 4.5, 0.0]])
    others = points[np.linalg.norm(points[:, :2] - [4.5, 4.5], axis=1) > 2.5] + [0.0, 0.0, 0.0]
    queries = np.concatenate([pair, others])
    out = R.spread_points(queries, points, rate=1, iters=1, step=1.0, spacing=1.0, k=1, density_k=4)
    shift = 0.5 * (np.sqrt(np.pi / 4) - 0.2)
    assert_close(out[:2], pair + [[-shift, 0, 0], [shift, 0, 0]], atol=1e-12)


def test_spread_points_evens_out_a_clumped_plane():
    rng = np.random.default_rng(1)
    points = _grid_plane(30)
    queries = np.repeat(points, 4, axis=0) + np.column_stack([rng.normal(scale=0.15, size=(3600, 2)), np.zeros(3600)])
    inner = lambda p: p[(np.abs(p[:, :2] - 14.5) < 10).all(axis=1)]  # away from the rim
    before = knn_points(queries, inner(queries), 2).dists[:, 1]
    out = R.spread_points(queries, points, rate=4)
    after = knn_points(out, inner(out), 2).dists[:, 1]
    assert np.abs(out[:, 2]).max() == 0.0  # in-plane neighbours push in the plane
    assert np.percentile(before, 10) < 0.15 and np.percentile(after, 10) > 0.3  # measured 0.08 -> 0.35
    assert np.array_equal(out, R.spread_points(queries, points, rate=4, workers=1))
    assert np.array_equal(out, R.spread_points(queries, points, rate=4, chunk=1000, workers=2))
    assert np.array_equal(R.spread_points(queries, points, rate=4, iters=0), queries)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rate": 0}, "rate, step and spacing must be > 0, got 0, 0.7, 1.1"),
        ({"rate": 4, "iters": -1}, "iters must be >= 0, chunk and refresh >= 1, got -1, 16384, 2"),
        ({"rate": 4, "chunk": 0}, "iters must be >= 0, chunk and refresh >= 1, got 4, 0, 2"),
        ({"rate": 4, "refresh": 0}, "iters must be >= 0, chunk and refresh >= 1, got 4, 16384, 0"),
        ({"rate": 4, "k": 40}, r"k must be in \[1, 39\] and density_k in \[1, 99\], got 40, 10"),
    ],
)
def test_spread_points_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        R.spread_points(_sphere(40, 1), _sphere(100, 0), **kwargs)


def test_clamp_to_inputs_pulls_back_points_past_an_edge_and_keeps_inner_ones(refine_form):
    points = _grid_plane(5)  # x, y in 0..4
    queries = np.array([
        [2.3, 2.4, 0.0],   # inside: unchanged
        [4.6, 2.0, 0.0],   # 0.6 past the x = 4 edge, nearest (4, 2): no neighbour further in +x
        [4.3, 2.3, 0.0],   # past the edge diagonally: the +y neighbour (4, 3) reaches 1 * 0.707
        [-0.2, -0.2, 0.0],  # past a corner: back to (0, 0)
    ])
    out = R.clamp_to_inputs(queries, points)
    assert_close(out[0], queries[0])
    assert_close(out[1], [4.0, 2.0, 0.0], atol=1e-12)
    assert_close(out[2], queries[2], atol=1e-12)  # reach 0.707 > its 0.42 offset: inside the span
    assert_close(out[3], [0.0, 0.0, 0.0], atol=1e-12)
    assert_close(out, R.clamp_to_inputs_naive(queries, points), atol=1e-12)


def test_clamp_to_inputs_matches_naive_reference_on_a_sphere_cap(refine_form):
    rng = np.random.default_rng(3)
    cap = _sphere(3000, 0)
    cap = cap[cap[:, 2] > 0.3]  # an open surface with a rim
    queries = cap[rng.integers(len(cap), size=400)] * 1.01 + rng.normal(scale=0.05, size=(400, 3))
    out = R.clamp_to_inputs(queries, cap)
    assert_close(out, R.clamp_to_inputs_naive(queries, cap), atol=1e-12)
    assert np.array_equal(out, R.clamp_to_inputs(queries, cap, chunk=37, workers=2))
    past = lambda p: (0.3 - p[:, 2]).max()  # furthest reach past the rim
    assert past(queries) > 0.05 and past(out) < 0.03  # measured 0.064 -> 0.024 (input spacing ~0.065)


def test_clamp_to_inputs_rejects_bad_k():
    with pytest.raises(ValueError, match=r"k must be in \[1, 9\] and chunk >= 1, got 10, 16384"):
        R.clamp_to_inputs(_sphere(5, 1), _sphere(10, 0), k=10)


def test_project_to_surface_leaves_points_between_two_sheets_alone(refine_form):
    # 10 neighbours on a unit ring, alternately on z = 0 and z = 0.6 (the two sides of a thin
    # part): no quadric over (x, y) follows a 5-fold zig-zag, the fit's weighted RMS residual
    # is between 0.25 and 0.28 (in units of d_10), over 0.2, and the query must stay where it is
    angles = np.arange(10) * np.pi / 5
    points = np.column_stack([np.cos(angles), np.sin(angles), np.where(np.arange(10) % 2, 0.6, 0.0)])
    queries = np.array([[0.0, 0.0, 0.45]])
    assert np.array_equal(R.project_to_surface(queries, points), queries)
    assert np.array_equal(R.project_to_surface_naive(queries, points), queries)
    assert np.array_equal(R.project_to_surface(queries, points, max_residual=0.25), queries)
    moved = R.project_to_surface(queries, points, max_residual=0.28)
    assert 0.3 < moved[0, 2] < 0.35  # measured 0.3446: towards the middle of the two sheets
    assert_close(moved, R.project_to_surface_naive(queries, points, max_residual=0.28), atol=1e-7)
    flat = points * [1, 1, 0]  # one sheet: fits exactly, the gate never triggers
    assert R.project_to_surface(queries, flat)[0, 2] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("form", ["numpy", "compiled"])
def test_normal_frames_match_eigh_and_handle_degenerate_neighbourhoods(form):
    from puup import kernels

    normal_frames = kernels.normal_frames if form == "compiled" else R._normal_frames
    rng = np.random.default_rng(4)
    x = rng.normal(size=(500, 10, 3)) * rng.uniform(0.01, 1, (500, 1, 3))
    cov = np.matmul(x.transpose(0, 2, 1), x)
    line = np.outer(np.linspace(-1, 1, 10), [1.0, 2.0, 2.0])[None]  # collinear: repeated zero eigenvalue
    cov = np.concatenate([cov, np.matmul(line.transpose(0, 2, 1), line), np.zeros((1, 3, 3))])
    frames = normal_frames(cov)
    assert_close(np.matmul(frames.transpose(0, 2, 1), frames), np.broadcast_to(np.eye(3), frames.shape), atol=1e-12)
    _, vecs = np.linalg.eigh(cov[:500])
    assert_close(np.abs((frames[:500, :, 0] * vecs[:, :, 0]).sum(axis=1)), np.ones(500), atol=1e-9)
    assert abs(frames[500, :, 0] @ [1.0, 2.0, 2.0]) < 1e-9  # a normal of the line



@pytest.fixture(params=["numpy", "compiled"])
def refine_form(request, monkeypatch):
    """Run a refinement test through both forms: numpy, and the compiled kernels."""
    from puup import defaults

    monkeypatch.setattr(defaults, "KERNEL_MIN_POINTS", 10**9 if request.param == "numpy" else 0)
    return request.param


def test_the_compiled_and_numpy_refinements_agree(monkeypatch):
    from puup import defaults

    rng = np.random.default_rng(3)
    points = _sphere(3000, 0) * [1.0, 0.6, 0.3]
    queries = points[rng.integers(0, 3000, 9000)] + rng.normal(0, 0.01, (9000, 3))
    noisy = points + rng.normal(0, 0.01, points.shape)
    results = {}
    for form, limit in [("numpy", 10**9), ("compiled", 0)]:
        monkeypatch.setattr(defaults, "KERNEL_MIN_POINTS", limit)
        projected = R.project_to_surface(queries, points)
        spread = R.spread_points(projected, points, rate=3)
        results[form] = [projected, spread, R.clamp_to_inputs(R.project_to_surface(spread, points), points),
                         R.denoise_points(noisy, k=20, sigma=0.01)]
    for fast, slow in zip(results["compiled"], results["numpy"]):
        assert_close(fast, slow, atol=1e-12)
    assert np.abs(results["compiled"][2] - queries).max() > 1e-3  # the refinement moved them


def test_without_numba_large_steps_run_in_numpy_to_the_same_result(monkeypatch):
    import sys

    from puup import defaults

    rng = np.random.default_rng(5)
    points = _sphere(2000, 0)
    queries = points[rng.integers(0, 2000, 3000)] + rng.normal(0, 0.01, (3000, 3))
    monkeypatch.setattr(defaults, "KERNEL_MIN_POINTS", 0)
    compiled = R.project_to_surface(queries, points)
    monkeypatch.delitem(sys.modules, "puup.kernels")
    monkeypatch.setitem(sys.modules, "numba", None)  # `import numba` raises ImportError
    R.kernels_available.cache_clear()
    try:
        assert not R.kernels_available()
        assert_close(R.project_to_surface(queries, points), compiled, atol=1e-12)
        assert "puup.kernels" not in sys.modules
    finally:
        R.kernels_available.cache_clear()


def test_kernels_are_used_only_from_their_threshold(monkeypatch):
    import sys

    from puup import defaults

    calls = []
    monkeypatch.setattr(defaults, "KERNEL_MIN_POINTS", 300)
    import puup.kernels as K

    real = K.project_onto_quadrics
    monkeypatch.setattr(K, "project_onto_quadrics", lambda *a, **k: calls.append(len(a[0])) or real(*a, **k))
    points = _sphere(1000, 0)
    R.project_to_surface(_sphere(299, 1) * 1.01, points)
    assert calls == []
    R.project_to_surface(_sphere(300, 1) * 1.01, points, chunk=100)
    assert calls == [100, 100, 100]  # every chunk of a large enough call, however small the chunk
    assert "puup.kernels" in sys.modules


# ----------------------------------------------------------------------------- noise


def noisy_sphere(n, sigma, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p + np.random.default_rng(seed + 1).normal(0, sigma, p.shape) if sigma else p


def test_estimate_noise_matches_its_naive_reference_and_the_true_sigma():
    from puup.refine import estimate_noise, estimate_noise_naive

    pts = noisy_sphere(400, 0.02)
    fast, slow = estimate_noise(pts), estimate_noise_naive(pts)
    assert fast.ratio == pytest.approx(slow.ratio, rel=1e-4) and fast.spacing == slow.spacing  # ridge vs lstsq
    assert 0.015 < fast.sigma < 0.025  # the Gaussian sigma it was given: 0.02
    clean = estimate_noise(noisy_sphere(400, 0))
    assert clean.ratio < 0.005 < 0.04 < fast.ratio * 2


def test_noise_coherence_matches_its_naive_reference_and_is_near_zero_for_noise():
    from puup import defaults
    from puup.refine import estimate_noise, estimate_noise_naive, is_noisy

    pts = noisy_sphere(300, 0.05)
    fast, slow = estimate_noise(pts), estimate_noise_naive(pts)
    assert fast.ratio > defaults.NOISE_THRESHOLD  # so the coherence is computed
    assert fast.coherence == pytest.approx(slow.coherence, abs=1e-6)
    assert abs(fast.coherence) < 0.15 and is_noisy(fast)  # noise moves neighbours independently
    assert estimate_noise(noisy_sphere(300, 0)).coherence == 0.0  # below the threshold: not computed


def test_a_clean_cad_sample_with_coherent_moves_is_not_noisy(shared_data):
    # cheese (train): a clean 2048-point sample reaches the ratio threshold, but its moves go together
    from puup import defaults
    from puup.io import read_mesh
    from puup.refine import NoiseEstimate, denoise_neighbours, estimate_noise, is_noisy, noisy_denoise_neighbours
    from puup.sampling import normalise_mesh_vertices, sample_poisson_disk

    mesh = read_mesh(shared_data / "meshes" / "train" / "cheese.off")
    pts = sample_poisson_disk(normalise_mesh_vertices(mesh.vertices), mesh.faces, 2048, rng=np.random.default_rng(0))
    noise = estimate_noise(pts)
    assert noise.ratio > 2 * defaults.NOISE_THRESHOLD and noise.coherence > defaults.NOISE_MAX_COHERENCE
    assert not is_noisy(noise) and denoise_neighbours(noise) == 0 and noisy_denoise_neighbours(noise) == 0
    assert denoise_neighbours(noise._replace(coherence=0.0)) > 0  # the coherence alone decided
    assert is_noisy(NoiseEstimate(0.1, 1.0, 1.0, defaults.NOISE_MAX_COHERENCE))  # at the limit: still noisy


def test_estimate_noise_samples_large_clouds_with_its_seed():
    from puup.refine import estimate_noise

    pts = noisy_sphere(3000, 0.01)
    a, b = estimate_noise(pts, sample=500, seed=1), estimate_noise(pts, sample=500, seed=1)
    assert a == b and estimate_noise(pts, sample=500, seed=2) != a
    with pytest.raises(ValueError, match=r"^k must be an int in \[6, 2999\]"):
        estimate_noise(pts, k=5)
    with pytest.raises(ValueError, match=r"^sample must be an int >= 1, got 0$"):
        estimate_noise(pts, sample=0)


def test_denoise_points_brings_a_noisy_sphere_closer_and_bounds_each_move(refine_form):
    from puup.refine import denoise_points, estimate_noise

    pts = noisy_sphere(2000, 0.02)
    noise = estimate_noise(pts)
    out = denoise_points(pts, k=30, sigma=noise.sigma)
    before = np.abs(np.linalg.norm(pts, axis=1) - 1).mean()
    after = np.abs(np.linalg.norm(out, axis=1) - 1).mean()
    assert out.shape == pts.shape and after < 0.6 * before
    assert np.linalg.norm(out - pts, axis=1).max() <= 3.0 * noise.sigma + 1e-12
    assert np.array_equal(denoise_points(pts, k=30, sigma=noise.sigma, chunk=333, workers=2), out)
    assert np.array_equal(denoise_points(pts, k=30, sigma=0.0), pts)  # no noise, no move
    with pytest.raises(ValueError, match=r"^sigma, move_sigmas and residual_sigmas must be >= 0"):
        denoise_points(pts, k=30, sigma=-1.0)


def test_denoise_neighbours_grows_with_the_noise():
    from puup import defaults
    from puup.refine import NoiseEstimate, denoise_neighbours

    assert denoise_neighbours(NoiseEstimate(defaults.NOISE_THRESHOLD, 1.0, 1.0)) == 0
    assert denoise_neighbours(NoiseEstimate(0.06, 1.0, 1.0)) == 18
    assert denoise_neighbours(NoiseEstimate(0.11, 1.0, 1.0)) == 33
    assert denoise_neighbours(NoiseEstimate(1.0, 1.0, 1.0)) == defaults.DENOISE_MAX_NEIGHBOURS


def test_noisy_denoise_neighbours_hand_computed(monkeypatch):
    # pinned schedule: 0 up to the noise threshold (not noisy), then scale x ratio clipped to the noisy range
    from puup import defaults
    from puup.refine import NoiseEstimate, noisy_denoise_neighbours

    monkeypatch.setattr(defaults, "NOISE_THRESHOLD", 0.04)
    monkeypatch.setattr(defaults, "NOISY_DENOISE_SCALE", 750.0)
    monkeypatch.setattr(defaults, "NOISY_DENOISE_MIN_NEIGHBOURS", 30)
    monkeypatch.setattr(defaults, "NOISY_DENOISE_MAX_NEIGHBOURS", 160)
    k = lambda ratio: noisy_denoise_neighbours(NoiseEstimate(ratio, 1.0, 1.0))  # noqa: E731
    assert [k(0.0), k(0.02), k(0.04)] == [0, 0, 0]  # not noisy: the default model, no denoising
    assert k(0.0401) == 30 and k(0.05) == 38 and k(0.1) == 75 and k(0.2) == 150  # 750 x 0.05 = 37.5 rounds to the even 38
    assert k(0.3) == 160 and k(5.0) == 160


def test_noisy_denoise_neighbours_with_the_defaults_is_a_schedule():
    # whatever the measured values: 0 at and below the noise threshold, then non-decreasing within the clip range
    from puup import defaults
    from puup.refine import NoiseEstimate, noisy_denoise_neighbours

    t = defaults.NOISE_THRESHOLD
    assert noisy_denoise_neighbours(NoiseEstimate(t, 1.0, 1.0)) == 0
    ks = [noisy_denoise_neighbours(NoiseEstimate(t + d, 1.0, 1.0)) for d in (1e-6, 0.01, 0.05, 0.2, 1.0)]
    assert ks == sorted(ks) and all(defaults.NOISY_DENOISE_MIN_NEIGHBOURS <= k <= defaults.NOISY_DENOISE_MAX_NEIGHBOURS for k in ks)


@pytest.mark.parametrize("spread", [0, 4])
def test_refine_candidates_is_the_four_steps_over_a_tree_of_the_input_in_morton_order(refine_form, spread):
    rng = np.random.default_rng(11)
    points = _sphere(3000, 2) * [1.0, 0.7, 0.4]
    points = points[rng.permutation(3000)]
    candidates = points[rng.integers(0, 3000, 12000)] + rng.normal(0, 0.01, (12000, 3))
    stepwise = candidates
    if spread:
        stepwise = R.spread_points(R.project_to_surface(stepwise, points), points, rate=4, iters=spread)
    stepwise = R.clamp_to_inputs(R.project_to_surface(stepwise, points), points)
    refined = R.refine_candidates(candidates, points, rate=4, spread=spread)
    assert refined.shape == (12000, 3) and refined.dtype == np.float64
    assert_close(refined, stepwise, atol=1e-12)  # the input's order changes nothing
    assert np.abs(refined - candidates).max() > 1e-3


def test_refinement_steps_reject_a_tree_of_other_points():
    from scipy.spatial import cKDTree

    points = _sphere(500, 0)
    queries = points[:50] + 0.01
    wrong = cKDTree(points[:400])
    for call in (lambda: R.project_to_surface(queries, points, tree=wrong),
                 lambda: R.spread_points(queries, points, rate=4, tree=wrong),
                 lambda: R.clamp_to_inputs(queries, points, tree=wrong)):
        with pytest.raises(ValueError, match="tree holds 400 points but points has 500; build it from points"):
            call()


@pytest.mark.parametrize("iters", [1, 2, 3])
def test_steps_may_write_into_their_input_to_the_same_result(refine_form, iters):
    rng = np.random.default_rng(12)
    points = _sphere(2000, 3)
    queries = points[rng.integers(0, 2000, 6000)] + rng.normal(0, 0.01, (6000, 3))
    kept = queries.copy()
    projected = R.project_to_surface(queries, points)
    spread = R.spread_points(projected, points, rate=3, iters=iters)
    clamped = R.clamp_to_inputs(spread, points)
    refined = R.clamp_to_inputs(R.project_to_surface(spread, points), points)
    assert np.array_equal(queries, kept)  # without out/overwrite, nothing the caller passed is written
    a = queries.copy()
    assert R.project_to_surface(a, points, out=a) is a
    assert_close(a, projected, atol=0)
    b = R.spread_points(a, points, rate=3, iters=iters, overwrite=True)
    assert_close(b, spread, atol=0)
    assert R.clamp_to_inputs(b, points, out=b) is b
    assert_close(b, clamped, atol=0)
    for overwrite in (False, True):
        c = queries.copy()
        assert_close(R.refine_candidates(c, points, rate=3, spread=iters, overwrite=overwrite), refined, atol=1e-12)
        assert np.array_equal(c, queries) != overwrite  # written only when allowed


def test_steps_reject_an_out_array_that_cannot_hold_the_result():
    points = _sphere(500, 0)
    queries = points[:50] + 0.01
    for out in (np.empty((50, 3), np.float32), np.empty((49, 3)), [[0.0] * 3] * 50):
        with pytest.raises(ValueError, match=r"out must be a float64 array of the queries' shape \(50, 3\)"):
            R.project_to_surface(queries, points, out=out)
        with pytest.raises(ValueError, match=r"out must be a float64 array of the queries' shape \(50, 3\)"):
            R.clamp_to_inputs(queries, points, out=out)


# --- one query for two steps: nearest inputs after a move, the inputs' own neighbours ------


@pytest.mark.parametrize("form", ["numpy", "compiled"])
def test_nearest_among_is_the_nearest_point_or_says_it_is_unsure(form):
    from scipy.spatial import cKDTree

    from puup import kernels

    rng = np.random.default_rng(21)
    points = rng.uniform(-1, 1, (5000, 3))
    tree = cKDTree(points)
    queries = rng.uniform(-1, 1, (4000, 3))
    dist, idx = tree.query(queries, k=10)
    moves = rng.normal(size=(4000, 3)) * (dist[:, :1] * rng.uniform(0, 1, (4000, 1)))  # moves about as long as the nearest's distance
    moved = queries + moves
    fn = kernels.nearest_among if form == "compiled" else R.nearest_among
    found = fn(moved, queries, points, idx, dist)
    assert found.shape == (4000,) and found.dtype == np.int64
    truth = tree.query(moved, k=1)[1]
    sure = found >= 0
    assert np.array_equal(found[sure], truth[sure])  # never wrong where it answers
    step = np.linalg.norm(moves, axis=1)
    bound = dist[:, -1] - step
    assert not sure[np.linalg.norm(points[truth] - moved, axis=1) >= bound].any()  # unsure wherever no bound holds
    assert 0.5 < sure.mean() < 1.0  # moves this large leave some unsure
    assert np.array_equal(found, R.nearest_among(moved, queries, points, idx, dist))  # both forms, to the index
    assert np.array_equal(fn(queries, queries, points, idx, dist), idx[:, 0])  # no move: the query's nearest
    with pytest.raises(ValueError, match=r"moved and queries \(M, 3\), idx and dist \(M, k\) expected, got \(4000, 3\), "
                                         r"\(3999, 3\), \(4000, 10\), \(4000, 10\)"):
        fn(moved, queries[:-1], points, idx, dist)


def test_projection_reports_the_exact_nearest_input_of_each_result(refine_form):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(22)
    points = _sphere(3000, 4) * [1.0, 0.7, 0.4]
    queries = points[rng.integers(0, 3000, 9000)] + rng.normal(0, 0.02, (9000, 3))
    nearest = np.full(9000, -7, np.int32)
    out = R.project_to_surface(queries, points, nearest=nearest)
    assert_close(out, R.project_to_surface(queries, points), atol=0)  # the result is the projection's own
    assert np.array_equal(nearest, cKDTree(points).query(out, k=1)[1])
    inplace, again = queries.copy(), np.empty(9000, np.int64)
    R.project_to_surface(inplace, points, out=inplace, nearest=again)  # each chunk reads its rows before writing
    assert np.array_equal(again, nearest)


def test_input_neighbours_are_the_queries_each_step_made():
    from scipy.spatial import cKDTree

    points = _sphere(2000, 5)
    tree = cKDTree(points)
    radii, around, table = R.input_neighbours(points, tree, radius_k=10, around_k=8, chunk=300, workers=2)
    d, i = tree.query(points, k=11)
    assert radii.shape == (2000,) and around.shape == (2000, 8) and around.dtype == np.int32 and table is None
    assert_close(radii, d[:, 10], atol=0)
    assert np.array_equal(around, i[:, 1:9])
    none, just, _ = R.input_neighbours(points, tree, radius_k=0, around_k=8)
    assert none is None and np.array_equal(just, around)
    # the table: each point's 25 nearest, itself first, from the same query
    again, also, table = R.input_neighbours(points, tree, radius_k=10, around_k=8, table_k=25, chunk=300, workers=2)
    d, i = tree.query(points, k=25)
    assert np.array_equal(again, radii) and np.array_equal(also, around)
    assert table.idx.shape == (2000, 25) and table.idx.dtype == np.int32 and np.array_equal(table.idx, i)
    assert np.array_equal(table.idx[:, 0], np.arange(2000))
    assert_close(table.reach, d[:, 24], atol=0)


def test_projections_from_the_neighbour_table_equal_the_trees(monkeypatch):
    from scipy.spatial import cKDTree

    from puup import defaults

    monkeypatch.setattr(defaults, "KERNEL_MIN_POINTS", 0)  # the table is the compiled path's
    rng = np.random.default_rng(24)
    points = _sphere(3000, 7) * [1.0, 0.7, 0.4]
    sources = rng.integers(0, 3000, 12000)
    queries = points[sources] + rng.normal(0, 0.01, (12000, 3))
    tree = cKDTree(points)
    table = R.input_neighbours(points, tree, radius_k=0, around_k=8, table_k=defaults.TABLE_NEIGHBOURS).table
    plain, nearest = np.empty(12000, np.int32), np.empty(12000, np.int32)
    expected = R.project_to_surface(queries, points, tree=tree, nearest=plain)
    looked_up = R.project_to_surface(queries, points, tree=tree, nearest=nearest, seeds=sources, table=table, chunk=1000)
    assert_close(looked_up, expected, atol=0)
    assert np.array_equal(nearest, plain)
    # seeds far from their queries only make the table unsure, never wrong
    far = R.project_to_surface(queries, points, tree=tree, seeds=rng.integers(0, 3000, 12000), table=table)
    assert_close(far, expected, atol=0)
    with pytest.raises(ValueError, match="give both seeds and table, or neither"):
        R.project_to_surface(queries, points, seeds=sources)
    with pytest.raises(ValueError, match=r"seeds must index the 3000 points, got values in \[-1, "):
        R.project_to_surface(queries, points, seeds=np.concatenate([[-1], sources[1:]]), table=table)
    with pytest.raises(ValueError, match=r"table.idx must be an integer array of shape \(3000, >= 10\), got int32 \(3000, 8\)"):
        R.project_to_surface(queries, points, seeds=sources, table=R.NeighbourTable(table.idx[:, :8].copy(), table.reach))


@pytest.mark.parametrize("spread", [0, 4])
def test_refine_candidates_given_their_sources_gives_the_same_result(monkeypatch, spread):
    from puup import defaults

    monkeypatch.setattr(defaults, "KERNEL_MIN_POINTS", 0)
    rng = np.random.default_rng(25)
    points = _sphere(3000, 8) * [1.0, 0.7, 0.4]
    sources = rng.integers(0, 3000, 12000).astype(np.int32)
    candidates = points[sources] + rng.normal(0, 0.01, (12000, 3))
    refined = R.refine_candidates(candidates, points, rate=4, spread=spread)
    assert_close(R.refine_candidates(candidates, points, rate=4, spread=spread, sources=sources), refined, atol=0)
    # overwrite: the candidates and the int32 sources are the refinement's buffers (the pipeline's own)
    given, buffer = candidates.copy(), sources.copy()
    assert_close(R.refine_candidates(given, points, rate=4, spread=spread, sources=buffer, overwrite=True), refined, atol=0)
    assert not np.array_equal(buffer, sources) and buffer.min() >= 0 and buffer.max() < 3000
    # the input's part prepared beforehand (the pipeline's background thread) gives the same; for other points, an error
    inputs = R.prepare_refinement(points, count=12000, spread=spread)
    assert_close(R.refine_candidates(candidates, points, rate=4, spread=spread, sources=sources, inputs=inputs), refined, atol=0)
    with pytest.raises(ValueError, match=r"inputs were prepared for other points, or for 12000 candidates and spread"):
        R.refine_candidates(candidates, points + 1e-3, rate=4, spread=spread, inputs=inputs)
    with pytest.raises(ValueError, match=r"or for 12000 candidates and spread \d instead of 11999 and"):
        R.refine_candidates(candidates[:-1], points, rate=4, spread=spread, inputs=inputs)
    with pytest.raises(ValueError, match=r"sources must be an integer array of shape \(12000,\), got float64 \(12000,\)"):
        R.refine_candidates(candidates, points, rate=4, sources=sources.astype(float))
    with pytest.raises(ValueError, match=r"sources must index the 3000 points, got values in \[0, 3000\]"):
        R.refine_candidates(candidates, points, rate=4, sources=np.where(sources == sources.max(), 3000, sources))


def test_steps_given_the_tables_they_would_query_give_the_same_result(refine_form):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(23)
    points = _sphere(2500, 6)
    queries = points[rng.integers(0, 2500, 7500)] + rng.normal(0, 0.01, (7500, 3))
    tree = cKDTree(points)
    radii, around, _ = R.input_neighbours(points, tree, radius_k=10, around_k=8)
    nearest = tree.query(queries, k=1)[1].astype(np.int32)
    assert_close(R.spread_points(queries, points, rate=3, radii=radii, nearest=nearest),
                 R.spread_points(queries, points, rate=3), atol=0)
    assert_close(R.clamp_to_inputs(queries, points, around=around, nearest=nearest), R.clamp_to_inputs(queries, points), atol=0)


def test_steps_reject_tables_of_the_wrong_shape_or_kind():
    points = _sphere(500, 0)
    queries = points[:50] + 0.01
    with pytest.raises(ValueError, match=r"nearest must be an integer array of shape \(50,\), got float64 \(50,\)"):
        R.project_to_surface(queries, points, nearest=np.zeros(50))
    with pytest.raises(ValueError, match=r"radii must be a float array of shape \(500,\), got float64 \(499,\)"):
        R.spread_points(queries, points, rate=4, radii=np.ones(499))
    with pytest.raises(ValueError, match=r"around must be an integer array of shape \(500, 8\), got int64 \(500, 9\)"):
        R.clamp_to_inputs(queries, points, around=np.zeros((500, 9), np.int64))
    with pytest.raises(ValueError, match=r"nearest must be an integer array of shape \(50,\), got int32 \(51,\)"):
        R.clamp_to_inputs(queries, points, nearest=np.zeros(51, np.int32))
