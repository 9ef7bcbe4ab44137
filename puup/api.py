"""The Python API: what ``puup upsample``, ``reconstruct`` and ``eval`` run, callable from code.

    import puup
    dense = puup.upsample("scan.ply")                 # x4 with the bundled model
    dense.points                                       # (M, 3) float64
    up = puup.Upsampler(threads=2)                     # keeps one onnxruntime session (or engine="openvino")
    for cloud in clouds:                               # numpy arrays or open3d PointClouds
        up.upsample(cloud, rate=4).points
    puup.upsample_file("scan.ply", "scan_x4.ply")      # read, upsample, carry attributes, write

Every command of the CLI parses its flags and makes one call here; nothing in this module
prints. Errors about a parameter are ``InputError`` naming the parameter (``rate must be
...``); the CLI shows the same error with its flag (``--rate must be ...``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from puup import defaults
from puup.errors import InputError

PointsLike = Any
"""A path (str or Path) to a point file, an ``(N, 3)`` array, an ``open3d.geometry.PointCloud``
or a ``puup.io.PointCloud``."""

# Largest integer value of an 8-bit colour channel (open3d stores colours as floats in [0, 1]).
COLOR_MAX = 255.0


@dataclass
class Upsampled:
    """What one upsampling did.

    points: ``(M, 3) float64``, M = ``round(rate * input_points)``; attributes: per-point
    arrays carried from each new point's nearest input point (``colors (M, 3) uint8``,
    ``normals (M, 3) float32``, ``intensity (M,)``; empty with ``carry_attributes=False``);
    passes: one ``PassStats`` per pass of the model; seconds: wall time of the call;
    engine: the inference engine that ran the model (``"onnxruntime"`` or ``"openvino"``);
    noisy_model: the noise-trained model file that ran the first pass (the input was noisy),
    or None when ``model`` ran every pass; noise_ratio, noise_coherence: the input's noise
    estimate (`puup.refine.NoiseEstimate`; None with ``denoise="off"``); tiling: the tiling
    asked for (``"auto"``, ``"balls"`` or ``"cells"``; each pass's ``PassStats.tiling`` says
    which one it ran).
    """

    points: np.ndarray
    attributes: dict
    rate: float
    passes: list
    input_points: int
    dropped_nonfinite: int
    seconds: float
    model: Path
    precision: str
    device: str
    refine: bool
    spread: int
    noise_ratio: float | None = None
    denoise_k: int = 0
    source: Any = field(default=None, repr=False)
    engine: str = defaults.ENGINES[0]
    noisy_model: Path | None = None
    noise_coherence: float | None = None
    tiling: str = "auto"

    @property
    def kept_per_evaluation(self) -> float:
        """Kept outputs per network evaluation over every pass: the passes' input points /
        their patches x patch_points (`puup.pipeline.PassStats.kept_per_evaluation`); 0.0
        without passes."""
        evaluated = sum(p.patches * p.patch_points for p in self.passes)
        return sum(p.n_in for p in self.passes) / evaluated if evaluated else 0.0

    def to_open3d(self):
        """The points (and colours and normals, if carried) as an ``open3d.geometry.PointCloud``."""
        from puup._open3d import import_open3d

        o3d = import_open3d()
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        if "colors" in self.attributes:
            cloud.colors = o3d.utility.Vector3dVector(np.asarray(self.attributes["colors"], np.float64) / COLOR_MAX)
        if "normals" in self.attributes:
            cloud.normals = o3d.utility.Vector3dVector(np.asarray(self.attributes["normals"], np.float64))
        return cloud

    def as_dict(self) -> dict:
        """JSON-ready summary (no arrays), as ``puup upsample --json`` prints it."""
        return {
            "input_points": self.input_points, "dropped_nonfinite": self.dropped_nonfinite,
            "output_points": len(self.points), "rate": self.rate, "model": str(self.model), "precision": self.precision,
            "refine": self.refine, "spread": self.spread if self.refine else 0, "tiling": self.tiling,
            "device": self.device, "engine": self.engine,
            "noise_ratio": self.noise_ratio, "noise_coherence": self.noise_coherence, "denoise_k": self.denoise_k,
            "noisy_model": None if self.noisy_model is None else str(self.noisy_model),
            "seconds": self.seconds, "kept_per_evaluation": self.kept_per_evaluation,
            "passes": [vars(p) for p in self.passes], "attributes": sorted(self.attributes),
        }  # fmt: skip


@dataclass
class UpsampledFile:
    """`Upsampler.upsample_file`'s result: the written ``path`` and the `Upsampled` run."""

    path: Path
    result: Upsampled
    seconds: float

    def as_dict(self) -> dict:
        return {"output": str(self.path), **self.result.as_dict(), "seconds": self.seconds}

    def summary(self, model_rate: int) -> str:
        """``Wrote scan_x4.ply (81,920 points = x4 of 20,480; x4 (164 patches), merged to 81,920; 2.1 s)``."""
        r = self.result
        passes = " then ".join(f"x{model_rate} ({p.patches:,} patches)" for p in r.passes)
        return (f"Wrote {self.path} ({len(r.points):,} points = x{format_rate(r.rate)} of {r.input_points:,}; "
                f"{passes}, merged to {len(r.points):,}; {self.seconds:.1f} s)")


