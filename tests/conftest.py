"""Shared fixtures: a tiny exported model (torch), assert_close, data paths."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

# The project's shared data: ../shared/data beside the checkout. Every test finds it through
# the `shared_data` fixture; in CI (CI=true) a missing folder fails the run instead of skipping.
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def pytest_sessionstart(session):
    if os.environ.get("CI", "").lower() in ("1", "true", "yes") and not SHARED.is_dir():
        raise pytest.UsageError(f"shared data folder {SHARED} is missing; CI needs ../shared/data beside the checkout")


def assert_close(actual, expected, *, atol: float = 0.0, rtol: float = 0.0) -> None:
    """Shapes must match exactly, values within atol + rtol * |expected|."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, f"shape {actual.shape} != {expected.shape}"
    np.testing.assert_allclose(actual, expected, atol=atol, rtol=rtol)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED.is_dir():
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"shared data folder {SHARED} is missing in CI")
        pytest.skip(f"shared data folder {SHARED} is not present (it lives in ../shared/data beside the checkout)")
    return SHARED


def tiny_network_config():
    from training.config import NetworkConfig

    # 64 -> 256 points; levels of 64/32/16/8 centroids, 8 neighbours each; small widths.
    return NetworkConfig(
        num_points=64,
        nsample=(8, 8, 8, 8),
        radii=(0.2, 0.4, 0.6, 0.8),
        mlps=((16, 16), (16, 32), (32, 32), (32, 64)),
        feature_channels=16,
        expansion=(32, 16),
        reconstruction=(16, 3),
    )


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """(torch model, path of its ONNX export): He-initialised, not trained."""
    torch = pytest.importorskip("torch")
    from export.onnx_export import export_onnx
    from training.network import PUNet

    torch.manual_seed(0)
    model = PUNet(tiny_network_config()).eval()
    path = tmp_path_factory.mktemp("model") / "tiny.onnx"
    export_onnx(model, path, provenance={"data": "none", "note": "untrained test model"})
    return model, path


@pytest.fixture(scope="session")
def single_input_model(tiny_model, tmp_path_factory):
    """Path of the tiny model exported without the row input (format version 1), as files
    before it were: the same weights."""
    from export.onnx_export import export_onnx

    path = tmp_path_factory.mktemp("single") / "single.onnx"
    export_onnx(tiny_model[0], path, provenance={"data": "none", "note": "untrained test model"}, row_input=False)
    return path


@pytest.fixture(scope="session")
def fixed_width_model(tiny_model, tmp_path_factory):
    """Path of the tiny model with its point axis fixed at its patch size, as an older export
    wrote it: a model that cannot take wide patches (no cell tiling)."""
    import onnx

    proto = onnx.load(str(tiny_model[1]))
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    dims[1].Clear()
    dims[1].dim_value = tiny_network_config().num_points
    path = tmp_path_factory.mktemp("fixed") / "fixed.onnx"
    onnx.save(proto, path)
    return path
