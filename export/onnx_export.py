"""Export a trained PU-Net to a self-describing ONNX file and check it.

The file carries its metadata as JSON values in ``metadata_props`` (see
docs/model-format.md); `puup upsample` needs nothing else. After export every node must
be in the default ONNX domain and onnxruntime must match torch on random patches.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from puup.defaults import METADATA_FORMAT_VERSION
from training.checkpoint import load_checkpoint
from puup.io import publish_file  # noqa: F401 - export.quantize takes it from here too
from training.config import NetworkConfig
from training.network import PUNet

# Opset the graph is written in (TopK with `largest`, ReduceMax with axes input...).
OPSET = 18
# Largest |onnxruntime - torch| accepted on unit-sphere patches (float32 kernels differ
# in summation order; measured ~1e-6 on trained and He-initialised nets).
PARITY_TOLERANCE = 1e-4
# Patches per parity batch, and batches (with different sizes, to exercise the dynamic axis).
PARITY_BATCHES = (1, 3)


class ParityReport(NamedTuple):
    """Largest absolute difference between onnxruntime and torch, and the tolerance."""

    max_abs_diff: float
    tolerance: float
    patches: int


def build_metadata(config: NetworkConfig, provenance: dict | None = None, metrics: dict | None = None) -> dict:
    """The metadata dict written into the model file (each value is JSON-encoded)."""
    return {
        "puup_format_version": METADATA_FORMAT_VERSION,
        "architecture": "PU-Net (Yu et al., CVPR 2018)",
        "precision": "fp32",
        "rate": config.rate,
        "patch_size": config.num_points,
        "input_name": "points",
        "output_name": "upsampled",
        "normalisation": {
            "type": "unit_sphere",
            "center": "centroid of the patch's input points",
            "scale": "largest distance of an input point from the centre",
        },
        "input_ordering": {
            "type": "fps_prefix",
            "description": "points of each patch ordered by farthest point sampling from index 0; "
            "set-abstraction level i uses the first patch_size / level_divisors[i] points as centroids",
        },
        "output_layout": "row j * patch_size + i comes from expansion branch j of input point i",
        "network": config.to_dict(),
        "training": provenance or {},
        "metrics": metrics or {},
    }


def random_unit_patches(batch: int, num_points: int, *, seed: int) -> np.ndarray:
    """Random surface-like patches for parity checks: (batch, num_points, 3) float32.

    Points on a randomly bent sheet, normalised to the unit sphere and FPS-ordered, so
    ball queries see realistic neighbourhoods rather than an empty cube.
    """
    import fpsample

    rng = np.random.default_rng(seed)
    out = np.empty((batch, num_points, 3), np.float32)
    for b in range(batch):
        uv = rng.uniform(-1, 1, size=(num_points, 2))
        a, c = rng.uniform(-0.5, 0.5, size=2)
        z = a * uv[:, 0] ** 2 + c * uv[:, 0] * uv[:, 1]
        p = np.column_stack([uv, z])
        p -= p.mean(0)
        p /= np.linalg.norm(p, axis=1).max()
        order = fpsample.fps_sampling(p.astype(np.float32), num_points, start_idx=0).astype(np.int64)
        out[b] = p[order]
    return out


def check_default_domain(path: str | Path) -> None:
    """Raise ValueError naming any node outside the default ONNX domain."""
    import onnx

    model = onnx.load(str(path))
    foreign = sorted({f"{n.op_type} ({n.domain})" for n in model.graph.node if n.domain not in ("", "ai.onnx")})
    if foreign:
        raise ValueError(f"{path}: nodes outside the default ONNX domain: {', '.join(foreign)}")


def check_parity(model: PUNet, path: str | Path, *, seed: int = 0, tolerance: float = PARITY_TOLERANCE) -> ParityReport:
    """Compare onnxruntime with torch eager on random patches; raise if over `tolerance`."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst, count = 0.0, 0
    model = model.eval()
    for i, b in enumerate(PARITY_BATCHES):
        x = random_unit_patches(b, model.config.num_points, seed=seed + i)
        got = session.run(None, {"points": x})[0]
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        if got.shape != want.shape:
            raise ValueError(f"onnxruntime output shape {got.shape} differs from torch {want.shape}")
        worst = max(worst, float(np.abs(got - want).max()))
        count += b
    if not worst <= tolerance:
        raise ValueError(f"onnxruntime differs from torch by {worst:.3g} > tolerance {tolerance:g}")
    return ParityReport(worst, tolerance, count)


def export_onnx(model: PUNet, path: str | Path, *, provenance: dict | None = None, metrics: dict | None = None) -> ParityReport:
    """Export `model` to `path` (opset OPSET, dynamic batch, weights inside the file).

    Writes through a temporary file in the same folder, checks the domain and parity,
    then renames; on any failure no file is left at `path`.
    """
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.onnx")
    os.close(fd)
    try:
        example = torch.from_numpy(random_unit_patches(2, model.config.num_points, seed=0))
        batch = torch.export.Dim("batch", min=1, max=4096)
        # the exporter logs a warning per missing torchvision op; nothing here uses torchvision
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                model,
                (example,),
                tmp,
                input_names=["points"],
                output_names=["upsampled"],
                dynamic_shapes={"xyz": {0: batch}},
                opset_version=OPSET,
                dynamo=True,
                external_data=False,
                verbose=False,
            )
        proto = onnx.load(tmp)
        del proto.metadata_props[:]
        for key, value in build_metadata(model.config, provenance, metrics).items():
            entry = proto.metadata_props.add()
            entry.key = key
            entry.value = json.dumps(value)
        proto.producer_name = "puup-export"
        onnx.save(proto, tmp)
        check_default_domain(tmp)
        report = check_parity(model, tmp)
        publish_file(tmp, path)
        return report
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        data = Path(tmp + ".data")
        if data.exists():
            data.unlink()


def load_checkpoint_model(checkpoint: str | Path) -> tuple[PUNet, dict]:
    """Rebuild a PUNet from a training checkpoint; returns (model, checkpoint dict).

    The file is read as tensors and plain values only (training.checkpoint), so a crafted
    one cannot run code; raises InputError naming the file when it is not a checkpoint.
    """
    ckpt = load_checkpoint(checkpoint)
    config = NetworkConfig.from_dict(ckpt["config"]["network"])
    model = PUNet(config)
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt
