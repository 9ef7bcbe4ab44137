"""The inference engines of puup.model (issue 13): OpenVINO against onnxruntime on the same
patches, clouds and files; the same metadata checks; the errors of a missing package, a GPU,
an int8 model and an unknown name; the engine through the API, the CLI and chunked mode."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import puup
from puup import chunks, defaults
from puup.cli import app
from puup.errors import InputError, PuupError
from puup.geometry import normalise_patches
from puup.io import read_points, write_points
from puup.model import Model, available_engines, default_model_path, probe_patch
from puup.pipeline import upsample_points
from puup.tiling import extract_patches, order_patch_fps

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()

# Largest |openvino - onnxruntime| of upsample_points' output at rate 4 on a unit sphere: the refinement's local
# fits move with the network's last-bit differences. Measured 1.8e-6 (600 points); 1e-4 is a thousandth of the
# output spacing.
PIPELINE_TOLERANCE = 1e-4
# On the patches of a real scan (examples/milk.pcd, depth-quantised, so distances tie) a few output rows differ
# by more than defaults.ENGINE_TOLERANCE: where a neighbour's distance ties the ball radius or the k-th
# neighbour's within float32 rounding, each engine's matrix product puts it on another side. Measured 27 of
# 126,976 rows, up to 0.016 (onnxruntime against the torch network itself: 226 rows, up to 0.025).
TIE_ROW_FRACTION = 1e-3
TIE_MAX_DIFF = 0.05


@pytest.fixture(scope="module")
def ov():
    return pytest.importorskip("openvino")


@pytest.fixture(scope="module")
def both(ov):
    """The bundled model in each engine, one thread each."""
    return Model(threads=1), Model(threads=1, engine="openvino")


def sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def sheet_patches(batch: int, size: int, *, seed: int) -> np.ndarray:
    """``(batch, size, 3) float32`` random bent sheets, normalised and FPS-ordered as the pipeline sends them."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(batch):
        uv = rng.uniform(-1, 1, size=(size, 2))
        a, c = rng.uniform(-0.5, 0.5, size=2)
        out.append(np.column_stack([uv, a * uv[:, 0] ** 2 + c * uv[:, 0] * uv[:, 1]]))
    norm = normalise_patches(np.stack(out))
    return np.stack([p[order_patch_fps(p)] for p in norm.points])


def scan_patches(path: Path, size: int, count: int) -> np.ndarray:
    """The first ``count`` patches the pipeline cuts from a point file, normalised and FPS-ordered."""
    points = read_points(path).points
    norm = normalise_patches(points[extract_patches(points, size).patches[:count]])
    return np.stack([p[order_patch_fps(p)] for p in norm.points])


def run_batches(model: Model, x: np.ndarray) -> np.ndarray:
    return np.concatenate([model.run(x[lo : lo + defaults.BATCH_SIZE]) for lo in range(0, len(x), defaults.BATCH_SIZE)])


# ------------------------------------------------------------------ the same outputs


def test_probe_patch_and_metadata_match(both):
    ort, ovm = both
    assert ovm.engine == "openvino" and ort.engine == "onnxruntime"
    assert ovm.info == ort.info  # the same metadata_props, read through OpenVINO's ONNX frontend
    x = probe_patch(ort.patch_size)
    assert np.abs(ovm.run(x) - ort.run(x)).max() < defaults.ENGINE_TOLERANCE


def test_random_fps_ordered_patches_match(both):
    ort, ovm = both
    x = sheet_patches(16, ort.patch_size, seed=0)
    assert np.abs(run_batches(ovm, x) - run_batches(ort, x)).max() < defaults.ENGINE_TOLERANCE


def test_scan_patches_match_but_for_rounding_ties(both):
    ort, ovm = both
    x = scan_patches(ROOT / "examples" / "milk.pcd", ort.patch_size, 48)
    rows = np.abs(run_batches(ovm, x) - run_batches(ort, x)).max(axis=2)
    assert np.median(rows) < defaults.ENGINE_TOLERANCE
    assert (rows > defaults.ENGINE_TOLERANCE).mean() < TIE_ROW_FRACTION and rows.max() < TIE_MAX_DIFF


