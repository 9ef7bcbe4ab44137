"""The training loop: Adam on fresh 1/r subsets, validation with puup's own pipeline and
metrics, checkpoints with resume, export to ONNX with provenance.

A run lives in ``runs/NAME/``: ``config.json`` (resolved settings), ``log.jsonl`` (one
line per logged step and per validation), ``last.pt`` and ``best.pt`` checkpoints, and
``model.onnx`` exported from ``best.pt`` at the end.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import platform
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from puup import defaults
from training.config import CONFIGS, TrainConfig

# Fraction of the initial learning rate the cosine schedule decays to at the end of a budget.
LR_FLOOR = 0.05
# Steps between log lines (loss averaged over them).
LOG_EVERY = 10
# Points per validation input and output: the PU-GAN test protocol (2048 -> 8192).
VAL_INPUT_POINTS = 2048
# Threads for the exact EMD matching (scipy releases the GIL): 2 halves its time here.
EMD_WORKERS = 2
# Seed of the validation inputs and ground truths (fixed, so scores compare across runs).
VAL_SEED = 1234
# Fraction of training inputs that are farthest-point subsets of the gt (see puup.defaults).
FPS_INPUTS = defaults.TRAIN_FPS_INPUTS


@dataclass
class TrainOptions:
    """What `puup train` was asked to do; `config` names an entry of training.config.CONFIGS."""

    data_dir: Path
    name: str = "default"
    runs_dir: Path = Path("runs")
    config: str = "fast"
    max_minutes: float | None = None
    steps: int | None = None
    resume: bool = False
    seed: int = 0
    device: str = "cpu"
    val_dir: Path | None = None
    val_every: int = 200
    batch_size: int | None = None
    learning_rate: float | None = None
    loss: str | None = None
    repulsion_h: float | None = None
    jitter: float = 0.0
    noise_max: float = 0.0
    noise_fraction: float = 0.5
    val_noise: tuple[float, ...] = ()
    nonuniform: float = 0.0
    fps_inputs: float = FPS_INPUTS
    init: Path | None = None
    patches_per_mesh: int | None = None
    cache_dir: Path | None = None
    threads: int | None = None
    export: bool = True

    def resolved(self) -> TrainConfig:
        if self.config not in CONFIGS:
            raise ValueError(f"unknown config {self.config!r}; choose one of {', '.join(CONFIGS)}")
        cfg = CONFIGS[self.config]
        changes = {
            k: v
            for k, v in (("batch_size", self.batch_size), ("learning_rate", self.learning_rate), ("loss", self.loss),
                         ("repulsion_h", self.repulsion_h))
            if v is not None
        }
        return dataclasses.replace(cfg, **changes)


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    seconds: float
    best: dict = field(default_factory=dict)
    model_path: Path | None = None


class TorchRunner:
    """Duck-types puup.model.Model over a torch PUNet so validation runs the real pipeline."""

    def __init__(self, net, device: str):
        self.net, self.device = net, device
        self.rate = net.config.rate
        self.patch_size = net.config.num_points

    def run(self, patches: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.net(torch.from_numpy(patches).to(self.device)).cpu().numpy()


def make_validation_set(val_dir: Path, *, n_input: int = VAL_INPUT_POINTS, rate: int = 4, seed: int = VAL_SEED,
                        noise: tuple[float, ...] = ()) -> list[dict]:
    """Per val mesh: normalised mesh, Poisson-disk input (n_input) and gt (rate * n_input).

    For each level p in ``noise`` a second item of the mesh has the same input plus Gaussian
    noise of sigma p x the bounding-box diagonal (the noise protocol of bench/upsampling.py);
    its gt stays clean.
    """
    from puup.io import MESH_SUFFIXES, read_mesh
    from puup.sampling import normalise_mesh_vertices, sample_poisson_disk

    items = []
    for i, path in enumerate(sorted(p for p in Path(val_dir).iterdir() if p.suffix.lower() in MESH_SUFFIXES)):
        mesh = read_mesh(path)
        v = normalise_mesh_vertices(mesh.vertices)
        rng = np.random.default_rng([seed, i])
        items.append({
            "name": path.stem, "vertices": v, "faces": mesh.faces,
            "input": sample_poisson_disk(v, mesh.faces, n_input, rng=rng),
            "gt": sample_poisson_disk(v, mesh.faces, rate * n_input, rng=rng),
        })
        diagonal = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
        for p in noise:
            noisy = items[-1]["input"] + np.random.default_rng([seed, i, 1]).normal(0, p * diagonal, items[-1]["input"].shape)
            items.append({**items[-1], "name": f"{path.stem}@{p:g}", "input": noisy})
    return items


def validate(runner, items: list[dict]) -> dict:
    """Mean Chamfer (PU-GAN convention) and point-to-surface distance over the val set."""
    from puup.metrics import chamfer_distance, point_to_surface
    from puup.pipeline import upsample_points

    cds, p2s = [], []
    for item in items:
        pred = upsample_points(item["input"], runner).points
        cds.append(chamfer_distance(pred, item["gt"]))
        p2s.append(float(np.mean(point_to_surface(pred, (item["vertices"], item["faces"])))))
    return {"val_cd": float(np.mean(cds)), "val_p2s": float(np.mean(p2s)), "per_shape_cd": dict(zip((i["name"] for i in items), cds))}


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _data_digest(data_dir: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(Path(data_dir).iterdir()):
        if p.is_file():
            h.update(p.name.encode())
            h.update(str(p.stat().st_size).encode())
    return h.hexdigest()[:16]


def load_onnx_weights(path: Path, cfg: TrainConfig) -> dict:
    """A checkpoint-like dict ``{"model": state_dict, "config", "step"}`` from an exported
    puup model file: its initializers carry the torch parameter names. Reads tensors only
    (no pickle), so an untrusted file cannot run code."""
    import onnx
    from onnx import numpy_helper

    from puup.model import Model

    try:
        info = Model(path, threads=1).info
        graph = onnx.load(str(path)).graph
    except Exception as exc:
        raise ValueError(f"--init {path} is not a puup model file ({exc})") from None
    if info.metadata.get("network") != json.loads(json.dumps(cfg.network.to_dict())):
        raise ValueError(f"--init {path} has a different network than this recipe; use a model of the same --config")
    from training.network import PUNet

    names = set(PUNet(cfg.network).state_dict())
    weights = {t.name: torch.from_numpy(numpy_helper.to_array(t).copy()) for t in graph.initializer if t.name in names}
    if set(weights) != names:
        raise ValueError(f"--init {path} lacks weights {sorted(names - set(weights))[:3]}")
    return {"model": weights, "config": cfg.to_dict(), "step": (info.metadata.get("training") or {}).get("steps")}


def load_init_checkpoint(path: Path, cfg: TrainConfig, *, device: str = "cpu") -> dict:
    """The checkpoint at ``path`` (a ``.pt`` written by train, or an exported ``.onnx``
    model), checked to hold a network of ``cfg``'s shape; raises ValueError naming what differs."""
    if Path(path).suffix.lower() == ".onnx":
        return load_onnx_weights(Path(path), cfg)
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
    except Exception as exc:  # torch raises several types for non-checkpoints
        raise ValueError(f"--init {path} is not a puup training checkpoint ({type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise ValueError(f"--init {path} is not a puup training checkpoint (no model and config)")
    if ckpt["config"].get("network") != cfg.network.to_dict():
        raise ValueError(f"--init {path} has a different network than this recipe; use a checkpoint of the same --config")
    return ckpt


def _lr_at(progress: float, base: float) -> float:
    """Cosine decay from base to LR_FLOOR * base over progress in [0, 1]."""
    p = min(max(progress, 0.0), 1.0)
    return base * (LR_FLOOR + (1 - LR_FLOOR) * 0.5 * (1 + math.cos(math.pi * p)))


def train(opts: TrainOptions, *, on_step: Callable[[int, float, dict], None] | None = None, log: Callable[[str], None] = print) -> TrainResult:
    """Run (or resume) a training run; see the module docstring for what it writes.

    The budget is --steps total steps and/or --max-minutes of this invocation, whichever
    ends first (neither: the config's epochs over the patch set). on_step(step, fraction
    of the budget done, parts) drives a progress bar.
    """
    from training.data import PatchSampler, PatchSettings, SamplerSettings, build_patches
    from training.losses import total_loss
    from training.network import PUNet

    if opts.threads:
        torch.set_num_threads(opts.threads)
    cfg = opts.resolved()
    net_cfg = cfg.network
    run_dir = Path(opts.runs_dir) / opts.name
    last_path = run_dir / "last.pt"
    if run_dir.exists() and any(run_dir.iterdir()) and not opts.resume:
        raise FileExistsError(f"run folder {run_dir} exists; pass --resume to continue it or choose another --name")
    if opts.resume and not last_path.exists():
        raise FileNotFoundError(f"nothing to resume: {last_path} does not exist")
    run_dir.mkdir(parents=True, exist_ok=True)

    settings_kwargs = {"gt_points": cfg.gt_points}
    if opts.patches_per_mesh:
        settings_kwargs["patches_per_mesh"] = opts.patches_per_mesh
    patch_settings = PatchSettings(**settings_kwargs)
    cache_dir = opts.cache_dir or (Path(opts.runs_dir) / ".cache")
    t_data = time.perf_counter()
    patch_set = build_patches(opts.data_dir, patch_settings, cache_dir=cache_dir)
    for skipped in patch_set.skipped:
        log(f"skipped {skipped.path.name}: {skipped.reason}")
    log(f"{len(patch_set.patches)} patches from {opts.data_dir} ({time.perf_counter() - t_data:.1f} s"
        f"{', cached' if patch_set.from_cache else ''})")
    sampler = PatchSampler(
        patch_set.patches,
        SamplerSettings(
            rate=net_cfg.rate, jitter_sigma=opts.jitter, noise_max=opts.noise_max, noise_fraction=opts.noise_fraction,
            nonuniform_fraction=opts.nonuniform, fps_fraction=opts.fps_inputs
        ),
    )
    if net_cfg.num_points != sampler.n_in:
        raise ValueError(f"config {opts.config}: patches give {sampler.n_in} input points, network expects {net_cfg.num_points}")

    torch.manual_seed(opts.seed)
    model = PUNet(net_cfg).to(opts.device)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(opts.seed)
    step, elapsed_before, best = 0, 0.0, {}
    if opts.init is not None and not opts.resume:
        init = load_init_checkpoint(opts.init, cfg, device=opts.device)
        model.load_state_dict(init["model"])
        log(f"initialised from {opts.init} (step {init.get('step')}); optimiser and schedule start fresh")
    if opts.resume:
        ckpt = torch.load(last_path, map_location=opts.device, weights_only=False)
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        rng.bit_generator.state = ckpt["rng"]
        step, elapsed_before, best = ckpt["step"], ckpt["elapsed"], ckpt.get("best", {})
        log(f"resumed {run_dir} at step {step} ({elapsed_before / 60:.1f} min trained)")

    steps_per_epoch = max(1, len(sampler) // cfg.batch_size)
    total_steps = opts.steps if opts.steps is not None else (None if opts.max_minutes else cfg.epochs * steps_per_epoch)
    budget_s = opts.max_minutes * 60 if opts.max_minutes else None

    val_items = make_validation_set(opts.val_dir, rate=net_cfg.rate, noise=tuple(opts.val_noise)) if opts.val_dir else []

    provenance_base = {
        "data": str(opts.data_dir), "data_digest": _data_digest(opts.data_dir), "patches": int(len(sampler)),
        "recipe": opts.config, "config": cfg.to_dict(), "patch_settings": json.loads(patch_settings.to_json()),
        "seed": opts.seed, "device": opts.device, "init": str(opts.init) if opts.init else None, "hardware": f"{platform.machine()} {platform.processor() or ''} "
        f"{torch.get_num_threads()} threads".strip(), "commit": _git_commit(), "torch": torch.__version__,
    }
    (run_dir / "config.json").write_text(json.dumps({"options": {k: str(v) for k, v in vars(opts).items()}, **provenance_base}, indent=2))
    log_file = (run_dir / "log.jsonl").open("a")

    def save(path: Path, elapsed: float) -> None:
        tmp = path.with_suffix(".tmp")
        torch.save({
            "config": cfg.to_dict(), "model": model.state_dict(), "optimizer": optimiser.state_dict(),
            "step": step, "elapsed": elapsed, "rng": rng.bit_generator.state, "best": best,
            "provenance": {**provenance_base, "steps": step, "wall_time_s": round(elapsed, 1)},
            "metrics": {k: v for k, v in best.items() if k != "per_shape_cd"},
        }, tmp)
        tmp.replace(path)

    validated_at = -1

    def run_validation(elapsed: float) -> None:
        nonlocal best, validated_at
        if not val_items or validated_at == step:
            return
        validated_at = step
        model.eval()
        scores = validate(TorchRunner(model, opts.device), val_items)
        model.train()
        log_file.write(json.dumps({"step": step, "elapsed": round(elapsed, 1), **scores}) + "\n")
        log_file.flush()
        log(f"step {step}: val CD {scores['val_cd'] * 1e3:.3f}e-3, P2S {scores['val_p2s'] * 1e3:.3f}e-3")
        if not best or scores["val_cd"] < best["val_cd"]:
            best = {**scores, "step": step}
            save(run_dir / "best.pt", elapsed)

    t0 = time.perf_counter()
    running: dict[str, float] = {}
    model.train()
    while True:
        elapsed_here = time.perf_counter() - t0
        frac_steps = step / total_steps if total_steps else 0.0
        frac_time = elapsed_here / budget_s if budget_s else 0.0
        progress = max(frac_steps, frac_time)
        if (total_steps is not None and step >= total_steps) or (budget_s is not None and elapsed_here >= budget_s):
            break
        for group in optimiser.param_groups:
            group["lr"] = _lr_at(progress, cfg.learning_rate)
        batch = sampler.sample_batch(rng, cfg.batch_size)
        inputs = torch.from_numpy(batch.inputs).to(opts.device)
        gts = torch.from_numpy(batch.gts).to(opts.device)
        pred = model(inputs)
        loss, parts = total_loss(pred, gts, alpha=cfg.alpha, h=cfg.repulsion_h, kind=cfg.loss, workers=EMD_WORKERS)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        step += 1
        for k, v in {"loss": float(loss.detach()), **{k: float(v) for k, v in parts.items()}}.items():
            running[k] = running.get(k, 0.0) + v
        if step % LOG_EVERY == 0:
            avg = {k: v / LOG_EVERY for k, v in running.items()}
            log_file.write(json.dumps({"step": step, "elapsed": round(elapsed_before + elapsed_here, 1), "lr": optimiser.param_groups[0]["lr"], **avg}) + "\n")
            log_file.flush()
            running = {}
        if on_step is not None:
            on_step(step, progress, {"loss": float(loss.detach())})
        if opts.val_every and step % opts.val_every == 0:
            run_validation(elapsed_before + time.perf_counter() - t0)
            save(last_path, elapsed_before + time.perf_counter() - t0)
    elapsed = elapsed_before + time.perf_counter() - t0
    run_validation(elapsed)
    save(last_path, elapsed)
    if not (run_dir / "best.pt").exists():
        save(run_dir / "best.pt", elapsed)
    log_file.close()
    result = TrainResult(run_dir, step, elapsed, best)
    if opts.export:
        from export.onnx_export import export_onnx, load_checkpoint_model

        best_model, ckpt = load_checkpoint_model(run_dir / "best.pt")
        model_path = run_dir / "model.onnx"
        report = export_onnx(best_model, model_path, provenance=ckpt["provenance"], metrics=ckpt["metrics"])
        log(f"exported {model_path} (onnxruntime vs torch max |diff| {report.max_abs_diff:.2g})")
        result.model_path = model_path
    return result