def format_rate(rate: float) -> str:
    """4.0 -> '4', 2.5 -> '2.5' (for file names and summaries)."""
    return f"{rate:g}"


def default_output_path(input_path: str | Path, rate: float) -> Path:
    """``scan.ply`` upsampled x4 -> ``scan_x4.ply`` beside it."""
    input_path = Path(input_path)
    return input_path.with_name(f"{input_path.stem}_x{format_rate(rate)}{input_path.suffix}")


def as_point_cloud(data: PointsLike):
    """Any `PointsLike` as a ``puup.io.PointCloud`` (points ``(N, 3) float64``, non-finite
    rows dropped and counted). Paths are read with ``puup.io.read_points``; open3d clouds
    keep their colours (as uint8) and normals."""
    from puup.io import PointCloud, read_points

    if isinstance(data, (str, Path)):
        return read_points(data)
    if isinstance(data, PointCloud):
        return data
    attributes = {}
    if hasattr(data, "points") and hasattr(data, "has_colors"):  # open3d.geometry.PointCloud
        points = np.asarray(data.points, dtype=np.float64)
        if data.has_colors():
            attributes["colors"] = np.clip(np.rint(np.asarray(data.colors) * COLOR_MAX), 0, COLOR_MAX).astype(np.uint8)
        if data.has_normals():
            attributes["normals"] = np.asarray(data.normals, dtype=np.float32)
    elif isinstance(data, (np.ndarray, list, tuple)) or hasattr(data, "__array__"):
        points = np.asarray(data)
        if points.ndim != 2 or points.shape[1] != 3:
            raise InputError(f"{{points}} must have shape (N, 3), got {points.shape}", params=["points"])
        if not np.issubdtype(points.dtype, np.number) or np.issubdtype(points.dtype, np.complexfloating):
            raise InputError(f"{{points}} must be real numbers, got dtype {points.dtype}", params=["points"])
        points = points.astype(np.float64)
    else:
        raise InputError(
            f"{{points}} must be a path, an (N, 3) array (or nested list) or an open3d PointCloud, got {type(data).__name__}", params=["points"]
        )
    finite = np.isfinite(points).all(axis=1)
    dropped = int((~finite).sum())
    if dropped:
        points = points[finite]
        attributes = {k: v[finite] for k, v in attributes.items()}
    return PointCloud(points=points, attributes=attributes, format="array", n_dropped=dropped)


