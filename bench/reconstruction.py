"""Reconstruction benchmark (issue 5): does upsampling with puup give better Poisson meshes?

For each val mesh (centred on its bounding box, farthest vertex at distance 1): 2048
Poisson-disk surface points, optionally with Gaussian noise of 0.5 % or 1 % of the bounding-box
diagonal (PU-Net's noise levels), are meshed by `puup reconstruct`'s pipeline
(`puup.meshing.reconstruct_points`, default options) three ways: from the 2048 points
themselves, from puup's x4 output and from its x16 output (`--iters 2`). Each mesh is
compared with the true one on dense uniform surface samples:

- CD: Chamfer distance between the two sample sets (`puup.metrics.chamfer_distance`,
  normalise="none": the sum of the two mean squared nearest distances, in the true mesh's
  unit-sphere frame), shown x1e3;
- NC: normal consistency, the mean |cos| between each sample's face normal and the normal
  of the face nearest to it on the other mesh, averaged over both directions;
- F: F-score at tau = FSCORE_THRESHOLD x the true mesh's bounding-box diagonal: harmonic
  mean of precision (reconstructed samples within tau of the true surface) and recall (true
  samples within tau of the reconstructed surface), exact point-to-surface distances.

    python bench/reconstruction.py                         # every val mesh, 3 noise levels
    python bench/reconstruction.py --shapes ball --noise 0 --out /tmp/r.json
    python bench/reconstruction.py --markdown > section.md # the docs/benchmarks.md section

stdout: the table (--markdown: the whole section); stderr: progress. The picture (input,
x4, the mesh from each) of --picture-shape without noise goes to --picture.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from common import cpu_name as _cpu_name, list_meshes, select_shapes
from puup import defaults, metrics
from puup.errors import InputError
from puup.io import Mesh, read_mesh
from puup.meshing import reconstruct_points
from puup.sampling import normalise_mesh_vertices, sample_poisson_disk

ROOT = Path(__file__).resolve().parents[1]
# The val meshes (the shared data folder beside the checkout).
MESH_DIR = ROOT.parent / "shared" / "data" / "meshes" / "val"
# Points of each input: PU-GAN's protocol (2048 Poisson-disk points per shape).
N_INPUT = 2048
# Gaussian noise sigma as fractions of the bounding-box diagonal: PU-Net's 0.5 % and 1 %.
NOISE_LEVELS = (0.0, 0.005, 0.01)
# Inputs to Poisson, in table order: name -> puup passes (0: the input itself).
SOURCES = {"input": 0, "puup x4": 1, "puup x16": 2}
# Uniform surface samples per mesh for CD, NC and F: with 100k, two samplings of the same
# mesh score CD 0.026e-3 and NC 1.000 (knight), the floor of those columns.
N_EVAL_SAMPLES = 100_000
# The picture: one panel per view, square, pixels.
PANEL_PX = 420
# Camera of the picture: direction from the shape's centre to the eye, and distance (the
# shape fits in the unit sphere), vertical field of view in degrees.
VIEW_DIRECTION = (0.9, 0.55, 1.6)
VIEW_DISTANCE = 3.4
VIEW_FOV_DEG = 38.0


# ----------------------------------------------------------------------------- inputs




def bbox_diagonal(vertices: np.ndarray) -> float:
    """Length of the axis-aligned bounding box diagonal of ``vertices`` (V, 3)."""
    return float(np.linalg.norm(np.ptp(vertices, axis=0)))


def noisy_input(clean: np.ndarray, level: float, diagonal: float, *, seed: int, index: int, level_index: int) -> np.ndarray:
    """``clean`` (N, 3) plus Gaussian noise of sigma ``level * diagonal`` per coordinate,
    from ``default_rng([seed, index, 1, level_index])``; the clean points when level is 0."""
    if level == 0:
        return clean
    rng = np.random.default_rng([seed, index, 1, level_index])
    return clean + rng.normal(scale=level * diagonal, size=clean.shape)


# ----------------------------------------------------------------------------- metrics


def face_normals(mesh: Mesh) -> np.ndarray:
    """Unit normal of each face: ``(F, 3) float64`` (zero for degenerate faces)."""
    v, f = mesh
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def normal_consistency(a: Mesh, b: Mesh, samples_a: metrics.SurfacePoints, samples_b: metrics.SurfacePoints) -> float:
    """Mean |cos| between each sample's face normal and the normal of the nearest face of
    the other mesh, averaged over both directions. 1 = every normal agrees up to sign."""

    def one_way(src: Mesh, dst: Mesh, samples: metrics.SurfacePoints) -> float:
        near = metrics.closest_points_on_mesh(samples.points, dst)
        cos = np.einsum("ij,ij->i", face_normals(src)[samples.faces], face_normals(dst)[near.faces])
        return float(np.mean(np.abs(cos)))

    return 0.5 * (one_way(a, b, samples_a) + one_way(b, a, samples_b))


class FScore(NamedTuple):
    """``precision``, ``recall`` and their harmonic mean ``f`` at ``threshold`` (mesh units)."""

    precision: float
    recall: float
    f: float
    threshold: float


def f_score(rec: Mesh, true: Mesh, rec_samples: np.ndarray, true_samples: np.ndarray, threshold: float) -> FScore:
    """Precision: fraction of ``rec_samples`` (N, 3) within ``threshold`` of the true
    surface; recall: fraction of ``true_samples`` (M, 3) within it of the reconstructed
    surface (exact point-to-surface distances, not squared); F: their harmonic mean."""
    precision = float(np.mean(metrics.point_to_surface(rec_samples, true) < threshold))
    recall = float(np.mean(metrics.point_to_surface(true_samples, rec) < threshold))
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return FScore(precision, recall, f, threshold)


def score_mesh(rec: Mesh, true: Mesh, true_samples: metrics.SurfacePoints, *, seed) -> dict:
    """CD, NC, F-score (and its precision and recall) of ``rec`` against ``true``."""
    rec_samples = metrics.sample_surface(rec, N_EVAL_SAMPLES, seed=seed)
    tau = defaults.FSCORE_THRESHOLD * bbox_diagonal(true.vertices)
    fs = f_score(rec, true, rec_samples.points, true_samples.points, tau)
    return {
        "cd": metrics.chamfer_distance(rec_samples.points, true_samples.points, normalise="none"),
        "nc": normal_consistency(rec, true, rec_samples, true_samples),
        "f": fs.f, "precision": fs.precision, "recall": fs.recall, "tau": tau,
    }  # fmt: skip


# ----------------------------------------------------------------------------- picture


class Camera(NamedTuple):
    """Pinhole camera: ``intrinsic (3, 3)``, ``extrinsic (4, 4)`` world -> camera (x right,
    y down, z forward, open3d's convention), square images of ``size`` pixels."""

    intrinsic: np.ndarray
    extrinsic: np.ndarray
    size: int


def look_at_camera(size: int = PANEL_PX) -> Camera:
    """The picture's camera: at VIEW_DISTANCE along VIEW_DIRECTION from the origin, looking
    at it, world +y up."""
    eye = VIEW_DISTANCE * np.asarray(VIEW_DIRECTION, float) / np.linalg.norm(VIEW_DIRECTION)
    z = -eye / np.linalg.norm(eye)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = np.stack([x, y, z])
    extrinsic[:3, 3] = -extrinsic[:3, :3] @ eye
    focal = 0.5 * size / np.tan(np.radians(VIEW_FOV_DEG) / 2)
    intrinsic = np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1]])
    return Camera(intrinsic, extrinsic, size)


