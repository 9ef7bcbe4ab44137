"""Upsampling benchmark (issues 3, 12): puup against baselines, two protocols, clean and noisy inputs.

Protocol A: 2048 Poisson-disk points in, 8192 Poisson-disk ground-truth points (PU-GAN's).
Protocol B: 5000 uniform random surface points in, 20000 Poisson-disk ground truth.
Methods (bench/baselines.py): the input itself, midpoint interpolation, Poisson
reconstruction + Poisson-disk resampling, CGAL's EAR, and puup's model; all x4, each
returning exactly 4 N points, and the floor: a second, independent Poisson-disk sampling
of the true surface with 4 N points (what a perfect upsampler could score). ``--noise``
adds rows whose input carries Gaussian noise of sigma p x the mesh's bounding-box diagonal
(the ground truth stays clean). Metrics (puup/metrics.py): Chamfer and Hausdorff (PU-GCN:
each cloud in its own unit sphere, squared), point-to-surface distance pooled over all
points, NUC pooled over shapes (the same disks for every method), seconds per shape.

    python bench/upsampling.py                              # both protocols, every val mesh
    python bench/upsampling.py --split test --protocols A --noise 0.005,0.01   # to report, never to tune
    python bench/upsampling.py --shapes ball,knight --disks 100 --out /tmp/r.json
    python bench/upsampling.py --markdown > section.md     # the docs/benchmarks.md section

stdout: one markdown table per protocol (--markdown: the whole section, with the set-up
and checks); progress goes to stderr.
"""

from __future__ import annotations

import argparse
import difflib
import hashlib
import json
import os
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path


import numpy as np

import baselines
from common import cpu_name as _cpu_name, fail, list_meshes, select_shapes
from puup import defaults, metrics
from puup.errors import InputError
from puup.io import read_mesh
from puup.sampling import normalise_mesh_vertices, sample_poisson_disk, sample_surface_points

ROOT = Path(__file__).resolve().parents[1]
# The mesh splits (the shared data folder beside the checkout): train and val to tune, test only to report.
SPLITS_DIR = ROOT.parent / "shared" / "data" / "meshes"
MESH_DIR = SPLITS_DIR / "val"
# Key of the noise draws in the input seeds, apart from the protocols' keys (0, 1).
NOISE_KEY = 7
# Key of the floor's second sampling of the surface.
FLOOR_KEY = 99
# Upsampling rate of every method: PU-Net's x4.
RATE = 4
# Methods, in table order; "input" is the reference row (N points, not 4 N).
# "puup" is the product's default; "puup no-spread" skips the spreading step (--spread 0: projection
# and clamping only), "puup no-refine" drops every refinement (what the network alone gives),
# "puup int8" uses the bundled int8 copy (puup upsample --precision int8), "puup bf16" the same model in mixed bf16
# through OpenVINO (--precision bf16 --engine openvino).
METHODS = ("input", "floor", "midpoint", "poisson-resample", "EAR", "puup", "puup no-spread", "puup no-refine", "puup int8",
           "puup bf16")
# NUC columns of the printed table (fractions of the surface area); the JSON has all of
# defaults.NUC_P_VALUES.
TABLE_P_VALUES = defaults.NUC_P_VALUES
# Issue 3's checks: the metrics on which puup must beat each baseline (lower is better).
CLAIMS = (("midpoint", ("cd", "nuc")), ("EAR", ("cd", "nuc", "p2s_mean")), ("poisson-resample", ("cd", "nuc", "p2s_mean")))
# Issue 12's checks on noisy inputs: puup beats midpoint and EAR on every metric, and its points
# lie closer to the true surface than the noisy input's own (it denoises while it upsamples).
NOISY_CLAIMS = (("midpoint", ("cd", "hd", "p2s_mean", "nuc")), ("EAR", ("cd", "hd", "p2s_mean", "nuc")), ("input", ("p2s_mean",)))
CLAIM_NAMES = {"cd": "CD", "hd": "HD", "p2s_mean": "P2S mean"}


