"""Load a puup ONNX model, validate its metadata, run batches of patches."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from puup import defaults
from puup.checks import check_shape
from puup.errors import InputError

# Keys every model file must carry, and the JSON type of each.
REQUIRED_KEYS = {
    "puup_format_version": int,
    "rate": int,
    "patch_size": int,
    "normalisation": dict,
    "input_ordering": dict,
    "network": dict,
}


# Keys a model file may carry, with the JSON type each must have when present (puup info
# shows them; a wrong type is named instead of failing while they are displayed).
OPTIONAL_KEYS = {
    "architecture": str,
    "precision": str,
    "training": dict,
    "metrics": dict,
}


@dataclass(frozen=True)
class ModelInfo:
    """What a model file says about itself (its `metadata_props`, decoded)."""

    path: Path
    rate: int
    patch_size: int
    normalisation: str
    input_ordering: str
    metadata: dict
    precision: str = "fp32"


def import_onnxruntime():
    """onnxruntime, with its usage telemetry off (unless ORT_DISABLE_TELEMETRY is already set):
    onnxruntime >= 1.2x starts it on import and, when HOME cannot be written, prints a
    warning ('Failed to persist telemetry device ID') on stderr before any line of puup's."""
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
    import onnxruntime

    return onnxruntime


def int8_model_path(path: str | Path) -> Path:
    """Where the int8 copy of a model lives (export/quantize.py): ``m.onnx`` -> ``m_int8.onnx``."""
    path = Path(path)
    return path.with_name(f"{path.stem}_int8{path.suffix}")


def default_model_path(precision: str = "fp32") -> Path:
    """The model bundled with the package, or its int8 copy for ``precision="int8"``
    (about twice as fast on CPU; quality cost in docs/benchmarks.md)."""
    if precision not in defaults.PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(defaults.PRECISIONS)}, got {precision!r}")
    path = Path(str(resources.files("puup.models").joinpath(defaults.DEFAULT_MODEL_NAME)))
    return path if precision == "fp32" else int8_model_path(path)


def probe_patch(patch_size: int) -> np.ndarray:
    """The patch every model is run on once when it is loaded: ``(1, patch_size, 3) float32``
    points spread evenly over the unit sphere (a Fibonacci lattice), the same every time."""
    i = np.arange(patch_size, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / patch_size
    r = np.sqrt(1.0 - z * z)
    angle = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(angle), r * np.sin(angle), z], axis=1)[None].astype(np.float32)


def parse_metadata(props: dict[str, str], path: Path) -> ModelInfo:
    """Decode and validate metadata_props; InputError names the first bad key."""
    meta = {}
    for key, raw in props.items():
        try:
            meta[key] = json.loads(raw)
        except json.JSONDecodeError:
            raise InputError(f"model {path}: metadata key {key!r} is not valid JSON; re-export the model") from None
    for key, kind in REQUIRED_KEYS.items():
        if key not in meta:
            raise InputError(f"model {path}: metadata key {key!r} is missing; export it with `python -m export`")
        if not isinstance(meta[key], kind) or isinstance(meta[key], bool):
            raise InputError(f"model {path}: metadata key {key!r} should be {kind.__name__}, got {meta[key]!r}")
    for key, kind in OPTIONAL_KEYS.items():
        if key in meta and not isinstance(meta[key], kind):
            raise InputError(f"model {path}: metadata key {key!r} should be {kind.__name__}, got {meta[key]!r}")
    version = meta["puup_format_version"]
    if version != defaults.METADATA_FORMAT_VERSION:
        raise InputError(
            f"model {path}: metadata format version {version} is not supported (this puup reads "
            f"{defaults.METADATA_FORMAT_VERSION}); upgrade puup or re-export the model"
        )
    norm = meta["normalisation"].get("type")
    if norm != "unit_sphere":
        raise InputError(f"model {path}: metadata key 'normalisation' has unknown type {norm!r}")
    order = meta["input_ordering"].get("type")
    if order != "fps_prefix":
        raise InputError(f"model {path}: metadata key 'input_ordering' has unknown type {order!r}")
    if meta["rate"] < 2 or meta["patch_size"] < 8:
        raise InputError(f"model {path}: metadata rate={meta['rate']} patch_size={meta['patch_size']} are not usable")
    precision = meta.get("precision", "fp32")
    if precision not in defaults.PRECISIONS:
        raise InputError(f"model {path}: metadata key 'precision' is {precision!r}, not one of {', '.join(defaults.PRECISIONS)}")
    return ModelInfo(path, meta["rate"], meta["patch_size"], norm, order, meta, precision)


