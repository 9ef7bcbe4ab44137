"""Mixed bf16 (issue 13): the bundled fp32 model through OpenVINO with its layers in bfloat16 and
its geometry and output layer in float32 (puup.model.split_for_bf16). Its outputs against fp32 on
real patches, through the pipeline, the API, the CLI and chunked mode; what it refuses and says."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import puup
from puup import chunks
from puup.cli import app
from puup.errors import InputError, PuupError
from puup.io import read_points, write_points
from puup.metrics import nearest_distances
from puup.model import FEATURES, GEOMETRY, OUTPUT_LAYER, PART_PRECISIONS, Model, default_model_path, split_for_bf16
from puup.pipeline import upsample_points
from test_engine import run_batches, scan_patches, sheet_patches, sphere, terrain

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()

# |bf16 - fp32| per output row (largest of x, y, z; patch radius 1) on the first 32 patches of examples/milk.pcd,
# against onnxruntime fp32. Measured (OpenVINO 2026.5, AMX): median 2.1e-4, 99.9th percentile 1.3e-3, max 2.1e-3
# but for the one row that a rounding tie already puts elsewhere in OpenVINO f32 (0.011; test_engine's
# TIE_MAX_DIFF). OpenVINO's plain bf16 hint, geometry in bf16 too: median 5.6e-3, 99.9th percentile 0.056, max 0.09.
BF16_MEDIAN_DIFF = 5e-4
BF16_Q999_DIFF = 2.5e-3
BF16_TIE_MAX_DIFF = 0.05
# Against OpenVINO f32, which takes the same side of every tie as the float32 geometry: measured max 2.1e-3.
BF16_MAX_DIFF = 5e-3
# Chamfer of the bf16 pipeline's output against fp32's (mean of both directions' nearest distances), in median
# output spacings, on a 600-point unit sphere at x4: measured 0.016 (the int8 copy: 0.066; the FPS merge keeps
# other candidates where they moved, so single points differ by up to a spacing).
BF16_PIPELINE_CHAMFER_SPACINGS = 0.05


@pytest.fixture(scope="module")
def ov():
    ov = pytest.importorskip("openvino")
    from puup.model import openvino_has_bf16

    if not openvino_has_bf16():
        pytest.skip("this CPU has no bfloat16 instructions that OpenVINO uses")
    return ov


@pytest.fixture(scope="module")
def models(ov):
    """The bundled model: onnxruntime fp32, OpenVINO f32 and mixed bf16, one thread each."""
    return Model(threads=1), Model(threads=1, engine="openvino"), Model(threads=1, engine="openvino", precision="bf16")


def row_diffs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a - b).max(axis=2).ravel()


# ------------------------------------------------------------------ the outputs


def test_scan_patches_are_close_to_fp32(models):
    ort, ovf, bf16 = models
    x = scan_patches(ROOT / "examples" / "milk.pcd", ort.patch_size, 32)
    out = run_batches(bf16, x)
    rows = row_diffs(out, run_batches(ort, x))
    assert np.median(rows) < BF16_MEDIAN_DIFF and np.quantile(rows, 0.999) < BF16_Q999_DIFF
    assert rows.max() < BF16_TIE_MAX_DIFF
    assert row_diffs(out, run_batches(ovf, x)).max() < BF16_MAX_DIFF


def test_random_sheets_are_close_to_fp32(models):
    ort, _, bf16 = models
    x = sheet_patches(8, ort.patch_size, seed=0)
    rows = row_diffs(run_batches(bf16, x), run_batches(ort, x))
    assert np.quantile(rows, 0.999) < BF16_Q999_DIFF and rows.max() < BF16_MAX_DIFF


def runtime_precisions(request) -> set[tuple[str, str]]:
    """(layer type, precision it ran in) of every node of a compiled OpenVINO part."""
    ops = request.get_compiled_model().get_runtime_model().get_ordered_ops()
    return {(op.get_rt_info()["layerType"].astype(str), op.get_rt_info()["runtimePrecision"].astype(str)) for op in ops}


def test_the_layers_run_in_bf16_and_the_geometry_and_output_layer_in_f32(models):
    bf16 = models[2]
    assert bf16.precision == "bf16" and bf16.info.precision == "fp32"
    geometry, features, output = (runtime_precisions(request) for request, _ in bf16.session.parts)
    assert ("TopK", "f32") in geometry and ("MatMul", "f32") in geometry
    assert not any(precision == "bf16" for _, precision in geometry | output)
    assert ("FullyConnected", "bf16") in features and ("FullyConnected", "f32") not in features
    assert not any(kind == "TopK" for kind, _ in features | output)
    assert ("FullyConnected", "f32") in output and ("Eltwise", "f32") in output  # the last layer, the residual add


def test_split_cuts_at_the_layers_with_weights(ov):
    from openvino.frontend import FrontEndManager

    frontend = FrontEndManager().load_by_framework("onnx")
    split = split_for_bf16(frontend.convert(frontend.load(str(default_model_path()))))
    assert [precision for _, precision in split.parts] == [PART_PRECISIONS[k] for k in (GEOMETRY, FEATURES, OUTPUT_LAYER)]
    (geometry, _), (features, _), (output, _) = split.parts
    kinds = [{node.get_type_name() for node in m.get_ordered_ops()} for m, _ in split.parts]
    assert {"TopK", "MatMul", "Sqrt"} <= kinds[0] and "TopK" not in kinds[1] | kinds[2]
    assert not any(node.get_type_name() == "Constant" and int(np.prod(node.get_output_shape(0))) > 1 and
                   node.get_output_element_type(0).is_real() for node in geometry.get_ordered_ops())  # fmt: skip
    matmuls = [n for n in output.get_ordered_ops() if n.get_type_name() == "MatMul"]
    assert len(matmuls) == 1 and list(matmuls[0].get_output_partial_shape(0))[-1] == 3  # the layer that writes xyz
    # the expansion's concat reads the xyz divided by the patch extent, which the geometry part computes in
    # float32 (training/network.py): the layers never read the network's input directly
    assert split.sources[0] == [None, None] and split.sources[1].count(None) == 0  # the points and the rows
    for k, (m, _) in enumerate(split.parts):
        assert len(split.sources[k]) == len(m.inputs)
        assert all(s is None or s[0] == -1 or (s[0] < k and s[1] < len(split.parts[s[0]][0].outputs)) for s in split.sources[k])
    assert len(output.outputs) == 1


@pytest.mark.parametrize("batch", [1, 3, 11])
def test_any_batch_size_runs_and_repeats_bit_for_bit(models, batch):
    ort, _, bf16 = models
    x = sheet_patches(batch, ort.patch_size, seed=batch)
    out = bf16.run(x)
    assert out.shape == (batch, ort.rate * ort.patch_size, 3) and out.dtype == np.float32
    assert np.array_equal(bf16.run(x), out)
    assert row_diffs(out, ort.run(x)).max() < BF16_MAX_DIFF


def test_wide_patches_run_in_mixed_precision_too(models):
    ort, _, bf16 = models
    assert bf16.wide
    x = sheet_patches(2, 1024, seed=4)
    out = bf16.run(x)
    assert out.shape == (2, ort.rate * 1024, 3)
    assert row_diffs(out, ort.run(x)).max() < BF16_MAX_DIFF


def test_same_bits_for_any_thread_count(models):
    bf16 = models[2]
    x = sheet_patches(8, bf16.patch_size, seed=1)
    assert np.array_equal(Model(threads=2, engine="openvino", precision="bf16").run(x), bf16.run(x))


def test_pipeline_output_is_close_to_fp32(models):
    ort, _, bf16 = models
    pts = sphere(600)
    a, b = upsample_points(pts, ort).points, upsample_points(pts, bf16).points
    assert a.shape == b.shape == (2400, 3)
    from scipy.spatial import cKDTree

    spacing = np.median(cKDTree(a).query(a, k=2)[0][:, 1])  # each point's distance to its nearest other point
    d = nearest_distances(b, a)
    assert (d.a_to_b.mean() + d.b_to_a.mean()) / 2 < BF16_PIPELINE_CHAMFER_SPACINGS * spacing


# ------------------------------------------------------------------ what it refuses


def test_onnxruntime_and_bf16_is_refused_with_the_engine_to_use():
    for make in (lambda: Model(precision="bf16"), lambda: puup.Upsampler(precision="bf16")):
        with pytest.raises(InputError, match=r"^precision bf16 runs on OpenVINO only \(onnxruntime's CPU provider has no "
                                             r"bfloat16 matrix products\): add engine openvino$"):
            make()


def test_without_openvino_bf16_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)
    with pytest.raises(InputError, match=r"^engine openvino needs the openvino package, which is not installed: "
                                         r"pip install 'puup\[openvino\]'"):
        puup.Upsampler(precision="bf16", engine="openvino")


def test_int8_files_cpus_without_bf16_and_weightless_models_are_refused(ov, tmp_path, monkeypatch):
    with pytest.raises(InputError, match=r"^precision bf16 runs an fp32 model in mixed precision; .*punet_x4_int8.onnx is "
                                         r"int8: use the original fp32 file$"):
        Model(default_model_path("int8"), engine="openvino", precision="bf16")
    pytest.importorskip("onnx")
    from model_files import repeat_model

    with pytest.raises(InputError, match=r"^precision bf16: the model's output does not depend on any layer with weights"):
        Model(repeat_model(tmp_path / "tile.onnx"), engine="openvino", precision="bf16")
    monkeypatch.setattr("puup.model.openvino_has_bf16", lambda: False)
    with pytest.raises(InputError, match=r"^precision bf16 needs a CPU with bfloat16 instructions \(AVX-512 BF16 or AMX\)"):
        Model(engine="openvino", precision="bf16")


def test_default_model_path_of_bf16_is_the_fp32_file():
    assert default_model_path("bf16") == default_model_path()


# ------------------------------------------------------------------ API, CLI, chunks


def test_api_reports_bf16(ov):
    one = puup.Upsampler(threads=1, engine="openvino", precision="bf16").upsample(sphere(300))
    assert one.precision == "bf16" and one.engine == "openvino" and one.as_dict()["precision"] == "bf16"
    assert len(one.points) == 1200


def test_cli_precision_bf16_end_to_end(ov, tmp_path):
    src = tmp_path / "scan.xyz"
    np.savetxt(src, sphere(600), fmt="%.9f")
    out = tmp_path / "bf16.xyz"
    res = runner.invoke(app, ["upsample", str(src), "--precision", "bf16", "--engine", "openvino", "-o", str(out), "--json",
                              "--quiet"])  # fmt: skip
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["precision"] == "bf16" and summary["engine"] == "openvino" and summary["output_points"] == 2400
    assert np.loadtxt(out).shape == (2400, 3)


def test_cli_bf16_on_onnxruntime_exits_2_with_one_line(tmp_path):
    src = tmp_path / "scan.xyz"
    np.savetxt(src, sphere(100), fmt="%.9f")
    res = runner.invoke(app, ["upsample", str(src), "--precision", "bf16"])
    assert res.exit_code == 2 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: --precision bf16 runs on OpenVINO only"), res.stderr
    assert lines[0].endswith("add --engine openvino")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.xyz"]


def test_chunked_mode_runs_bf16_in_every_chunk_and_records_it(ov, tmp_path):
    src = write_points(tmp_path / "scan.ply", terrain(800, 0))
    seen = []

    def task(spec):
        seen.append(spec.options.precision)
        return chunks.run_chunk(spec)

    options = chunks.UpsampleOptions(engine="openvino", precision="bf16")
    kw = {"model_path": default_model_path(), "chunk_size": 50.0, "buffer": 20.0}
    result = chunks.upsample_file_chunked(src, tmp_path / "bf16.ply", options=options, task=task, **kw)
    assert set(seen) == {"bf16"} and len(seen) == result.chunks
    assert len(read_points(result.output).points) == result.output_points and result.output_points >= 3200  # x4 per chunk
    assert chunks._model(str(default_model_path()), None, "cpu", "openvino", "bf16").precision == "bf16"

    def fail(spec):
        raise RuntimeError("simulated crash")

    out = tmp_path / "again.ply"
    with pytest.raises(PuupError):
        chunks.upsample_file_chunked(src, out, options=options, task=fail, **kw)
    manifest = json.loads((chunks.work_dir_for(out) / chunks.MANIFEST_NAME).read_text())
    assert manifest["arguments"]["precision"] == "bf16"
    with pytest.raises(InputError, match=r"holds a run with other arguments \(precision\)"):
        chunks.upsample_file_chunked(src, out, options=chunks.UpsampleOptions(engine="openvino"), **kw)


def test_release_memory_frees_every_part_and_changes_no_output(models):
    mixed = models[2]
    rng = np.random.default_rng(9)
    x = rng.normal(size=(2, 1024, 3))
    x = (x / np.linalg.norm(x, axis=2, keepdims=True).max(axis=1, keepdims=True)).astype(np.float32)
    before = mixed.run(x)
    assert len(mixed.session.compiled) > 1  # split_for_bf16's parts
    mixed.release_memory()
    np.testing.assert_array_equal(mixed.run(x), before)