@dataclass(frozen=True)
class Protocol:
    """``n_in`` input points drawn by ``sampler`` ("poisson" or "random"), ground truth
    ``n_gt`` Poisson-disk points; methods output ``RATE * n_in``; ``key`` separates the
    seeds of the protocols."""

    name: str
    title: str
    n_in: int
    sampler: str
    n_gt: int
    key: int


PROTOCOLS = (
    Protocol("A", "2048 Poisson-disk points → 8192", 2048, "poisson", 8192, 0),
    Protocol("B", "5000 random points → 20000", 5000, "random", 20000, 1),
)


# ----------------------------------------------------------------------------- inputs




def protocol_samples(vertices: np.ndarray, faces: np.ndarray, protocol: Protocol, index: int, seed: int, noise: float = 0.0):
    """``(input (n_in, 3), ground truth (n_gt, 3))`` float64 for one shape, drawn in that
    order from ``default_rng([seed, index, protocol.key])``: the same with or without --shapes.

    noise: sigma of Gaussian noise added to the input, as a fraction of the bounding-box
    diagonal (drawn from ``default_rng([seed, index, protocol.key, NOISE_KEY])``, so the
    clean input and the ground truth are those of the clean row)."""
    rng = np.random.default_rng([seed, index, protocol.key])
    if protocol.sampler == "poisson":
        inp = sample_poisson_disk(vertices, faces, protocol.n_in, rng=rng)
    else:
        inp = sample_surface_points(vertices, faces, protocol.n_in, rng=rng).points
    gt = sample_poisson_disk(vertices, faces, protocol.n_gt, rng=rng)
    if noise > 0:
        diagonal = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
        inp = inp + np.random.default_rng([seed, index, protocol.key, NOISE_KEY]).normal(0, noise * diagonal, inp.shape)
    return inp, gt


def floor_sample(vertices: np.ndarray, faces: np.ndarray, protocol: Protocol, index: int, seed: int, n_out: int) -> np.ndarray:
    """The floor row: an independent Poisson-disk sampling of the true surface, ``(n_out, 3)``."""
    return sample_poisson_disk(vertices, faces, n_out, rng=np.random.default_rng([seed, index, protocol.key, FLOOR_KEY]))


# ----------------------------------------------------------------------------- methods


def make_methods(model, seed: int, *, int8_model=None, bf16_model=None, noisy_models=None, tiling: str = "auto") -> dict:
    """Method name -> ``f(points (N, 3) float64, n_out) -> (n_out, 3)``; None where the
    method cannot run here (EAR without the ``cgal`` package, int8 without its model, bf16
    without openvino or a CPU with bfloat16 instructions). noisy_models: ``{"fp32", "int8",
    "bf16"}`` -> zero-argument loaders of the noisy model (`upsample_points(noisy_model=...)`)
    of each precision, or None for none. tiling: `upsample_points(tiling=...)` of every puup row."""
    from puup.pipeline import upsample_points

    noisy_models = noisy_models or {}

    def puup_with(net, refine, spread=defaults.SPREAD_ITERS, precision="fp32"):
        def run(points, n_out):
            out = upsample_points(points, net, rate=n_out / len(points), seed=seed, refine=refine, spread=spread,
                                  noisy_model=noisy_models.get(precision), tiling=tiling).points
            if len(out) != n_out:
                raise RuntimeError(f"puup returned {len(out)} points, expected {n_out}")
            return np.asarray(out, dtype=np.float64)

        return run

    def run_ear(points, n_out):
        return baselines.ear_upsample(points, n_out, seed=seed)

    return {
        "input": lambda points, n_out: points,
        "floor": "floor",  # sampled from the mesh in run_protocol
        "midpoint": lambda points, n_out: baselines.midpoint_upsample(points, n_out, seed=seed),
        "poisson-resample": lambda points, n_out: baselines.poisson_resample(points, n_out, seed=seed),
        "EAR": run_ear if baselines.cgal_available() else None,
        "puup": puup_with(model, True),
        "puup no-spread": puup_with(model, True, spread=0),
        "puup no-refine": puup_with(model, False),
        "puup int8": puup_with(int8_model, True, precision="int8") if int8_model is not None else None,
        "puup bf16": puup_with(bf16_model, True, precision="bf16") if bf16_model is not None else None,
    }