@pytest.mark.parametrize("batch", [1, 3, 8, 11])
def test_any_batch_size_runs(both, batch):
    ort, ovm = both
    x = sheet_patches(batch, ort.patch_size, seed=batch)
    out = ovm.run(x)
    assert out.shape == (batch, ort.rate * ort.patch_size, 3) and out.dtype == np.float32
    assert np.abs(out - ort.run(x)).max() < defaults.ENGINE_TOLERANCE


@pytest.mark.parametrize("width", [512, 1024])
def test_wide_patches_match(both, width):
    ort, ovm = both
    assert ovm.wide and ovm.max_patch_points == ort.max_patch_points
    x = sheet_patches(2, width, seed=width)
    out = ovm.run(x)
    assert out.shape == (2, ort.rate * width, 3)
    assert np.abs(out - ort.run(x)).max() < defaults.ENGINE_TOLERANCE


def test_cell_tiling_runs_the_same_in_both_engines(both):
    ort, ovm = both
    pts = sphere(3000)
    a = upsample_points(pts, ort, tiling="cells")
    b = upsample_points(pts, ovm, tiling="cells")
    assert a.passes[0].tiling == b.passes[0].tiling == "cells"
    assert np.abs(a.points - b.points).max() < PIPELINE_TOLERANCE


def test_same_bits_for_any_thread_count(both):
    _, one = both
    x = sheet_patches(8, one.patch_size, seed=1)
    assert np.array_equal(Model(threads=2, engine="openvino").run(x), one.run(x))


def test_upsample_points_match(both):
    ort, ovm = both
    pts = sphere(600)
    a, b = upsample_points(pts, ort).points, upsample_points(pts, ovm).points
    assert a.shape == b.shape == (2400, 3)
    assert np.abs(a - b).max() < PIPELINE_TOLERANCE


def test_a_fixed_batch_axis_is_made_dynamic(ov, tmp_path):
    pytest.importorskip("onnx")
    from model_files import repeat_model

    path = repeat_model(tmp_path / "fixed.onnx", batch=1)
    x = sheet_patches(3, 16, seed=0)
    assert np.array_equal(Model(path, engine="openvino").run(x), np.tile(x, (1, 4, 1)))


# ------------------------------------------------------------------ the same checks of the file


@pytest.mark.parametrize(("kind", "message"), [
    ({"repeats": 3}, r"48, 3.* 'rate' \(4\) and 'patch_size' \(16\) promise \(batch, 64, 3\)"),  # OpenVINO infers 48 at load
    ({"flat": True}, r"gives an output of shape \(1, 192\)"),
    ({"fill": float("nan")}, r"gives 192 NaN or infinite values for a probe patch"),
    ({"metadata": {"rate": None}}, r"metadata key 'rate' is missing"),
    ({"metadata": {"rate": "four"}}, r"metadata key 'rate' should be int, got 'four'"),
])  # fmt: skip
def test_broken_models_are_named_by_both_engines(ov, tmp_path, kind, message):
    pytest.importorskip("onnx")
    from model_files import repeat_model

    path = repeat_model(tmp_path / "m.onnx", **kind)
    for engine in defaults.ENGINES:
        with pytest.raises(InputError, match=message):
            Model(path, engine=engine)


def test_a_file_that_is_not_onnx_is_named_and_nothing_else_printed(ov, tmp_path, capfd):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"this is not a protobuf" * 10)
    with pytest.raises(InputError, match=r"^model .*bad.onnx is not a loadable ONNX model \(Model can't be parsed\)$"):
        Model(bad, engine="openvino")
    assert capfd.readouterr().err == ""  # Core.read_model would let TensorFlow's frontend print here


# ------------------------------------------------------------------ what openvino does not run


def test_without_openvino_the_error_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # `import openvino` raises ImportError
    with pytest.raises(InputError, match=r"^engine openvino needs the openvino package, which is not installed: "
                                         r"pip install 'puup\[openvino\]' \(or leave out engine"):
        Model(engine="openvino")
    assert Model(probe=False).engine == "onnxruntime"  # the default still works


