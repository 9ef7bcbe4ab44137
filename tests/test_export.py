import json

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
torch = pytest.importorskip("torch")

from export.onnx_export import (  # noqa: E402
    PARITY_TOLERANCE,
    check_default_domain,
    check_parity,
    feed,
    random_unit_patches,
)
from puup.model import Model  # noqa: E402


def test_all_nodes_in_default_domain(tiny_model):
    _, path = tiny_model
    check_default_domain(path)
    domains = {n.domain for n in onnx.load(str(path)).graph.node}
    assert domains <= {"", "ai.onnx"}


def test_onnxruntime_matches_torch_on_random_patches(tiny_model):
    model, path = tiny_model
    report = check_parity(model, path, seed=5)
    assert report.max_abs_diff <= PARITY_TOLERANCE
    assert report.patches == 5  # batches of 1 and 3 at the training width, one patch twice as wide


def test_wide_patch_axis_matches_torch_and_is_described(tiny_model):
    model, path = tiny_model
    meta = {p.key: json.loads(p.value) for p in onnx.load(str(path)).metadata_props}
    assert meta["wide_patches"]["multiple"] == 8 and meta["wide_patches"]["scale_points"] == 64
    net = Model(path)
    assert net.wide and net.max_patch_points == meta["wide_patches"]["max"] and net.patch_multiple == 8
    for n in (64, 128, 200):
        x = random_unit_patches(2, n, seed=n)
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        out = net.run(x)
        assert out.shape == (2, 4 * n, 3)
        np.testing.assert_allclose(out, want, atol=PARITY_TOLERANCE)
    with pytest.raises(ValueError, match="patches have 100 points; .* takes 64, or a multiple of 8 up to 8192"):
        net.run(random_unit_patches(1, 100, seed=0))


def test_network_reads_a_unit_patch_as_before_and_a_wider_patch_at_training_scale(tiny_model):
    """The xyz channel is divided by the patch's extent: 1 for a unit-sphere patch (so the
    outputs equal those of the formula without the division), and for a patch twice as
    wide the channel sees the same positions as the same patch shrunk into the unit sphere."""
    model, _ = tiny_model
    x = torch.from_numpy(random_unit_patches(1, 64, seed=1))
    f = torch.cat([*model.features(x), x], dim=-1)
    with torch.no_grad():
        h = torch.relu(model.expand1(f.reshape(-1, f.shape[-1]))).reshape(1, 64, 4, -1).transpose(1, 2)
        h = torch.relu(torch.matmul(h, model.expand2_weight.unsqueeze(0)) + model.expand2_bias)
        plain = model.reconstruct(h.reshape(1, 4 * 64, -1)) + (x.repeat(1, 4, 1) if model.config.residual else 0)
        np.testing.assert_allclose(model(x).numpy(), plain.numpy(), atol=1e-6)
        wide = model(2 * x)  # all the ball queries change, so only the shape and finiteness are checked
    assert wide.shape == (1, 256, 3) and torch.isfinite(wide).all()


def test_dynamic_batch_axis(tiny_model):
    model, path = tiny_model
    net = Model(path)
    for b in (1, 5, 9):
        x = random_unit_patches(b, 64, seed=b)
        out = net.run(x)
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        assert out.shape == (b, 256, 3)
        np.testing.assert_allclose(out, want, atol=PARITY_TOLERANCE)


def test_metadata_is_json_and_drives_the_runtime(tiny_model):
    _, path = tiny_model
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    meta = {k: json.loads(v) for k, v in props.items()}
    assert meta["puup_format_version"] == 2 and meta["row_input"] == "rows"
    assert meta["rate"] == 4 and meta["patch_size"] == 64
    assert meta["network"]["radii"] == [0.2, 0.4, 0.6, 0.8]
    assert meta["training"]["data"] == "none"
    net = Model(path)
    assert (net.rate, net.patch_size) == (4, 64)


def test_parity_check_catches_a_different_model(tiny_model):
    model, path = tiny_model
    from training.network import PUNet

    torch.manual_seed(123)
    other = PUNet(model.config)
    with pytest.raises(ValueError, match="differs from torch"):
        check_parity(other, path)


def test_random_unit_patches_are_normalised():
    x = random_unit_patches(3, 128, seed=0)
    assert x.shape == (3, 128, 3) and x.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(x, axis=2).max(axis=1), 1.0, atol=1e-6)


