"""The upsampling pipeline: tile -> normalise -> infer -> refine -> merge, repeated per pass."""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from puup import defaults
from puup.checks import check_points
from puup.errors import InputError
from puup.geometry import denormalise_patches, normalise_patches
from puup.model import Model
from puup.refine import (NoiseEstimate, denoise_neighbours, denoise_points, estimate_noise, is_noisy, noisy_denoise_neighbours,
                         prepare_refinement, refine_candidates, use_kernels)
from puup.tiling import CellTiling, Tiling, assign_owners, extract_cells, extract_patches, merge_patches, order_patch_fps

# Slack when deciding how many x`rate` passes a requested rate needs (4**2 = 16 exactly).
RATE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class PassPlan:
    """One pass: points in, points out (after the FPS merge)."""

    n_in: int
    n_out: int


@dataclass
class PassStats:
    """What one pass did; ``seconds`` is its wall time, split into the stages after it
    (tiling and ownership, patch ordering + network + bookkeeping, refinement: spreading +
    projection + clamping, FPS merge)."""

    n_in: int
    n_out: int
    patches: int
    candidates: int
    mean_coverage: float
    seconds: float
    tiling_s: float = 0.0
    network_s: float = 0.0
    refine_s: float = 0.0
    merge_s: float = 0.0
    # "balls" or "cells" (upsample_pass), and the rows of each patch the network ran on
    tiling: str = "balls"
    patch_points: int = 0

    @property
    def kept_per_evaluation(self) -> float:
        """Kept outputs per network evaluation: input points / (patches x patch_points)."""
        return self.n_in / (self.patches * self.patch_points) if self.patches and self.patch_points else 0.0


@dataclass
class UpsampleResult:
    """``points (M, 3) float64`` and what each pass did; ``noise``: the input's estimated
    noise (refine.NoiseEstimate; None with denoise="off"), ``denoise_k``: the neighbours
    of the denoising fit applied to the input before the first pass (0: none),
    ``denoise_s``: the seconds both took (and loading the noisy model, when it was loaded);
    ``noisy``: whether the first pass ran the noisy model (``upsample_points(noisy_model=...)``)
    instead of the default one."""

    points: np.ndarray
    rate: float
    passes: list[PassStats] = field(default_factory=list)
    noise: NoiseEstimate | None = None
    denoise_k: int = 0
    denoise_s: float = 0.0
    noisy: bool = False


def plan_passes(n: int, model_rate: int, *, rate: float | None = None, iters: int | None = None) -> list[PassPlan]:
    """How many passes and how many points each yields.

    rate: total factor (any real >= 1); default model_rate ** iters (iters default 1).
    iters: number of passes; default the fewest x`model_rate` passes reaching `rate`.
    Every pass but the last keeps model_rate x its input; the last is reduced by FPS to
    exactly round(rate * n). rate 2 -> one x4 pass, FPS to 2n; rate 16 -> two passes.
    """
    if iters is not None and iters < 1:
        raise InputError(f"{{iters}} must be >= 1, got {iters}", params=["iters"])
    if rate is None:
        rate = float(model_rate ** (iters or 1))
    if not math.isfinite(rate) or rate < 1:
        raise InputError(f"{{rate}} must be a number >= 1, got {rate}", params=["rate"])
    needed = max(1, math.ceil(math.log(rate) / math.log(model_rate) - RATE_TOLERANCE))
    if iters is None:
        iters = needed
    elif iters < needed:
        raise InputError(
            f"{{rate}} {rate:g} needs {needed} passes of the model's x{model_rate}, but {{iters}} is {iters}; "
            f"raise {{iters}} to {needed} or leave it out", params=["rate", "iters"]
        )
    plans, current = [], n
    for i in range(iters):
        out = round(rate * n) if i == iters - 1 else current * model_rate
        plans.append(PassPlan(current, out))
        current = out
    return plans


def estimate_memory(plans: list[PassPlan], model_rate: int) -> int:
    """Bytes the passes ``plans`` need beyond the loaded model: defaults.UPSAMPLE_BYTES_PER_CANDIDATE
    per candidate point (``model_rate`` x input points) of the largest pass."""
    return defaults.UPSAMPLE_BYTES_PER_CANDIDATE * max(model_rate * plan.n_in for plan in plans)