def test_cuda_unknown_names_and_int8_are_refused(ov):
    with pytest.raises(InputError, match=r"^engine openvino runs on the CPU only, not device cuda; use engine onnxruntime"):
        Model(engine="openvino", device="cuda")
    with pytest.raises(InputError, match=r"^engine must be one of onnxruntime, openvino, got 'OpenVino'; did you mean 'openvino'\?"):
        Model(engine="OpenVino")
    with pytest.raises(InputError, match=r"^engine must be one of onnxruntime, openvino, got 'tensorrt'$"):
        Model(engine="tensorrt")
    with pytest.raises(InputError, match=r"^engine openvino runs fp32 models only; .*punet_x4_int8.onnx is int8"):
        Model(default_model_path("int8"), engine="openvino")
    with pytest.raises(InputError, match=r"^engine openvino runs fp32 models only"):
        puup.Upsampler(precision="int8", engine="openvino")


# ------------------------------------------------------------------ API, CLI, chunks


def test_api_passes_the_engine_through(ov):
    pts = sphere(300)
    up = puup.Upsampler(threads=1, engine="openvino")
    assert up.model.engine == "openvino"
    one = up.upsample(pts)
    assert one.engine == "openvino" and one.as_dict()["engine"] == "openvino"
    assert np.array_equal(puup.upsample(pts, threads=1, engine="openvino").points, one.points)
    ref = puup.upsample(pts, threads=1)
    assert ref.engine == "onnxruntime" and np.abs(ref.points - one.points).max() < PIPELINE_TOLERANCE


def test_cli_engine_openvino_end_to_end(ov, tmp_path):
    src = tmp_path / "scan.xyz"
    np.savetxt(src, sphere(600), fmt="%.9f")
    res = runner.invoke(app, ["upsample", str(src), "--engine", "openvino", "-o", str(tmp_path / "ov.xyz"), "--json", "--quiet"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["engine"] == "openvino" and summary["output_points"] == 2400
    res = runner.invoke(app, ["upsample", str(src), "-o", str(tmp_path / "ort.xyz"), "--quiet"])
    assert res.exit_code == 0, res.stderr
    a, b = np.loadtxt(tmp_path / "ov.xyz"), np.loadtxt(tmp_path / "ort.xyz")
    assert a.shape == b.shape and np.abs(a - b).max() < PIPELINE_TOLERANCE


def test_cli_several_inputs_run_the_engine(ov, tmp_path):
    for i in range(2):
        np.savetxt(tmp_path / f"s{i}.xyz", sphere(200, seed=i), fmt="%.9f")
    res = runner.invoke(app, ["upsample", str(tmp_path / "s0.xyz"), str(tmp_path / "s1.xyz"), "--engine", "openvino", "--json",
                              "--quiet"])  # fmt: skip
    assert res.exit_code == 0, res.stderr
    assert [f["engine"] for f in json.loads(res.stdout)["files"]] == ["openvino", "openvino"]


@pytest.mark.parametrize(("args", "says"), [
    (["--engine", "openvin"], "Error: --engine must be one of onnxruntime, openvino, got 'openvin'; did you mean 'openvino'?"),
    (["--engine", "openvino", "--device", "cuda"], "Error: --engine openvino runs on the CPU only, not --device cuda"),
])  # fmt: skip
def test_cli_bad_engine_exits_2_with_one_line(tmp_path, args, says):
    src = tmp_path / "scan.xyz"
    np.savetxt(src, sphere(100), fmt="%.9f")
    before = sorted(tmp_path.iterdir())
    res = runner.invoke(app, ["upsample", str(src), *args])
    assert res.exit_code == 2 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(says), res.stderr
    assert sorted(tmp_path.iterdir()) == before


def test_cli_without_openvino_exits_2_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)
    src = tmp_path / "scan.xyz"
    np.savetxt(src, sphere(100), fmt="%.9f")
    res = runner.invoke(app, ["upsample", str(src), "--engine", "openvino"])
    assert res.exit_code == 2 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'puup[openvino]'" in lines[0], res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.xyz"]