def _light(camera: Camera) -> np.ndarray:
    """A light from the upper left of the camera, in world coordinates."""
    rot = camera.extrinsic[:3, :3]
    d = rot.T @ np.array([-0.5, -0.7, -1.0])
    return d / np.linalg.norm(d)


def render_mesh(mesh: Mesh, camera: Camera, color=(0.62, 0.72, 0.86)) -> np.ndarray:
    """Ray-cast ``mesh`` (open3d RaycastingScene) with two-sided Lambert shading.
    Returns ``(size, size, 3) uint8``, white background."""
    from puup._open3d import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(camera.intrinsic), o3d.core.Tensor(camera.extrinsic), camera.size, camera.size
    )
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy()
    normals = hit["primitive_normals"].numpy()
    shade = 0.25 + 0.75 * np.abs(normals @ _light(camera))
    image = np.ones((camera.size, camera.size, 3))
    seen = np.isfinite(t)
    image[seen] = shade[seen][:, None] * np.asarray(color)
    return (np.clip(image, 0, 1) * 255).astype(np.uint8)


def render_points(points: np.ndarray, camera: Camera, color=(0.15, 0.3, 0.6), radius_px: float = 1.5) -> np.ndarray:
    """Splat ``points`` (N, 3) as discs of ``radius_px`` with a z-buffer, farther points
    lighter. Returns ``(size, size, 3) uint8``, white background."""
    rot, trans = camera.extrinsic[:3, :3], camera.extrinsic[:3, 3]
    cam = points @ rot.T + trans
    cam = cam[cam[:, 2] > 1e-6]
    uv = cam[:, :2] / cam[:, 2:] * camera.intrinsic[0, 0] + camera.intrinsic[:2, 2]
    r = int(np.ceil(radius_px))
    offsets = [(dx, dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1) if dx * dx + dy * dy <= radius_px**2]
    px = np.concatenate([np.floor(uv[:, 0]).astype(int) + dx for dx, _ in offsets])
    py = np.concatenate([np.floor(uv[:, 1]).astype(int) + dy for _, dy in offsets])
    depth = np.tile(cam[:, 2], len(offsets))
    inside = (px >= 0) & (px < camera.size) & (py >= 0) & (py < camera.size)
    px, py, depth = px[inside], py[inside], depth[inside]
    order = np.argsort(depth, kind="stable")
    flat = py[order] * camera.size + px[order]
    flat, first = np.unique(flat, return_index=True)  # nearest splat of each pixel
    z = depth[order][first]
    fade = (z - VIEW_DISTANCE + 1) / 2  # 0 at the front of the unit sphere, 1 at the back
    image = np.ones((camera.size * camera.size, 3))
    image[flat] = np.asarray(color) + np.clip(fade, 0, 1)[:, None] * (0.8 - np.asarray(color))
    return (image.reshape(camera.size, camera.size, 3) * 255).astype(np.uint8)