class Upsampler:
    """PU-Net upsampling with one loaded model: build it once, call it on many clouds.

    model: an ONNX model file [default: the bundled one, or its int8 copy for
    ``precision="int8"``]; precision: ``"fp32"`` or ``"int8"``, checked against the file, or
    ``"bf16"``: an fp32 file in mixed precision (bfloat16 layers, float32 geometry and output layer), with
    ``engine="openvino"`` only [default: the file's own];
    threads: the engine's CPU threads [default: all cores]; device: ``"cpu"`` or ``"cuda"``;
    engine: ``"onnxruntime"`` (the default) or ``"openvino"`` (the openvino extra; fp32 models
    on the CPU, outputs within defaults.ENGINE_TOLERANCE of onnxruntime's; `puup.model.Model`).
    noisy_model: the model run on noisy input (``denoise="auto"``, see
    `puup.pipeline.upsample_points`): ``"auto"`` [default] the bundled noise-trained model
    (`puup.model.default_noisy_model_path` of ``precision``) when ``model`` is None, and none
    when you give your own ``model``; a path: that file; None: ``model`` for every input. It
    is loaded with the same precision, threads, device and engine at the first noisy input
    (`load_noisy_model`) and kept; only its path is checked here.
    """

    def __init__(self, model: str | Path | None = None, *, precision: str | None = None,
                 threads: int | None = None, device: str = "cpu", engine: str = defaults.ENGINES[0],
                 noisy_model: str | Path | None = "auto"):
        from puup.model import Model, check_model_file, default_model_path, default_noisy_model_path

        if precision is not None and precision not in defaults.PRECISIONS:
            raise InputError(f"{{precision}} must be one of {', '.join(defaults.PRECISIONS)}, got {precision!r}",
                             params=["precision"])
        if threads is not None and (not isinstance(threads, (int, np.integer)) or isinstance(threads, bool) or threads < 1):
            raise InputError(f"{{threads}} must be an integer >= 1, got {threads!r}", params=["threads"])
        # Model checks the precision against the file (and bf16 against the engine and the CPU)
        if noisy_model is not None and not isinstance(noisy_model, (str, Path)):
            raise InputError(f"{{noisy_model}} must be a path, 'auto' or None, got {type(noisy_model).__name__}",
                             params=["noisy_model"])
        self.model = Model(model if model is not None else default_model_path(precision or "fp32"), threads=threads,
                           device=device, engine=engine, precision=precision)
        if isinstance(noisy_model, str) and noisy_model == "auto":
            noisy_model = default_noisy_model_path(precision or "fp32") if model is None else None
        # the noisy model's file (None: never one), and the model once `load_noisy_model` has loaded it
        self.noisy_model_path = None if noisy_model is None else check_model_file(noisy_model, param="noisy_model")
        self._noisy_model = None
        self._load_options = {"threads": threads, "device": device, "engine": engine, "precision": precision}

    @property
    def rate(self) -> int:
        """The model's rate per pass."""
        return self.model.rate

    @property
    def info(self):
        """The model file's metadata (`puup.model.ModelInfo`)."""
        return self.model.info

    def load_noisy_model(self):
        """The noisy model (`puup.model.Model`), loaded at the first call and kept; None
        without one. Its errors name ``noisy_model``; its rate is checked by the pipeline."""
        from puup.model import load_model_as

        if self.noisy_model_path is None:
            return None
        if self._noisy_model is None:
            self._noisy_model = load_model_as(self.noisy_model_path, param="noisy_model", **self._load_options)
        return self._noisy_model

    def output_rate(self, *, rate: float | None = None, iters: int | None = None) -> float:
        """The total factor a call with these options gives: ``rate``, or the model's rate ** iters."""
        return float(rate) if rate is not None else float(self.rate ** (iters or 1))

    def check_tiling(self, tiling: str) -> None:
        """InputError naming ``tiling`` unless it is one of ``puup.pipeline.TILINGS`` that this
        model can run (``"cells"`` needs a model that takes wide patches; `puup.pipeline.check_tiling`)."""
        from puup.pipeline import check_tiling

        check_tiling(tiling, self.model)

    def upsample(
        self,
        data: PointsLike,
        *,
        rate: float | None = None,
        iters: int | None = None,
        seed: int = defaults.SEED,
        refine: bool = True,
        spread: int = defaults.SPREAD_ITERS,
        denoise: str | int = "auto",
        carry_attributes: bool = True,
        on_pass: Callable[[int, int, int], None] | None = None,
        on_batch: Callable[[int, int], None] | None = None,
        check_memory: bool = True,
        tiling: str = "auto",
    ) -> Upsampled:
        """Upsample a cloud (see `PointsLike`) by ``rate`` in ``iters`` passes.

        rate: total factor, any real >= 1 [default: model rate ** iters]; iters: passes,
        each feeding the next [default: the fewest reaching rate]; seed: FPS start points,
        same seed same output bit for bit; refine/spread: the refinement after the network
        (puup.pipeline.upsample_pass); denoise: "auto" (a noisy input, as estimated from its
        own local fits, goes to the noisy model, or is denoised first without one), "off", or a
        neighbour count (puup.pipeline.upsample_points);
        carry_attributes: give new points the colours,
        intensity and normals of their nearest input point. on_pass(i, n, n_in) and
        on_batch(done, total) report progress. check_memory: refuse, before any work, a rate
        whose memory estimate exceeds what the machine has (``puup.pipeline.check_memory_for``).
        tiling: how each pass cuts its input into patches: ``"auto"`` (cells from
        defaults.CELL_MIN_POINTS points with a model that takes wide patches, balls below),
        ``"balls"`` or ``"cells"`` (puup.pipeline.upsample_pass).
        """
        from puup.pipeline import carry_attributes as carry, upsample_points

        if not isinstance(spread, (int, np.integer)) or isinstance(spread, bool) or spread < 0:
            raise InputError(f"{{spread}} must be an integer >= 0, got {spread!r}", params=["spread"])
        self.check_tiling(tiling)
        t0 = time.perf_counter()
        cloud = as_point_cloud(data)
        noisy = self.load_noisy_model if self.noisy_model_path is not None else None
        result = upsample_points(cloud.points, self.model, rate=rate, iters=iters, seed=seed, refine=refine, spread=spread,
                                 denoise=denoise, on_pass=on_pass, on_batch=on_batch, check_memory=check_memory,
                                 noisy_model=noisy, tiling=tiling)
        attributes = carry(cloud.points, cloud.attributes, result.points) if carry_attributes else {}
        total = rate if rate is not None else result.rate
        return Upsampled(
            result.points, attributes, float(total), result.passes, len(cloud.points), cloud.n_dropped,
            time.perf_counter() - t0, self.model.path, self.model.precision, self.model.device, refine, spread,
            noise_ratio=None if result.noise is None else float(result.noise.ratio), denoise_k=result.denoise_k,
            source=getattr(cloud, "source", None), engine=self.model.engine,
            noisy_model=self.noisy_model_path if result.noisy else None,
            noise_coherence=None if result.noise is None else float(result.noise.coherence), tiling=tiling,
        )

    def check_output(self, input_path: str | Path, output_path: str | Path | None = None, *, rate: float | None = None,
                     iters: int | None = None, force: bool = False) -> Path:
        """Where `upsample_file` will write, checked before any work (`check_upsample_output`
        with this model's total rate)."""
        return check_upsample_output(input_path, output_path, output_rate=self.output_rate(rate=rate, iters=iters),
                                     force=force)

    def upsample_file(
        self,
        input_path: str | Path,
        output_path: str | Path | None = None,
        *,
        force: bool = False,
        xyz_only: bool = False,
        **options,
    ) -> UpsampledFile:
        """Read a point file, upsample it (options as `upsample`) and write the result.

        output_path: the extension picks the format [default: ``INPUT_x<rate>`` beside
        the input, same format]. The output is written to a temporary file and renamed;
        an existing file is kept unless ``force``. xyz_only: drop colours, intensity and
        normals. Everything that can be checked is checked before reading the points.
        """
        from puup.io import check_point_output, read_points, write_points

        t0 = time.perf_counter()
        out = self.check_output(input_path, output_path, rate=options.get("rate"), iters=options.get("iters"), force=force)
        self.check_tiling(options.get("tiling", "auto"))
        cloud = read_points(input_path)
        # new points stay within the input's extent: a LAS grid that cannot hold it fails now, not after the work
        check_point_output(out, force=force, points=cloud.points, source=cloud.source)
        result = self.upsample(cloud, carry_attributes=not xyz_only, **options)
        written = write_points(out, result.points, attributes=result.attributes, source=cloud.source, force=force)
        return UpsampledFile(written, result, time.perf_counter() - t0)


