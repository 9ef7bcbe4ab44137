"""Where noisy input loses quality (issue 12): puup's pipeline stage by stage, and refinement variants.

    python bench/noise_stages.py [--split train] [--shapes arm,spot] [--noise 0.005,0.01]
                                 [--variants raw,denoised,...] [--disks 300] [--out FILE.json]

Protocol A of bench/upsampling.py (2048 Poisson-disk points -> 8192, the same inputs, ground
truth and noise draws, seed 0), the bundled model, scored with bench/upsampling.py's metrics
(CD, HD, P2S ×10⁻³, NUC pooled over shapes). The input is denoised as `puup upsample` does
(`--denoise auto`), the network runs once per shape and noise level, and every variant starts
from the same network outputs. Variants:

- stages of the default pipeline: ``raw`` (the noisy input itself), ``denoised`` (after the
  denoising), ``network`` (its outputs), ``projected`` (after the first projection), ``spread``
  (after the spreading), ``default`` (the whole refinement: second projection and clamp);
- refinement variants, used only on noisy input (clean input runs ``default``):
  ``wide`` (both projections fit to the denoising's k neighbours, residual gate 1.0),
  ``post`` (the default, then the output denoised onto fits of 2k of its own points),
  ``wide-post`` (both), ``tangentN`` (N spreading steps whose moves keep only their part in the
  tangent plane of k-neighbour normals), ``spreadN`` (N spreading steps instead of 4).
``--gate W`` keeps a denoising move only where it climbs the noisy input's density (kernel
width W noise sigmas), before the network runs; ``--coherence T`` refuses a denoising move
when the moves of its K nearest input points (``--coherence-k``, 6) have a mean cosine above T,
or cuts it to S noise sigmas (``--coherent-move``, 0).

Prints one markdown table per noise level; stderr: one line per shape and variant. The numbers
in docs/benchmarks.md ("Noisy input stage by stage") come from ``--split train`` (ten train
meshes, and all 42 for one gate setting) and ``--split val``; never choose anything on
``--split test``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import upsampling as U
from common import list_meshes, select_shapes
from puup import defaults, metrics
from puup.io import read_mesh
from puup.model import Model, default_model_path
from puup.pipeline import upsample_pass
from puup.refine import (clamp_to_inputs, denoise_neighbours, denoise_points, estimate_noise, project_to_surface,
                          refine_candidates, spread_points)
from puup.sampling import normalise_mesh_vertices

RATE = 4
STAGES = ("raw", "denoised", "network", "projected", "spread", "default")
VARIANTS = ("wide", "post", "wide-post", "tangent4", "tangent8", "spread1", "spread8")


def _normals(points: np.ndarray, k: int) -> np.ndarray:
    """(N, 3) unit PCA normals of each point's k nearest neighbours (itself included)."""
    from scipy.spatial import cKDTree

    nb = cKDTree(points).query(points, k=k + 1)[1]
    rel = points[nb] - points[nb].mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", rel, rel))[1][:, :, 0]


