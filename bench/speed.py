"""Inference speed: onnxruntime vs torch eager on the same patches, the FLOP rate against
the machine's measured matmul peak, the inference engines (onnxruntime, OpenVINO, and
OpenVINO in mixed bf16) on the same patches, and end-to-end `puup upsample` at 100k and 1M points.

    python bench/speed.py [--model PATH] [--checkpoint runs/NAME/best.pt] [--sizes 100000,1000000] [--sweep]
    python bench/speed.py --engines-only [--repeats 10] [--rounds 3]   # the engine table alone (issue 13)

The end-to-end clouds are dense uniform samples of the val meshes (scaled to 1 m), each
run in a fresh process so its peak RSS is its own. Prints markdown.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from importlib.util import find_spec
from pathlib import Path

import numpy as np

from common import fail, run_puup_json
from puup.defaults import SPREAD_ITERS

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT.parent / "shared" / "data" / "meshes" / "val"
# Timed repetitions per measurement (the median is reported).
REPEATS = 10
# Patches per batch in the network timing (the runtime's default batch).
BATCH = 8
# Engine table: rounds of one block per engine each, in turn, so a change of load touches every engine alike.
ENGINE_ROUNDS = 3
# Engine table: patches of the bundled example scan compared with onnxruntime fp32 (8 batches; the first is timed).
ENGINE_COMPARE_PATCHES = 64
EXAMPLE_SCAN = ROOT / "examples" / "milk.pcd"


def count_macs(net: dict, distinct: list[float] | None = None) -> int:
    """Multiply-accumulates of one patch through the PU-Net described by `net` (metadata), as the
    exported graph computes them: a level with input features runs its first layer's feature
    part once per point of the level below (on ``[0, 0, 0, f_j]``, training/network.py,
    SetAbstraction.forward) and its xyz part and the rest of its MLP on each grouped slot it
    keeps; 1.00 GFLOP per 256-point patch at the paper's sizes with every slot kept, against
    1.22 for every layer on every grouped row. distinct: per level, the share of the slots the
    graph keeps (the distinct points of each ball, `distinct_fractions`); None: all of them."""
    n, r = net["num_points"], net["rate"]
    pts = [n // d for d in net["level_divisors"]]
    macs, cin, below = 0, 0, n
    shares = distinct if distinct is not None else [1.0] * len(pts)
    for s, k, widths, share in zip(pts, net["nsample"], net["mlps"], shares):
        k = k * share  # the slots the MLP runs on, per centroid
        w0 = widths[0]
        macs += below * (cin + 3) * w0 + s * k * 3 * w0 if cin else s * k * 3 * w0
        c = w0
        for w in widths[1:]:
            macs += s * k * c * w
            c = w
        cin, below = widths[-1], s
    c = net["feature_channels"]
    macs = int(round(macs))
    macs += sum(s * w[-1] * c for s, w in zip(pts[1:], net["mlps"][1:]))
    concat = c * len(net["mlps"]) + 3
    e1, e2 = net["expansion"]
    macs += n * concat * r * e1 + r * n * e1 * e2
    c = e2
    for w in net["reconstruction"]:
        macs += r * n * c * w
        c = w
    return macs


def distinct_fractions(patches: np.ndarray, net: dict) -> list[float]:
    """Per set-abstraction level, the share of its ball-query slots the exported graph runs the
    MLP on for these normalised patches ``(B, N, 3)``: each centroid's distinct points within
    the radius, at most nsample, at least itself (a padded slot repeats slot 0 and is skipped:
    training/network.py, SetAbstraction.forward)."""
    n = patches.shape[1]
    shares, searched = [], 1
    for kept, radius, k in zip(net["level_divisors"], net["radii"], net["nsample"]):
        points, centroids = patches[:, : n // searched], patches[:, : n // kept]
        d2 = (centroids**2).sum(-1)[:, :, None] + (points**2).sum(-1)[:, None, :] - 2 * centroids @ points.transpose(0, 2, 1)
        inside = np.minimum((d2 <= radius * radius).sum(-1), k).clip(min=1)
        shares.append(float(inside.mean() / k))
        searched = kept
    return shares


def matmul_peak_gflops(sizes: tuple[int, ...] = (2048, 4096)) -> float:
    """float32 matmul peak of numpy's BLAS on all cores, GFLOP/s: the fastest of REPEATS
    calls at each of ``sizes``. A peak is what the cores can reach, so the best call counts,
    not the median: on these shared machines the median of 2048^2 calls ranged 183-310
    GFLOP/s between runs, and the same quiet minute gave a best of 223 at 2048^2 and 287 at
    4096^2."""
    best = 0.0
    for size in sizes:
        a = np.random.default_rng(0).standard_normal((size, size), dtype=np.float32)
        a @ a
        for _ in range(REPEATS):
            t = time.perf_counter()
            a @ a
            best = max(best, 2 * size**3 / (time.perf_counter() - t) / 1e9)
    return best


# Seconds to sleep after a block of runs: onnxruntime's and torch's worker threads spin for a
# while after each call, and would steal the cores from whatever runs next.
SETTLE_S = 1.0


def _time_block(run, repeats: int = REPEATS) -> list[float]:
    """Seconds of ``repeats`` calls of ``run()`` after one warm-up call, then a pause of SETTLE_S."""
    run()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        times.append(time.perf_counter() - t)
    time.sleep(SETTLE_S)
    return times


def time_networks(model_path: Path, checkpoint: Path | None, int8_path: Path | None = None) -> dict:
    """Median ms per patch of onnxruntime (fp32, and int8 when ``int8_path`` exists) and of
    torch eager (with ``checkpoint``) on the same batch, one block of runs each."""
    from export.onnx_export import random_unit_patches
    from puup.model import Model

    model = Model(model_path)
    x = random_unit_patches(BATCH, model.patch_size, seed=0)
    runners = {"ort": model.run}
    if int8_path is not None and int8_path.is_file():
        runners["int8"] = Model(int8_path).run
    if checkpoint is not None or find_spec("torch") is not None:
        import torch

        from export.onnx_export import load_checkpoint_model, load_onnx_model

        # the checkpoint, or the file's own weights (the same network: `python -m export --from-onnx`)
        net = load_checkpoint_model(checkpoint)[0] if checkpoint is not None else load_onnx_model(model_path)[0]
        xt = torch.from_numpy(x)

        def run_torch(_):
            with torch.no_grad():
                return net(xt)

        runners["torch"] = run_torch
    times = {name: _time_block(lambda f=f: f(x)) for name, f in runners.items()}
    out = {f"{k}_ms_per_patch": statistics.median(v) / BATCH * 1e3 for k, v in times.items()}
    network = model.info.metadata["network"]
    out["distinct"] = distinct_fractions(x, network)
    out["macs"] = count_macs(network, out["distinct"])
    out["dense_macs"] = count_macs(network)
    return out


def sweep_session_settings(model_path: Path) -> list[tuple[str, float]]:
    """Median ms per patch of onnxruntime sessions over the settings puup fixes: patches
    per call (at all cores, ORT_ENABLE_ALL), graph optimisation level and thread count
    (at batch 8), one block of runs each."""
    import onnxruntime as ort

    from export.onnx_export import feed, random_unit_patches

    levels = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL, "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED, "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }
    configs = [(f"batch {b}", b, "all", 0) for b in (1, 4, 8, 16, 32)]
    configs += [(f"optimisation {name}", 8, name, 0) for name in levels if name != "all"]
    configs += [("threads 1", 8, "all", 1)]
    sessions = {}
    for label, batch, level, threads in configs:
        opts = ort.SessionOptions()
        opts.graph_optimization_level = levels[level]
        opts.log_severity_level = 3
        if threads:
            opts.intra_op_num_threads = threads
        sess = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
        x = random_unit_patches(batch, sess.get_inputs()[0].shape[1], seed=0)
        sessions[label] = (sess, x, batch)
    feeds = {label: feed(sess, x) for label, (sess, x, _) in sessions.items()}  # every row of the row input
    times = {label: _time_block(lambda s=sess, f=feeds[label]: s.run(None, f)) for label, (sess, _, _) in sessions.items()}
    return [(label, statistics.median(times[label]) / sessions[label][2] * 1e3) for label in sessions]


def scan_patches(path: Path, model, count: int | None = None, *, cells: bool = False) -> np.ndarray:
    """The patches `puup upsample` cuts from a point file, normalised and ordered as
    `model`'s network gets them: the first ``count`` ball patches of its width, or (cells)
    every cell patch of the cell tiling that passes of defaults.CELL_MIN_POINTS points or
    more run (defaults.CELL_PATCH_POINTS points, only the FPS prefix ordered):
    ``(patches, width, 3) float32``."""
    from puup.io import read_points
    from puup.pipeline import prepare_patches, tile_pass

    points = read_points(path).points
    tiles = tile_pass(points, model, tiling="cells" if cells else "balls")
    return prepare_patches(points, tiles.tiles.patches if cells else tiles.tiles.patches[:count], tiles).points


def _openvino_runner(path: Path, precision: str):
    """``(run, the precision OpenVINO used)`` of a file compiled as puup compiles it but with
    another inference precision for the whole graph (puup offers f32, and bf16 only with the
    geometry kept in f32, `--precision bf16`): for the information rows."""
    import openvino as ov
    from openvino.frontend import FrontEndManager

    from puup.model import every_row, openvino_config

    frontend = FrontEndManager().load_by_framework("onnx")
    compiled = ov.Core().compile_model(frontend.convert(frontend.load(str(path))), "CPU", openvino_config(precision=precision))
    request = compiled.create_infer_request()
    rows = len(compiled.inputs) > 1  # the row input: every row, as `Model.run` without rows

    def run(x):
        return request.infer({0: x, 1: every_row(x)} if rows else {0: x})[0]

    return run, compiled.get_property("INFERENCE_PRECISION_HINT").to_string()


def time_engines(model_path: Path, int8_path: Path, *, repeats: int = REPEATS, rounds: int = ENGINE_ROUNDS,
                 cells: bool = False) -> list[dict]:
    """One row per engine setting: median ms per patch over ``rounds`` x ``repeats`` calls on the
    same batch of BATCH patches of the example scan (the engines take turns each round), and
    the largest |output - onnxruntime fp32| over ENGINE_COMPARE_PATCHES of its patches (and the
    99.9th percentile of the rows' largest), with the count of output rows off by more than
    defaults.ENGINE_TOLERANCE. cells: the scan's cell patches instead (`scan_patches`), in
    the batches the pipeline makes of BATCH ball patches' points (`cell_batch_size`), every
    one compared."""
    from puup.defaults import ENGINE_TOLERANCE
    from puup.errors import InputError
    from puup.model import Model
    from puup.pipeline import cell_batch_size

    ref = Model(model_path)
    x = scan_patches(EXAMPLE_SCAN, ref, None if cells else ENGINE_COMPARE_PATCHES, cells=cells)
    batch_size = cell_batch_size(BATCH, ref) if cells else BATCH
    shares = distinct_fractions(x, ref.info.metadata["network"])
    rows = [{"engine": "onnxruntime fp32", "run": ref.run, "note": "reference (the default)"}]
    if int8_path.is_file():
        rows.append({"engine": "onnxruntime int8", "run": Model(int8_path).run, "note": "--precision int8", "int8": True})
    try:
        ov = Model(model_path, engine="openvino")
    except InputError as exc:  # openvino is not installed: onnxruntime rows only
        print(f"{exc}\n")
        ov = None
    if ov is not None:
        rows.append({"engine": "openvino f32", "run": ov.run, "note": "--engine openvino"})
        try:
            mixed = Model(model_path, engine="openvino", precision="bf16")
        except InputError as exc:  # no bfloat16 instructions on this CPU
            print(f"{exc}\n")
        else:
            rows.append({"engine": "openvino mixed bf16", "run": mixed.run, "note": "--precision bf16 --engine openvino",
                         "bf16": True})
        run, used = _openvino_runner(model_path, "bf16")
        rows.append({"engine": f"openvino bf16 hint (ran {used})", "run": run, "note": "not equal outputs: information only"})
        if int8_path.is_file():
            run, used = _openvino_runner(int8_path, "f32")
            rows.append({"engine": "openvino, int8 file", "run": run, "note": "refused by puup: information only", "int8": True})
    expected = np.concatenate([ref.run(x[lo : lo + batch_size]) for lo in range(0, len(x), batch_size)])
    for row in rows:
        out = np.concatenate([row["run"](x[lo : lo + batch_size]) for lo in range(0, len(x), batch_size)])
        diff = np.abs(out - expected).max(axis=2)
        row.update(max_diff=float(diff.max()), q999_diff=float(np.quantile(diff, 0.999)),
                   tie_rows=int((diff > ENGINE_TOLERANCE).sum()), rows=diff.size, times=[])
    batch = x[:batch_size]
    for _ in range(rounds):
        for row in rows:
            row["times"] += _time_block(lambda f=row["run"]: f(batch), repeats)
    for row in rows:
        row["ms_per_patch"] = statistics.median(row.pop("times")) / batch_size * 1e3
        row["patch_points"], row["batch"], row["distinct"] = int(x.shape[1]), batch_size, shares
        del row["run"]
    return rows


def print_engine_table(model_path: Path, int8_path: Path, *, repeats: int, rounds: int, peak: float | None) -> None:
    """The engine tables (issue 13) as markdown, with the load average before and after each:
    the training width's ball patches, then the cell patches the default runs from
    defaults.CELL_MIN_POINTS points (GFLOP/s counted from the multiply-adds per point, which
    the wide patches keep: the levels keep the same fractions of their points)."""
    from puup.defaults import ENGINE_TOLERANCE
    from puup.model import Model

    info = Model(model_path, probe=False)
    net = info.info.metadata["network"]
    for cells in (False, True):
        start = os.getloadavg()
        rows = time_engines(model_path, int8_path, repeats=repeats, rounds=rounds, cells=cells)
        end = os.getloadavg()
        width, batch, shares = rows[0]["patch_points"], rows[0]["batch"], rows[0]["distinct"]
        gflop = 2 * count_macs({**net, "num_points": width}, shares) / 1e9
        dense = 2 * count_macs({**net, "num_points": width}) / 1e9
        print(f"load average (1, 5, 15 min) at the start: {start[0]:.2f} {start[1]:.2f} {start[2]:.2f}; "
              f"at the end: {end[0]:.2f} {end[1]:.2f} {end[2]:.2f} ({os.cpu_count()} cores)\n")
        kind = "cell patches" if cells else "ball patches"
        print(f"| engine, {kind} of {width} points, batch of {batch} | ms / patch | GFLOP/s | % of matmul peak | "
              f"max abs diff vs onnxruntime fp32 | 99.9th pct row diff | rows off by > {ENGINE_TOLERANCE:g} | what it is |")
        print("|---|---|---|---|---|---|---|---|")
        for row in rows:
            rate = gflop / (row["ms_per_patch"] / 1e3)
            ops = " (int8 ops)" if row.get("int8") else " (bf16 ops)" if row.get("bf16") else ""
            share = "n/a" if ops or peak is None else f"{100 * rate / peak:.0f}%"  # the peak is float32's
            print(f"| {row['engine']} | {row['ms_per_patch']:.1f} | {rate:.0f}{ops} | {share} | {row['max_diff']:.2g} | "
                  f"{row['q999_diff']:.2g} | {row['tie_rows']:,} of {row['rows']:,} | {row['note']} |")
        by_name = {row["engine"]: row for row in rows}
        if "openvino f32" in by_name:
            ort, ov = by_name["onnxruntime fp32"]["ms_per_patch"], by_name["openvino f32"]["ms_per_patch"]
            print(f"\nopenvino f32 / onnxruntime fp32 time ratio, this run: {ov / ort:.2f} "
                  f"(onnxruntime takes {ort / ov:.2f}x openvino's time; the issue's bar is 1.3x at equal outputs)")
        if "openvino mixed bf16" in by_name:
            ort, ov = by_name["onnxruntime fp32"]["ms_per_patch"], by_name["openvino f32"]["ms_per_patch"]
            mixed = by_name["openvino mixed bf16"]["ms_per_patch"]
            print(f"openvino mixed bf16 speed-up, this run: {ort / mixed:.2f}x onnxruntime fp32, {ov / mixed:.2f}x openvino f32 "
                  "(the issue's bar for a reduced precision: 2x the fp32 path)")
        if "onnxruntime int8" in by_name:
            ort, q = by_name["onnxruntime fp32"]["ms_per_patch"], by_name["onnxruntime int8"]["ms_per_patch"]
            print(f"onnxruntime int8 speed-up, this run: {ort / q:.2f}x onnxruntime fp32")
        print(f"\n{batch}-patch batches of {EXAMPLE_SCAN.name}; medians of {rounds} rounds x {repeats} calls, all cores; "
              f"differences over {rows[0]['rows'] // (width * info.rate)} patches; GFLOP/s from the fp32 network's "
              f"multiply-adds in every row: {gflop:.2f} GFLOP per patch, the MLPs on the distinct slots of each ball "
              f"({', '.join(f'{100 * v:.0f}%' for v in shares)} of the four levels' slots on these patches; "
              f"{dense:.2f} GFLOP with every slot).\n")


def _has_mixed_bf16() -> bool:
    """Whether `--precision bf16` runs here: openvino installed, on a CPU with bfloat16 instructions."""
    if find_spec("openvino") is None:
        return False
    from puup.model import openvino_has_bf16

    return openvino_has_bf16()


def dense_cloud(n: int, path: Path) -> Path:
    from puup.io import read_mesh, write_points
    from puup.sampling import normalise_mesh_vertices, sample_surface_points

    meshes = sorted(MESHES.iterdir())
    parts, rng = [], np.random.default_rng(0)
    for i, m in enumerate(meshes):
        mesh = read_mesh(m)
        v = normalise_mesh_vertices(mesh.vertices) + [3.0 * i, 0, 0]  # side by side, 1 m radius each
        parts.append(sample_surface_points(v, mesh.faces, n // len(meshes) + (i < n % len(meshes)), rng=rng).points)
    return write_points(path, np.concatenate(parts), force=True)


def run_upsample(src: Path, extra: list[str], patch_size: int) -> dict:
    out = src.with_name(src.stem + "_up.ply")
    summary, wall, peak = run_puup_json(["upsample", str(src), "-o", str(out), "--force", "--quiet", *extra])
    out.unlink()
    stages = {k: sum(p[k] for p in summary["passes"]) for k in ("tiling_s", "network_s", "refine_s", "merge_s")}
    # kept outputs per network evaluation: each input point's r outputs are kept once, out of r x patch width per patch
    evaluated = sum(p["patches"] * p.get("patch_points", patch_size) for p in summary["passes"])
    kept = sum(p["n_in"] for p in summary["passes"]) / evaluated
    tilings = "+".join(dict.fromkeys(p.get("tiling", "balls") for p in summary["passes"]))  # the tiling each pass ran
    return {"wall_s": wall, "peak_mib": peak, "out": summary["output_points"], "n": summary["input_points"], "kept": kept,
            "tilings": tilings,
            **stages}


def cpu_flags() -> set[str]:
    """The CPU's feature flags as Linux lists them (/proc/cpuinfo); empty elsewhere."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    return {flag for line in text.splitlines() if line.startswith("flags") for flag in line.split(":", 1)[1].split()}


# CPU flags of matrix units for each reduced precision: without one, torch's products run a slow
# reference loop (minutes for one 2048^2 product on the AMD EPYC of session 15), no peak to measure.
PRECISION_UNITS = {"bf16": ("avx512_bf16", "amx_bf16"), "int8": ("avx512_vnni", "avx_vnni", "amx_int8")}


def reduced_precision_peaks(size: int = 2048) -> dict:
    """GFLOP/s (GOP/s for int8) of a size^2 matmul in bf16 and int8 through torch (oneDNN: AMX and VNNI),
    the fastest of REPEATS calls like `matmul_peak_gflops`, for each precision the CPU has units for
    (PRECISION_UNITS); {} without torch."""
    try:
        import torch
    except ImportError:
        return {}
    out = {}
    flags = cpu_flags()
    a = torch.randn(size, size)
    runs = {}
    if flags & set(PRECISION_UNITS["bf16"]):
        runs["bf16"] = lambda x=a.to(torch.bfloat16): x @ x
    q = torch.randint(-128, 127, (size, size), dtype=torch.int8)
    if hasattr(torch, "_int_mm") and flags & set(PRECISION_UNITS["int8"]):
        runs["int8"] = lambda q=q: torch._int_mm(q, q)
    for name, run in runs.items():
        try:
            run()
        except RuntimeError:
            continue
        times = []
        for _ in range(REPEATS):
            t = time.perf_counter()
            run()
            times.append(time.perf_counter() - t)
        out[name] = 2 * size**3 / min(times) / 1e9
    return out


def small_files_table() -> str:
    """bench/small_files.py's table (22 files of 2048 points: one process against one per file)."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, str(Path(__file__).with_name("small_files.py"))], capture_output=True, text=True)
    return res.stdout.strip() if res.returncode == 0 else f"small files failed: {res.stderr.strip()[-300:]}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--checkpoint", type=Path, default=None, help="torch checkpoint of the same model, for the eager ratio [default: the model file's own weights, when torch is installed]")
    parser.add_argument("--sizes", default="100000,1000000")
    parser.add_argument("--sweep", action="store_true", help="also time batch sizes, optimisation levels and threads")
    parser.add_argument("--iters2-max", type=int, default=200_000, help="largest input also run with --iters 2 (x16)")
    parser.add_argument("--no-small-files", action="store_true", help="skip the 22-small-files throughput (bench/small_files.py)")
    parser.add_argument("--engines-only", action="store_true", help="print the engine table (onnxruntime, OpenVINO) alone")
    parser.add_argument("--repeats", type=int, default=REPEATS, help="timed calls per block of the engine table")
    parser.add_argument("--rounds", type=int, default=ENGINE_ROUNDS, help="rounds of the engine table (one block per engine each)")
    args = parser.parse_args()
    if args.repeats < 1 or args.rounds < 1:
        fail(f"--repeats and --rounds must be >= 1, got {args.repeats} and {args.rounds}")
    from puup.model import default_model_path, int8_model_path

    model_path = args.model or default_model_path()
    load_start = os.getloadavg()
    print(f"load average (1, 5, 15 min) at the start of the run: {load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f}\n")
    peak = matmul_peak_gflops()
    int8 = int8_model_path(model_path)
    if args.engines_only:
        print(f"matmul peak (numpy float32, best of 2048^2 and 4096^2, {os.cpu_count()} cores): {peak:.0f} GFLOP/s\n")
        print_engine_table(model_path, int8, repeats=args.repeats, rounds=args.rounds, peak=peak)
        return
    net = time_networks(model_path, args.checkpoint, int8)
    gflop = 2 * net["macs"] / 1e9
    ort_rate = gflop / (net["ort_ms_per_patch"] / 1e3)
    print(f"matmul peak (numpy float32, best of 2048^2 and 4096^2, {os.cpu_count()} cores): {peak:.0f} GFLOP/s")
    reduced = reduced_precision_peaks()
    for name, rate in reduced.items():
        print(f"matmul peak ({name}, torch 2048^2, {os.cpu_count()} cores): {rate:.0f} {'GOP' if name == 'int8' else 'GFLOP'}/s")
    for name in PRECISION_UNITS.keys() - reduced.keys():
        print(f"matmul peak ({name}): not measured, this CPU has no {' / '.join(PRECISION_UNITS[name])} units")
    print()
    print(f"ball patches of {BATCH}: the MLPs run on {', '.join(f'{100 * v:.0f}%' for v in net['distinct'])} of the four "
          f"levels' slots (the distinct points of each ball); {2 * net['dense_macs'] / 1e9:.2f} GFLOP per patch with every slot\n")
    print("| network, batch of 8 | ms / patch | GFLOP / patch | GFLOP/s | % of matmul peak |")
    print("|---|---|---|---|---|")
    print(f"| onnxruntime | {net['ort_ms_per_patch']:.1f} | {gflop:.2f} | {ort_rate:.0f} | {100 * ort_rate / peak:.0f}% |")
    if "int8_ms_per_patch" in net:
        rate = gflop / (net["int8_ms_per_patch"] / 1e3)
        print(f"| onnxruntime int8 | {net['int8_ms_per_patch']:.1f} | {gflop:.2f} | {rate:.0f} (int8 ops) | n/a |")
    if "torch_ms_per_patch" in net:
        rate = gflop / (net["torch_ms_per_patch"] / 1e3)
        print(f"| torch eager | {net['torch_ms_per_patch']:.1f} | {gflop:.2f} | {rate:.0f} | {100 * rate / peak:.0f}% |")
        print(f"\nonnxruntime / torch eager time ratio: {net['ort_ms_per_patch'] / net['torch_ms_per_patch']:.2f}")
    if "int8_ms_per_patch" in net:
        print(f"onnxruntime int8 / fp32 time ratio: {net['int8_ms_per_patch'] / net['ort_ms_per_patch']:.2f}")
    print()
    print_engine_table(model_path, int8, repeats=args.repeats, rounds=args.rounds, peak=peak)
    if args.sweep:
        print("| onnxruntime session (fp32) | ms / patch |")
        print("|---|---|")
        for label, ms in sweep_session_settings(model_path):
            print(f"| {label} | {ms:.1f} |")
        print()
    bf16 = _has_mixed_bf16()
    from puup.model import available_engines

    ov = "openvino" in available_engines()
    from puup.model import Model

    patch_size = Model(model_path, probe=False).patch_size
    print("| input points | passes | engine | precision | spread | tiling | output points | wall s | input points/s | peak RSS MiB | kept outputs / evaluation | tiling s | network s | refinement s | merge s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(s) for s in args.sizes.split(",") if s.strip()):
            src = dense_cloud(n, Path(tmp) / f"dense_{n}.ply")
            # (passes, engine, precision, spreading iterations, tiling): the default first, then the ball
            # tiling it replaced; int8 with and without spreading; OpenVINO f32 and mixed bf16
            runs = [(1, "onnxruntime", "fp32", SPREAD_ITERS, "auto"), (1, "onnxruntime", "fp32", SPREAD_ITERS, "balls")]
            runs += [(2, "onnxruntime", "fp32", SPREAD_ITERS, "auto")] if n <= args.iters2_max else []
            runs += [(1, "openvino", "fp32", SPREAD_ITERS, "auto")] if ov else []
            runs += [(1, "onnxruntime", "int8", SPREAD_ITERS, "auto"), (1, "onnxruntime", "int8", 0, "auto")] if int8.is_file() else []
            runs += [(1, "openvino", "bf16", SPREAD_ITERS, "auto")] if bf16 else []
            for iters, engine, precision, spread, tiling in runs:
                model = ["--model", str(int8 if precision == "int8" else model_path), "--engine", engine]
                if precision == "bf16":
                    model += ["--precision", "bf16"]
                r = run_upsample(src, ["--iters", str(iters), "--spread", str(spread), "--tiling", tiling, *model], patch_size)
                print(f"| {r['n']:,} | {iters} | {engine} | {precision} | {spread} | {r['tilings']} | {r['out']:,} | {r['wall_s']:.1f} | {r['n'] / r['wall_s']:,.0f} | "
                      f"{r['peak_mib']:.0f} | {r['kept']:.2f} | {r['tiling_s']:.1f} | {r['network_s']:.1f} | {r['refine_s']:.1f} | "
                      f"{r['merge_s']:.1f} |", flush=True)
    if not args.no_small_files:
        print()
        print(small_files_table())
    load_end = os.getloadavg()
    print(f"\nload average (1, 5, 15 min) at the end of the run: {load_end[0]:.2f} {load_end[1]:.2f} {load_end[2]:.2f}")


if __name__ == "__main__":
    main()