def write_png(path: Path, panels: list[np.ndarray], gap_px: int = 6) -> None:
    """Panels (H, W, 3) uint8 side by side on white, written as PNG through open3d."""
    from puup._open3d import import_open3d

    o3d = import_open3d()
    gap = np.full((panels[0].shape[0], gap_px, 3), 255, np.uint8)
    row = np.concatenate([part for panel in panels for part in (panel, gap)][:-1], axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.io.write_image(str(path), o3d.geometry.Image(np.ascontiguousarray(row))):
        raise RuntimeError(f"open3d could not write {path}")


# ----------------------------------------------------------------------------- the run


def run_shape(index: int, path: Path, model, *, noise_levels, seed: int, orient_k: int, log, keep_for_picture: bool) -> dict:
    """Every (noise level, source) of one shape: counts, seconds and scores."""
    from puup.pipeline import upsample_points

    m = read_mesh(path)
    true = Mesh(normalise_mesh_vertices(m.vertices), m.faces)
    diagonal = bbox_diagonal(true.vertices)
    rng = np.random.default_rng([seed, index, 0])
    clean = sample_poisson_disk(true.vertices, true.faces, N_INPUT, rng=rng)
    true_samples = metrics.sample_surface(true, N_EVAL_SAMPLES, seed=np.random.default_rng([seed, index, 2]))
    rows, picture = [], {}
    for li, level in enumerate(noise_levels):
        points = noisy_input(clean, level, diagonal, seed=seed, index=index, level_index=li)
        for source, passes in SOURCES.items():
            t0 = time.perf_counter()
            cloud = points if passes == 0 else upsample_points(points, model, iters=passes, seed=seed).points
            t_up = time.perf_counter() - t0
            t0 = time.perf_counter()
            try:
                rec = reconstruct_points(cloud, orient_k=orient_k)
            except (InputError, RuntimeError) as exc:
                log(f"  {path.stem} noise {level:g} {source}: reconstruction failed ({exc})")
                rows.append({"noise": level, "source": source, "points": len(cloud), "failed": str(exc)})
                continue
            t_rec = time.perf_counter() - t0
            mesh = Mesh(rec.vertices, rec.faces)
            scores = score_mesh(mesh, true, true_samples, seed=np.random.default_rng([seed, index, 3, li, passes]))
            rows.append({
                "noise": level, "source": source, "points": len(cloud), "vertices": len(rec.vertices),
                "faces": len(rec.faces), "watertight": rec.watertight, "orientation": rec.orientation,
                "upsample_seconds": t_up, "reconstruct_seconds": t_rec, **scores,
            })  # fmt: skip
            log(f"  {path.stem} noise {level:g} {source}: {len(cloud):,} points -> {len(rec.faces):,} faces, "
                f"CD {scores['cd'] * 1e3:.3f}e-3, NC {scores['nc']:.3f}, F {scores['f']:.3f} ({t_up + t_rec:.1f} s)")
            if keep_for_picture and level == 0 and passes <= 1:
                picture[source] = (cloud, mesh)
    return {"shape": path.stem, "diagonal": diagonal, "rows": rows, "picture": picture}


def pool(shapes: list[dict], noise_levels) -> list[dict]:
    """Mean over shapes of each (noise, source); failed runs counted, not averaged."""
    pooled = []
    for level in noise_levels:
        for source in SOURCES:
            rows = [r for s in shapes for r in s["rows"] if r["noise"] == level and r["source"] == source]
            ok = [r for r in rows if "failed" not in r]
            entry = {"noise": level, "source": source, "shapes": len(ok), "failed": len(rows) - len(ok)}
            if ok:
                for key in ("cd", "nc", "f", "precision", "recall", "points", "vertices", "upsample_seconds", "reconstruct_seconds"):
                    entry[key] = float(np.mean([r[key] for r in ok]))
                entry["watertight"] = sum(bool(r["watertight"]) for r in ok)
            pooled.append(entry)
    return pooled


def markdown_table(pooled: list[dict]) -> str:
    """Pooled results, one row per (noise, source); the best of each noise level in bold."""
    cols = [("CD ×10⁻³ ↓", "cd", 1e3, 3), ("NC ↑", "nc", 1, 3), ("F ↑", "f", 1, 3),
            ("precision", "precision", 1, 3), ("recall", "recall", 1, 3)]  # fmt: skip
    lines = [
        "| noise | input to Poisson | points | " + " | ".join(c[0] for c in cols)
        + " | watertight | vertices | seconds (upsample + mesh) |",
        "|---" * (len(cols) + 6) + "|",
    ]
    for level in sorted({e["noise"] for e in pooled}):
        group = [e for e in pooled if e["noise"] == level and e["shapes"]]
        best = {key: (min if key == "cd" else max)(e[key] for e in group) for _, key, _, _ in cols} if group else {}
        for e in (e for e in pooled if e["noise"] == level):
            head = f"| {level * 100:g} % | {e['source']} |"
            if not e["shapes"]:
                lines.append(head + " n/a |" * (len(cols) + 4))
                continue
            cells = []
            for _, key, scale, digits in cols:
                text = f"{e[key] * scale:.{digits}f}"
                cells.append(f"**{text}**" if e[key] == best[key] else text)
            fails = f" ({e['failed']} failed)" if e["failed"] else ""
            lines.append(
                f"{head} {e['points']:,.0f} | " + " | ".join(cells)
                + f" | {e['watertight']}/{e['shapes']}{fails} | {e['vertices']:,.0f} | "
                f"{e['upsample_seconds']:.1f} + {e['reconstruct_seconds']:.1f} |"
            )
    return "\n".join(lines)


def claims(pooled: list[dict]) -> list[tuple[str, bool]]:
    """Does upsampling help? For each noise level and upsampled source: beats the input on CD, NC, F."""
    out = []
    for level in sorted({e["noise"] for e in pooled}):
        base = next((e for e in pooled if e["noise"] == level and e["source"] == "input" and e["shapes"]), None)
        if base is None:
            continue
        for e in pooled:
            if e["noise"] != level or e["source"] == "input" or not e["shapes"]:
                continue
            better = [name for name, key, sign in (("CD", "cd", -1), ("NC", "nc", 1), ("F", "f", 1))
                      if sign * (e[key] - base[key]) > 0]  # fmt: skip
            label = f"noise {level * 100:g} %: {e['source']} beats the 2048-point input on CD, NC and F"
            out.append((label + (f" (better on: {', '.join(better) or 'none'})" if len(better) < 3 else ""), len(better) == 3))
    return out


def markdown_section(pooled: list[dict], config: dict) -> str:
    """The docs/benchmarks.md section: set-up, table, checks, picture."""
    r = config["reconstruct"]
    text = [
        "## Reconstruction from upsampled points (issue 5)",
        "",
        f"Reproduce: `{config['command']}` ({config['machine']}; {config['minutes']:.1f} min).",
        "",
        f"Shapes: the {len(config['shapes'])} meshes of `meshes/val` ({', '.join(config['shapes'])}), each centred on "
        "its bounding box and scaled so its farthest vertex is at distance 1. Input: "
        f"{N_INPUT} Poisson-disk surface points (`default_rng([{config['seed']}, shape index, 0])`), plus Gaussian noise "
        "of sigma 0.5 % or 1 % of the bounding-box diagonal. Each input is meshed three ways by `puup reconstruct`'s "
        f"pipeline (normals: PCA over {r['normal_k']} neighbours within {r['normal_radius_spacings']:g} median "
        f"spacings, oriented by tangent-plane propagation over {r['orient_k']} neighbours; screened Poisson at depth "
        f"{r['depth']}, scale {r['scale']:g}, {r['threads']} thread; vertices below the {r['trim_quantile']:g} density "
        f"quantile removed; pieces under {r['min_piece_fraction']:g} of the largest one's area removed): from the "
        f"input itself, from `puup upsample` x4, and from x16 (`--iters 2`), model `{config['model']}` "
        f"(sha256 {config['model_sha256'][:12]}).",
        "",
        f"Scores on {N_EVAL_SAMPLES:,} uniform samples of each mesh: **CD** = mean squared nearest distance both ways "
        "(true mesh's unit-sphere frame, x10⁻³); **NC** = mean |cos| between a sample's face normal and the nearest "
        f"face's normal on the other mesh, both ways; **F** = F-score at τ = {defaults.FSCORE_THRESHOLD * 100:g} % of "
        "the true bounding-box diagonal (precision: reconstructed samples within τ of the true surface; recall: "
        "true samples within τ of the reconstruction). Means over shapes; best per noise level in bold; "
        "watertight: closed, every edge shared by two faces.",
        "",
        markdown_table(pooled),
        "",
    ]
    text += [f"- [{'x' if ok else ' '}] {label}" for label, ok in claims(pooled)]
    if config.get("picture"):
        text += [
            "",
            f"![{config['picture_shape']}: input, x4, mesh from input, mesh from x4]({config['picture']})",
            "",
            f"*{config['picture_shape']}, no noise, left to right: the {N_INPUT}-point input, puup's x4 output, "
            "the Poisson mesh from the input, the Poisson mesh from the x4 output.*",
        ]
    return "\n".join(text) + "\n"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="stdout: the table; stderr: progress.")
    parser.add_argument("--shapes", help="comma-separated mesh names (stems) to run, e.g. ball,knight; default: all")
    parser.add_argument("--meshes", type=Path, default=MESH_DIR, help=f"folder of meshes (default {MESH_DIR})")
    parser.add_argument("--model", type=Path, help="puup model file (default: the bundled model)")
    parser.add_argument("--noise", default=",".join(f"{n:g}" for n in NOISE_LEVELS),
                        help="comma-separated noise sigmas as fractions of the bbox diagonal (default 0,0.005,0.01)")
    parser.add_argument("--orient-k", type=int, default=defaults.ORIENT_K,
                        help=f"neighbours of the normal-orientation graph (default {defaults.ORIENT_K}, puup reconstruct's)")
    parser.add_argument("--seed", type=int, default=defaults.SEED, help=f"seed of inputs, noise and samples (default {defaults.SEED})")
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime threads for puup (default 0: onnxruntime's choice)")
    parser.add_argument("--out", type=Path, help="write every number (per shape and pooled) to this JSON file")
    parser.add_argument("--picture", type=Path, default=Path("docs/img/reconstruction.png"),
                        help="PNG of --picture-shape, relative to the repository (default docs/img/reconstruction.png); '' for none")
    parser.add_argument("--picture-shape", default="knight", help="shape shown in the picture (default knight, else the first run)")
    parser.add_argument("--markdown", action="store_true", help="print the whole docs/benchmarks.md section, not just the table")
    args = parser.parse_args(argv)
    try:
        args.noise = tuple(float(t) for t in args.noise.split(",") if t.strip())
    except ValueError:
        parser.error(f"--noise must be comma-separated numbers, got {args.noise!r}")
    if not args.noise or any(not 0 <= n < 1 for n in args.noise):
        parser.error(f"--noise levels must be in [0, 1), got {args.noise}")
    if args.orient_k < 3:
        parser.error(f"--orient-k must be >= 3, got {args.orient_k}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from puup.model import Model, default_model_path

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    t_start = time.perf_counter()
    files = list_meshes(args.meshes)
    shapes = select_shapes(files, args.shapes)
    model_path = args.model or default_model_path()
    try:
        model = Model(model_path, threads=args.threads or None)
    except InputError as exc:
        raise SystemExit(f"Error: --model: {exc}") from None
    names = [p.stem for _, p in shapes]
    picture_shape = args.picture_shape if args.picture_shape in names else names[0]
    results = []
    for index, path in shapes:
        log(f"{path.stem} ({index + 1}/{len(files)} in {args.meshes})")
        results.append(run_shape(index, path, model, noise_levels=args.noise, seed=args.seed, orient_k=args.orient_k, log=log,
                                 keep_for_picture=path.stem == picture_shape and bool(str(args.picture))))
    pooled = pool(results, args.noise)
    picture = None
    if str(args.picture):
        shown = next(r["picture"] for r in results if r["shape"] == picture_shape)
        if {"input", "puup x4"} <= set(shown) and 0.0 in args.noise:
            camera = look_at_camera()
            (inp, inp_mesh), (up, up_mesh) = shown["input"], shown["puup x4"]
            picture = args.picture if args.picture.is_absolute() else ROOT / args.picture
            write_png(picture, [render_points(inp, camera), render_points(up, camera, radius_px=1.0),
                                render_mesh(inp_mesh, camera), render_mesh(up_mesh, camera)])
            log(f"Wrote {picture}")
        else:
            log("No picture: it needs noise level 0 and both the input's and x4's meshes")
    minutes = (time.perf_counter() - t_start) / 60
    config = {
        "command": "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(__file__, ROOT), *(sys.argv[1:] if argv is None else argv)]),
        "shapes": names,
        "noise": list(args.noise),
        "seed": args.seed,
        "model": os.path.relpath(model_path, ROOT) if Path(model_path).resolve().is_relative_to(ROOT) else str(model_path),
        "model_sha256": hashlib.sha256(Path(model_path).read_bytes()).hexdigest() if Path(model_path).is_file() else "",
        "threads": args.threads,
        "machine": f"{_cpu_name()}, {os.cpu_count()} CPUs",
        "minutes": minutes,
        "picture": os.path.relpath(picture, ROOT / "docs") if picture is not None else None,
        "picture_shape": picture_shape,
        "fscore_threshold": defaults.FSCORE_THRESHOLD,
        "eval_samples": N_EVAL_SAMPLES,
        "reconstruct": {
            "depth": defaults.POISSON_DEPTH, "scale": defaults.POISSON_SCALE, "trim_quantile": defaults.TRIM_QUANTILE,
            "orient_k": args.orient_k, "normal_k": defaults.NORMAL_K, "normal_radius_spacings": defaults.NORMAL_RADIUS_SPACINGS,
            "min_piece_fraction": defaults.MIN_PIECE_FRACTION, "threads": defaults.POISSON_THREADS,
        },  # fmt: skip
    }
    if args.out is not None:
        per_shape = [{k: v for k, v in r.items() if k != "picture"} for r in results]
        args.out.write_text(json.dumps({"config": config, "pooled": pooled, "shapes": per_shape}, indent=1) + "\n")
        log(f"Wrote {args.out}")
    if args.markdown:
        print(markdown_section(pooled, config), end="")
    else:
        print(markdown_table(pooled) + "\n")
        for label, ok in claims(pooled):
            print(f"- [{'x' if ok else ' '}] {label}")
    log(f"Done in {minutes:.1f} min ({len(shapes)} shapes, {len(args.noise)} noise levels)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
