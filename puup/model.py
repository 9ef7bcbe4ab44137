"""Load a puup ONNX model into an inference engine (onnxruntime, or OpenVINO), validate its
metadata, run batches of patches."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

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
    "wide_patches": dict,
    "row_input": str,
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


def _bundled_model_path(name: str, precision: str) -> Path:
    """The bundled file ``name`` of puup.models, or its int8 copy for ``precision="int8"``
    (``"bf16"`` runs the fp32 file)."""
    if precision not in defaults.PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(defaults.PRECISIONS)}, got {precision!r}")
    path = Path(str(resources.files("puup.models").joinpath(name)))
    return int8_model_path(path) if precision == "int8" else path


def default_model_path(precision: str = "fp32") -> Path:
    """The model bundled with the package, or its int8 copy for ``precision="int8"``
    (about twice as fast on CPU; quality cost in docs/benchmarks.md). ``"bf16"`` runs the
    fp32 file (in mixed precision, `Model`), so it gives the fp32 file's path."""
    return _bundled_model_path(defaults.DEFAULT_MODEL_NAME, precision)


def default_noisy_model_path(precision: str = "fp32") -> Path:
    """The bundled noise-trained model (defaults.NOISY_MODEL_NAME: what `puup upsample` runs
    on noisy input), or its int8 copy for ``precision="int8"``; ``"bf16"`` gives the fp32
    file's path, as `default_model_path` does."""
    return _bundled_model_path(defaults.NOISY_MODEL_NAME, precision)