# ----------------------------------------------------------------------------- scoring


def score_shape(pred: np.ndarray, gt: np.ndarray, mesh, *, n_disks: int, seed: int) -> dict:
    """Metrics of one prediction: cd, hd (squared, unit-sphere), p2s distances
    ``(N,) float64``, disk counts ``(D, P) int64`` for the pooled NUC."""
    return {
        "n_points": len(pred),
        "cd": metrics.chamfer_distance(pred, gt),
        "hd": metrics.hausdorff_distance(pred, gt),
        "p2s": metrics.point_to_surface(pred, mesh),
        "counts": metrics.disk_counts(pred, mesh, p_values=defaults.NUC_P_VALUES, n_disks=n_disks, seed=seed),
    }


def pool_method(shapes: list[dict]) -> dict:
    """Pooled metrics of a method over shapes: CD, HD and seconds averaged over shapes,
    P2S mean and std over all points of all shapes, NUC by the paper's formula over all
    shapes' disks (metrics.nuc_from_counts)."""
    p2s = np.concatenate([s["p2s"] for s in shapes])
    nuc = metrics.nuc_from_counts([s["counts"] for s in shapes], [s["n_points"] for s in shapes], defaults.NUC_P_VALUES)
    return {
        "cd": float(np.mean([s["cd"] for s in shapes])),
        "hd": float(np.mean([s["hd"] for s in shapes])),
        "p2s_mean": float(p2s.mean()),
        "p2s_std": float(p2s.std()),
        "nuc": {_p_label(p): float(v) for p, v in zip(defaults.NUC_P_VALUES, nuc)},
        "seconds": float(np.mean([s["seconds"] for s in shapes])),
    }


def _p_label(p: float) -> str:
    return f"{p * 100:g}%"


def run_protocol(protocol: Protocol, shapes, methods: dict, *, n_disks: int, seed: int, log, noise: float = 0.0) -> dict:
    """Every method on every shape of one protocol (inputs with ``noise``, see
    protocol_samples); returns the JSON-ready results."""
    per_method: dict[str, list[dict]] = {m: [] for m in methods}
    label = protocol.name + (f" {noise * 100:g}%" if noise else "")
    for index, path in shapes:
        mesh_file = read_mesh(path)
        vertices = normalise_mesh_vertices(mesh_file.vertices)
        mesh = (vertices, mesh_file.faces)
        inp, gt = protocol_samples(vertices, mesh_file.faces, protocol, index, seed, noise)
        for name, method in methods.items():
            if method is None:
                continue
            n_out = len(inp) if name == "input" else RATE * len(inp)
            t0 = time.perf_counter()
            if method == "floor":
                pred = floor_sample(vertices, mesh_file.faces, protocol, index, seed, n_out)
            else:
                pred = method(inp, n_out)
            seconds = time.perf_counter() - t0 if name not in ("input", "floor") else 0.0
            if pred.shape != (n_out, 3):
                raise RuntimeError(f"{name} returned {pred.shape}, expected ({n_out}, 3)")
            t1 = time.perf_counter()
            scored = score_shape(pred, gt, mesh, n_disks=n_disks, seed=seed)
            scored.update(name=path.stem, seconds=seconds)
            per_method[name].append(scored)
            scoring = time.perf_counter() - t1
            log(f"{label} {path.stem:<12} {name:<17} {seconds:7.2f} s  (scored in {scoring:.1f} s)")
    title = protocol.title + (f", input noise {noise * 100:g} % of the bounding-box diagonal" if noise else ", clean input")
    out = {"title": title, "noise": noise, "n_in": protocol.n_in, "n_out": RATE * protocol.n_in, "n_gt": protocol.n_gt}
    out["methods"] = {}
    for name, method in methods.items():
        if method is None:
            out["methods"][name] = {"unavailable": "the cgal package is not installed (pip install cgal)"}
            continue
        shapes_out = [
            {"name": s["name"], "n_points": s["n_points"], "cd": float(s["cd"]), "hd": float(s["hd"]),
             "p2s_mean": float(s["p2s"].mean()), "p2s_std": float(s["p2s"].std()), "seconds": s["seconds"]}
            for s in per_method[name]
        ]
        out["methods"][name] = {"pooled": pool_method(per_method[name]), "shapes": shapes_out}
    return out


