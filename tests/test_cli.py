"""The upsample and info commands through typer's CliRunner: exit codes, messages, files."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from puup.cli import app

runner = CliRunner()


def write_xyz(path, pts):
    np.savetxt(path, pts, fmt="%.9f")
    return path


def write_text(path, text):
    path.write_text(text)
    return path


def sphere(n, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def count_points(path):
    from puup.io import read_points

    return len(read_points(path).points)


@pytest.fixture
def cloud(tmp_path):
    return write_xyz(tmp_path / "scan.xyz", sphere(600))


def test_help_lists_commands():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for cmd in ("upsample", "info", "train"):
        assert cmd in res.stdout


def test_upsample_defaults_write_4x_beside_input(cloud):
    res = runner.invoke(app, ["upsample", str(cloud), "--quiet"])
    assert res.exit_code == 0, res.stderr
    out = cloud.with_name("scan_x4.xyz")
    assert res.stdout.strip() == str(out)
    assert count_points(out) == 2400


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz"])
def test_upsample_output_format_by_extension(cloud, tmp_path, suffix):
    out = tmp_path / f"out{suffix}"
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(out), "--rate", "2.5", "--quiet"])
    assert res.exit_code == 0, res.stderr
    assert count_points(out) == 1500


def test_upsample_json_summary(cloud, tmp_path):
    out = tmp_path / "o.ply"
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(out), "--iters", "2", "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["output_points"] == 600 * 16 and len(summary["passes"]) == 2


def test_nan_rows_dropped_with_warning(tmp_path):
    pts = sphere(300)
    pts[::10] = np.nan
    src = write_xyz(tmp_path / "nan.xyz", pts)
    res = runner.invoke(app, ["upsample", str(src)])
    assert res.exit_code == 0, res.stderr
    assert "dropped 30 points with non-finite coordinates" in res.stderr
    assert count_points(tmp_path / "nan_x4.xyz") == 270 * 4


@pytest.mark.parametrize(
    "make,message",
    [
        (lambda d: d / "missing.ply", "does not exist"),
        (lambda d: write_text(d / "empty.xyz", ""), "is empty"),
        (lambda d: write_text(d / "scan.obj", "v 0 0 0\n"), "unsupported extension"),
        (lambda d: write_xyz(d / "one.xyz", sphere(1)), "needs at least 16"),
        (lambda d: write_xyz(d / "allnan.xyz", np.full((40, 3), np.nan)), "no finite points"),
    ],
)
def test_bad_inputs_exit_2_one_line_no_file(tmp_path, make, message):
    src = make(tmp_path)
    before = set(tmp_path.iterdir())
    res = runner.invoke(app, ["upsample", str(src)])
    assert res.exit_code == 2, res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error:"), res.stderr
    assert message in res.stderr.replace("\n", " ")
    assert set(tmp_path.iterdir()) == before


def test_refuses_to_overwrite_without_force(cloud):
    out = cloud.with_name("scan_x4.xyz")
    out.write_text("keep me\n")
    res = runner.invoke(app, ["upsample", str(cloud)])
    assert res.exit_code == 2 and "pass --force" in res.stderr
    assert out.read_text() == "keep me\n"
    res = runner.invoke(app, ["upsample", str(cloud), "--force", "-q"])
    assert res.exit_code == 0 and count_points(out) == 2400


def test_unsupported_output_extension(cloud, tmp_path):
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(tmp_path / "o.obj")])
    assert res.exit_code == 2 and "unsupported extension" in res.stderr


def test_corrupt_model_exits_2(cloud, tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage" * 50)
    res = runner.invoke(app, ["upsample", str(cloud), "--model", str(bad)])
    assert res.exit_code == 2 and "not a loadable ONNX model" in res.stderr
    assert not cloud.with_name("scan_x4.xyz").exists()


def test_runtime_failure_exits_1_and_leaves_no_file(cloud, monkeypatch):
    import puup.pipeline

    def boom(*a, **k):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(puup.pipeline, "upsample_points", boom)
    res = runner.invoke(app, ["upsample", str(cloud)])
    assert res.exit_code == 1 and "simulated failure" in res.stderr
    assert not cloud.with_name("scan_x4.xyz").exists()


def test_failed_write_leaves_no_file(cloud, monkeypatch, tmp_path):
    from puup.io import POINT_FORMATS

    def partial_writer(path, points, attributes, source):
        def write(file):
            file.write(b"12.0 3.0 4")  # some bytes reach the temporary file, then the disk fills
            raise OSError("No space left on device")

        return write

    monkeypatch.setitem(POINT_FORMATS, ".xyz", POINT_FORMATS[".xyz"]._replace(write=partial_writer))
    out = tmp_path / "out"
    out.mkdir()
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(out / "o.xyz")])
    assert res.exit_code == 1 and "No space left on device" in res.stderr
    assert list(out.iterdir()) == []


def test_rate_iters_conflict_exit_2(cloud):
    res = runner.invoke(app, ["upsample", str(cloud), "--rate", "20", "--iters", "2"])
    assert res.exit_code == 2 and "needs 3 passes" in res.stderr


def test_info_prints_metadata_json():
    res = runner.invoke(app, ["info", "--json"])
    assert res.exit_code == 0
    meta = json.loads(res.stdout)
    assert meta["rate"] == 4 and meta["puup_format_version"] == 2 and meta["row_input"] == "rows"


def test_info_says_whether_a_model_takes_wide_patches(fixed_width_model):
    res = runner.invoke(app, ["info"], terminal_width=200)
    assert res.exit_code == 0 and "multiples of 8 points up to 8,192 (--tiling cells)" in res.stdout
    assert json.loads(runner.invoke(app, ["info", "--json"]).stdout)["wide_patches"]["scale_points"] == 256
    res = runner.invoke(app, ["info", str(fixed_width_model)], terminal_width=200)
    assert res.exit_code == 0 and "no: ball tiling only" in res.stdout


def test_info_missing_model_exits_2(tmp_path):
    res = runner.invoke(app, ["info", str(tmp_path / "none.onnx")])
    assert res.exit_code == 2


def test_runtime_never_imports_torch():
    import subprocess
    import sys

    code = "import puup.cli, puup.pipeline, puup.io, puup.model, sys; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_small_file_never_loads_numba(cloud, tmp_path):
    import subprocess
    import sys

    # numba costs a process ~0.6 s to load: only refinement steps of defaults.KERNEL_MIN_POINTS need it
    code = ("import sys; from puup.cli import app; from typer.testing import CliRunner; "
            f"r = CliRunner().invoke(app, ['upsample', {str(cloud)!r}, '-o', {str(tmp_path / 'o.ply')!r}, '-q']); "
            "print(r.exit_code, 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["0", "False"]


def test_output_identical_across_thread_counts(cloud, tmp_path):
    outs = []
    for threads in ("1", "2"):
        out = tmp_path / f"t{threads}.ply"
        res = runner.invoke(app, ["upsample", str(cloud), "-o", str(out), "--threads", threads, "-q"])
        assert res.exit_code == 0, res.stderr
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]


def test_reconstruct_flag_writes_mesh_too(cloud):
    res = runner.invoke(app, ["upsample", str(cloud), "--reconstruct", "-q"])
    assert res.exit_code == 0, res.stderr
    paths = res.stdout.split()
    assert paths == [str(cloud.with_name("scan_x4.xyz")), str(cloud.with_name("scan_x4_mesh.ply"))]
    from puup.io import read_mesh

    assert len(read_mesh(paths[1]).faces) > 100


def test_attributes_carried_unless_xyz_only(tmp_path):
    from puup.io import read_points, write_points

    pts = sphere(400)
    colors = (np.abs(pts) * 255).astype(np.uint8)
    src = write_points(tmp_path / "c.ply", pts, attributes={"colors": colors})
    res = runner.invoke(app, ["upsample", str(src), "-q"])
    assert res.exit_code == 0, res.stderr
    out = read_points(tmp_path / "c_x4.ply")
    assert out.attributes["colors"].shape == (1600, 3)
    from scipy.spatial import cKDTree

    nearest = cKDTree(pts).query(out.points)[1]
    assert np.array_equal(out.attributes["colors"], colors[nearest])
    res = runner.invoke(app, ["upsample", str(src), "--xyz-only", "-o", str(tmp_path / "bare.ply"), "-q"])
    assert res.exit_code == 0 and read_points(tmp_path / "bare.ply").attributes == {}


def test_las_round_trip_keeps_grid_crs_and_attributes(shared_data, tmp_path):
    pytest.importorskip("laspy")
    from puup.io import read_points, write_points

    scan = read_points(shared_data / "scans" / "autzen_trim.las")
    keep = np.argsort(np.linalg.norm(scan.points - scan.points[0], axis=1))[:1500]  # a compact piece
    small = write_points(tmp_path / "piece.las", scan.points[keep],
                         attributes={k: v[keep] for k, v in scan.attributes.items()}, source=scan.source)
    res = runner.invoke(app, ["upsample", str(small), "-q"])
    assert res.exit_code == 0, res.stderr
    out = read_points(tmp_path / "piece_x4.las")
    assert len(out.points) == 6000
    assert out.source["las_scale"] == scan.source["las_scale"]
    assert len(out.source["las_vlrs"]) == len(scan.source["las_vlrs"])
    grid = (out.points - np.asarray(out.source["las_offset"])) / np.asarray(out.source["las_scale"])
    assert np.abs(grid - np.round(grid)).max() < 1e-6
    assert sorted(out.attributes) == ["colors", "intensity"]


def test_no_refine_and_precision_in_json_summary(cloud, tmp_path):
    out = tmp_path / "o.xyz"
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(out), "--json", "--no-refine", "--precision", "int8"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["refine"] is False and summary["precision"] == "int8" and summary["device"] == "cpu"
    assert summary["spread"] == 0
    assert summary["model"].endswith("punet_x4_int8.onnx") and count_points(out) == 2400


def test_spread_option_in_json_summary_and_its_bounds(cloud, tmp_path):
    out = tmp_path / "o.xyz"
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(out), "--json", "--spread", "2"])
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout)["spread"] == 2 and count_points(out) == 2400
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(tmp_path / "p.xyz"), "--spread", "-1"])
    assert res.exit_code == 2 and "--spread" in res.stderr and not (tmp_path / "p.xyz").exists()


def test_precision_mismatch_with_model_exits_2(cloud, tiny_model):
    _, path = tiny_model
    res = runner.invoke(app, ["upsample", str(cloud), "--model", str(path), "--precision", "int8"])
    assert res.exit_code == 2 and "is fp32; use python -m export.quantize" in res.stderr
    res = runner.invoke(app, ["upsample", str(cloud), "--precision", "half"])
    assert res.exit_code == 2 and "--precision must be one of fp32, int8, bf16, got 'half'" in res.stderr
    assert not cloud.with_name("scan_x4.xyz").exists()


def test_denoise_flag_values(cloud, tmp_path):
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(tmp_path / "a.xyz"), "--denoise", "maybe"])
    assert res.exit_code == 2 and res.stderr.strip() == "Error: --denoise must be auto, off or a neighbour count, got 'maybe'"
    assert not (tmp_path / "a.xyz").exists()
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(tmp_path / "b.xyz"), "--denoise", "3"])
    assert res.exit_code == 2 and "--denoise must be auto, off or a neighbour count in [6, 599], got 3" in res.stderr
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(tmp_path / "c.xyz"), "--json", "--denoise", "off"])
    assert res.exit_code == 0 and json.loads(res.stdout)["denoise_k"] == 0 and json.loads(res.stdout)["noise_ratio"] is None


def test_tiling_option_reaches_every_pass(tmp_path):
    from puup import defaults

    src = write_xyz(tmp_path / "big.xyz", sphere(3000))
    seen = {}
    for tiling in ("cells", "balls", None):
        out = tmp_path / f"{tiling}.xyz"
        res = runner.invoke(app, ["upsample", str(src), "-o", str(out), "--json", *(["--tiling", tiling] if tiling else [])])
        assert res.exit_code == 0, res.stderr
        seen[tiling] = summary = json.loads(res.stdout)
        assert summary["tiling"] == (tiling or "auto") and summary["output_points"] == 12_000 and count_points(out) == 12_000
    assert [seen["cells"]["passes"][0][k] for k in ("tiling", "patches", "patch_points")] == ["cells", 4, defaults.CELL_PATCH_POINTS]
    assert seen["cells"]["kept_per_evaluation"] == 3000 / (4 * defaults.CELL_PATCH_POINTS)
    assert [seen["balls"]["passes"][0][k] for k in ("tiling", "patch_points")] == ["balls", 256]
    assert seen[None]["passes"][0]["tiling"] == "balls"  # auto: 3,000 points are below defaults.CELL_MIN_POINTS
    assert (tmp_path / "None.xyz").read_bytes() == (tmp_path / "balls.xyz").read_bytes() != (tmp_path / "cells.xyz").read_bytes()
    many = tmp_path / "many"
    many.mkdir()
    other = write_xyz(tmp_path / "other.xyz", sphere(1500, seed=1))
    res = runner.invoke(app, ["upsample", str(src), str(other), "-o", str(many), "--tiling", "cells", "--json", "--quiet"])
    assert res.exit_code == 0, res.stderr
    files = json.loads(res.stdout)["files"]
    assert [(f["tiling"], f["passes"][0]["tiling"], f["output_points"]) for f in files] == [("cells", "cells", 12_000),
                                                                                           ("cells", "cells", 6_000)]
    assert (many / "big_x4.xyz").read_bytes() == (tmp_path / "cells.xyz").read_bytes()


def test_bad_tiling_exits_2_one_line_no_file(cloud, tmp_path, fixed_width_model):
    out = tmp_path / "o.xyz"
    other = write_xyz(tmp_path / "b.xyz", sphere(100, seed=1))
    for args in (["-o", str(out)], [str(other)]):  # one file; several (checked before the first is read)
        res = runner.invoke(app, ["upsample", str(cloud), *args, "--tiling", "tiles"])
        assert res.exit_code == 2 and res.stderr.strip() == "Error: --tiling must be one of auto, balls, cells, got 'tiles'"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["b.xyz", "scan.xyz"]
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(out), "--model", str(fixed_width_model), "--tiling", "cells"])
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1
    assert res.stderr.startswith("Error: --tiling cells needs a model that takes patches of 1024 points")
    assert res.stderr.strip().endswith("use --tiling balls") and not out.exists()


def test_several_inputs_and_folders_share_one_session(tmp_path):
    src = tmp_path / "scans"
    src.mkdir()
    for i in range(3):
        write_xyz(src / f"s{i}.xyz", sphere(300, seed=i))
    (src / "notes.md").write_text("not a point file")
    out = tmp_path / "dense"
    out.mkdir()
    res = runner.invoke(app, ["upsample", str(src), "-o", str(out), "--quiet"])
    assert res.exit_code == 0, res.stderr
    assert res.stdout.split() == [str(out / f"s{i}_x4.xyz") for i in range(3)]
    single = tmp_path / "single.xyz"
    assert runner.invoke(app, ["upsample", str(src / "s1.xyz"), "-o", str(single), "--quiet"]).exit_code == 0
    assert (out / "s1_x4.xyz").read_bytes() == single.read_bytes()  # the same bytes as one file alone
    # beside the inputs, then a rerun skips those outputs as inputs and refuses to overwrite them
    res = runner.invoke(app, ["upsample", str(src / "s0.xyz"), str(src / "s2.xyz"), "--quiet", "--json"])
    assert res.exit_code == 0, res.stderr
    assert [f["output_points"] for f in json.loads(res.stdout)["files"]] == [1200, 1200]
    res = runner.invoke(app, ["upsample", str(src)])
    assert res.exit_code == 2 and "s0_x4.xyz exists; pass --force" in res.stderr and "s0_x4_x4" not in res.stderr


@pytest.mark.parametrize(
    "extra, message",
    [
        (["-o", "{tmp}/missing"], "-o {tmp}/missing must be an existing folder when upsampling 2 files; create it first"),
        (["--chunk-size", "10"], "chunked mode (--chunk-size, --buffer, --workers, --scheduler) takes one input file"),
    ],
)
def test_several_inputs_errors(tmp_path, extra, message):
    a, b = write_xyz(tmp_path / "a.xyz", sphere(100)), write_xyz(tmp_path / "b.xyz", sphere(100, seed=1))
    res = runner.invoke(app, ["upsample", str(a), str(b), *[e.replace("{tmp}", str(tmp_path)) for e in extra]])
    assert res.exit_code == 2 and res.stderr.strip() == "Error: " + message.replace("{tmp}", str(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.xyz", "b.xyz"]


def test_empty_folder_is_one_line(tmp_path):
    res = runner.invoke(app, ["upsample", str(tmp_path)])
    assert res.exit_code == 2 and res.stderr.strip().startswith(f"Error: folder {tmp_path} has no point files (")


# ----------------------------------------------------------------------------- --noisy-model


@pytest.fixture
def noisy_cloud(tmp_path):
    return write_xyz(tmp_path / "noisy.xyz", sphere(1000) + np.random.default_rng(1).normal(0, 0.03, (1000, 3)))


def test_noisy_input_runs_the_noise_trained_model_unless_none(noisy_cloud, tmp_path):
    from puup.model import default_model_path, default_noisy_model_path

    res = runner.invoke(app, ["upsample", str(noisy_cloud), "-o", str(tmp_path / "a.xyz"), "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["noisy_model"] == str(default_noisy_model_path()) and summary["noise_ratio"] > 0.04
    line = " ".join(res.stderr.split())
    assert line.startswith(f"Noisy input (noise ratio {summary['noise_ratio']:.3f}): ")
    assert summary["denoise_k"] > 0 and f"denoised with {summary['denoise_k']}-neighbour fits, then upsampled" in line
    assert ("with the noise-trained model punet_x4_noisy.onnx (--noisy-model none: denoise it for --model instead; "
            "--denoise off: neither)") in line
    for i, args in enumerate((["--noisy-model", "none"], ["--noisy-model", "None", "--model", str(default_model_path())],
                              ["--model", str(default_model_path())])):  # your own --model: no bundled noisy model
        out = tmp_path / f"{i}.xyz"
        res = runner.invoke(app, ["upsample", str(noisy_cloud), "-o", str(out), "--json", *args])
        assert res.exit_code == 0, res.stderr
        summary = json.loads(res.stdout)
        assert summary["noisy_model"] is None and summary["denoise_k"] > 0
        assert f"denoised with {summary['denoise_k']}-neighbour fits before upsampling" in res.stderr
    assert (tmp_path / "0.xyz").read_bytes() == (tmp_path / "2.xyz").read_bytes() != (tmp_path / "a.xyz").read_bytes()


def test_clean_input_says_nothing_about_noise(cloud, tmp_path):
    res = runner.invoke(app, ["upsample", str(cloud), "-o", str(tmp_path / "c.xyz"), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["noisy_model"] is None and "Noisy input" not in res.stderr


def test_bad_noisy_models_exit_2_one_line(noisy_cloud, tmp_path):
    from model_files import repeat_model

    out = tmp_path / "o.xyz"
    cases = [
        (tmp_path / "nope.onnx", f"Error: --noisy-model {tmp_path / 'nope.onnx'} does not exist; check the path"),
        (tmp_path, f"Error: --noisy-model {tmp_path} is a folder; give an .onnx model file"),
    ]
    for path, message in cases:
        res = runner.invoke(app, ["upsample", str(noisy_cloud), "-o", str(out), "--noisy-model", str(path)])
        assert res.exit_code == 2 and res.stderr.strip() == message
    broken = write_text(tmp_path / "broken.onnx", "not onnx")
    res = runner.invoke(app, ["upsample", str(noisy_cloud), "-o", str(out), "--noisy-model", str(broken)])
    assert res.exit_code == 2 and res.stderr.strip().startswith(f"Error: --noisy-model {broken} is not a loadable ONNX model (")
    x2 = repeat_model(tmp_path / "x2.onnx", rate=2, patch_size=256)
    res = runner.invoke(app, ["upsample", str(noisy_cloud), "-o", str(out), "--noisy-model", str(x2)])
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1
    assert (f"Error: --noisy-model {x2} upsamples x2 per pass, but --model " in res.stderr
            and "x4; give a noise-trained model of the same rate, or --noisy-model none to run the model alone" in res.stderr)
    assert not out.exists()


def test_several_inputs_load_the_noisy_model_once(tmp_path, monkeypatch):
    import puup.model
    from puup.model import default_noisy_model_path

    src = tmp_path / "scans"
    src.mkdir()
    write_xyz(src / "a_clean.xyz", sphere(300))
    for name in ("b_noisy", "c_noisy"):
        write_xyz(src / f"{name}.xyz", sphere(1000) + np.random.default_rng(1).normal(0, 0.03, (1000, 3)))
    loaded = []

    class Counted(puup.model.Model):
        def __init__(self, path=None, **kw):
            loaded.append(path)
            super().__init__(path, **kw)

    monkeypatch.setattr(puup.model, "Model", Counted)
    res = runner.invoke(app, ["upsample", str(src), "--json"])
    assert res.exit_code == 0, res.stderr
    files = json.loads(res.stdout)["files"]
    assert [f["noisy_model"] for f in files] == [None, str(default_noisy_model_path()), str(default_noisy_model_path())]
    assert [p for p in loaded if p == default_noisy_model_path()] == [default_noisy_model_path()]
    assert "2 noisy, upsampled with the noise-trained model punet_x4_noisy.onnx (--noisy-model none" in " ".join(res.stderr.split())


def test_info_says_whether_a_model_computes_only_the_kept_rows(single_input_model):
    res = runner.invoke(app, ["info"], terminal_width=200)
    assert res.exit_code == 0 and "yes ('rows'): computes only the rows each patch keeps" in res.stdout
    res = runner.invoke(app, ["info", str(single_input_model)], terminal_width=200)
    assert res.exit_code == 0 and "no: computes every row of a patch" in res.stdout and "│ 1 " in res.stdout