def _first_number(path: str, key: str = "") -> int | None:
    """The first integer of a /proc or /sys file (of its ``key`` line, if given); None if absent."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError:
        return None
    words = next((line.split()[1:] for line in lines if line.startswith(key)), []) if key else lines[0].split()[:1]
    return int(words[0]) if words and words[0].isdigit() else None


def available_memory() -> int | None:
    """Bytes this process may still allocate, or None where that is unknown: the kernel's
    MemAvailable (Linux), lowered to what the process's cgroup limit (v2 or v1) and its
    address-space limit (RLIMIT_AS) leave."""
    import resource

    found = []
    available = _first_number("/proc/meminfo", "MemAvailable:")
    if available is not None:
        found.append(available * 1024)
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        cap, used = _first_number(limit), _first_number(usage)
        if cap is not None and used is not None and cap < 2**60:  # v2 writes no limit as "max", v1 as ~2**63
            found.append(max(cap - used, 0))
    soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    size = _first_number("/proc/self/status", "VmSize:")
    if soft != resource.RLIM_INFINITY and size is not None:
        found.append(max(soft - size * 1024, 0))
    return min(found) if found else None


def _gib(n_bytes: float) -> str:
    """1.5 * 2**30 -> '1.5 GiB' (TiB from 1024 GiB)."""
    gib = n_bytes / 2**30
    return f"{gib / 1024:,.1f} TiB" if gib >= 1024 else f"{gib:,.1f} GiB"


def check_memory_for(plans: list[PassPlan], model_rate: int, *, rate: float | None, iters: int | None) -> None:
    """InputError, saying the estimate, when `estimate_memory` exceeds `available_memory`
    (nothing is refused where the available memory is unknown)."""
    need, have = estimate_memory(plans, model_rate), available_memory()
    if have is None or need <= have:
        return
    asked = f"{{rate}} {rate:g}" if rate is not None else (f"{{iters}} {iters}" if iters is not None else "the model's rate")
    params = ["rate"] if rate is not None else (["iters"] if iters is not None else [])
    raise InputError(
        f"{asked} makes {plans[-1].n_out:,} points in {len(plans)} pass{'es' * (len(plans) != 1)} of x{model_rate} "
        f"and needs about {_gib(need)} of memory, but {_gib(have)} is available; ask for fewer points, or pass "
        "{check_memory=False} to start anyway", params=[*params, "check_memory=False"],
    )


TILINGS = ("auto", "balls", "cells")


def fps_prefix(model: Model, patch_points: int) -> int:
    """Rows of a patch that must be in FPS order: the largest centroid set below the whole
    patch (patch_points / the first level divisor above 1, from the model's metadata);
    the rest can follow in any order, and exact FPS costs O(patch_points x prefix)."""
    divisors = [d for d in model.info.metadata.get("network", {}).get("level_divisors", []) if isinstance(d, int) and d > 1]
    return patch_points // min(divisors) if divisors else patch_points


def cell_batch_size(batch_size: int, model: Model) -> int:
    """Cell patches per network call: as many points as ``batch_size`` patches of the
    model's width (per point, two 1,024-point patches ran as fast as eight of 256, and
    8,192 points in one call 1.3x slower)."""
    return max(1, batch_size * model.patch_size // defaults.CELL_PATCH_POINTS)


def check_tiling(tiling: str, model: Model) -> bool:
    """Whether `model` can run cell patches; InputError for an unknown `tiling`, or for
    "cells" with a model that cannot (whatever the cloud's size)."""
    if tiling not in TILINGS:
        raise InputError(f"{{tiling}} must be one of {', '.join(TILINGS)}, got {tiling!r}", params=["tiling"])
    fits = getattr(model, "wide", False) and model.max_patch_points >= defaults.CELL_PATCH_POINTS
    if tiling == "cells" and not fits:
        raise InputError(f"{{tiling}} cells needs a model that takes patches of {defaults.CELL_PATCH_POINTS} points "
                         f"(re-export it with `python -m export --from-onnx`); use {{tiling}} balls", params=["tiling"])
    return fits


def choose_tiling(tiling: str, n: int, model: Model) -> str:
    """The tiling a pass over `n` points runs: "balls" or "cells" (see `upsample_pass`).
    Raises InputError as `check_tiling` does."""
    fits = check_tiling(tiling, model)
    if tiling == "auto":
        return "cells" if fits and n >= defaults.CELL_MIN_POINTS else "balls"
    if tiling == "cells" and n <= defaults.CELL_PATCH_POINTS:
        return "balls"  # one patch holds the whole cloud: nothing to cut
    return tiling


class PassTiles(NamedTuple):
    """How one pass cuts its points (`tile_pass`): ``tiles`` (`tiling.Tiling` or `CellTiling`: rows of each
    patch, coverage), ``owned`` (per patch, a bool mask of the rows whose outputs it keeps),
    ``tiling`` ("balls" or "cells"), and how `prepare_patches` reads each patch: its centre
    and scale from the first ``scale_rows`` rows (None: all of them), and only the first
    ``prefix`` rows in FPS order (None: all)."""

    tiles: Tiling | CellTiling
    owned: list[np.ndarray]
    tiling: str
    scale_rows: int | None
    prefix: int | None


def tile_pass(points: np.ndarray, model: Model, *, tiling: str = "auto", start: int = 0) -> PassTiles:
    """Cut points (N, 3) float64 into the patches one pass runs (`choose_tiling`): cells of
    defaults.CELL_POINTS in patches of defaults.CELL_PATCH_POINTS, each read at the scale of
    its model.patch_size rows nearest the seed; or balls of the model's width from FPS
    seeds starting at row ``start``, each point owned by one of them."""
    tiling = choose_tiling(tiling, len(points), model)
    if tiling == "cells":
        tiles = extract_cells(points, defaults.CELL_PATCH_POINTS, defaults.CELL_POINTS)
        return PassTiles(tiles, tiles.owned, tiling, model.patch_size, fps_prefix(model, defaults.CELL_PATCH_POINTS))
    tiles = extract_patches(points, model.patch_size, start=start)
    return PassTiles(tiles, assign_owners(tiles, len(points)), tiling, None, None)


class NetworkBatch(NamedTuple):
    """Patches as the network gets them (`prepare_patches`): ``points`` (B, P, 3) float32,
    normalised and FPS-ordered; ``orders`` (B,) of (P,) int64, row i of patch b is row
    ``orders[b][i]`` of its tile; ``centres`` (B, 3) and ``scales`` (B,) float64 to undo the
    normalisation (`geometry.denormalise_patches`)."""

    points: np.ndarray
    orders: list[np.ndarray]
    centres: np.ndarray
    scales: np.ndarray


def prepare_patches(points: np.ndarray, rows: np.ndarray, tiles: PassTiles, *, pool=None) -> NetworkBatch:
    """Normalise and order the patches ``rows`` (B, P) int64 (rows of `tile_pass`'s
    ``tiles.patches``) of points (N, 3) float64 for the network. pool: a
    concurrent.futures executor to order the patches on, with the compiled FPS
    (`order_patch_fps(compiled=True)`, the same order); None: one after another, with fpsample."""
    norm = normalise_patches(points[rows], tiles.scale_rows)
    if pool is None:
        orders = [order_patch_fps(p, tiles.prefix) for p in norm.points]
    else:
        orders = list(pool.map(lambda p: order_patch_fps(p, tiles.prefix, compiled=True), norm.points))
    return NetworkBatch(np.stack([p[o] for p, o in zip(norm.points, orders)]), orders, norm.centres, norm.scales)


def owned_rows(owned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows to ask a network for (`Model.run(rows=...)`), from ``owned (B, P)`` bool, the rows
    of each patch whose outputs are kept: ``(rows (B, K) int64, valid (B, K) bool)`` with K the most
    any patch owns (at least 1), each patch's owned rows in order, then its first one repeated
    (row 0 where it owns none), ``valid`` False on those repeats."""
    counts = owned.sum(axis=1)
    k = max(int(counts.max(initial=0)), 1)
    valid = np.arange(k) < counts[:, None]
    rows = np.zeros((len(owned), k), np.int64)
    rows[valid] = np.nonzero(owned)[1]  # row by row, in order
    first = rows[:, :1].copy()
    rows[~valid] = np.broadcast_to(first, rows.shape)[~valid]
    return rows, valid


def _run_patches(points: np.ndarray, model: Model, plan: PassTiles, candidates: np.ndarray, sources: np.ndarray,
                 batch_size: int, pool, on_batch: Callable[[int, int], None] | None) -> int:
    """The network over every patch of ``plan``, ``batch_size`` at a time (`prepare_patches` with
    ``pool``), writing the owned points' outputs into ``candidates`` and the index of the point each
    came from into ``sources``; returns how many rows it wrote. With a pool, the next batch is
    prepared on a thread of its own while the model runs this one: onnxruntime's two threads leave
    a core idle often enough that 600 cell patches took 21.5-22.2 s instead of 22.4-24.4 s."""
    total, r, filled = len(plan.tiles.patches), model.rate, 0
    ahead = None if pool is None else ThreadPoolExecutor(1, thread_name_prefix="puup-prepare")

    def prepare(lo: int) -> tuple[np.ndarray, NetworkBatch]:
        rows = plan.tiles.patches[lo : lo + batch_size]
        return rows, prepare_patches(points, rows, plan, pool=pool)

    try:
        pending = ahead.submit(prepare, 0) if ahead is not None and total else None
        for lo in range(0, total, batch_size):
            rows, batch = prepare(lo) if pending is None else pending.result()
            following = lo + batch_size
            pending = ahead.submit(prepare, following) if ahead is not None and following < total else None
            order = np.stack(batch.orders)  # (b, P)
            owned = np.take_along_axis(plan.owned[lo : lo + len(order)], order, axis=1)  # of the ordered rows
            ordered = np.take_along_axis(rows, order, axis=1)  # the point of each ordered row
            if getattr(model, "selects_rows", False):
                # the network computes the owned rows only (after the levels, which group every row)
                wanted, owned = owned_rows(owned)
                ordered = np.take_along_axis(ordered, wanted, axis=1)
                out = model.run(batch.points, wanted)  # (b, r * K, 3)
            else:
                out = model.run(batch.points)  # (b, r * P, 3)
            out = denormalise_patches(out, batch.centres, batch.scales)
            # output row j * P + i comes from ordered input i (j * K + m from wanted row m); keep the owned ones
            keep = np.tile(owned, r)
            kept = out[keep]
            candidates[filled : filled + len(kept)] = kept
            sources[filled : filled + len(kept)] = np.tile(ordered, r)[keep]
            filled += len(kept)
            if on_batch is not None:
                on_batch(min(following, total), total)
    finally:
        if ahead is not None:
            ahead.shutdown(cancel_futures=True)
    return filled


def upsample_pass(
    points: np.ndarray,
    model: Model,
    n_out: int,
    *,
    batch_size: int = defaults.BATCH_SIZE,
    start: int = 0,
    refine: bool = True,
    spread: int = defaults.SPREAD_ITERS,
    on_batch: Callable[[int, int], None] | None = None,
    tiling: str = "auto",
) -> tuple[np.ndarray, PassStats]:
    """One pass: points (N, 3) float64 -> (n_out, 3) float64.

    tiling: "balls" (`extract_patches`, patches of the model's patch_size), "cells"
    (`extract_cells`, wide patches: a model with ``wide_patches`` and N above
    defaults.CELL_PATCH_POINTS) or "auto": cells for such a model from
    defaults.CELL_MIN_POINTS points, balls otherwise (`choose_tiling`).

    refine: before the FPS merge, refine the network's outputs (`refine.refine_candidates`): project_to_surface
    moves them onto the surface of the input points, `spread` iterations of
    spread_points (0: none) push clumped points apart, a second projection puts
    them back on the surface, and clamp_to_inputs keeps them from reaching past
    the input's tips and rims. on_batch(done, total) is called
    after each batch of patches (progress bars).
    """
    t0 = time.perf_counter()
    r = model.rate
    # what the refinement reads of the input alone, prepared on one thread while the tiling and the network
    # run (onnxruntime's two threads leave a core idle often enough to take most of it; on two threads of its
    # own, or during the network alone, it slowed them more: docs/benchmarks.md)
    background = ThreadPoolExecutor(1, thread_name_prefix="puup-refine") if refine and use_kernels(r * len(points)) else None
    # in a list that the refinement empties, so that the future does not keep the 150 MB for the merge after it
    prepared = None if background is None else background.submit(
        lambda: [prepare_refinement(points, count=r * len(points), spread=spread, workers=1)])
    try:
        return _upsample_pass(points, model, n_out, batch_size=batch_size, start=start, refine=refine, spread=spread,
                              on_batch=on_batch, tiling=tiling, prepared=prepared, t0=t0)
    finally:
        if background is not None:
            background.shutdown(cancel_futures=True)


def _upsample_pass(points: np.ndarray, model: Model, n_out: int, *, batch_size: int, start: int, refine: bool, spread: int,
                   on_batch: Callable[[int, int], None] | None, tiling: str, prepared, t0: float) -> tuple[np.ndarray, PassStats]:
    """`upsample_pass` once its background work has started; prepared: None, or the future of a
    list holding the refinement's `prepare_refinement`."""
    plan = tile_pass(points, model, tiling=tiling, start=start)
    tiles, tiling = plan.tiles, plan.tiling
    if tiling == "cells":
        batch_size = cell_batch_size(batch_size, model)
    t_tiled = time.perf_counter()
    total = len(tiles.patches)
    r = model.rate
    candidates = np.empty((r * len(points), 3), np.float64)
    sources = np.empty(len(candidates), np.int32 if len(points) < 2**31 else np.int64)  # the point each came from
    # where the refinement loads the compiled kernels anyway, the patches of a batch are FPS-ordered on
    # every core (1.2 ms each for a 1,024-point cell patch on one): onnxruntime waits for them
    large = use_kernels(len(candidates))
    pool = ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="puup-fps") if large else None
    try:
        filled = _run_patches(points, model, plan, candidates, sources, batch_size, pool, on_batch)
    finally:
        if pool is not None:
            pool.shutdown()
    release = getattr(model, "release_memory", None)  # a Model's; a stand-in that runs patches may have none
    if release is not None and refine and large:
        release()  # the engine's working memory, before a large refinement's peak (a small one's is no concern)
    if filled != len(candidates):  # every point is owned once, so this is a bug, not bad input
        raise RuntimeError(f"patches gave {filled} candidates for {len(points)} points x {r}; expected {len(candidates)}")
    t_net = time.perf_counter()
    if refine:
        inputs = None if prepared is None else prepared.result().pop()
        candidates = refine_candidates(candidates, points, rate=r, spread=spread, overwrite=True, sources=sources, inputs=inputs)
        del inputs
    t_refined = time.perf_counter()
    merged = candidates if n_out == len(candidates) else merge_patches(candidates, n_out, start=0)
    t_end = time.perf_counter()
    cov = tiles.coverage
    stats = PassStats(
        len(points), n_out, total, len(candidates), float(cov.mean()), t_end - t0,
        tiling_s=t_tiled - t0, network_s=t_net - t_tiled, refine_s=t_refined - t_net, merge_s=t_end - t_refined,
        tiling=tiling, patch_points=int(tiles.patches.shape[1]),
    )
    return merged, stats


def carry_attributes(source: np.ndarray, attributes: dict[str, np.ndarray], points: np.ndarray) -> dict[str, np.ndarray]:
    """Give each new point the attributes of its nearest source point.

    source: (N, 3) float64 input points, attributes: per-point arrays aligned with source
    (colors (N, 3) uint8, intensity (N,), normals (N, 3) ...), points: (M, 3) float64.
    Returns the same keys with (M, ...) arrays of the same dtypes. Nearest-neighbour
    transfer keeps colours and intensities exactly as measured (no blending across an
    edge) and normals from the closest real surface sample.
    """
    if not attributes:
        return {}
    from scipy.spatial import cKDTree

    nearest = cKDTree(source).query(points, k=1)[1]
    return {name: np.asarray(values)[nearest] for name, values in attributes.items()}


def load_noisy_model(noisy_model: Model | Callable[[], Model], model: Model) -> Model:
    """The noisy model `upsample_points` runs (``noisy_model``, or what calling it returns),
    checked against ``model``: InputError unless its rate is ``model``'s, since the passes
    are planned with that rate."""
    net = noisy_model() if callable(noisy_model) else noisy_model
    if net.rate != model.rate:
        raise InputError(
            f"{{noisy_model}} {getattr(net, 'path', '')} upsamples x{net.rate} per pass, but {{model}} "
            f"{getattr(model, 'path', '')} x{model.rate}; give a noise-trained model of the same rate, or "
            "{noisy_model=None} to run the model alone", params=["noisy_model", "model", "noisy_model=None"],
        )
    return net


def upsample_points(
    points: np.ndarray,
    model: Model,
    *,
    rate: float | None = None,
    iters: int | None = None,
    seed: int = defaults.SEED,
    batch_size: int = defaults.BATCH_SIZE,
    refine: bool = True,
    spread: int = defaults.SPREAD_ITERS,
    denoise: str | int = "auto",
    on_pass: Callable[[int, int, int], None] | None = None,
    on_batch: Callable[[int, int], None] | None = None,
    check_memory: bool = True,
    noisy_model: Model | Callable[[], Model] | None = None,
    tiling: str = "auto",
) -> UpsampleResult:
    """Upsample `points` (N, 3) float64 by `rate` in `iters` passes (see plan_passes).

    seed picks the first FPS seed of each pass, so the same input, seed and model give
    the same output bit for bit. refine, spread: see upsample_pass. denoise: "auto"
    estimates the input's noise (refine.estimate_noise) and, when refine.is_noisy says
    it is noisy (ratio above defaults.NOISE_THRESHOLD, moves not coherent), moves the input onto wider local fits first
    (refine.denoise_points with refine.denoise_neighbours' k); "off" never; an int k
    always denoises with k neighbours. noisy_model: a model trained on noisy patches, or a
    zero-argument callable returning one (called only when an input needs it, so it loads
    lazily), or None. Under denoise="auto" only, when refine.is_noisy and noisy_model is
    given, the first pass runs noisy_model on the input denoised with
    refine.noisy_denoise_neighbours' k and moves of at most defaults.NOISY_DENOISE_MOVE_SIGMAS
    noise sigmas; later passes see puup's own output and run `model`. Its rate must be
    `model`'s (InputError when it is loaded). Without it, or with denoise "off" or an int,
    the output is the same bit for bit as with noisy_model=None. on_pass(i, n_passes, n_patches_estimate)
    announces each pass. check_memory: before the first pass, refuse work whose memory
    estimate (`estimate_memory`) exceeds what the machine has available (see
    `check_memory_for`). tiling: how each pass cuts its input into patches ("auto",
    "balls" or "cells": see upsample_pass). Raises InputError for fewer than
    defaults.MIN_POINTS points.
    """
    check_points(points)
    n = len(points)
    check_tiling(tiling, model)  # an unknown name, or cells with a model that cannot, fails before any work
    if n < defaults.MIN_POINTS:
        raise InputError(f"the cloud has {n} finite points; puup needs at least {defaults.MIN_POINTS}")
    if np.ptp(points, axis=0).max() <= defaults.MIN_PATCH_RADIUS:
        raise InputError("all points are at one location; there is no surface to upsample")
    if denoise not in ("auto", "off") and (isinstance(denoise, bool) or not isinstance(denoise, (int, np.integer))
                                           or not 6 <= denoise < n):
        raise InputError(f"{{denoise}} must be auto, off or a neighbour count in [6, {n - 1}], got {denoise!r}",
                         params=["denoise"])
    plans = plan_passes(n, model.rate, rate=rate, iters=iters)
    if check_memory:
        check_memory_for(plans, model.rate, rate=rate, iters=iters)
    if noisy_model is not None and not callable(noisy_model) and not hasattr(noisy_model, "run"):
        raise InputError(f"{{noisy_model}} must be a Model, a function returning one, or None, got {type(noisy_model).__name__}",
                         params=["noisy_model"])
    rng = np.random.default_rng(seed)
    result = UpsampleResult(points, float(rate if rate is not None else plans[-1].n_out / n))
    current = points
    first_model = model
    if denoise != "off" and (n >= defaults.NOISE_MIN_POINTS if denoise == "auto" else n > defaults.NOISE_NEIGHBOURS):
        t0 = time.perf_counter()
        result.noise = estimate_noise(points)
        move_sigmas = defaults.DENOISE_MOVE_SIGMAS
        if denoise != "auto":
            result.denoise_k = int(denoise)
        elif noisy_model is not None and is_noisy(result.noise):
            first_model = load_noisy_model(noisy_model, model)
            result.noisy = True
            result.denoise_k = noisy_denoise_neighbours(result.noise)
            move_sigmas = defaults.NOISY_DENOISE_MOVE_SIGMAS
        else:
            result.denoise_k = denoise_neighbours(result.noise)
        if result.denoise_k:
            current = denoise_points(points, k=min(result.denoise_k, n - 1), sigma=result.noise.sigma, move_sigmas=move_sigmas)
        result.denoise_s = time.perf_counter() - t0
    for i, plan in enumerate(plans):
        if on_pass is not None:
            on_pass(i, len(plans), plan.n_in)
        start = int(rng.integers(len(current)))
        net = first_model if i == 0 else model
        current, stats = upsample_pass(current, net, plan.n_out, batch_size=batch_size, start=start, refine=refine, spread=spread,
                                       on_batch=on_batch, tiling=tiling)
        result.passes.append(stats)
    result.points = current
    return result