def check_upsample_output(input_path: str | Path, output_path: str | Path | None = None, *,
                          output_rate: float | None, force: bool = False) -> Path | None:
    """Where upsampling ``input_path`` writes, checked before any work (and before the model
    is read): the input exists and is a point format; the output is a point format, not a
    folder, not an existing file without ``force``, not the input, in an existing folder
    that can be written, with the format's packages installed (``puup.io.check_point_output``).

    output_rate: the total factor, which names the default output ``INPUT_x<rate>``; None
    when it is not known yet (the model's rate ** iters, before the model is loaded): then
    without ``output_path`` everything but that name is checked and None is returned.
    Returns the output path.
    """
    from puup.io import check_point_file, check_point_output, point_format

    input_path = Path(input_path)
    check_point_file(input_path)
    point_format(input_path)
    if output_path is None and output_rate is None:
        # the default output's folder and format are the input's: all but its name is known
        check_point_output(default_output_path(input_path, 1.0), force=True)
        return None
    default_name = default_output_path(input_path, output_rate).name if output_rate is not None else input_path.name
    out = Path(output_path) if output_path is not None else default_output_path(input_path, output_rate)
    if out.is_dir():
        raise InputError(f"{{output}} {out} is a folder; give a file name such as {out / default_name}", params=["output"])
    point_format(out)
    if out.exists() and not force:
        raise InputError(f"{out} exists; pass {{force}} to overwrite or choose another {{output}}", params=["force", "output"])
    if out.exists() and input_path.exists() and out.resolve() == input_path.resolve():
        raise InputError(f"{{output}} {out} is the input file; choose another", params=["output"])
    if not out.parent.is_dir():
        raise InputError(f"{{output}} {out}: folder {out.parent} does not exist; create it first", params=["output"])
    check_point_output(out, force=force)
    return out


