import json

import pytest

onnx = pytest.importorskip("onnx")

from puup.errors import InputError  # noqa: E402
from puup.model import Model, default_model_path, parse_metadata  # noqa: E402


def rewrite_metadata(src, dst, change):
    proto = onnx.load(str(src))
    meta = {p.key: p.value for p in proto.metadata_props}
    change(meta)
    del proto.metadata_props[:]
    for k, v in meta.items():
        e = proto.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(proto, str(dst))
    return dst


def test_bundled_model_loads():
    net = Model()
    assert net.path == default_model_path()
    assert net.rate == 4 and net.patch_size in (256, 1024)
    assert net.info.metadata["training"], "the bundled model must say how it was trained"


def test_missing_key_is_named(tiny_model, tmp_path):
    _, path = tiny_model
    bad = rewrite_metadata(path, tmp_path / "m.onnx", lambda m: m.pop("rate"))
    with pytest.raises(InputError, match="metadata key 'rate' is missing"):
        Model(bad)


def test_non_json_value_is_named(tiny_model, tmp_path):
    _, path = tiny_model
    bad = rewrite_metadata(path, tmp_path / "m.onnx", lambda m: m.update(patch_size="{'a': 1"))
    with pytest.raises(InputError, match="metadata key 'patch_size' is not valid JSON"):
        Model(bad)


def test_wrong_type_is_named(tiny_model, tmp_path):
    _, path = tiny_model
    bad = rewrite_metadata(path, tmp_path / "m.onnx", lambda m: m.update(rate=json.dumps("four")))
    with pytest.raises(InputError, match="metadata key 'rate' should be int"):
        Model(bad)


def test_unsupported_version(tmp_path):
    props = {"puup_format_version": "99"}
    with pytest.raises(InputError, match="format version 99 is not supported"):
        parse_metadata({**props, "rate": "4", "patch_size": "64", "normalisation": '{"type": "unit_sphere"}',
                        "input_ordering": '{"type": "fps_prefix"}', "network": "{}"}, tmp_path / "x.onnx")


def test_corrupt_model_file(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"this is not a protobuf" * 10)
    with pytest.raises(InputError, match="is not a loadable ONNX model"):
        Model(bad)


def test_missing_model_file(tmp_path):
    with pytest.raises(InputError, match="^model .* does not exist; check the path"):
        Model(tmp_path / "nope.onnx")


def test_precision_defaults_to_fp32_and_unknown_is_named(tiny_model, tmp_path):
    _, path = tiny_model
    assert Model(path).info.precision == "fp32"
    no_key = rewrite_metadata(path, tmp_path / "old.onnx", lambda m: m.pop("precision"))
    assert Model(no_key).info.precision == "fp32"  # files written before the key existed
    bad = rewrite_metadata(path, tmp_path / "m.onnx", lambda m: m.update(precision=json.dumps("fp8")))
    with pytest.raises(InputError, match=r"metadata key 'precision' is 'fp8', not one of fp32, int8"):
        Model(bad)


def test_bundled_int8_copy_loads():
    net = Model(default_model_path("int8"))
    assert net.info.precision == "int8" and net.rate == Model().rate
    with pytest.raises(ValueError, match="precision must be one of fp32, int8, bf16, got 'fp16'"):
        default_model_path("fp16")


def test_bundled_noisy_model_and_its_int8_copy_load():
    from puup import defaults
    from puup.model import default_noisy_model_path, int8_model_path

    path = default_noisy_model_path()
    assert path.name == defaults.NOISY_MODEL_NAME and path.parent == default_model_path().parent
    assert default_noisy_model_path("int8") == int8_model_path(path) and default_noisy_model_path("bf16") == path
    fp32, int8 = Model(path, probe=False), Model(default_noisy_model_path("int8"), probe=False)
    assert fp32.info.precision == "fp32" and int8.info.precision == "int8"
    assert fp32.rate == int8.rate == Model(probe=False).rate  # upsample_points refuses a noisy model of another rate
    with pytest.raises(ValueError, match="precision must be one of fp32, int8, bf16, got 'fp16'"):
        default_noisy_model_path("fp16")