def test_int8_copy_keeps_metadata_and_stays_close(tiny_model, tmp_path):
    import onnx

    from export.quantize import quantize_model
    from puup.model import Model, int8_model_path

    _, path = tiny_model
    small = int8_model_path(tmp_path / "tiny.onnx")
    assert small.name == "tiny_int8.onnx"
    report = quantize_model(path, small)
    assert 0 < report.max_abs_diff <= report.tolerance and report.mean_abs_diff < report.max_abs_diff
    ops = {n.op_type for n in onnx.load(str(small)).graph.node}
    assert "MatMulInteger" in ops and "Gemm" not in ops
    check_default_domain(small)
    fp32, int8 = Model(path), Model(small)
    assert int8.info.precision == "int8" and int8.info.metadata["network"] == fp32.info.metadata["network"]
    assert "onnx.infer" not in int8.info.metadata
    with pytest.raises(ValueError, match="is not an fp32 puup model"):
        quantize_model(small, tmp_path / "twice.onnx")
    assert not (tmp_path / "twice.onnx").exists() and not list(tmp_path.glob(".*tmp*"))


def test_int8_over_tolerance_leaves_no_file(tiny_model, tmp_path):
    from export.quantize import quantize_model

    _, path = tiny_model
    with pytest.raises(ValueError, match="the int8 copy differs from"):
        quantize_model(path, tmp_path / "q.onnx", tolerance=1e-9)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("noisy", [False, True])
def test_bundled_files_rebuild_in_torch_with_every_weight_by_name(noisy):
    # `python -m export --from-onnx` and `puup train --init` read the weights back by their torch names:
    # an export that folds a slice of a weight into an anonymous constant would lose one
    import onnxruntime as ort

    from export.onnx_export import load_onnx_model
    from puup.model import default_model_path, default_noisy_model_path

    path = default_noisy_model_path() if noisy else default_model_path()
    model, meta = load_onnx_model(path)
    x = random_unit_patches(2, 256, seed=3)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    want = session.run(None, feed(session, x))[0]
    with torch.no_grad():
        got = model(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_row_input_runs_only_the_asked_rows_with_the_whole_outputs_values(tiny_model, single_input_model):
    from export.onnx_export import ROW_INPUT, sample_rows
    from puup.model import rows_of_output

    model, path = tiny_model
    net, old = Model(path), Model(single_input_model)
    assert net.selects_rows and not old.selects_rows
    assert [i.name for i in onnx.load(str(path)).graph.input] == ["points", ROW_INPUT]
    assert [i.name for i in onnx.load(str(single_input_model)).graph.input] == ["points"]
    for n in (64, 128):
        x = random_unit_patches(3, n, seed=n)
        rows = sample_rows(3, n, seed=n)
        rows[2, -4:] = rows[2, 0]
        whole = net.run(x)
        got = net.run(x, rows)
        assert got.shape == (3, 4 * rows.shape[1], 3)
        np.testing.assert_array_equal(got, rows_of_output(whole, rows, 4))  # the same computation on each row
        with torch.no_grad():
            want = model(torch.from_numpy(x), torch.from_numpy(rows)).numpy()
        np.testing.assert_allclose(got, want, atol=PARITY_TOLERANCE)
        # a file without the row input computes every row and picks them: the same values
        np.testing.assert_allclose(old.run(x, rows), got, atol=PARITY_TOLERANCE)
        np.testing.assert_array_equal(old.run(x, rows), rows_of_output(old.run(x), rows, 4))
    x = random_unit_patches(2, 64, seed=0)
    with pytest.raises(ValueError, match=r"rows must be in \[0, 64\), got 0..64"):
        net.run(x, np.array([[0, 1], [2, 64]]))
    with pytest.raises(ValueError, match="rows must be \\(B, K\\) integers with B = 2 and K >= 1, got float64"):
        net.run(x, np.zeros((2, 3)))


def test_single_input_export_is_format_version_1(single_input_model):
    meta = {p.key: json.loads(p.value) for p in onnx.load(str(single_input_model)).metadata_props}
    assert meta["puup_format_version"] == 1 and "row_input" not in meta and "rows" not in meta["output_layout"]


def test_export_prints_nothing_unless_it_fails(tiny_model, tmp_path, capfd):
    # torch.export's first capture prints a partial graph to stderr before the exporter's next strategy works
    from export.onnx_export import _replayed_on_error, export_onnx

    export_onnx(tiny_model[0], tmp_path / "m.onnx")
    out, err = capfd.readouterr()
    assert "def forward" not in err and err.strip() == "" and out.strip() == ""
    import contextlib
    import io

    printed = io.StringIO()
    with pytest.raises(RuntimeError, match="boom"):
        with _replayed_on_error(printed), contextlib.redirect_stderr(printed):
            print("what the failed capture said", file=__import__("sys").stderr)
            raise RuntimeError("boom")
    assert "what the failed capture said" in capfd.readouterr().err
