"""puup's Python API (puup.api, re-exported by puup): arrays, open3d clouds and files in,
the same bytes as the command line out; errors that name parameters."""

import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import puup
from puup.cli import app
from puup.model import Model
from puup.pipeline import upsample_points

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def sphere(n, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def upsampler():
    return puup.Upsampler(threads=1)


def test_upsample_array_matches_the_pipeline_bit_for_bit(upsampler):
    pts = sphere(600)
    ours = upsampler.upsample(pts, rate=2.5, seed=3)
    ref = upsample_points(pts, Model(threads=1), rate=2.5, seed=3)
    assert ours.points.shape == (1500, 3) and ours.points.dtype == np.float64
    assert np.array_equal(ours.points, ref.points)
    assert ours.rate == 2.5 and ours.input_points == 600 and len(ours.passes) == 1


def test_upsampler_keeps_one_session_and_is_deterministic(upsampler):
    session = upsampler.model.session
    a = upsampler.upsample(sphere(300, seed=1))
    b = upsampler.upsample(sphere(300, seed=1))
    assert upsampler.model.session is session
    assert np.array_equal(a.points, b.points) and a.points.shape == (1200, 3)


def test_module_level_upsample_takes_float32_and_lists():
    pts = sphere(200).astype(np.float32)
    out = puup.upsample(pts, threads=1)
    assert out.points.shape == (800, 3) and out.points.dtype == np.float64
    assert np.array_equal(puup.upsample(pts.tolist(), threads=1).points, out.points)


def test_nonfinite_rows_are_dropped_and_counted(upsampler):
    pts = sphere(300)
    pts[[3, 7]] = np.nan
    out = upsampler.upsample(pts)
    assert out.dropped_nonfinite == 2 and out.input_points == 298 and out.points.shape == (1192, 3)


def test_open3d_cloud_keeps_colours_and_normals(upsampler):
    from puup._open3d import import_open3d

    o3d = import_open3d()
    pts = sphere(400)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    colours = np.random.default_rng(0).integers(0, 256, size=(400, 3))
    cloud.colors = o3d.utility.Vector3dVector(colours / 255.0)
    cloud.normals = o3d.utility.Vector3dVector(pts)
    out = upsampler.upsample(cloud)
    assert out.attributes["colors"].dtype == np.uint8 and out.attributes["colors"].shape == (1600, 3)
    # every carried colour is one of the input's, exactly
    assert {tuple(c) for c in out.attributes["colors"]} <= {tuple(c) for c in colours}
    back = out.to_open3d()
    assert len(back.points) == 1600 and back.has_colors() and back.has_normals()
    assert np.allclose(np.asarray(back.colors) * 255, out.attributes["colors"], atol=1e-9)


@pytest.mark.parametrize(
    "data, message",
    [
        (np.zeros((5, 2)), r"^points must have shape \(N, 3\), got \(5, 2\)$"),
        (np.array([["a", "b", "c"]] * 20), r"^points must be real numbers, got dtype <U1$"),
        (42, r"^points must be a path, an \(N, 3\) array \(or nested list\) or an open3d PointCloud, got int$"),
    ],
)
def test_bad_points_name_the_parameter(upsampler, data, message):
    with pytest.raises(puup.InputError, match=message):
        upsampler.upsample(data)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"rate": 0.5}, r"^rate must be a number >= 1, got 0.5$"),
        ({"iters": 0}, r"^iters must be >= 1, got 0$"),
        ({"spread": -1}, r"^spread must be an integer >= 0, got -1$"),
        ({"tiling": "tiles"}, r"^tiling must be one of auto, balls, cells, got 'tiles'$"),
    ],
)
def test_bad_options_name_the_parameter(upsampler, kwargs, message):
    with pytest.raises(puup.InputError, match=message):
        upsampler.upsample(sphere(100), **kwargs)


def test_bad_model_options_name_the_parameter(tmp_path):
    with pytest.raises(puup.InputError, match=r"^threads must be an integer >= 1, got 0$"):
        puup.Upsampler(threads=0)
    with pytest.raises(puup.InputError, match=r"^precision must be one of fp32, int8, bf16, got 'fp16'$"):
        puup.Upsampler(precision="fp16")
    with pytest.raises(puup.InputError, match=r"^model .* is a folder; give an .onnx model file$"):
        puup.Upsampler(tmp_path)


def test_the_cli_shows_the_same_errors_with_its_flags(tmp_path):
    cloud = tmp_path / "s.xyz"
    np.savetxt(cloud, sphere(100))
    res = runner.invoke(app, ["upsample", str(cloud), "--rate", "0.5"])
    assert res.exit_code == 2 and res.stderr.strip() == "Error: --rate must be a number >= 1, got 0.5"
    res = runner.invoke(app, ["upsample", str(cloud), "--rate", "20", "--iters", "2"])
    assert res.exit_code == 2 and "but --iters is 2; raise --iters to 3" in res.stderr
    res = runner.invoke(app, ["upsample", str(cloud), "--model", str(tmp_path)])
    assert res.exit_code == 2 and res.stderr.strip() == f"Error: --model {tmp_path} is a folder; give an .onnx model file"