def test_check_model_file_names_the_parameter(tmp_path):
    from puup.model import check_model_file

    with pytest.raises(InputError, match=r"^noisy_model .* is a folder; give an .onnx model file$"):
        check_model_file(tmp_path, param="noisy_model")
    with pytest.raises(InputError, match=r"^model .*nope.onnx does not exist; check the path$"):
        check_model_file(tmp_path / "nope.onnx")
    assert check_model_file(str(default_model_path())) == default_model_path()


def test_cuda_without_the_gpu_package_is_named(tiny_model):
    import onnxruntime as ort

    _, path = tiny_model
    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    with pytest.raises(InputError, match="^device cuda needs onnxruntime with CUDA"):
        Model(path, device="cuda")
    with pytest.raises(InputError, match="^device must be one of cpu, cuda, got .tpu."):
        Model(path, device="tpu")


@pytest.mark.parametrize("precision", ["fp32", "int8"])
def test_onnxruntime_threads_flush_denormals_to_the_same_outputs(precision):
    import numpy as np
    import onnxruntime as ort

    from puup.model import every_row, probe_patch

    net = Model(precision=precision)
    options = net.session.session.get_session_options()
    assert options.get_session_config_entry("session.set_denormal_as_zero") == "1"
    plain = ort.InferenceSession(str(net.path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    patches = np.concatenate([probe_patch(net.patch_size)] + [rng.normal(size=(1, net.patch_size, 3)) for _ in range(3)])
    patches = (patches / np.linalg.norm(patches, axis=2, keepdims=True).max(axis=1, keepdims=True)).astype(np.float32)
    out = net.run(patches)
    assert out.shape == (4, net.rate * net.patch_size, 3)
    assert [i.name for i in plain.get_inputs()] == ["points", "rows"]  # the bundled files have the row input
    np.testing.assert_array_equal(out, plain.run(None, {"points": patches, "rows": every_row(patches)})[0])
    # this (the calling) thread, and threads it starts, still keep IEEE denormals
    import threading

    def keeps_denormals():
        tiny = np.array([1e-39], np.float32)
        return bool(tiny[0] != 0 and (tiny * np.float32(0.5))[0] != 0)

    seen = []
    worker = threading.Thread(target=lambda: seen.append(keeps_denormals()))
    worker.start()
    worker.join()
    assert keeps_denormals() and seen == [True]


def test_release_memory_asks_the_arena_to_shrink_and_changes_no_output():
    import numpy as np

    net = Model(threads=2)
    rng = np.random.default_rng(1)
    patches = rng.normal(size=(2, 1024, 3))
    patches = (patches / np.linalg.norm(patches, axis=2, keepdims=True).max(axis=1, keepdims=True)).astype(np.float32)
    before = net.run(patches)
    real, seen = net.session.session, []

    class Spy:  # what the release's run asks onnxruntime for (its arena statistics are not exposed)
        def run(self, names, feeds, options=None):
            seen.append(None if options is None else options.get_run_config_entry("memory.enable_memory_arena_shrinkage"))
            return real.run(names, feeds, options)

    net.session.session = Spy()
    net.release_memory()
    assert seen == ["cpu:0"]
    np.testing.assert_array_equal(net.run(patches), before)
    assert seen == ["cpu:0", None]  # the batches after it run without shrinking


def test_a_second_input_must_be_the_declared_row_input(tiny_model, tmp_path):
    _, path = tiny_model
    assert Model(path).selects_rows
    bad = rewrite_metadata(path, tmp_path / "m.onnx", lambda m: m.pop("row_input"))
    with pytest.raises(InputError, match=r"its second input 'rows' \(int64, \[None, None\]\) is not the row input "
                                         r"\(metadata key 'row_input' None: \(batch, K\) int64\); re-export the model"):
        Model(bad)
    other = rewrite_metadata(path, tmp_path / "o.onnx", lambda m: m.update(row_input=json.dumps("points")))
    with pytest.raises(InputError, match="is not the row input"):
        Model(other)