class Model:
    """An onnxruntime session over a puup model file.

    `run(patches)` takes ``(B, patch_size, 3) float32`` normalised, FPS-ordered patches and
    returns ``(B, rate * patch_size, 3) float32``. With ``probe`` (the default) the model
    is run once on `probe_patch` when loaded; an output of another shape or dtype, or with
    NaN or inf, is an InputError naming the model (and `run` checks every batch the same way).
    """

    def __init__(
        self, path: str | Path | None = None, *, threads: int | None = None, device: str = "cpu", probe: bool = True
    ):
        ort = import_onnxruntime()
        self.path = Path(path) if path is not None else default_model_path()
        if self.path.is_dir():
            raise InputError(f"{{model}} {self.path} is a folder; give an .onnx model file", params=["model"])
        if not self.path.is_file():
            raise InputError(f"{{model}} {self.path} does not exist; check the path", params=["model"])
        if device not in defaults.DEVICES:
            raise InputError(f"{{device}} must be one of {', '.join(defaults.DEVICES)}, got {device!r}", params=["device"])
        providers = ["CPUExecutionProvider"]
        if device == "cuda":
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise InputError(
                    "{device} cuda needs onnxruntime with CUDA (pip uninstall onnxruntime && pip install onnxruntime-gpu) "
                    "and a CUDA GPU; this onnxruntime has " + ", ".join(ort.get_available_providers()), params=["device"]
                )
            providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
        self.device = device
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        if threads:
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"{{model}} {self.path} is not a loadable ONNX model ({first[:160]})", params=["model"]) from None
        props = self.session.get_modelmeta().custom_metadata_map
        self.info = parse_metadata(dict(props), self.path)
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or inputs[0].shape[-2:] != [self.info.patch_size, 3]:
            raise InputError(
                f"model {self.path}: input {[i.shape for i in inputs]} does not match patch_size={self.info.patch_size}"
            )
        self.input_name = inputs[0].name
        if probe:
            self._probe()

    def _probe(self) -> None:
        """Run the model once on `probe_patch` and check its output against the metadata, so
        a model that breaks its own metadata is named here, not deep in the pipeline."""
        outputs = self.session.get_outputs()
        rows = self.info.rate * self.info.patch_size
        declared = outputs[0].shape if outputs else []
        if len(declared) == 3 and isinstance(declared[1], int) and declared[1:] != [rows, 3]:
            raise self._output_error(f"declares output {outputs[0].name!r} of shape {declared}")
        try:
            out = self.session.run(None, {self.input_name: probe_patch(self.patch_size)})
        except Exception as exc:  # onnxruntime raises its own exception types
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise InputError(f"model {self.path} fails on a probe patch ({first[:160]}); re-export the model") from None
        self._check_output(out[0], 1, "a probe patch")

    def _output_error(self, what: str) -> InputError:
        info = self.info
        return InputError(
            f"model {self.path} {what}, but its metadata keys 'rate' ({info.rate}) and 'patch_size' "
            f"({info.patch_size}) promise (batch, {info.rate * info.patch_size}, 3); re-export the model"
        )

    def _check_output(self, out, batch: int, what: str) -> None:
        """InputError unless ``out`` is (batch, rate * patch_size, 3) float32 and finite."""
        out = np.asarray(out)
        if out.shape != (batch, self.info.rate * self.info.patch_size, 3):
            raise self._output_error(f"gives an output of shape {out.shape} for {what} of shape ({batch}, {self.patch_size}, 3)")
        if out.dtype != np.float32:
            raise InputError(f"model {self.path} gives {out.dtype} output for {what}; a puup model outputs float32")
        bad = int(out.size - np.count_nonzero(np.isfinite(out)))
        if bad:
            raise InputError(
                f"model {self.path} gives {bad:,} NaN or infinite values for {what}; the model is broken, "
                "re-export or retrain it"
            )

    @property
    def rate(self) -> int:
        return self.info.rate

    @property
    def patch_size(self) -> int:
        return self.info.patch_size

    def run(self, patches: np.ndarray) -> np.ndarray:
        """patches: (B, patch_size, 3) float32 -> (B, rate * patch_size, 3) float32."""
        check_shape(patches, ("B", self.patch_size, 3), name="patches")
        out = self.session.run(None, {self.input_name: np.ascontiguousarray(patches, dtype=np.float32)})[0]
        self._check_output(out, len(patches), "a batch of patches")
        return out