def test_upsample_file_writes_the_same_bytes_as_the_command(upsampler, tmp_path):
    cloud = tmp_path / "scan.xyz"
    np.savetxt(cloud, sphere(500), fmt="%.9f")
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(tmp_path / "cli.ply"), "--quiet"])
    assert res.exit_code == 0, res.stderr
    done = upsampler.upsample_file(cloud, tmp_path / "api.ply")
    assert done.path == tmp_path / "api.ply" and len(done.result.points) == 2000
    assert (tmp_path / "api.ply").read_bytes() == (tmp_path / "cli.ply").read_bytes()
    default = upsampler.upsample_file(cloud)
    assert default.path == tmp_path / "scan_x4.xyz"
    with pytest.raises(puup.InputError, match=r"scan_x4.xyz exists; pass force to overwrite or choose another output$"):
        upsampler.upsample_file(cloud)


def test_upsample_file_checks_the_output_before_reading(upsampler, tmp_path):
    cloud = tmp_path / "scan.xyz"
    np.savetxt(cloud, sphere(100))
    with pytest.raises(puup.InputError, match=r"folder .*nowhere does not exist; create it first$"):
        upsampler.upsample_file(cloud, tmp_path / "nowhere" / "o.ply")
    with pytest.raises(puup.InputError, match=r"^output .* is a folder; give a file name such as .*scan_x4.xyz$"):
        upsampler.upsample_file(cloud, tmp_path)
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(tmp_path)])
    assert res.exit_code == 2 and res.stderr.startswith(f"Error: -o {tmp_path} is a folder")


# ----------------------------------------------------------------------------- tiling


