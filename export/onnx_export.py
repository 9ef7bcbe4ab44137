"""Export a trained PU-Net to a self-describing ONNX file and check it.

The file carries its metadata as JSON values in ``metadata_props`` (see
docs/model-format.md); `puup upsample` needs nothing else. After export every node must
be in the default ONNX domain and onnxruntime must match torch on random patches.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import sys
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
# Widest patch a model with a dynamic point axis is exported for (the ball queries are
# quadratic in it: 8192 points are 256 MiB of distances per patch at the first level).
MAX_PATCH_POINTS = 8192
# Patch widths, in multiples of num_points, the parity check also runs on such a model.
PARITY_WIDTHS = (2,)
# The second input of every export: (batch, K) int64, the rows of each patch whose outputs are wanted
# (`PUNet.forward(rows=...)`; docs/model-format.md). Feeding all rows gives the whole output.
ROW_INPUT = "rows"


def feed(session, points: np.ndarray, rows: np.ndarray | None = None) -> dict:
    """onnxruntime's input dict for ``points`` (B, P, 3) float32 on ``session``: with the file's
    row input, if it has one, set to ``rows`` (B, K) int64 or, for None, every row of each patch."""
    from puup.model import every_row

    names = [i.name for i in session.get_inputs()]
    out = {names[0]: points}
    if ROW_INPUT in names[1:]:
        out[ROW_INPUT] = every_row(points) if rows is None else rows
    return out


def sample_rows(batch: int, points: int, *, seed: int) -> np.ndarray:
    """(batch, K) int64 sorted random rows of each of ``batch`` patches of ``points`` rows
    (K = 3/4 of them, as a cell patch owns ~800 of 1,024), for parity checks."""
    rng = np.random.default_rng(seed)
    k = max(1, 3 * points // 4)
    return np.stack([np.sort(rng.choice(points, k, replace=False)) for _ in range(batch)]).astype(np.int64)


class ParityReport(NamedTuple):
    """Largest absolute difference between onnxruntime and torch, and the tolerance."""

    max_abs_diff: float
    tolerance: float
    patches: int


def build_metadata(config: NetworkConfig, provenance: dict | None = None, metrics: dict | None = None, *,
                   row_input: bool = True) -> dict:
    """The metadata dict written into the model file (each value is JSON-encoded); without
    ``row_input``, that of a file without the row input (format version 1)."""
    layout = "row j * patch_size + i comes from expansion branch j of input point i"
    rows = {"row_input": ROW_INPUT} if row_input else {}
    return {
        "puup_format_version": METADATA_FORMAT_VERSION if row_input else 1,
        "architecture": "PU-Net (Yu et al., CVPR 2018)",
        "precision": "fp32",
        "rate": config.rate,
        "patch_size": config.num_points,
        "input_name": "points",
        "output_name": "upsampled",
        **rows,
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
        "output_layout": layout + (f"; for the {ROW_INPUT!r} input (B, K) int64, row j * K + m from branch j of input "
                                   "point rows[b, m]" if row_input else ""),
        **({"wide_patches": wide_patches(config)} if wide_patches(config) else {}),
        "network": config.to_dict(),
        "training": provenance or {},
        "metrics": metrics or {},
    }


def wide_patches(config: NetworkConfig) -> dict | None:
    """The ``wide_patches`` metadata of a model that takes patches of any multiple of its
    last level divisor (PointNet++ backbones; the PointNet baseline max-pools over the
    whole patch, so a wider patch would change its global feature): None for the others."""
    if config.backbone != "pointnet++":
        return None
    return {
        "multiple": config.level_divisors[-1],
        "max": MAX_PATCH_POINTS,
        "scale_points": config.num_points,
        "description": "the input axis 1 takes any multiple of `multiple` up to `max` points; a patch wider "
        "than patch_size is centred and scaled by its first `scale_points` rows (the points nearest its seed), "
        "so the network reads it at its training scale",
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
    sizes = [(b, model.config.num_points) for b in PARITY_BATCHES]
    if wide_patches(model.config):
        sizes += [(1, w * model.config.num_points) for w in PARITY_WIDTHS]
    selects = ROW_INPUT in [node.name for node in session.get_inputs()]
    for i, (b, n) in enumerate(sizes):
        x = random_unit_patches(b, n, seed=seed + i)
        for rows in (None, sample_rows(b, n, seed=seed + i)) if selects else (None,):  # every row, and some
            got = session.run(None, feed(session, x, rows))[0]
            with torch.no_grad():
                want = model(torch.from_numpy(x), None if rows is None else torch.from_numpy(rows)).numpy()
            if got.shape != want.shape:
                raise ValueError(f"onnxruntime output shape {got.shape} differs from torch {want.shape}")
            worst = max(worst, float(np.abs(got - want).max()))
        count += b
    if not worst <= tolerance:
        raise ValueError(f"onnxruntime differs from torch by {worst:.3g} > tolerance {tolerance:g}")
    return ParityReport(worst, tolerance, count)


@contextlib.contextmanager
def _replayed_on_error(printed: io.StringIO):
    """Write what was captured in ``printed`` to stderr if the block raises."""
    try:
        yield
    except BaseException:
        sys.stderr.write(printed.getvalue())
        raise


def export_onnx(model: PUNet, path: str | Path, *, provenance: dict | None = None, metrics: dict | None = None,
                row_input: bool = True) -> ParityReport:
    """Export `model` to `path` (opset OPSET, dynamic batch, weights inside the file).

    row_input: give the file its second input, ROW_INPUT (format version 2); without it the
    file has the points alone and is what puup read before (version 1), for an older puup.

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
        example_rows = torch.from_numpy(sample_rows(2, model.config.num_points, seed=0))
        batch = torch.export.Dim("batch", min=1, max=4096)
        axes = {0: batch}
        row_axes = {0: batch, 1: torch.export.Dim("rows", min=1, max=MAX_PATCH_POINTS)}
        wide = wide_patches(model.config)
        if wide:  # the point axis too, in multiples of the last level's divisor
            m = wide["multiple"]
            axes[1] = m * torch.export.Dim("patch", min=max(1, 16 // m), max=MAX_PATCH_POINTS // m)
        # the exporter logs a warning per missing torchvision op; nothing here uses torchvision
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)
        # torch.export's first capture fails on the ball queries' data-dependent widths (`_ball_slots`) and prints
        # its partial graph (~75 lines) to stderr before the exporter's next strategy succeeds: kept unless it fails
        printed = io.StringIO()
        with warnings.catch_warnings(), _replayed_on_error(printed), contextlib.redirect_stderr(printed):
            warnings.simplefilter("ignore")
            torch.onnx.export(
                model,
                (example, example_rows) if row_input else (example,),
                tmp,
                input_names=["points", ROW_INPUT] if row_input else ["points"],
                output_names=["upsampled"],
                dynamic_shapes={"xyz": axes, "rows": row_axes} if row_input else {"xyz": axes},
                opset_version=OPSET,
                dynamo=True,
                external_data=False,
                verbose=False,
            )
        proto = onnx.load(tmp)
        for node in proto.graph.node:  # the exporter's per-node notes (stack traces): 0.6 of 3.9 MB, read by nothing
            del node.metadata_props[:]
        del proto.metadata_props[:]
        for key, value in build_metadata(model.config, provenance, metrics, row_input=row_input).items():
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


def load_onnx_model(path: str | Path) -> tuple[PUNet, dict]:
    """Rebuild the PUNet of a puup model file from its ``network`` metadata and its weights
    (the initialisers keep the torch parameter names); returns (model, metadata).

    For re-exporting a released file with the current exporter (``python -m export
    --from-onnx``): the weights are copied exactly, so the network is the same function.
    Raises InputError naming the file if it is not an fp32 puup model.
    """
    import onnx
    from onnx import numpy_helper

    from puup.errors import InputError

    proto = onnx.load(str(path))
    try:
        meta = {p.key: json.loads(p.value) for p in proto.metadata_props}
        config = NetworkConfig.from_dict(meta["network"])
    except (KeyError, ValueError, TypeError) as exc:
        raise InputError(f"{path} is not a puup model file (its network metadata: {exc})") from None
    if meta.get("precision", "fp32") != "fp32":
        raise InputError(f"{path} is a {meta['precision']} copy; re-export its fp32 model, then quantise that")
    model = PUNet(config)
    weights = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    missing = [k for k in model.state_dict() if k not in weights]
    if missing:
        raise InputError(f"{path}: weights {', '.join(missing[:3])} are missing; it was not exported by puup")
    model.load_state_dict({k: torch.from_numpy(weights[k].copy()) for k in model.state_dict()})
    return model.eval(), meta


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