# ----------------------------------------------------------------------------- report


def claims(result: dict) -> list[tuple[str, bool]]:
    """Issue 3's checks on one protocol: puup beats midpoint, EAR and Poisson-resample
    on CD and on NUC (every disk size), and EAR and Poisson-resample on P2S mean."""
    m = result["methods"]
    if "pooled" not in m.get("puup", {}):
        return []
    ours = m["puup"]["pooled"]
    out = []
    for other, keys in (NOISY_CLAIMS if result.get("noise") else CLAIMS):
        if "pooled" not in m.get(other, {}):
            continue
        theirs = m[other]["pooled"]
        for key in keys:
            if key == "nuc":
                ok = all(ours["nuc"][p] < theirs["nuc"][p] for p in ours["nuc"])
                label = f"NUC < {other}'s at every disk size"
            else:
                ok = ours[key] < theirs[key]
                label = f"{CLAIM_NAMES[key]} < {other}'s"
            out.append((label, ok))
    return out


def markdown_table(result: dict) -> str:
    """One protocol's pooled results as a markdown table (distances x1e-3); the best
    value of each column among the upsampling methods in bold."""
    s = defaults.CD_HD_P2F_DISPLAY_SCALE
    cols = [
        ("CD ×10⁻³", lambda r: r["cd"] * s, 3),
        ("HD ×10⁻³", lambda r: r["hd"] * s, 2),
        ("P2S mean ×10⁻³", lambda r: r["p2s_mean"] * s, 3),
        ("P2S std ×10⁻³", lambda r: r["p2s_std"] * s, 3),
    ]
    cols += [(f"NUC {_p_label(p)}", (lambda r, p=p: r["nuc"][_p_label(p)]), 3) for p in TABLE_P_VALUES]
    cols += [("seconds", lambda r: r["seconds"], 2)]
    rows = {name: m["pooled"] for name, m in result["methods"].items() if "pooled" in m}
    best = {}
    for title, get, _ in cols[:-1]:
        values = [get(r) for name, r in rows.items() if name not in ("input", "floor")]
        best[title] = min(values) if values else None
    lines = ["| method | " + " | ".join(c[0] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, m in result["methods"].items():
        if "pooled" not in m:
            lines.append(f"| {name} (n/a: {m['unavailable']}) | " + " | ".join(["n/a"] * len(cols)) + " |")
            continue
        cells = []
        for title, get, digits in cols:
            value = get(m["pooled"])
            text = f"{value:.{digits}f}"
            is_best = name not in ("input", "floor") and best.get(title) is not None and value == best[title]
            cells.append(f"**{text}**" if is_best else text)
        label = {"input": f"input ({result['n_in']} pts, reference)", "floor": "floor (2nd sampling of the true surface)"}.get(name, name)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_section(results: dict, config: dict) -> str:
    """The docs/benchmarks.md section: set-up, one table and its checks per protocol."""
    b = baselines
    shapes = ", ".join(config["shapes"])
    text = [
        "## Upsampling quality (issue 3)",
        "",
        f"Reproduce: `{config['command']}` ({config['machine']}; {config['minutes']:.1f} min).",
        "",
        f"Shapes: the {len(config['shapes'])} meshes of `{config['meshes']}` ({shapes}), each centred on its bounding box and "
        "scaled so its farthest vertex is at distance 1 (`puup.sampling.normalise_mesh_vertices`). "
        f"Every method upsamples x{RATE} to exactly 4 N points. Inputs and ground truths are drawn with "
        f"`numpy.random.default_rng([{config['seed']}, shape index, protocol])` (A: 0, B: 1).",
        "",
        "- **input**: the input itself (reference; its NUC is over N, not 4 N, points).",
        f"- **midpoint**: the input pooled with the midpoints to each point's {b.MIDPOINT_K} nearest neighbours "
        "(each pair once), reduced to 4 N by farthest point sampling.",
        f"- **poisson-resample**: normals estimated from the input (PCA over {b.NORMAL_K} neighbours, oriented over "
        f"the {b.NORMAL_K}-neighbour tangent-plane graph, open3d), screened Poisson reconstruction (open3d, depth "
        f"{b.POISSON_DEPTH}, one thread), vertices below the {b.POISSON_DENSITY_QUANTILE:g} density quantile removed, "
        f"then open3d's Poisson-disk sampling (sample elimination, init factor {b.POISSON_INIT_FACTOR}) of 4 N points.",
        f"- **EAR**: CGAL's `edge_aware_upsample_point_set` (cgal {config['cgal']}) with the same estimated normals, "
        f"sharpness angle {b.EAR_SHARPNESS_ANGLE:g}°, edge sensitivity {b.EAR_EDGE_SENSITIVITY:g}, neighbour radius "
        f"{b.EAR_RADIUS_SPACINGS:g} x CGAL's average spacing ({b.EAR_SPACING_NEIGHBOURS} neighbours), asked for 4 N "
        "points and trimmed to exactly 4 N by farthest point sampling.",
        f"- **puup**: `upsample_points(points, Model('{config['model']}'), rate=4"
        + (f", noisy_model=Model('{config['noisy_model']}'))` (sha256 {config['model_sha256'][:12]} and "
           f"{config['noisy_model_sha256'][:12]}" if config.get("noisy_model") else f")` (sha256 {config['model_sha256'][:12]}")
        + f"; onnxruntime threads: {config['threads'] or 'default'}): the network, "
        f"then the refinement `puup upsample` runs by default: {defaults.SPREAD_ITERS} iterations of spreading "
        "(`puup.refine.spread_points`), the surface projection (`project_to_surface`) and the clamp to the input's "
        "extent (`clamp_to_inputs`)"
        + (". A noisy input (noise ratio above NOISE_THRESHOLD) is denoised with the noisy schedule and its network "
           "pass runs the noise-trained model, as `puup upsample` does; a clean one runs the first model alone."
           if config.get("noisy_model") else "; noisy input is denoised first and runs the same model (no noisy model)."),
        "- **puup no-spread**: the same without the spreading (`spread=0`, `--spread 0`): projection and clamp only.",
        "- **puup no-refine**: the network alone (`refine=False`, `--no-refine`).",
        f"- **puup int8**: the default pipeline with the int8 copy `{config['int8_model']}` (`--precision int8`).",
        "- **puup bf16**: the default pipeline with the same model in mixed bf16 through OpenVINO (`--precision bf16 "
        "--engine openvino`: the layers with weights in bfloat16, the geometry and the output layer in float32).",
        "",
        "CD and HD as PU-GCN's `evaluate.py` (each cloud in its own unit sphere; squared distances; HD is the sum "
        "of the two directed maxima), averaged over shapes; P2S is the distance of each point to the mesh, mean and "
        f"std over all points of all shapes; NUC is PU-Net's, {config['disks']} geodesic disks per shape of "
        "0.2 %-1.2 % of the area, the same disks for every method, pooled over shapes. Seconds: the mean time "
        "of one shape's upsampling, normal estimation included; puup on onnxruntime's threads, the baselines as "
        "their libraries run them (the Poisson solver on one thread, for reproducible meshes).",
    ]
    for result in results.values():
        text += ["", f"### {result['title']}", "", markdown_table(result)]
        checks = claims(result)
        if checks:
            text += [""] + [f"- [{'x' if ok else ' '}] puup {label}" for label, ok in checks]
    return "\n".join(text) + "\n"


# ----------------------------------------------------------------------------- main


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="stdout: the tables; stderr: progress.",
    )
    add = parser.add_argument
    add("--shapes", help="comma-separated mesh names (stems) to run, e.g. ball,knight; default: all")
    add("--split", choices=("train", "val", "test"), default="val",
        help="mesh split of the shared data (default val); test only to report, never to choose a setting")
    add("--meshes", type=Path, help="folder of meshes (overrides --split)")
    add("--noise", default="", help="also run inputs with Gaussian noise of these sigmas (fractions of the "
        "bounding-box diagonal, comma-separated), e.g. 0.005,0.01")
    add("--model", type=Path, help="puup model file (default: the bundled model)")
    add("--int8-model", type=Path, help="int8 copy for the 'puup int8' row (default: MODEL_int8.onnx beside --model)")
    add("--noisy-model", help="model run on noisy input, as `puup upsample --noisy-model` (default: the bundled "
        "noise-trained model without --model, none with it; 'none': never; its int8 copy for the 'puup int8' row)")
    add("--disks", type=int, default=defaults.NUC_DISKS, help=f"NUC disks per shape (default {defaults.NUC_DISKS})")
    add("--protocols", default="A,B", help="protocols to run: A (2048 -> 8192), B (5000 -> 20000); default A,B")
    add("--methods", help=f"comma-separated subset of {','.join(METHODS)}; default: all")
    add("--seed", type=int, default=defaults.SEED, help=f"seed of inputs, disks and methods (default {defaults.SEED})")
    add("--tiling", choices=("auto", "balls", "cells"), default="auto",
        help="how puup cuts each input into patches (`puup upsample --tiling`; default auto)")
    add("--threads", type=int, default=0, help="onnxruntime threads for puup (default 0: onnxruntime's choice)")
    add("--out", type=Path, help="write every number (per shape and pooled) to this JSON file")
    add("--markdown", action="store_true", help="print the whole docs/benchmarks.md section, not just the tables")
    args = parser.parse_args(argv)
    if args.disks < 1:
        parser.error(f"--disks must be >= 1, got {args.disks}")
    try:
        args.noise = [float(v) for v in args.noise.split(",") if v.strip()]
    except ValueError:
        parser.error(f"--noise must be comma-separated numbers, got {args.noise!r}")
    if any(not (0 < v < 1) for v in args.noise):
        parser.error(f"--noise levels must be in (0, 1), got {args.noise}")
    if args.meshes is None:
        args.meshes = SPLITS_DIR / args.split
    return args


def _subset(text: str | None, known, option: str) -> list:
    if text is None:
        return list(known)
    chosen = [t.strip() for t in text.split(",") if t.strip()]
    for t in chosen:
        if t not in known:
            close = difflib.get_close_matches(t, list(known), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            fail(f"{option}: unknown {t!r}{hint}; choose from {','.join(known)}")
    return [k for k in known if k in chosen]


def main(argv=None) -> int:
    args = parse_args(argv)
    from puup.model import Model, default_model_path, default_noisy_model_path, int8_model_path

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    t_start = time.perf_counter()
    shapes = select_shapes(list_meshes(args.meshes), args.shapes)
    protocols = [p for p in PROTOCOLS if p.name in _subset(args.protocols, [p.name for p in PROTOCOLS], "--protocols")]
    method_names = _subset(args.methods, METHODS, "--methods")
    model_path = args.model or default_model_path()
    int8_path = args.int8_model or int8_model_path(model_path)
    try:
        model = Model(model_path, threads=args.threads or None) if any(m.startswith("puup") for m in method_names) else None
        int8_model = Model(int8_path, threads=args.threads or None) if "puup int8" in method_names and int8_path.is_file() else None
    except InputError as exc:
        fail(str(exc))
    bf16_model = None
    if "puup bf16" in method_names:
        try:
            bf16_model = Model(model_path, threads=args.threads or None, engine="openvino", precision="bf16")
        except InputError as exc:  # openvino missing, or no bfloat16 instructions on this CPU
            log(f"puup bf16: {exc}; its rows are n/a")
    noisy_path = (None if args.model is not None else default_noisy_model_path()) if args.noisy_model is None else (
        None if args.noisy_model.strip().lower() == "none" else Path(args.noisy_model))
    if noisy_path is not None and not noisy_path.is_file():
        fail(f"--noisy-model {noisy_path} does not exist; check the path, or give --noisy-model none")
    noisy_models = {}
    if noisy_path is not None:
        loaded = {}

        def loader(key, path, **options):
            def load():
                if key not in loaded:
                    loaded[key] = Model(path, threads=args.threads or None, **options)
                return loaded[key]
            return load

        noisy_models = {"fp32": loader("fp32", noisy_path), "int8": loader("int8", int8_model_path(noisy_path)),
                        "bf16": loader("bf16", noisy_path, engine="openvino", precision="bf16")}
    methods = {k: v for k, v in make_methods(model, args.seed, int8_model=int8_model, bf16_model=bf16_model,
                                             noisy_models=noisy_models, tiling=args.tiling).items()
               if k in method_names}
    if "puup int8" in methods and methods["puup int8"] is None:
        log(f"puup int8: {int8_path} does not exist (python -m export.quantize MODEL); its rows are n/a")
    if "EAR" in methods and methods["EAR"] is None:
        log("EAR: the cgal package is not installed (pip install cgal); its rows are n/a")
    results = {}
    for protocol in protocols:
        for noise in [0.0, *args.noise]:
            key = protocol.name + (f" {noise * 100:g}%" if noise else "")
            results[key] = run_protocol(protocol, shapes, methods, n_disks=args.disks, seed=args.seed, log=log, noise=noise)
    minutes = (time.perf_counter() - t_start) / 60
    config = {
        "command": "python " + shlex.join([os.path.relpath(__file__, ROOT), *(sys.argv[1:] if argv is None else argv)]),
        "shapes": [p.stem for _, p in shapes],
        "meshes": _shown_path(args.meshes),
        "noise": args.noise,
        "seed": args.seed,
        "tiling": args.tiling,
        "disks": args.disks,
        "model": _shown_path(model_path),
        "int8_model": _shown_path(int8_path),
        "noisy_model": _shown_path(noisy_path) if noisy_path is not None else None,
        "noisy_model_sha256": hashlib.sha256(noisy_path.read_bytes()).hexdigest() if noisy_path is not None else "",
        "model_sha256": hashlib.sha256(Path(model_path).read_bytes()).hexdigest() if Path(model_path).is_file() else "",
        "threads": args.threads,
        "cgal": _version("cgal"),
        "open3d": _version("open3d"),
        "machine": f"{_cpu_name()}, {os.cpu_count()} CPUs",
        "minutes": minutes,
        "baselines": {k: getattr(baselines, k) for k in dir(baselines)
                      if k.isupper() and isinstance(getattr(baselines, k), (int, float, str, tuple, list))},
    }
    if args.out is not None:
        args.out.write_text(json.dumps({"config": config, "protocols": results}, indent=1) + "\n")
        log(f"Wrote {args.out}")
    if args.markdown:
        print(markdown_section(results, config), end="")
    else:
        for result in results.values():
            print(f"### {result['title']}\n\n{markdown_table(result)}\n")
            for label, ok in claims(result):
                print(f"- [{'x' if ok else ' '}] puup {label}")
            print()
    log(f"Done in {minutes:.1f} min ({len(shapes)} shapes, {len(protocols)} protocols, {args.disks} disks)")
    return 0


def _shown_path(path: Path) -> str:
    path = Path(path).resolve()
    return os.path.relpath(path, ROOT) if path.is_relative_to(ROOT) else str(path)


def _version(package: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


if __name__ == "__main__":
    sys.exit(main())