def test_tiling_reaches_the_pipeline_and_the_summary(upsampler):
    from puup import defaults

    pts = sphere(3000)
    cells = upsampler.upsample(pts, tiling="cells")
    assert np.array_equal(cells.points, upsample_points(pts, upsampler.model, tiling="cells").points)
    assert cells.points.shape == (12_000, 3) and cells.tiling == "cells"
    (stats,) = cells.passes
    cell_count = -(-3000 // defaults.CELL_POINTS)  # 4 cells of 750 points
    assert (stats.tiling, stats.patches, stats.patch_points) == ("cells", cell_count, defaults.CELL_PATCH_POINTS)
    summary = cells.as_dict()
    assert summary["tiling"] == "cells" and summary["passes"][0]["tiling"] == "cells"
    assert summary["kept_per_evaluation"] == 3000 / (cell_count * defaults.CELL_PATCH_POINTS)
    balls = upsampler.upsample(pts, tiling="balls")
    assert balls.points.shape == (12_000, 3) and not np.array_equal(balls.points, cells.points)
    assert (balls.passes[0].tiling, balls.passes[0].patch_points) == ("balls", upsampler.model.patch_size)
    auto = upsampler.upsample(pts)  # below defaults.CELL_MIN_POINTS: the balls
    assert auto.tiling == "auto" and auto.as_dict()["tiling"] == "auto" and np.array_equal(auto.points, balls.points)


def test_auto_tiling_switches_to_cells_in_a_pass_of_enough_points(upsampler):
    from puup import defaults

    n = 2100  # the second pass sees 8,400 points, at least defaults.CELL_MIN_POINTS
    out = upsampler.upsample(sphere(n), iters=2)
    assert out.points.shape == (16 * n, 3) and [p.tiling for p in out.passes] == ["balls", "cells"]
    assert 4 * n >= defaults.CELL_MIN_POINTS
    evaluated = sum(p.patches * p.patch_points for p in out.passes)
    assert out.as_dict()["kept_per_evaluation"] == pytest.approx((n + 4 * n) / evaluated)
    assert out.passes[0].kept_per_evaluation < out.kept_per_evaluation < out.passes[1].kept_per_evaluation


def test_cells_are_refused_before_reading_with_a_model_of_fixed_width(fixed_width_model, tmp_path, monkeypatch):
    import puup.io

    up = puup.Upsampler(fixed_width_model, threads=1, noisy_model=None)
    with pytest.raises(puup.InputError, match=r"^tiling cells needs a model that takes patches of 1024 points .*"
                                              r"use tiling balls$"):
        up.upsample(sphere(3000), tiling="cells")
    assert up.upsample(sphere(3000), tiling="auto").passes[0].tiling == "balls"
    cloud = tmp_path / "scan.xyz"
    np.savetxt(cloud, sphere(100))
    monkeypatch.setattr(puup.io, "read_points", lambda *a, **k: pytest.fail("read before the options were checked"))
    for tiling in ("cells", "tiles"):
        with pytest.raises(puup.InputError, match=r"^tiling "):
            up.upsample_file(cloud, tmp_path / "o.ply", tiling=tiling)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.xyz"]


def test_evaluate_arrays_and_files_agree(tmp_path, shared_data):
    from puup.io import Mesh, read_mesh

    knight = shared_data / "meshes" / "val" / "knight.off"
    mesh = read_mesh(knight)
    pred = mesh.vertices[::2] + 0.001
    ev = puup.evaluate(pred, mesh=mesh, gt=mesh.vertices, n_disks=50)
    np.savetxt(tmp_path / "p.xyz", pred, fmt="%.17g")
    np.savetxt(tmp_path / "g.xyz", mesh.vertices, fmt="%.17g")
    ev_files = puup.evaluate(tmp_path / "p.xyz", mesh=knight,
                             gt=tmp_path / "g.xyz", n_disks=50)
    assert isinstance(mesh, Mesh) and ev.n_points == len(pred) == ev_files.n_points
    assert ev.cd == pytest.approx(ev_files.cd, rel=1e-12) and 0 < ev.p2f_mean < 0.002


def test_reconstruct_points_returns_a_closed_mesh():
    rec = puup.reconstruct(sphere(3000), depth=6)
    r = np.linalg.norm(rec.vertices, axis=1)
    assert rec.faces.shape[1] == 3 and len(rec.vertices) > 100
    assert abs(np.median(r) - 1) < 0.02


def test_docs_api_example_runs(monkeypatch, capsys):
    text = (ROOT / "docs" / "api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "docs/api.md has no python example"
    monkeypatch.chdir(ROOT)
    for block in blocks:
        exec(compile(block, "docs/api.md", "exec"), {})
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("milk_x4.pcd ") and out[-1] == "rate must be a number >= 1, got 0.5"


# ----------------------------------------------------------------------------- the noisy model


def noisy_sphere(n=1000, sigma=0.03):
    return sphere(n) + np.random.default_rng(1).normal(0, sigma, (n, 3))


def test_upsampler_picks_its_noisy_model(tmp_path):
    from puup.model import default_noisy_model_path

    assert puup.Upsampler(threads=1).noisy_model_path == default_noisy_model_path()
    assert puup.Upsampler(threads=1, precision="int8").noisy_model_path == default_noisy_model_path("int8")
    assert puup.Upsampler(threads=1, noisy_model=None).noisy_model_path is None
    own = puup.Upsampler(Model().path, threads=1)  # your own model: no bundled noisy model beside it
    assert own.noisy_model_path is None and own.load_noisy_model() is None
    given = puup.Upsampler(Model().path, threads=1, noisy_model=str(default_noisy_model_path()))
    assert given.noisy_model_path == default_noisy_model_path()


def test_the_noisy_model_loads_at_the_first_noisy_input_once(monkeypatch):
    import puup.model
    from puup.model import default_noisy_model_path

    loaded = []

    class Counted(puup.model.Model):
        def __init__(self, path, **kw):
            loaded.append(Path(path))
            super().__init__(path, **kw)

    up = puup.Upsampler(threads=1)
    monkeypatch.setattr(puup.model, "Model", Counted)
    clean = up.upsample(sphere(300))
    assert clean.noisy_model is None and clean.as_dict()["noisy_model"] is None and loaded == []
    first, second = up.upsample(noisy_sphere()), up.upsample(noisy_sphere(), seed=1)
    assert loaded == [default_noisy_model_path()] and up.load_noisy_model() is up.load_noisy_model()
    assert first.noisy_model == second.noisy_model == default_noisy_model_path()
    assert first.as_dict()["noisy_model"] == str(default_noisy_model_path()) and first.denoise_k >= 0
    assert np.array_equal(first.points, upsample_points(noisy_sphere(), up.model, noisy_model=up.load_noisy_model()).points)
    none = puup.upsample(noisy_sphere(), threads=1, noisy_model=None)
    assert none.noisy_model is None and none.denoise_k > 0
    assert np.array_equal(none.points, upsample_points(noisy_sphere(), up.model).points)


def test_bad_noisy_models_name_the_parameter(tmp_path):
    with pytest.raises(puup.InputError, match=r"^noisy_model .*nope.onnx does not exist; check the path$"):
        puup.Upsampler(threads=1, noisy_model=tmp_path / "nope.onnx")
    with pytest.raises(puup.InputError, match=r"^noisy_model .* is a folder; give an .onnx model file$"):
        puup.Upsampler(threads=1, noisy_model=tmp_path)
    with pytest.raises(puup.InputError, match=r"^noisy_model must be a path, 'auto' or None, got int$"):
        puup.Upsampler(threads=1, noisy_model=3)
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not onnx")
    up = puup.Upsampler(threads=1, noisy_model=broken)  # only its path is checked until a noisy input needs it
    assert up.upsample(sphere(300)).noisy_model is None
    with pytest.raises(puup.InputError, match=r"^noisy_model .*broken.onnx is not a loadable ONNX model"):
        up.upsample(noisy_sphere())