def test_cli_help_and_info_show_the_engines():
    res = runner.invoke(app, ["upsample", "--help"], terminal_width=200)
    text = " ".join(res.stdout.replace("│", " ").split())
    assert "--engine" in text and "[default: onnxruntime]" in text
    res = runner.invoke(app, ["info"], terminal_width=200)
    assert res.exit_code == 0 and "engines installed" in res.stdout
    assert "onnxruntime" in available_engines()


def terrain(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 100, size=(n, 2))
    return np.column_stack([xy, 3 * np.sin(xy[:, 0] / 12) * np.cos(xy[:, 1] / 17)])


def test_chunked_mode_builds_the_engine_in_every_chunk_and_records_it(ov, tmp_path):
    src = write_points(tmp_path / "scan.ply", terrain(1500, 0))
    seen = []

    def task(spec):
        seen.append(spec.options.engine)
        return chunks.run_chunk(spec)

    kw = {"model_path": default_model_path(), "chunk_size": 50.0, "buffer": 20.0}
    ovr = chunks.upsample_file_chunked(src, tmp_path / "ov.ply", options=chunks.UpsampleOptions(engine="openvino"),
                                       task=task, **kw)  # fmt: skip
    assert ovr.inference_engine == "openvino" and set(seen) == {"openvino"} and len(seen) == ovr.chunks
    ref = chunks.upsample_file_chunked(src, tmp_path / "ort.ply", **kw)
    a, b = read_points(ovr.output).points, read_points(ref.output).points
    assert a.shape == b.shape and np.abs(a - b).max() < PIPELINE_TOLERANCE * 100  # 100 m wide: measured 3.9e-5 m

    def fail(spec):
        raise RuntimeError("simulated crash")

    out = tmp_path / "again.ply"
    with pytest.raises(PuupError):
        chunks.upsample_file_chunked(src, out, options=chunks.UpsampleOptions(engine="openvino"), task=fail, **kw)
    manifest = json.loads((chunks.work_dir_for(out) / chunks.MANIFEST_NAME).read_text())
    assert manifest["arguments"]["engine"] == "openvino"
    with pytest.raises(InputError, match=r"holds a run with other arguments \(engine\)"):
        chunks.upsample_file_chunked(src, out, **kw)


def test_openvino_release_memory_changes_no_output(both):
    _, net = both
    x = sheet_patches(2, 1024, seed=4)
    before = net.run(x)
    assert len(net.session.compiled) == 1
    net.release_memory()
    np.testing.assert_array_equal(net.run(x), before)


def test_the_mixed_precision_split_runs_the_row_input_as_the_whole_model(monkeypatch):
    """`split_for_bf16` cuts the graph into parts that read the network's two inputs (points,
    rows) and each other's tensors. With every part compiled in f32 (no bfloat16 units are
    needed for that) the chained parts must give OpenVINO f32's outputs, with and without rows."""
    pytest.importorskip("openvino")
    import puup.model as M
    from puup.pipeline import owned_rows

    monkeypatch.setattr(M, "openvino_has_bf16", lambda: True)
    monkeypatch.setattr(M, "PART_PRECISIONS", dict.fromkeys(M.PART_PRECISIONS, "f32"))
    whole, split = Model(threads=1, engine="openvino"), Model(threads=1, engine="openvino", precision="bf16")
    assert len(split.session.compiled) == 3 and split.selects_rows
    x = scan_patches(ROOT / "examples" / "milk.pcd", split.patch_size, 4)
    rng = np.random.default_rng(0)
    rows, _ = owned_rows(rng.random((4, split.patch_size)) < 0.5)
    np.testing.assert_allclose(split.run(x), whole.run(x), atol=1e-6)
    got = split.run(x, rows)
    assert got.shape == (4, 4 * rows.shape[1], 3)
    np.testing.assert_allclose(got, whole.run(x, rows), atol=1e-6)
    np.testing.assert_allclose(got, M.rows_of_output(whole.run(x), rows, 4), atol=1e-6)