def upsample(data: PointsLike, *, model: str | Path | None = None, precision: str | None = None,
             threads: int | None = None, device: str = "cpu", engine: str = defaults.ENGINES[0],
             noisy_model: str | Path | None = "auto", **options) -> Upsampled:
    """Upsample one cloud with a fresh `Upsampler` (its model options, then options as
    `Upsampler.upsample`). For many clouds build one `Upsampler` and call it, so the models load once."""
    return Upsampler(model, precision=precision, threads=threads, device=device, engine=engine,
                     noisy_model=noisy_model).upsample(data, **options)


def upsample_file(input_path: str | Path, output_path: str | Path | None = None, *, model: str | Path | None = None,
                  precision: str | None = None, threads: int | None = None, device: str = "cpu",
                  engine: str = defaults.ENGINES[0], noisy_model: str | Path | None = "auto", **options) -> UpsampledFile:
    """Read, upsample and write one file (options as `Upsampler.upsample_file`)."""
    up = Upsampler(model, precision=precision, threads=threads, device=device, engine=engine, noisy_model=noisy_model)
    return up.upsample_file(input_path, output_path, **options)


def reconstruct(data: PointsLike, output_path: str | Path | None = None, **options):
    """Mesh points: normals, screened Poisson, density trim, small pieces removed.

    A path is read and the mesh written (``puup.meshing.reconstruct_file``: returns a
    ``FileReconstruction`` with the written path; output_path defaults to
    ``INPUT_mesh.ply``); an array or open3d cloud returns a ``Reconstruction`` (vertices,
    faces) without writing, unless output_path is given. Options: normals, depth, scale,
    linear_fit, trim_quantile, orient_k, threads, force (see reconstruct_file).
    """
    from puup.meshing import reconstruct_file, reconstruct_points

    if isinstance(data, (str, Path)):
        return reconstruct_file(data, output_path, **options)
    force = options.pop("force", False)
    normals_mode = options.pop("normals", "estimate")
    cloud = as_point_cloud(data)
    normals = None
    if normals_mode == "keep":
        normals = cloud.attributes.get("normals")
        if normals is None:
            raise InputError("{normals} 'keep' needs points with normals (an open3d cloud with normals)", params=["normals"])
        normals = np.asarray(normals, np.float64)
    result = reconstruct_points(cloud.points, normals=normals, **options)
    if output_path is not None:
        from puup.io import write_mesh

        write_mesh(output_path, result.vertices, result.faces, force=force)
    return result


def evaluate(pred: PointsLike, *, mesh, gt: PointsLike | None = None, **options):
    """Score predicted points against the true surface (``puup.metrics.evaluate``).

    pred, gt: paths or arrays; mesh: a mesh file path, a ``puup.io.Mesh`` or a
    ``(vertices, faces)`` pair. A folder ``pred`` is paired by name with the meshes of
    the folder ``mesh`` (and the points of the folder ``gt``) and pooled
    (``FolderEvaluation``). Options: p_values, n_disks, seed, metric, normalise_mesh.
    """
    from puup import metrics

    if isinstance(pred, (str, Path)) and Path(pred).is_dir():
        if mesh is None or not Path(mesh).is_dir():
            raise InputError(f"{pred} is a folder: give a folder of meshes as {{mesh}}", params=["mesh"])
        return metrics.evaluate_folder(pred, mesh, gt, **options)
    if mesh is None:
        raise InputError(f"give the ground-truth surface of {pred if isinstance(pred, (str, Path)) else 'the points'} with {{mesh}}",
                         params=["mesh"])
    if isinstance(pred, (str, Path)) and isinstance(mesh, (str, Path)) and (gt is None or isinstance(gt, (str, Path))):
        return metrics.evaluate_files(pred, mesh, gt, **options)
    mesh_data = metrics.read_mesh_file(mesh) if isinstance(mesh, (str, Path)) else mesh
    pred_points = as_point_cloud(pred).points
    gt_points = None if gt is None else as_point_cloud(gt).points
    return metrics.evaluate(pred_points, mesh_data, gt_points, **options)