def density_gate(raw: np.ndarray, denoised: np.ndarray, width: float, k: int = 16) -> np.ndarray:
    """Keep a denoising move only where the noisy input's density (Gaussian kernel of
    ``width``, over the ``k`` nearest other input points) at the new position is at least
    that at the old one; (N, 3) float64. Tried for thin parts, not adopted (docs/benchmarks.md)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(raw)

    def density(x):
        d, i = tree.query(x, k=k + 1)
        w = np.exp(-0.5 * (d / width) ** 2)
        w[i == np.arange(len(x))[:, None]] = 0.0  # not the point itself
        return w.sum(axis=1)

    keep = density(denoised) >= density(raw)
    return np.where(keep[:, None], denoised, raw)


def coherence_gate(raw: np.ndarray, denoised: np.ndarray, threshold: float, k: int = 6, clip: float = 0.0) -> np.ndarray:
    """Refuse a denoising move when the moves of the point's ``k`` nearest input points go the
    same way (mean cosine of the move directions above ``threshold``): noise moves
    neighbours independently, while a fit across both sides of a thin part, or one that
    flattens a curved patch, moves them together. A refused move is cut to length ``clip``
    (0: the point stays). (N, 3) float64. A lead for issue 12, not used by puup, which
    uses the same cosines once per cloud instead (`puup.refine.is_noisy`; docs/benchmarks.md)."""
    from scipy.spatial import cKDTree

    move = denoised - raw
    length = np.linalg.norm(move, axis=1)
    unit = move / np.maximum(length, np.finfo(float).tiny)[:, None]
    neighbours = cKDTree(raw).query(raw, k=k + 1)[1][:, 1:]
    cosine = np.einsum("nc,nkc->nk", unit, unit[neighbours]).mean(axis=1)
    keep = (cosine <= threshold) | (length <= clip)
    cut = raw + move * (clip / np.maximum(length, np.finfo(float).tiny))[:, None]
    return np.where(keep[:, None], denoised, cut)


def refine(variant: str, raw: np.ndarray, points: np.ndarray, candidates: np.ndarray, sigma: float, k: int) -> np.ndarray:
    """The points one variant returns. raw: the noisy input; points: what the network saw
    (denoised); candidates: the network's outputs; sigma, k: the denoising's noise and
    neighbours (k = 0: the input was not denoised)."""
    def default_from(c):
        return clamp_to_inputs(project_to_surface(c, points), points)

    def spread(iters=defaults.SPREAD_ITERS):
        return spread_points(project_to_surface(candidates, points), points, rate=RATE, iters=iters)

    if variant == "raw":
        return raw
    if variant == "denoised":
        return points
    if variant == "network":
        return candidates
    if variant == "projected":
        return project_to_surface(candidates, points)
    if variant == "spread":
        return spread()
    if variant == "default" or k == 0:
        return refine_candidates(candidates, points, rate=RATE)  # what upsample_pass runs
    wide_k = min(max(defaults.REFINE_NEIGHBOURS, k), len(points))
    if variant in ("wide", "wide-post"):
        c = spread_points(project_to_surface(candidates, points, k=wide_k, max_residual=1.0), points, rate=RATE)
        out = clamp_to_inputs(project_to_surface(c, points, k=wide_k, max_residual=1.0), points)
    elif variant == "post":
        out = default_from(spread())
    elif variant.startswith("spread"):
        out = default_from(spread(int(variant[6:])))
    elif variant.startswith("tangent"):
        from scipy.spatial import cKDTree

        normals, tree = _normals(points, min(wide_k, len(points) - 1)), cKDTree(points)
        c = project_to_surface(candidates, points)
        for _ in range(int(variant[7:])):
            delta = spread_points(c, points, rate=RATE, iters=1) - c
            n = normals[tree.query(c, k=1)[1]]
            c = c + delta - (delta * n).sum(axis=1, keepdims=True) * n
        out = default_from(c)
    else:
        raise ValueError(f"unknown variant {variant!r}")
    if variant.endswith("post"):
        out = denoise_points(out, k=min(2 * k, len(out) - 1), sigma=sigma)
    return out


def pipeline_inputs(raw: np.ndarray, model: Model, args: argparse.Namespace):
    """What `refine` starts from, as `upsample_points` computes it for ``--denoise auto``:
    ``(noise estimate, denoising k, the points the network sees, its outputs)``, with the
    gates of ``args`` (``gate``, ``coherence``, ``coherence_k``, ``coherent_move``) on the
    denoising moves."""
    estimate = estimate_noise(raw)
    k = denoise_neighbours(estimate) if args.denoise else 0
    points = denoise_points(raw, k=min(k, len(raw) - 1), sigma=estimate.sigma) if k else raw
    if args.gate > 0 and k:
        points = density_gate(raw, points, args.gate * estimate.sigma)
    if args.coherence is not None and k:
        points = coherence_gate(raw, points, args.coherence, args.coherence_k, args.coherent_move * estimate.sigma)
    start = int(np.random.default_rng(defaults.SEED).integers(len(points)))
    candidates, _ = upsample_pass(points, model, RATE * len(points), start=start, refine=False)
    return estimate, k, points, candidates


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("--split", choices=("train", "val", "test"), default="train", help="mesh split (default train); test only to report")
    add("--shapes", help="comma-separated mesh names; default: all of the split")
    add("--noise", default="0.005,0.01", help="noise sigmas, fractions of the bounding-box diagonal (0: clean)")
    add("--variants", default=",".join(STAGES + VARIANTS), help=f"comma-separated subset of {','.join(STAGES + VARIANTS)}")
    add("--disks", type=int, default=300, help="NUC disks per shape (default 300)")
    add("--gate", type=float, default=0.0, help="density gate on the denoising moves, kernel width in noise "
        "sigmas (0: none, as puup does)")
    add("--coherence", type=float, help="coherence gate on the denoising moves: refuse a move when its "
        "--coherence-k neighbours' moves have a mean cosine above this (default: no gate, as puup does)")
    add("--coherence-k", type=int, default=6, help="neighbours of the coherence gate (default 6)")
    add("--coherent-move", type=float, default=0.0, help="a move the coherence gate refuses is cut to this many "
        "noise sigmas (default 0: the point stays)")
    add("--model", type=Path, help="puup model file (default: the bundled model)")
    add("--no-denoise", dest="denoise", action="store_false", help="give the network the noisy input, as "
        "`puup upsample --denoise off` does")
    add("--out", type=Path, help="write the pooled numbers to this JSON file")
    args = parser.parse_args(argv)
    try:
        args.noise = [float(v) for v in args.noise.split(",") if v.strip()]
    except ValueError:
        parser.error(f"--noise must be comma-separated numbers, got {args.noise!r}")
    if args.disks < 1 or args.coherence_k < 1:
        parser.error(f"--disks and --coherence-k must be >= 1, got {args.disks} and {args.coherence_k}")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in STAGES + VARIANTS]
    if unknown:
        parser.error(f"unknown --variants {unknown}; known: {', '.join(STAGES + VARIANTS)}")
    shapes = select_shapes(list_meshes(U.SPLITS_DIR / args.split), args.shapes)
    model = Model(args.model or default_model_path())
    protocol = U.PROTOCOLS[0]
    pooled: dict[str, dict] = {}
    for noise in args.noise:
        per: dict[str, list[dict]] = {v: [] for v in variants}
        for index, path in shapes:
            mesh_file = read_mesh(path)
            vertices = normalise_mesh_vertices(mesh_file.vertices)
            mesh = (vertices, mesh_file.faces)
            raw, gt = U.protocol_samples(vertices, mesh_file.faces, protocol, index, 0, noise)
            estimate, k, points, candidates = pipeline_inputs(raw, model, args)
            for variant in variants:
                t0 = time.perf_counter()
                out = refine(variant, raw, points, candidates, estimate.sigma, k)
                scored = U.score_shape(out, gt, mesh, n_disks=args.disks, seed=0)
                scored.update(name=path.stem, seconds=time.perf_counter() - t0)
                per[variant].append(scored)
                nuc = metrics.nuc_from_counts([scored["counts"]], [scored["n_points"]], defaults.NUC_P_VALUES)[0]
                print(f"{noise:g} {path.stem:<14} {variant:<10} k={k:3d} cd={scored['cd'] * 1e3:.3f} "
                      f"hd={scored['hd'] * 1e3:.2f} p2s={scored['p2s'].mean() * 1e3:.2f} nuc0.2%={nuc:.3f}",
                      file=sys.stderr, flush=True)
        print(f"\n### noise {noise * 100:g} %, {args.split} split, {len(shapes)} shapes, {args.disks} disks\n")
        print("| variant | CD ×10⁻³ | HD ×10⁻³ | P2S mean ×10⁻³ | NUC 0.2% | NUC 1% |")
        print("|---|---|---|---|---|---|")
        for variant in variants:
            p = U.pool_method(per[variant])
            pooled[f"{noise:g}/{variant}"] = {key: p[key] for key in ("cd", "hd", "p2s_mean", "nuc")}
            print(f"| {variant} | {p['cd'] * 1e3:.3f} | {p['hd'] * 1e3:.2f} | {p['p2s_mean'] * 1e3:.2f} "
                  f"| {p['nuc']['0.2%']:.3f} | {p['nuc']['1%']:.3f} |", flush=True)
    if args.out:
        args.out.write_text(json.dumps(pooled, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
