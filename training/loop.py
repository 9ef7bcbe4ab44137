"""The training loop: Adam on fresh 1/r subsets, validation with puup's own pipeline and
metrics, checkpoints with resume, export to ONNX with provenance.

A run lives in ``runs/NAME/``: ``config.json`` (the full resolved
:class:`training.config.TrainConfig`, the options and the provenance), ``log.jsonl`` (one
line per logged step and per validation), ``last.pt`` and ``best.pt`` checkpoints
(training/checkpoint.py: tensors and plain values, loaded without unpickling code), and
``model.onnx`` exported from ``best.pt`` at the end. Every setting comes from the config.
"""

from __future__ import annotations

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

from puup.errors import InputError
from training.checkpoint import load_checkpoint, save_checkpoint
from training.config import ConfigError, TrainConfig, TrainOptions, ValidationConfig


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


def make_validation_set(val_dir: Path, *, n_input: int = ValidationConfig.val_input_points, rate: int = 4,
                        seed: int = ValidationConfig.val_seed, noise: tuple[float, ...] = (),
                        clean: bool = True) -> list[dict]:
    """Per val mesh: normalised mesh, Poisson-disk input (n_input) and gt (rate * n_input).

    For each level p in ``noise`` a second item of the mesh has the same input plus Gaussian
    noise of sigma p x the bounding-box diagonal (the noise protocol of bench/upsampling.py);
    its gt stays clean. clean=False: the noisy items only.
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
    return items if clean else [item for item in items if "@" in item["name"]]


# Disk size of the validation NUC: PU-Net's smallest (0.2 % of the area).
VAL_NUC_P = 0.002


def validate(runner, items: list[dict], *, nuc_disks: int = 0, seed: int = ValidationConfig.val_seed,
             noisy: bool = False) -> dict:
    """Mean Chamfer (PU-GAN convention) and point-to-surface distance over the val set,
    and with ``nuc_disks`` > 0 the NUC at 0.2 % pooled over it (the same disks every time).
    noisy: runner is a noise-trained model, run as `puup upsample` runs one (its
    ``noisy_model``: on a noisy input, after the noisy path's denoising)."""
    from puup.metrics import chamfer_distance, disk_counts, nuc_from_counts, point_to_surface
    from puup.pipeline import upsample_points

    cds, p2s, counts, sizes = [], [], [], []
    for item in items:
        pred = upsample_points(item["input"], runner, noisy_model=runner if noisy else None).points
        mesh = (item["vertices"], item["faces"])
        cds.append(chamfer_distance(pred, item["gt"]))
        p2s.append(float(np.mean(point_to_surface(pred, mesh))))
        if nuc_disks:
            counts.append(disk_counts(pred, mesh, p_values=(VAL_NUC_P,), n_disks=nuc_disks, seed=seed))
            sizes.append(len(pred))
    scores = {"val_cd": float(np.mean(cds)), "val_p2s": float(np.mean(p2s))}
    if nuc_disks:
        scores["val_nuc"] = float(nuc_from_counts(counts, sizes, (VAL_NUC_P,))[0])
    scores["per_shape_cd"] = {item["name"]: float(cd) for item, cd in zip(items, cds)}
    return scores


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


def _same_network(stored: dict | None, cfg: TrainConfig) -> bool:
    """Whether a network config read from a file (JSON lists or tuples) is ``cfg.network``; settings the
    file predates take their defaults (a file written before ``backbone`` existed is a PointNet++ PU-Net)."""
    from training.config import NetworkConfig

    try:
        stored = NetworkConfig.from_dict(stored or {}).to_dict()
    except (ConfigError, TypeError):
        return False
    return json.loads(json.dumps(stored)) == json.loads(json.dumps(cfg.network.to_dict()))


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
    except Exception as exc:  # noqa: BLE001 - onnx and onnxruntime raise many types for other files
        first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InputError(f"{path} is not a puup model file ({first_line})") from None
    if not _same_network(info.metadata.get("network"), cfg):
        raise ConfigError(f"{{init}} {path} has a different network than this recipe; use a model trained with the same recipe",
                          params=("init",))
    from training.network import PUNet

    names = set(PUNet(cfg.network).state_dict())
    weights = {t.name: torch.from_numpy(numpy_helper.to_array(t).copy()) for t in graph.initializer if t.name in names}
    if set(weights) != names:
        raise InputError(f"{path} lacks weights {sorted(names - set(weights))[:3]}; it is not a PU-Net of this recipe")
    return {"model": weights, "config": cfg.to_dict(), "step": (info.metadata.get("training") or {}).get("steps")}


def load_init_checkpoint(path: Path, cfg: TrainConfig, *, device: str = "cpu") -> dict:
    """The checkpoint at ``path`` (a ``.pt`` written by train, or an exported ``.onnx``
    model), tensors and plain values only, checked to hold a network of ``cfg``'s shape.

    Raises InputError naming the file when it is neither, and ConfigError (parameter
    ``init``) when its network differs from ``cfg.network``.
    """
    if Path(path).suffix.lower() == ".onnx":
        return load_onnx_weights(Path(path), cfg)
    ckpt = load_checkpoint(path, device=device)
    if not _same_network(ckpt["config"]["network"], cfg):
        raise ConfigError(f"{{init}} {path} has a different network than this recipe; use a checkpoint of the same recipe",
                          params=("init",))
    return ckpt


def _lr_at(progress: float, base: float, floor: float) -> float:
    """Cosine decay from base to floor * base over progress in [0, 1]."""
    p = min(max(progress, 0.0), 1.0)
    return base * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p)))