def check_model_file(path: str | Path, *, param: str = "model") -> Path:
    """``path`` as a Path; InputError naming the parameter ``param`` when it is a folder or
    does not exist (the first checks of `Model`, cheap enough to run before loading)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{{{param}}} {path} is a folder; give an .onnx model file", params=[param])
    if not path.is_file():
        raise InputError(f"{{{param}}} {path} does not exist; check the path", params=[param])
    return path


def load_model_as(path: str | Path, *, param: str, **options) -> "Model":
    """``Model(path, **options)`` for a parameter other than ``model`` (``noisy_model``): its
    InputErrors name ``param`` where they would name ``model``."""
    try:
        return Model(path, **options)
    except InputError as exc:
        raise InputError(exc.template.replace("{model}", "{" + param + "}"),
                         params=[param if p == "model" else p for p in exc.params]) from None


def probe_patch(patch_size: int) -> np.ndarray:
    """The patch every model is run on once when it is loaded: ``(1, patch_size, 3) float32``
    points spread evenly over the unit sphere (a Fibonacci lattice), the same every time."""
    i = np.arange(patch_size, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / patch_size
    r = np.sqrt(1.0 - z * z)
    angle = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(angle), r * np.sin(angle), z], axis=1)[None].astype(np.float32)


def _wide_limits(wide: dict, patch_size: int, path: Path) -> tuple[int, int]:
    """(max points, multiple) of a ``wide_patches`` metadata value; InputError when unusable."""
    limits = (wide.get("max"), wide.get("multiple"), wide.get("scale_points"))
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in limits) or \
            limits[2] != patch_size or limits[0] < patch_size or patch_size % limits[1]:
        raise InputError(f"model {path}: metadata key 'wide_patches' {wide!r} needs integers max >= patch_size, "
                         f"multiple dividing patch_size and scale_points = patch_size ({patch_size}); re-export the model")
    return limits[0], limits[1]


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
    if version not in defaults.METADATA_FORMAT_VERSIONS:
        raise InputError(
            f"model {path}: metadata format version {version} is not supported (this puup reads "
            f"{' and '.join(map(str, defaults.METADATA_FORMAT_VERSIONS))}); upgrade puup or re-export the model"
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
    if precision not in defaults.FILE_PRECISIONS:
        raise InputError(
            f"model {path}: metadata key 'precision' is {precision!r}, not one of {', '.join(defaults.FILE_PRECISIONS)}"
        )
    return ModelInfo(path, meta["rate"], meta["patch_size"], norm, order, meta, precision)


def import_openvino():
    """openvino, or an InputError saying how to install it (``engine="openvino"`` needs the extra)."""
    try:
        import openvino
    except ImportError:
        raise InputError(
            "{engine} openvino needs the openvino package, which is not installed: pip install 'puup[openvino]' "
            "(or leave out {engine} to run the default, onnxruntime)", params=["engine"]
        ) from None
    return openvino


def openvino_has_bf16() -> bool:
    """Whether OpenVINO's CPU plugin computes in bfloat16 on this CPU: its capabilities list
    BF16 (AVX-512 BF16 or AMX). `Model` refuses ``precision="bf16"`` without it."""
    import openvino as ov

    return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


class PrecisionSplit(NamedTuple):
    """An OpenVINO model of a puup network cut into parts run one after another
    (`split_for_bf16`).

    parts: ``(openvino.Model, inference precision)`` in run order, each a part's nodes with
    the tensors it reads from earlier parts as its inputs; sources[k][j]: where input j of
    part k comes from, ``(earlier part, its output index)``, ``(-1, i)`` for the network's
    input i, or None: in the first part, whose inputs are the network's, in order (the points,
    then the rows of a file that has them). The last part's one output is the network's.
    """

    parts: list[tuple[Any, str]]
    sources: list[list[tuple[int, int] | None]]


def _is_weight(node) -> bool:
    """A float Constant of more than one element: a layer's weights or bias (the network's
    scalars, radii and -2 of the distance expansion, have one element)."""
    return (
        node.get_type_name() == "Constant" and node.get_output_element_type(0).is_real()
        and int(np.prod(node.get_output_shape(0))) > 1
    )  # fmt: skip


# Parts of `split_for_bf16`: the geometry and the output layer in float32, the layers with weights between in bf16.
GEOMETRY, FEATURES, OUTPUT_LAYER = 0, 1, 2
PART_PRECISIONS = {GEOMETRY: "f32", FEATURES: "bf16", OUTPUT_LAYER: "f32"}


def split_for_bf16(model) -> PrecisionSplit:
    """Cut ``model`` (an ``openvino.Model`` of a puup network: its inputs, the points and the
    rows of a file that has them; one output) into a float32 geometry part, a bf16 part and a
    float32 output layer.

    A node is a *feature* node when one of its inputs is a weight (`_is_weight`) or another
    feature node, and a *geometry* node otherwise: in a puup network the geometry is the
    ball queries and 3-NN interpolations (pairwise distances, TopK, radius tests, inverse
    distance weights), the gathered xyz offsets from each centroid, the FPS-prefix slices,
    the shapes of the reshapes and the tiled xyz the residual output is added to. The
    *output layer* is the last matrix product with weights and every feature node after it:
    the reconstruction's last layer, which writes the coordinates (or their offsets), its
    bias and the residual add. The other feature nodes (the shared MLPs, max-pools, reducers,
    interpolated features, expansion, reconstruction's first layer) form the bf16 part.
    Each tensor a part reads from another (or from the input) becomes an output of the one
    and an input of the other.

    Why: under OpenVINO's bf16 inference precision every node runs in bfloat16 (8 significant
    bits), the distance products and ball-radius tests included, which moved outputs by up
    to 0.09 (patch radius 1); the plugin's per-node "keep this precision" runtime attribute
    (``DisablePrecisionConversion``) does not survive its own passes, which rebuild the
    distance products as new nodes, so each precision is compiled as a model of its own
    (docs/usage.md, "Precision and device").

    ``model`` is rewired in place (each part's nodes read the new inputs); use the parts
    only. InputError when the output depends on no weight (nothing would run in bf16).
    """
    from openvino import Model as OvModel
    from openvino import op

    ops = model.get_ordered_ops()
    feature: set[str] = set()
    for node in ops:
        if node.get_type_name() in ("Parameter", "Constant", "Result"):
            continue
        if any(_is_weight(s) or s.get_name() in feature for s in (i.get_source_output().get_node() for i in node.inputs())):
            feature.add(node.get_name())
    results = model.get_results()
    if len(results) != 1 or results[0].input_value(0).get_node().get_name() not in feature:
        raise InputError("{precision} bf16: the model's output does not depend on any layer with weights, so nothing "
                         "would run in bf16; use {precision} fp32", params=["precision"])
    part = {name: FEATURES for name in feature}
    products = [n for n in ops if n.get_type_name() == "MatMul" and n.get_name() in feature
                and any(_is_weight(i.get_source_output().get_node()) for i in n.inputs())]
    if products:
        last = {products[-1].get_name()}
        for node in ops:
            if node.get_name() in feature and any(i.get_source_output().get_node().get_name() in last for i in node.inputs()):
                last.add(node.get_name())
        if results[0].input_value(0).get_node().get_name() in last and len(last) < len(feature):
            part.update(dict.fromkeys(last, OUTPUT_LAYER))
    # tensors that cross from one part (or the input) into another: (node name, output index) -> (output, readers)
    crossing: dict[tuple[str, int], tuple[Any, set[int]]] = {}
    for node in ops:
        if node.get_type_name() in ("Parameter", "Constant", "Result"):
            continue
        here = part.get(node.get_name(), GEOMETRY)
        for i in node.inputs():
            out = i.get_source_output()
            src = out.get_node()
            if src.get_type_name() == "Constant":
                continue
            if src.get_type_name() == "Parameter" and here == GEOMETRY:
                continue
            if src.get_type_name() == "Parameter" or part.get(src.get_name(), GEOMETRY) != here:
                crossing.setdefault((src.get_name(), out.get_index()), (out, set()))[1].add(here)
    used = sorted({GEOMETRY, *part.values()})
    outputs: dict[int, list] = {k: [] for k in used}  # each part's crossing tensors, in graph order
    where: dict[tuple[str, int], tuple[int, int] | None] = {}
    inputs = list(model.get_parameters())
    names = [p.get_name() for p in inputs]
    for key, (out, _) in crossing.items():
        if out.get_node().get_type_name() == "Parameter":
            where[key] = (-1, names.index(key[0]))
        else:
            k = part.get(key[0], GEOMETRY)
            where[key] = (used.index(k), len(outputs[k]))
            outputs[k].append(out)
    params: dict[int, list] = {k: [] for k in used}
    sources: dict[int, list] = {k: [] for k in used}
    sources[GEOMETRY] += [None] * len(inputs)
    for key, (out, readers) in crossing.items():
        for k in sorted(readers):
            param = op.Parameter(out.get_element_type(), out.get_partial_shape())
            for target in list(out.get_target_inputs()):
                node = target.get_node()
                if node.get_type_name() != "Result" and part.get(node.get_name(), GEOMETRY) == k:
                    target.replace_source_output(param.output(0))
            params[k].append(param)
            sources[k].append(where[key])
    parts = []
    for k in used:
        ins = inputs if k == GEOMETRY else params[k]
        outs = results if k == used[-1] else outputs[k]
        parts.append((OvModel(outs, ins, f"puup_part{k}"), PART_PRECISIONS[k]))
    return PrecisionSplit(parts, [sources[k] for k in used])


def available_engines() -> list[str]:
    """The engines of defaults.ENGINES whose package is installed (looked up, not imported)."""
    from importlib.util import find_spec

    return [engine for engine in defaults.ENGINES if find_spec(engine) is not None]


def openvino_config(threads: int | None = None, *, precision: str = "f32") -> dict:
    """The CPU plugin settings puup compiles a model with (bench/speed.py changes ``precision`` only).

    precision: the inference precision, an ``openvino.Type`` name. OpenVINO's CPU default is
    bf16 wherever the CPU has it, which moved outputs by up to 0.09 (patch radius 1) here;
    f32 gives onnxruntime's outputs within defaults.ENGINE_TOLERANCE (docs/usage.md, "Engine"). One stream (latency: one batch
    at a time, as the pipeline runs). threads: the plugin's threads [default: its own, all
    cores]; when given, threads are not pinned to cores, since several processes (Dask
    workers) with a few threads each would otherwise be pinned to the same first cores.

    No runtime cache (``CPU_RUNTIME_CACHE_CAPACITY`` 0): the plugin keeps the primitives it
    builds for each new shape, and the set-abstraction levels run on each batch's own count
    of distinct ball slots (training/network.py). With one shape per batch the cache grew by
    2.8 MiB per 2-patch batch (1,074 MiB after 300 batches, 2,694 MiB peak at 1M ×4) and saved
    little time (38.7 against 39.9 ms per cell patch without it). The counts are now padded to
    multiples of DISTINCT_ROWS_MULTIPLE rows, a few shapes only, and the cache still took the
    1M ×4 peak from 1,010 to 1,089 MiB (network 51.3 against 54.3 s, a noisy phase), so it stays off.
    """
    import openvino as ov
    import openvino.properties as props
    import openvino.properties.hint as hints

    config = {hints.inference_precision: getattr(ov.Type, precision), hints.performance_mode: hints.PerformanceMode.LATENCY,
              "CPU_RUNTIME_CACHE_CAPACITY": 0}
    if threads:
        config[props.inference_num_threads] = int(threads)
        config[hints.enable_cpu_pinning] = False
    return config


def every_row(patches: np.ndarray) -> np.ndarray:
    """The row input that asks for every row of ``patches`` (B, P, 3): (B, P) int64, 0..P-1 in each."""
    b, p = patches.shape[:2]
    return np.broadcast_to(np.arange(p, dtype=np.int64), (b, p)).copy()


def rows_of_output(out: np.ndarray, rows: np.ndarray, rate: int) -> np.ndarray:
    """The rows ``rows (B, K)`` of each patch of a whole output ``out (B, rate * P, 3)`` (row j * P + i
    from branch j of input row i), as a row input gives them: (B, rate * K, 3), row j * K + m from
    branch j of input row rows[b, m]."""
    b, k = rows.shape
    whole = out.reshape(b, rate, -1, out.shape[-1])
    picked = whole[np.arange(b)[:, None, None], np.arange(rate)[None, :, None], rows[:, None, :]]
    return picked.reshape(b, rate * k, out.shape[-1])


def _static(dims) -> list[int | None]:
    """A shape as a list: ints for fixed sizes, None for dynamic ones (names, -1, '?')."""
    return [d if isinstance(d, int) and not isinstance(d, bool) and d >= 0 else None for d in dims]


def _openvino_shape(shape) -> list[int | None]:
    """An openvino PartialShape as `_static` writes shapes ([] for an unknown rank)."""
    if shape.rank.is_dynamic:
        return []
    return [d.get_length() if d.is_static else None for d in shape]


class _OnnxruntimeSession:
    """An onnxruntime InferenceSession as `Model` uses it: the file's metadata_props, its
    input and output shapes, and ``run``. onnxruntime compiles when it loads the file.

    The session flushes denormal floats to zero (onnxruntime's ``session.set_denormal_as_zero``:
    1.05-1.12x here, outputs identical to the bit on the example scan's patches, fp32 and
    int8). onnxruntime sets the flag on its pool threads, and on the thread that creates the
    process's first session; threads inherit it from the thread that starts them. So the
    session is created and run on a thread of its own, and the caller's threads (numpy, the
    refinement, the user's own code) keep IEEE denormals."""

    def __init__(self, path: Path, *, threads: int | None, device: str):
        from concurrent.futures import ThreadPoolExecutor

        self.thread = ThreadPoolExecutor(1, thread_name_prefix="puup-onnxruntime")
        self.thread.submit(self._open, path, threads=threads, device=device).result()

    def _open(self, path: Path, *, threads: int | None, device: str) -> None:
        ort = import_onnxruntime()
        providers = ["CPUExecutionProvider"]
        if device == "cuda":
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise InputError(
                    "{device} cuda needs onnxruntime with CUDA (pip uninstall onnxruntime && pip install onnxruntime-gpu) "
                    "and a CUDA GPU; this onnxruntime has " + ", ".join(ort.get_available_providers()), params=["device"]
                )
            providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        options.add_session_config_entry("session.set_denormal_as_zero", "1")  # on this thread only (class docstring)
        if threads:
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), options, providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise InputError(f"{{model}} {path} is not a loadable ONNX model ({self.error_line(exc)})", params=["model"]) from None
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.input_shapes = [_static(i.shape) for i in self.session.get_inputs()]
        outputs = self.session.get_outputs()
        self.output_shape = _static(outputs[0].shape) if outputs else []
        self.output_name = outputs[0].name if outputs else ""
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.input_types = [i.type.removeprefix("tensor(").removesuffix(")") for i in self.session.get_inputs()]
        self.input_name = self.input_names[0] if self.input_names else ""
        self.row_input = ""  # the name of the file's row input, once `Model` has checked it

    @staticmethod
    def error_line(exc: Exception) -> str:
        """The line of an onnxruntime error that says what went wrong (its first)."""
        return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]

    def compile(self, path: Path, *, bf16: bool = False) -> None:
        """Nothing to do: the session was compiled when the file was loaded (``bf16`` is
        OpenVINO's alone; `Model` refuses it here)."""

    def run(self, patches: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """The output for ``patches``; for a file with a row input, at ``rows`` (None: all)."""
        return self.thread.submit(self._run, patches, None, rows).result()

    def _run(self, patches: np.ndarray, options=None, rows: np.ndarray | None = None) -> np.ndarray:
        feed = {self.input_name: patches}
        if self.row_input:
            feed[self.row_input] = every_row(patches) if rows is None else rows
        return self.session.run(None, feed, options)[0]

    def release_memory(self, patch: np.ndarray) -> None:
        """Run ``patch`` once asking the arena to shrink: it keeps the largest working set any run
        has needed (~100 MB for two cell patches) until a run asks it to give that back."""
        options = import_onnxruntime().RunOptions()
        options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
        self.thread.submit(self._run, patch, options).result()


# OpenVINO's element type names as onnxruntime's (tensor(int64) -> "int64" in `_OnnxruntimeSession`)
_OPENVINO_TYPES = {"i64": "int64", "f32": "float", "i32": "int32"}


class _OpenvinoSession:
    """An OpenVINO model as `Model` uses it: read by the ONNX frontend (the metadata_props are
    its ``rt_info["framework"]`` strings, the same that onnxruntime reads), compiled for the
    CPU with `openvino_config` once `Model` has checked them, then run one batch at a time.
    In mixed bf16 (``compile(bf16=True)``) it is the compiled parts of `split_for_bf16`, each
    reading the output tensors of those before it."""

    def __init__(self, path: Path, *, threads: int | None, device: str):
        import_openvino()
        from openvino.frontend import FrontEndManager

        self.threads = threads
        self.compiled = []  # the compiled parts (one, or split_for_bf16's)
        self.parts = None  # in mixed bf16: one (infer request, its sources) per part of split_for_bf16
        try:
            # the ONNX frontend alone: Core.read_model tries every frontend on a file it cannot parse,
            # and TensorFlow's writes parse errors straight to stderr
            frontend = FrontEndManager().load_by_framework("onnx")
            self.model = frontend.convert(frontend.load(str(path)))
        except Exception as exc:  # openvino raises its own exception types
            raise InputError(f"{{model}} {path} is not a loadable ONNX model ({self.error_line(exc)})", params=["model"]) from None
        framework = self.model.get_rt_info()["framework"] if self.model.has_rt_info(["framework"]) else {}
        self.metadata = {str(key): value.astype(str) for key, value in framework.items()}
        self.input_shapes = [_openvino_shape(i.get_partial_shape()) for i in self.model.inputs]
        self.input_names = [i.get_any_name() for i in self.model.inputs]
        self.input_types = [_OPENVINO_TYPES.get(t, t) for t in (i.get_element_type().get_type_name() for i in self.model.inputs)]
        self.row_input = ""  # the name of the file's row input, once `Model` has checked it
        self.output_shape = _openvino_shape(self.model.outputs[0].get_partial_shape()) if self.model.outputs else []
        self.output_name = self.model.outputs[0].get_any_name() if self.model.outputs else ""

    @staticmethod
    def error_line(exc: Exception) -> str:
        """The line of an OpenVINO error that says what went wrong: its last (the first ones
        name the C++ source files that passed it on)."""
        return ([line for line in str(exc).splitlines() if line.strip()] or [type(exc).__name__])[-1].strip()[:160]

    def compile(self, path: Path, *, bf16: bool = False) -> None:
        """Compile for the CPU; a fixed batch size in the file is made dynamic first, since the
        pipeline sends batches of any size up to defaults.BATCH_SIZE. bf16: mixed precision,
        the geometry and the output layer in float32, the other layers with weights in
        bfloat16 (`split_for_bf16`)."""
        import openvino as ov

        shape = self.model.inputs[0].get_partial_shape()
        if shape[0].is_static:
            try:
                self.model.reshape({self.model.inputs[0]: ov.PartialShape([-1, *self.input_shapes[0][1:]])})
            except Exception as exc:  # openvino raises its own exception types
                raise InputError(
                    f"{{model}} {path} has a fixed batch size of {shape[0].get_length()} that OpenVINO cannot make dynamic "
                    f"({self.error_line(exc)}); re-export it with a dynamic batch axis or use {{engine}} onnxruntime",
                    params=["model", "engine"],
                ) from None
        split = split_for_bf16(self.model) if bf16 else PrecisionSplit([(self.model, "f32")], [[None]])
        core = ov.Core()
        try:
            self.compiled = [core.compile_model(m, "CPU", openvino_config(self.threads, precision=p)) for m, p in split.parts]
            requests = [c.create_infer_request() for c in self.compiled]
        except Exception as exc:  # openvino raises its own exception types
            raise InputError(
                f"{{model}} {path} cannot be compiled by OpenVINO ({self.error_line(exc)}); use {{engine}} onnxruntime",
                params=["model", "engine"],
            ) from None
        self.request = requests[0]
        if bf16:
            self.parts = list(zip(requests, split.sources))

    def release_memory(self, patch: np.ndarray) -> None:
        """Each compiled part gives back its intermediate buffers (``CompiledModel.release_memory``);
        the next run allocates them again."""
        for compiled in self.compiled:
            compiled.release_memory()

    def run(self, patches: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """The output for ``patches``; for a file with a row input, at ``rows`` (None: all)."""
        feed = {0: patches}
        if self.row_input:
            feed[1] = every_row(patches) if rows is None else rows
        if self.parts is None:
            return self.request.infer(feed)[0]
        self.request.infer(feed)
        for request, sources in self.parts[1:]:  # earlier parts' output tensors, shared, not copied
            for j, source in enumerate(sources):
                if source is None or source[0] < 0:  # the network's input (`PrecisionSplit`)
                    tensor = self.request.get_input_tensor(0 if source is None else source[1])
                else:
                    tensor = self.parts[source[0]][0].get_output_tensor(source[1])
                request.set_input_tensor(j, tensor)
            request.infer()
        return self.parts[-1][0].get_output_tensor(0).data.copy()


class Model:
    """A puup model file loaded into an inference engine.

    `run(patches)` takes ``(B, patch_size, 3) float32`` normalised, FPS-ordered patches and
    returns ``(B, rate * patch_size, 3) float32``, for any B. engine: ``"onnxruntime"`` (the
    default, always installed) or ``"openvino"`` (the openvino extra: OpenVINO's CPU plugin
    on the same file, in float32; fp32 models only, CPU only). precision: the file's own
    [default], which must then be what the file declares, or ``"bf16"``: an fp32 file in mixed
    precision, engine openvino on a CPU with bfloat16 instructions (`split_for_bf16`; its
    output differences in docs/usage.md, "Precision and device"). With ``probe`` (the default)
    the model is run once on `probe_patch` when loaded; an output of another shape or dtype,
    or with NaN or inf, is an InputError naming the model (and `run` checks every batch the
    same way).
    """

    def __init__(
        self, path: str | Path | None = None, *, threads: int | None = None, device: str = "cpu",
        engine: str = defaults.ENGINES[0], precision: str | None = None, probe: bool = True,
    ):
        self.path = check_model_file(path if path is not None else default_model_path(precision or "fp32"))
        if device not in defaults.DEVICES:
            raise InputError(f"{{device}} must be one of {', '.join(defaults.DEVICES)}, got {device!r}", params=["device"])
        if engine not in defaults.ENGINES:
            import difflib

            close = difflib.get_close_matches(str(engine).lower(), defaults.ENGINES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise InputError(f"{{engine}} must be one of {', '.join(defaults.ENGINES)}, got {engine!r}{hint}", params=["engine"])
        if engine == "openvino" and device != "cpu":
            raise InputError(f"{{engine}} openvino runs on the CPU only, not {{device}} {device}; use {{engine}} onnxruntime "
                             f"for {device}", params=["engine", "device"])
        if precision is not None and precision not in defaults.PRECISIONS:
            raise InputError(f"{{precision}} must be one of {', '.join(defaults.PRECISIONS)}, got {precision!r}",
                             params=["precision"])
        bf16 = precision == "bf16"
        if bf16 and engine != "openvino":
            raise InputError("{precision} bf16 runs on OpenVINO only (onnxruntime's CPU provider has no bfloat16 matrix "
                             "products): add {engine} openvino", params=["precision", "engine"])
        self.device, self.engine = device, engine
        opener = _OpenvinoSession if engine == "openvino" else _OnnxruntimeSession
        self.session = opener(self.path, threads=threads, device=device)
        self.info = parse_metadata(self.session.metadata, self.path)
        shapes = self.session.input_shapes
        self.max_patch_points, self.patch_multiple = self.info.patch_size, self.info.patch_size
        wide = self.info.metadata.get("wide_patches")
        if len(shapes) == 2:
            self._check_row_input()
        if len(shapes) in (1, 2) and shapes[0][-2:] == [None, 3] and wide is not None:
            self.max_patch_points, self.patch_multiple = _wide_limits(wide, self.info.patch_size, self.path)
        elif len(shapes) not in (1, 2) or shapes[0][-2:] != [self.info.patch_size, 3]:
            raise InputError(f"model {self.path}: input {shapes} does not match patch_size={self.info.patch_size}")
        if bf16 and self.info.precision != "fp32":
            raise InputError(f"{{precision}} bf16 runs an fp32 model in mixed precision; {self.path} is {self.info.precision}: "
                             "use the original fp32 file", params=["precision"])
        if precision is not None and not bf16 and precision != self.info.precision:
            hint = f"python -m export.quantize {self.path}" if precision == "int8" else "the original fp32 file"
            raise InputError(f"{{precision}} {precision}: model {self.path} is {self.info.precision}; use {hint}",
                             params=["precision"])
        if bf16 and not openvino_has_bf16():
            raise InputError("{precision} bf16 needs a CPU with bfloat16 instructions (AVX-512 BF16 or AMX), and this one "
                             "has none that OpenVINO uses; leave out {precision} to run fp32", params=["precision"])
        # "bf16" for a mixed-precision run, else the file's own precision
        self.precision = "bf16" if bf16 else self.info.precision
        if engine == "openvino" and self.info.precision != "fp32":
            raise InputError(
                f"{{engine}} openvino runs fp32 models only; {self.path} is {self.info.precision} (OpenVINO computes 8-bit "
                "matrix products in float32, so its outputs are not onnxruntime's: up to 3e-3 apart on the bundled int8 "
                "copy); use {engine} onnxruntime for it, or an fp32 model", params=["engine"],
            )
        self.session.compile(self.path, bf16=bf16)
        if probe:
            self._probe()

    def _check_row_input(self) -> None:
        """A second input must be the row input its metadata names ("row_input"): (batch, K) int64."""
        session = self.session
        name, shape, kind = session.input_names[1], session.input_shapes[1], session.input_types[1]
        declared = self.info.metadata.get("row_input")
        if declared != name or len(shape) != 2 or kind != "int64":
            raise InputError(f"model {self.path}: its second input {name!r} ({kind}, {shape}) is not the row input "
                             f"(metadata key 'row_input' {declared!r}: (batch, K) int64); re-export the model")
        session.row_input = name

    @property
    def selects_rows(self) -> bool:
        """Whether the file computes only the rows `run` asks for (a row input: docs/model-format.md);
        without one, `run` computes every row and picks them."""
        return bool(self.session.row_input)

    def _probe(self) -> None:
        """Run the model once on `probe_patch` and check its output against the metadata, so
        a model that breaks its own metadata is named here, not deep in the pipeline."""
        rows = self.info.rate * self.info.patch_size
        declared = self.session.output_shape
        if len(declared) == 3 and isinstance(declared[1], int) and declared[1:] != [rows, 3]:
            raise self._output_error(f"declares output {self.session.output_name!r} of shape {declared}")
        try:
            out = self.session.run(probe_patch(self.patch_size))
        except Exception as exc:  # each engine raises its own exception types
            raise InputError(f"model {self.path} fails on a probe patch ({self.session.error_line(exc)}); "
                             "re-export the model") from None
        self._check_output(out, 1, "a probe patch")

    def _output_error(self, what: str, points: int | None = None) -> InputError:
        info = self.info
        points = points or info.patch_size
        return InputError(
            f"model {self.path} {what}, but its metadata keys 'rate' ({info.rate}) and 'patch_size' "
            f"({info.patch_size}) promise (batch, {info.rate * points}, 3); re-export the model"
        )

    def _check_output(self, out, batch: int, what: str, points: int | None = None) -> None:
        """InputError unless ``out`` is (batch, rate * points, 3) float32 and finite
        (points: the patch width, default patch_size)."""
        out = np.asarray(out)
        points = points or self.patch_size
        if out.shape != (batch, self.info.rate * points, 3):
            raise self._output_error(f"gives an output of shape {out.shape} for {what} of shape ({batch}, {points}, 3)",
                                     points)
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

    @property
    def wide(self) -> bool:
        """Whether this model (file and engine) takes patches wider than patch_size."""
        return self.max_patch_points > self.patch_size

    def release_memory(self) -> None:
        """Give back the working memory the engine kept from its runs (the pipeline calls it after
        a pass's last batch, before a large refinement's peak): onnxruntime's arena held 106 MiB after
        two-patch batches of cell patches and 11 MiB after this, which runs `probe_patch` once (a
        few ms); OpenVINO's compiled parts release their intermediate buffers."""
        self.session.release_memory(probe_patch(self.patch_size))

    def run(self, patches: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """patches: (B, P, 3) float32 -> (B, rate * P, 3) float32. P is patch_size, or for a
        `wide` model any multiple of `patch_multiple` up to `max_patch_points`.

        rows: (B, K) integers in [0, P), or None for all P: only those rows' outputs,
        (B, rate * K, 3), row j * K + m from branch j of input row rows[b, m] (the same values
        as the whole output's row j * P + rows[b, m]). A file with a row input (`selects_rows`)
        computes only those; another computes every row and picks them (`rows_of_output`)."""
        check_shape(patches, ("B", "P" if self.wide else self.patch_size, 3), name="patches")
        points = patches.shape[1]
        if points != self.patch_size and not (points % self.patch_multiple == 0 and points <= self.max_patch_points):
            raise ValueError(f"patches have {points} points; model {self.path} takes {self.patch_size}, or a multiple "
                             f"of {self.patch_multiple} up to {self.max_patch_points}")
        patches = np.ascontiguousarray(patches, dtype=np.float32)
        if rows is not None:
            rows = np.asarray(rows)
            if rows.ndim != 2 or rows.shape[0] != len(patches) or rows.shape[1] < 1 or not np.issubdtype(rows.dtype, np.integer):
                raise ValueError(f"rows must be (B, K) integers with B = {len(patches)} and K >= 1, got {rows.dtype} {rows.shape}")
            if rows.min() < 0 or rows.max() >= points:
                raise ValueError(f"rows must be in [0, {points}), got {rows.min()}..{rows.max()}")
        if rows is not None and self.selects_rows:
            out = self.session.run(patches, np.ascontiguousarray(rows, dtype=np.int64))
            self._check_output(out, len(patches), "a batch of patches", rows.shape[1])
            return out
        out = self.session.run(patches)
        self._check_output(out, len(patches), "a batch of patches", points)
        return out if rows is None else rows_of_output(out, rows, self.rate)
