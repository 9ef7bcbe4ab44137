import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from puup import defaults
from puup.errors import InputError
from puup.model import Model
from puup.pipeline import plan_passes, upsample_points


def sphere(n, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.mark.parametrize(
    "rate,iters,want",
    [
        (None, None, [(100, 400)]),
        (4.0, None, [(100, 400)]),
        (2.0, None, [(100, 200)]),  # one x4 pass, FPS to 2N
        (2.5, None, [(100, 250)]),
        (16.0, None, [(100, 400), (400, 1600)]),
        (10.0, None, [(100, 400), (400, 1000)]),
        (None, 2, [(100, 400), (400, 1600)]),
        (4.0, 2, [(100, 400), (400, 400)]),
        (1.0, None, [(100, 100)]),
    ],
)
def test_plan_passes(rate, iters, want):
    plans = plan_passes(100, 4, rate=rate, iters=iters)
    assert [(p.n_in, p.n_out) for p in plans] == want


def test_plan_rejects_rate_below_one():
    with pytest.raises(InputError, match="^rate must be a number >= 1, got 0.5"):
        plan_passes(100, 4, rate=0.5)


def test_plan_rejects_too_few_iters():
    with pytest.raises(InputError, match="^rate 20 needs 3 passes of the model.s x4, but iters is 2; raise iters to 3"):
        plan_passes(100, 4, rate=20, iters=2)


def test_plan_rejects_zero_iters():
    with pytest.raises(InputError, match="^iters must be >= 1"):
        plan_passes(100, 4, iters=0)


@pytest.mark.parametrize("n,rate,iters,want", [(500, None, None, 2000), (333, 2.5, None, 832), (200, None, 2, 3200), (30, None, None, 120)])
def test_upsample_exact_counts(tiny_model, n, rate, iters, want):
    _, path = tiny_model
    res = upsample_points(sphere(n), Model(path), rate=rate, iters=iters)
    assert res.points.shape == (want, 3) and res.points.dtype == np.float64
    assert np.isfinite(res.points).all()
    assert len(res.passes) == (iters or 1)


def test_upsample_outputs_stay_near_the_input(tiny_model):
    # even untrained, outputs are mapped back into each patch's frame
    _, path = tiny_model
    pts = sphere(400) * 100 + 5000
    res = upsample_points(pts, Model(path))
    assert np.abs(res.points - 5000).max() < 100 * 3


def test_upsample_same_seed_same_output(tiny_model):
    _, path = tiny_model
    a = upsample_points(sphere(300), Model(path), seed=3).points
    b = upsample_points(sphere(300), Model(path), seed=3).points
    assert np.array_equal(a, b)


def test_upsample_rejects_too_few_points(tiny_model):
    _, path = tiny_model
    with pytest.raises(InputError, match="has 1 finite points; puup needs at least 16"):
        upsample_points(sphere(1), Model(path))


def test_upsample_rejects_coincident_points(tiny_model):
    _, path = tiny_model
    with pytest.raises(InputError, match="all points are at one location"):
        upsample_points(np.ones((50, 3)), Model(path))


def test_carry_attributes_from_nearest_input_point():
    from puup.pipeline import carry_attributes

    src = np.array([[0.0, 0, 0], [10, 0, 0]])
    attrs = {"colors": np.array([[255, 0, 0], [0, 0, 255]], np.uint8), "intensity": np.array([1.5, 7.0], np.float32)}
    new = np.array([[1.0, 0, 0], [9.0, 1, 0], [4.9, 0, 0]])
    out = carry_attributes(src, attrs, new)
    assert out["colors"].tolist() == [[255, 0, 0], [0, 0, 255], [255, 0, 0]]
    assert out["intensity"].dtype == np.float32 and out["intensity"].tolist() == [1.5, 7.0, 1.5]
    assert carry_attributes(src, {}, new) == {}


def test_refine_pulls_outputs_onto_the_surface():
    # the bundled (trained) model on a unit sphere: projection onto the input's quadrics
    # must bring the new points closer to the sphere than the network alone puts them
    model, pts = Model(), sphere(2000)
    raw = upsample_points(pts, model, refine=False).points
    refined = upsample_points(pts, model).points
    off_raw = np.abs(np.linalg.norm(raw, axis=1) - 1).mean()
    off_refined = np.abs(np.linalg.norm(refined, axis=1) - 1).mean()
    assert refined.shape == raw.shape == (8000, 3)
    assert off_refined < 0.5 * off_raw


def test_spreading_opens_up_the_clumps_the_network_leaves():
    # the bundled model on a unit sphere: with the default spreading the closest pairs of new
    # points are further apart than with projection alone, and the points stay on the sphere
    model, pts = Model(), sphere(2000)
    projected = upsample_points(pts, model, spread=0).points
    spread = upsample_points(pts, model).points
    nearest = lambda p: cKDTree(p).query(p, k=2)[0][:, 1]
    assert np.percentile(nearest(spread), 10) > 1.3 * np.percentile(nearest(projected), 10)
    assert np.abs(np.linalg.norm(spread, axis=1) - 1).mean() < 2e-4  # measured 4e-5


def test_pass_stats_split_the_time_into_stages(tiny_model):
    _, path = tiny_model
    res = upsample_points(sphere(500), Model(path), rate=2.5)
    (stats,) = res.passes
    stages = [stats.tiling_s, stats.network_s, stats.refine_s, stats.merge_s]
    assert all(s >= 0 for s in stages) and stats.refine_s > 0 and stats.merge_s > 0  # 2000 -> 1250 by FPS
    assert sum(stages) == pytest.approx(stats.seconds, rel=1e-6, abs=1e-6)
    assert stats.candidates == 2000 and stats.n_out == 1250


def test_clouds_with_duplicate_points_keep_every_candidate(tiny_model):
    # a small cloud (one padded patch) and a cloud with exact duplicates: each point's r
    # outputs are kept, none of the candidate rows is left unwritten
    _, path = tiny_model
    pts = sphere(300)
    for cloud in (sphere(30), np.concatenate([pts, pts[:100]])):
        for _ in range(3):
            res = upsample_points(cloud, Model(path), refine=False)
            assert res.points.shape == (4 * len(cloud), 3) and np.isfinite(res.points).all()
            assert np.abs(res.points).max() < 3  # outputs stay near the unit sphere, no garbage rows


def test_auto_denoise_leaves_clean_input_alone_and_denoises_noisy_input():
    from puup.model import Model

    rng = np.random.default_rng(0)
    p = rng.normal(size=(1500, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    net = Model(threads=1)
    clean_auto, clean_off = upsample_points(p, net), upsample_points(p, net, denoise="off")
    assert clean_auto.denoise_k == 0 and clean_off.noise is None
    assert np.array_equal(clean_auto.points, clean_off.points)
    noisy = p + np.random.default_rng(1).normal(0, 0.03, p.shape)
    auto, off = upsample_points(noisy, net), upsample_points(noisy, net, denoise="off")
    assert auto.denoise_k > 0 and auto.noise.ratio > 0.04
    err = lambda r: np.abs(np.linalg.norm(r.points, axis=1) - 1).mean()  # noqa: E731
    assert err(auto) < 0.8 * err(off)
    assert np.array_equal(upsample_points(noisy, net, denoise=auto.denoise_k).points, auto.points)


@pytest.mark.parametrize("bad", ["on", 3, True, 10**6])
def test_denoise_option_is_checked(tiny_model, bad):
    from puup.model import Model

    with pytest.raises(InputError, match=r"^denoise must be auto, off or a neighbour count in \[6, 99\]"):
        upsample_points(np.random.default_rng(0).normal(size=(100, 3)), Model(tiny_model[1]), denoise=bad)
def test_estimate_memory_hand_computed():
    from puup import defaults
    from puup.pipeline import estimate_memory

    plans = plan_passes(1000, 4, rate=16)  # 1000 -> 4000 -> 16000: the largest pass has 4 x 4000 candidates
    assert estimate_memory(plans, 4) == defaults.UPSAMPLE_BYTES_PER_CANDIDATE * 16000


def test_work_above_the_available_memory_is_refused_with_the_estimate(monkeypatch):
    import puup.pipeline as pipeline

    monkeypatch.setattr(pipeline, "available_memory", lambda: 3 * 2**30)
    plans = plan_passes(10**6, 4, rate=64)
    with pytest.raises(InputError, match=r"^rate 64 makes 64,000,000 points in 3 passes of x4 and needs about 14.9 GiB "
                                         r"of memory, but 3.0 GiB is available; .* pass check_memory=False"):
        pipeline.check_memory_for(plans, 4, rate=64, iters=None)
    monkeypatch.setattr(pipeline, "available_memory", lambda: None)  # unknown: nothing is refused
    pipeline.check_memory_for(plans, 4, rate=64, iters=None)


def test_available_memory_is_positive_here():
    from puup.pipeline import available_memory

    have = available_memory()
    assert have is None or have > 0


# ----------------------------------------------------------------------------- the noisy model


class CountingModel:
    """A Model as upsample_pass uses it (rate, patch_size, run), counting its batches."""

    def __init__(self, net):
        self.net, self.path, self.batches = net, net.path, 0

    @property
    def rate(self):
        return self.net.rate

    @property
    def patch_size(self):
        return self.net.patch_size

    def run(self, patches):
        self.batches += 1
        return self.net.run(patches)


def noisy_sphere(n=2000, sigma=0.02):
    """The unit sphere of tests/test_baselines.py and its noisy copy (Gaussian, sigma in radii)."""
    clean = sphere(n)
    return clean, clean + np.random.default_rng(1).normal(0, sigma, clean.shape)


@pytest.fixture(scope="module")
def bundled_pair():
    from puup.model import default_noisy_model_path

    return Model(threads=1), Model(default_noisy_model_path(), threads=1)


def test_noisy_input_runs_the_noisy_model_and_clean_input_does_not(bundled_pair):
    from puup.refine import denoise_neighbours, noisy_denoise_neighbours

    net, noisy_net = bundled_pair
    clean, noisy = noisy_sphere()
    spy = CountingModel(noisy_net)
    on_clean = upsample_points(clean, net, noisy_model=spy)
    assert not on_clean.noisy and spy.batches == 0 and on_clean.denoise_k == 0
    assert np.array_equal(on_clean.points, upsample_points(clean, net).points)
    with_noisy, without = upsample_points(noisy, net, noisy_model=spy), upsample_points(noisy, net)
    assert with_noisy.noisy and not without.noisy and spy.batches > 0
    assert denoise_neighbours(with_noisy.noise) > 0  # noisy by the default model's own test
    assert with_noisy.denoise_k == noisy_denoise_neighbours(with_noisy.noise)
    assert without.denoise_k == denoise_neighbours(without.noise) > 0
    assert with_noisy.points.shape == without.points.shape == (8000, 3)
    assert not np.array_equal(with_noisy.points, without.points)


def test_without_a_noisy_model_the_output_is_the_old_pipeline_bit_for_bit(bundled_pair):
    # noisy_model=None, denoise "off" or an int: the default model's output as before the noisy model existed
    from puup.pipeline import upsample_pass
    from puup.refine import denoise_neighbours, denoise_points, estimate_noise

    net, noisy_net = bundled_pair
    _, noisy = noisy_sphere(1000, sigma=0.03)
    noise = estimate_noise(noisy)
    assert denoise_neighbours(noise) > 0  # noisy: "auto" would run the noisy model if it were given
    denoised = denoise_points(noisy, k=denoise_neighbours(noise), sigma=noise.sigma)
    start = int(np.random.default_rng(0).integers(len(denoised)))
    old = upsample_pass(denoised, net, 4 * len(noisy), start=start)[0]
    assert np.array_equal(upsample_points(noisy, net, noisy_model=None).points, old)
    for denoise in ("off", 20):
        spy = CountingModel(noisy_net)
        given = upsample_points(noisy, net, denoise=denoise, noisy_model=spy)
        assert not given.noisy and spy.batches == 0
        assert np.array_equal(given.points, upsample_points(noisy, net, denoise=denoise).points)


def test_the_noisy_path_is_its_denoising_then_the_noisy_model_by_hand(bundled_pair):
    # what bench/noise_stages.py and the benchmark's notes compose by hand: the noisy schedule's k, its move cap,
    # then one pass of the noise-trained model
    from puup.pipeline import upsample_pass
    from puup.refine import denoise_points, estimate_noise, noisy_denoise_neighbours

    net, noisy_net = bundled_pair
    _, noisy = noisy_sphere(1000, sigma=0.03)
    noise = estimate_noise(noisy)
    k = noisy_denoise_neighbours(noise)
    assert defaults.NOISY_DENOISE_MIN_NEIGHBOURS <= k <= defaults.NOISY_DENOISE_MAX_NEIGHBOURS
    denoised = denoise_points(noisy, k=k, sigma=noise.sigma, move_sigmas=defaults.NOISY_DENOISE_MOVE_SIGMAS)
    moved = np.linalg.norm(denoised - noisy, axis=1)
    assert moved.max() <= defaults.NOISY_DENOISE_MOVE_SIGMAS * noise.sigma * (1 + 1e-9) and moved.mean() > 0
    start = int(np.random.default_rng(0).integers(len(denoised)))
    want = upsample_pass(denoised, noisy_net, 4 * len(noisy), start=start)[0]
    got = upsample_points(noisy, net, noisy_model=noisy_net)
    assert got.noisy and got.denoise_k == k
    np.testing.assert_array_equal(got.points, want)


def test_the_noisy_model_loads_lazily_and_runs_the_first_pass_only(tmp_path):
    from model_files import repeat_model

    net = Model(repeat_model(tmp_path / "default.onnx"))
    counted = CountingModel(net)
    loads = []

    def load():
        loads.append(1)
        return CountingModel(Model(repeat_model(tmp_path / "noisy.onnx")))

    clean, noisy = noisy_sphere(600, sigma=0.04)
    assert not upsample_points(clean, counted, noisy_model=load).noisy and loads == []
    counted.batches = 0
    res = upsample_points(noisy, counted, noisy_model=load, iters=2)
    assert res.noisy and loads == [1]
    assert counted.batches == -(-res.passes[1].patches // 8)  # the second pass alone, in batches of defaults.BATCH_SIZE


def test_a_noisy_model_of_another_rate_is_refused_when_it_is_loaded(tmp_path):
    from model_files import repeat_model

    net = Model(repeat_model(tmp_path / "x4.onnx"))
    other = Model(repeat_model(tmp_path / "x2.onnx", rate=2))
    clean, noisy = noisy_sphere(600, sigma=0.04)
    assert not upsample_points(clean, net, noisy_model=other).noisy  # not needed, not checked
    with pytest.raises(InputError, match=r"^noisy_model .*x2.onnx upsamples x2 per pass, but model .*x4.onnx x4; give a "
                                         r"noise-trained model of the same rate, or noisy_model=None"):
        upsample_points(noisy, net, noisy_model=other)
    with pytest.raises(InputError, match=r"^noisy_model must be a Model, a function returning one, or None, got str"):
        upsample_points(noisy, net, noisy_model="noisy.onnx")


# ----------------------------------------------------------------------------- tiling choice

def test_auto_tiling_uses_cells_for_large_clouds_of_a_wide_model_only(tiny_model):
    from puup.pipeline import choose_tiling

    _, path = tiny_model
    net = Model(path)
    assert net.wide
    assert choose_tiling("auto", defaults.CELL_MIN_POINTS, net) == "cells"
    assert choose_tiling("auto", defaults.CELL_MIN_POINTS - 1, net) == "balls"
    assert choose_tiling("cells", 2000, net) == "cells"
    assert choose_tiling("cells", defaults.CELL_PATCH_POINTS, net) == "balls"  # one patch holds it all
    assert choose_tiling("balls", 10**6, net) == "balls"
    with pytest.raises(InputError, match="must be one of auto, balls, cells, got 'tiles'"):
        choose_tiling("tiles", 5000, net)


def test_cells_are_refused_for_a_model_of_fixed_width(tmp_path, tiny_model):
    import onnx

    from puup.pipeline import choose_tiling

    _, path = tiny_model
    proto = onnx.load(str(path))
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    dims[1].Clear()
    dims[1].dim_value = 64  # the file of an older export: fixed patch width
    fixed = tmp_path / "fixed.onnx"
    onnx.save(proto, fixed)
    net = Model(fixed, probe=False)
    assert not net.wide
    assert choose_tiling("auto", 10**6, net) == "balls"
    with pytest.raises(InputError, match="cells needs a model that takes patches of 1024 points"):
        upsample_points(sphere(3000), net, rate=4, tiling="cells")


def test_cell_tiling_upsamples_to_exact_counts_deterministically(tiny_model):
    _, path = tiny_model
    net = Model(path)
    p = sphere(3000)
    a = upsample_points(p, net, rate=4, tiling="cells")
    b = upsample_points(p, net, rate=4, tiling="cells", seed=1)
    assert a.points.shape == (12_000, 3) and np.isfinite(a.points).all()
    assert a.passes[0].patches == math.ceil(3000 / defaults.CELL_POINTS)
    np.testing.assert_array_equal(a.points, upsample_points(p, net, rate=4, tiling="cells").points)
    assert b.points.shape == a.points.shape
    # outputs stay on the sphere's neighbourhood like the ball tiling's
    balls = upsample_points(p, net, rate=4, tiling="balls")
    ra, rb = np.linalg.norm(a.points, axis=1), np.linalg.norm(balls.points, axis=1)
    assert abs(np.median(ra) - np.median(rb)) < 0.02


@pytest.mark.parametrize(("n", "tiling", "width"), [(3000, "balls", 256), (12000, "cells", 1024)])
def test_tile_pass_owns_every_point_once_and_prepare_patches_is_undone_by_denormalising(n, tiling, width):
    from puup.geometry import denormalise_patches
    from puup.model import default_model_path
    from puup.pipeline import prepare_patches, tile_pass

    model = Model(default_model_path())
    p = np.random.default_rng(0).normal(size=(n, 3))
    points = p / np.linalg.norm(p, axis=1, keepdims=True) * [3.0, 2.0, 1.0] + [100.0, -50.0, 7.0]
    tiles = tile_pass(points, model)
    assert tiles.tiling == tiling and tiles.tiles.patches.shape[1] == width
    owners = np.zeros(n, int)
    for rows, own in zip(tiles.tiles.patches, tiles.owned):
        np.add.at(owners, rows[own], 1)
    assert (owners == 1).all()
    batch = prepare_patches(points, tiles.tiles.patches[:3], tiles)
    assert batch.points.shape == (3, width, 3) and batch.points.dtype == np.float32
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:  # the compiled FPS on threads: the same batch
        threaded = prepare_patches(points, tiles.tiles.patches[:3], tiles, pool=pool)
    assert np.array_equal(threaded.points, batch.points) and all(map(np.array_equal, threaded.orders, batch.orders))
    back = denormalise_patches(batch.points, batch.centres, batch.scales)
    want = np.stack([points[rows][order] for rows, order in zip(tiles.tiles.patches[:3], batch.orders)])
    np.testing.assert_allclose(back, want, atol=1e-5)
    scale_rows = model.patch_size if tiling == "cells" else width  # the rows that set each patch's scale
    first = [np.linalg.norm(batch.points[b][np.argsort(o)][:scale_rows], axis=1).max() for b, o in enumerate(batch.orders)]
    np.testing.assert_allclose(first, 1.0, atol=1e-6)


def test_large_passes_order_their_patches_on_threads_with_the_compiled_fps_to_the_same_candidates(monkeypatch):
    from puup import kernels, pipeline
    from puup.model import default_model_path

    model = Model(default_model_path())
    p = np.random.default_rng(3).normal(size=(9000, 3))
    points = p / np.linalg.norm(p, axis=1, keepdims=True) * [2.0, 1.0, 0.5]
    calls = []
    real = kernels.farthest_point_order
    monkeypatch.setattr(kernels, "farthest_point_order", lambda *a: calls.append(len(a[0])) or real(*a))
    plain, _ = pipeline.upsample_pass(points, model, 36000, refine=False)  # 36,000 candidates: under the threshold
    assert calls == []
    monkeypatch.setattr(defaults, "KERNEL_MIN_POINTS", 30000)
    threaded, stats = pipeline.upsample_pass(points, model, 36000, refine=False)
    assert stats.tiling == "cells" and len(calls) == stats.patches and set(calls) == {defaults.CELL_PATCH_POINTS}
    assert np.array_equal(threaded, plain)
    # refined: the input's tables prepared on a thread during the network, the candidates' sources handed
    # over, their neighbours looked up in the table; the same points as refining the candidates afterwards
    looked_up = []
    lookup = kernels.nearest_in_table
    monkeypatch.setattr(kernels, "nearest_in_table", lambda *a, **k: looked_up.append(len(a[0])) or lookup(*a, **k))
    refined, _ = pipeline.upsample_pass(points, model, 36000)
    assert sum(looked_up) >= 2 * 36000  # both projections, and the spreading's second refresh
    assert np.array_equal(refined, pipeline.refine_candidates(plain.copy(), points, rate=4))


def test_owned_rows_lists_each_patchs_owned_rows_then_repeats_its_first():
    from puup.pipeline import owned_rows

    owned = np.array([[False, True, False, True, True], [True, False, False, False, False], [False] * 5])
    rows, valid = owned_rows(owned)
    np.testing.assert_array_equal(rows, [[1, 3, 4], [0, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(valid, [[True, True, True], [True, False, False], [False, False, False]])
    rows, valid = owned_rows(np.zeros((2, 4), bool))  # no patch owns a row: one row asked, none kept
    assert rows.shape == (2, 1) and not valid.any()


@pytest.mark.parametrize("tiling, n", [("balls", 1500), ("cells", 9000)])
def test_the_row_input_asks_for_the_owned_rows_and_changes_no_output(tiny_model, monkeypatch, tiling, n):
    """Balls own about half of their rows and cells 800 of 1,024: with a row input the network
    computes only those, and the points are the same to the bit as from every row."""
    net = Model(tiny_model[1])
    asked = []
    run = net.run

    def spy(patches, rows=None):
        asked.append(None if rows is None else rows.shape[1] / patches.shape[1])
        return run(patches, rows)

    monkeypatch.setattr(net, "run", spy)
    rng = np.random.default_rng(3)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    selected = upsample_points(p, net, tiling=tiling).points
    assert asked and None not in asked and max(asked) < (0.85 if tiling == "cells" else 0.8)
    asked.clear()
    monkeypatch.setattr(Model, "selects_rows", property(lambda self: False))
    whole = upsample_points(p, net, tiling=tiling).points
    assert asked and set(asked) == {None}
    assert np.array_equal(selected, whole)