def train(opts: TrainOptions, *, on_step: Callable[[int, float, dict], None] | None = None, log: Callable[[str], None] = print) -> TrainResult:
    """Run (or resume) a training run; see the module docstring for what it writes.

    Every setting comes from ``opts.resolved()`` (raises ConfigError naming a bad one).
    The budget is ``opts.steps`` total steps and/or ``opts.max_minutes`` of this
    invocation, whichever ends first (neither: the schedule's epochs over the patch set).
    on_step(step, fraction of the budget done, parts) drives a progress bar.
    """
    from training.data import PairSampler, PatchSampler, build_denoised_pairs, build_patches
    from training.losses import total_loss
    from training.network import PUNet

    cfg = opts.resolved()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    schedule, loss_cfg, val_cfg = cfg.schedule, cfg.loss, cfg.validation
    run_dir = opts.run_dir
    last_path = run_dir / "last.pt"
    run_dir.mkdir(parents=True, exist_ok=True)

    cache_dir = opts.cache_dir or (Path(opts.runs_dir) / ".cache")
    t_data = time.perf_counter()
    denoised = bool(cfg.denoised.noise)
    if denoised:
        pair_set = build_denoised_pairs(opts.data_dir, cfg.denoised, n_in=cfg.network.num_points, rate=cfg.network.rate,
                                        cache_dir=cache_dir)
        skipped_files = pair_set.skipped
        sampler = PairSampler(pair_set.inputs, pair_set.gts, cfg.sampler)
        what = (f"{len(sampler)} denoised pairs from {int(pair_set.kept.sum())} of {len(pair_set.kept)} noisy clouds "
                "(puup calls the others clean: they would not reach the noisy path)")
    else:
        patch_set = build_patches(opts.data_dir, cfg.patches, cache_dir=cache_dir)
        skipped_files = patch_set.skipped
        sampler = PatchSampler(patch_set.patches, cfg.sampler)
        what = f"{len(sampler)} patches"
    for skipped in skipped_files:
        log(f"skipped {skipped.path.name}: {skipped.reason}")
    log(f"{what} from {opts.data_dir} ({time.perf_counter() - t_data:.1f} s"
        f"{', cached' if (pair_set if denoised else patch_set).from_cache else ''})")

    torch.manual_seed(cfg.seed)
    model = PUNet(cfg.network).to(opts.device)
    optimiser = torch.optim.Adam(model.parameters(), lr=schedule.learning_rate, weight_decay=schedule.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    step, elapsed_before, best = 0, 0.0, {}
    if opts.init is not None and not opts.resume:
        init = load_init_checkpoint(opts.init, cfg, device=opts.device)
        model.load_state_dict(init["model"])
        log(f"initialised from {opts.init} (step {init.get('step')}); optimiser and schedule start fresh")
    if opts.resume:
        ckpt = load_checkpoint(last_path, device=opts.device)
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        rng.bit_generator.state = ckpt["rng"]
        step, elapsed_before, best = ckpt["step"], ckpt["elapsed"], ckpt.get("best", {})
        log(f"resumed {run_dir} at step {step} ({elapsed_before / 60:.1f} min trained)")

    steps_per_epoch = max(1, len(sampler) // schedule.batch_size)
    timed = opts.max_minutes or opts.max_cpu_minutes
    total_steps = opts.steps if opts.steps is not None else (None if timed else schedule.epochs * steps_per_epoch)
    budget_s = opts.max_minutes * 60 if opts.max_minutes else None
    cpu_budget_s = opts.max_cpu_minutes * 60 if opts.max_cpu_minutes else None

    # A run on denoised pairs trains a noise-trained model: it is validated on noisy inputs only, through the noisy
    # path (at the ends of its noise range unless val_noise names levels).
    val_noise = (val_cfg.val_noise or cfg.denoised.noise) if denoised else val_cfg.val_noise
    val_items = make_validation_set(
        opts.val_dir, n_input=val_cfg.val_input_points, rate=cfg.network.rate, seed=val_cfg.val_seed, noise=val_noise,
        clean=not denoised,
    ) if opts.val_dir else []

    # Plain values only (str, int, float, dicts, lists), so checkpoints load with weights_only=True.
    provenance_base = {
        "data": str(opts.data_dir), "data_digest": _data_digest(opts.data_dir), "patches": int(len(sampler)),
        "recipe": opts.recipe, "config": cfg.to_dict(), "seed": cfg.seed, "device": opts.device,
        "init": str(opts.init) if opts.init else None,
        "hardware": f"{platform.machine()} {platform.processor() or ''} {torch.get_num_threads()} threads".strip(),
        "commit": _git_commit(), "torch": str(torch.__version__),
    }
    (run_dir / "config.json").write_text(json.dumps(
        {"config": cfg.to_dict(), "options": opts.to_dict(), "provenance": {k: v for k, v in provenance_base.items() if k != "config"}},
        indent=2,
    ))
    log_file = (run_dir / "log.jsonl").open("a")

    def save(path: Path, elapsed: float) -> None:
        # this checkpoint's own validation: best's for best.pt; for last.pt the one at its step, if it had one
        own = best if path.name == "best.pt" else latest if latest.get("step") == step else {}
        save_checkpoint(path, {
            "config": cfg.to_dict(), "model": model.state_dict(), "optimizer": optimiser.state_dict(),
            "step": step, "elapsed": elapsed, "cpu_elapsed": cpu_total(), "rng": rng.bit_generator.state, "best": best,
            "provenance": {**provenance_base, "steps": step, "wall_time_s": round(elapsed, 1)},
            "metrics": {k: v for k, v in own.items() if k != "per_shape_cd"},
        })

    validated_at = -1
    latest: dict = {}

    def run_validation(elapsed: float) -> None:
        nonlocal best, validated_at, latest
        if not val_items or validated_at == step:
            return
        validated_at = step
        cpu_at = cpu_total()
        model.eval()
        scores = validate(TorchRunner(model, opts.device), val_items, nuc_disks=val_cfg.val_nuc_disks, seed=val_cfg.val_seed,
                          noisy=denoised)
        model.train()
        log_file.write(json.dumps({"step": step, "elapsed": round(elapsed, 1), "cpu": round(cpu_at, 1), **scores}) + "\n")
        log_file.flush()
        nuc = f", NUC {scores['val_nuc']:.3f}" if "val_nuc" in scores else ""
        log(f"step {step}: val CD {scores['val_cd'] * 1e3:.3f}e-3, P2S {scores['val_p2s'] * 1e3:.3f}e-3{nuc}")
        latest = {**scores, "step": step}
        if not best or scores["val_cd"] < best["val_cd"]:
            best = latest
            save(run_dir / "best.pt", elapsed)

    t0 = time.perf_counter()
    cpu0 = time.process_time()
    cpu_before = float(ckpt.get("cpu_elapsed", 0.0)) if opts.resume else 0.0

    def cpu_total() -> float:
        """CPU seconds of the run so far (every invocation, all threads)."""
        return cpu_before + time.process_time() - cpu0

    running: dict[str, float] = {}
    model.train()
    while True:
        elapsed_here = time.perf_counter() - t0
        cpu_here = time.process_time() - cpu0
        frac_steps = step / total_steps if total_steps else 0.0
        frac_time = elapsed_here / budget_s if budget_s else 0.0
        frac_cpu = cpu_here / cpu_budget_s if cpu_budget_s else 0.0
        progress = max(frac_steps, frac_time, frac_cpu)
        if ((total_steps is not None and step >= total_steps) or (budget_s is not None and elapsed_here >= budget_s)
                or (cpu_budget_s is not None and cpu_here >= cpu_budget_s)):
            break
        for group in optimiser.param_groups:
            group["lr"] = _lr_at(progress, schedule.learning_rate, schedule.lr_floor)
        batch = sampler.sample_batch(rng, schedule.batch_size)
        inputs = torch.from_numpy(batch.inputs).to(opts.device)
        gts = torch.from_numpy(batch.gts).to(opts.device)
        pred = model(inputs)
        loss, parts = total_loss(pred, gts, alpha=loss_cfg.alpha, kind=loss_cfg.kind, workers=loss_cfg.emd_workers,
                                 k=loss_cfg.repulsion_neighbours, h=loss_cfg.repulsion_h)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        step += 1
        for k, v in {"loss": float(loss.detach()), **{k: float(v) for k, v in parts.items()}}.items():
            running[k] = running.get(k, 0.0) + v
        if step % schedule.log_every == 0:
            avg = {k: v / schedule.log_every for k, v in running.items()}
            log_file.write(json.dumps({"step": step, "elapsed": round(elapsed_before + elapsed_here, 1), "cpu": round(cpu_total(), 1), "lr": optimiser.param_groups[0]["lr"], **avg}) + "\n")
            log_file.flush()
            running = {}
        if on_step is not None:
            on_step(step, progress, {"loss": float(loss.detach())})
        if val_cfg.val_every and step % val_cfg.val_every == 0:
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
