"""The real scans (issues 2 and 12): time and peak memory of `puup upsample`, and the
self-supervised quality protocol.

    python bench/scans.py [--scans DIR] [--model PATH] [--iters 1]
    python bench/scans.py --quality [--scans DIR] [--crop 40000] [--seed 0]
                          [--methods midpoint,ear,puup-off,puup-auto] [--out results.json]

Timing (issue 2): each readable scan runs in a fresh `puup upsample` process (no flags
but -o, --force, --quiet and --json), so the peak RSS is that of the whole command.

--quality (issue 12, goal 3): there is no true surface for a real scan, so the scan is its
own reference. Each scan (every readable one, LAS included; non-finite rows dropped) is
cropped to the --crop points nearest a seeded random point of it (the whole scan if it has
fewer); a seeded random quarter of the crop is the input; each method upsamples it x4 to
exactly 4 N points (trimmed by farthest point sampling where a method overshoots), and the
output is scored against the full crop. Distances are in units of s, the crop's median
nearest-neighbour spacing:
- accuracy: mean distance output -> crop; "accuracy, generated": the same over the output
  points that are not copies of an input point (the input is a subset of the crop, so a
  method that keeps its input scores 0 on that quarter of its points);
- completeness: mean distance crop -> output;
- precision / recall / F at tau = 1 s: the share of output points within tau of the crop,
  of crop points within tau of the output, and their harmonic mean;
- NN CV: coefficient of variation (std / mean) of each output point's distance to its
  nearest other output point (0 = perfectly even spacing).
Methods: midpoint and CGAL EAR (bench/baselines.py, EAR needs the `cgal` package), and
puup through its Python API, `Upsampler(threads=2).upsample(points, rate=4, denoise=...)`
with denoise "off" and "auto". stdout: markdown (one table per scan, then the wins per
metric and the means over scans, with the seeds, the command and the load average);
progress goes to stderr.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import cpu_name, fail, run_puup_json

SCANS = Path(__file__).resolve().parents[2] / "shared" / "data" / "scans"
# Formats the timing table reads (issue 2's table; LAS came later, with issue 6).
READABLE = (".ply", ".pcd", ".pts", ".xyz", ".txt")
# Formats the quality protocol reads: every point format puup reads.
QUALITY_READABLE = READABLE + (".las", ".laz")
# Points kept around the seeded centre: the issue's ~40k-point crop.
CROP_POINTS = 40_000
# Share of the crop given as input; the methods upsample it by RATE, back to the crop's size.
INPUT_FRACTION = 0.25
RATE = 4
# F-score threshold, in crop spacings: a new point within one spacing of a real point is on
# the scan at the scan's own resolution.
F_THRESHOLD_SPACINGS = 1.0
# onnxruntime threads of puup's runs: the machine's 2 cores.
PUUP_THREADS = 2
# Methods, in table order: key -> row label.
METHODS = {"midpoint": "midpoint", "ear": "CGAL EAR", "puup-off": "puup (denoise off)", "puup-auto": "puup (denoise auto)"}
# Metric columns: key -> (header, True when higher is better, decimals shown).
METRICS = {
    "accuracy": ("accuracy ↓", False, 3),
    "accuracy_generated": ("accuracy, generated ↓", False, 3),
    "completeness": ("completeness ↓", False, 3),
    "precision": ("precision ↑", True, 3),
    "recall": ("recall ↑", True, 3),
    "f_score": ("F ↑", True, 3),
    "nn_cv": ("NN CV ↓", False, 3),
}


# ----------------------------------------------------------------------------- timing (issue 2)


def run_one(scan: Path, out_dir: Path, extra: list[str]) -> dict:
    out = out_dir / f"{scan.stem}_up{scan.suffix}"
    summary, wall, peak_mib = run_puup_json(["upsample", str(scan), "-o", str(out), "--force", "--quiet", *extra])
    return {"scan": scan.name, "input": summary["input_points"], "dropped": summary["dropped_nonfinite"],
            "output": summary["output_points"], "wall_s": wall, "peak_mib": peak_mib,
            "patches": sum(p["patches"] for p in summary["passes"])}


def timing(scans: list[Path], extra: list[str]) -> None:
    print("| scan | finite input points | dropped non-finite | output points | patches | wall s | input points/s | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for scan in scans:
            r = run_one(scan, Path(tmp), extra)
            print(f"| {r['scan']} | {r['input']:,} | {r['dropped']:,} | {r['output']:,} | {r['patches']:,} | "
                  f"{r['wall_s']:.1f} | {r['input'] / r['wall_s']:,.0f} | {r['peak_mib']:.0f} |")


# ----------------------------------------------------------------------------- quality (issue 12)


def crop_nearest(points: np.ndarray, n: int, *, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """The ``n`` points of ``points (M, 3)`` nearest a point of it drawn from ``rng`` (all
    of them if M <= n; the centre is drawn either way), in their original order:
    ``((min(n, M), 3) float64, index of the centre)``. A spatial crop: one connected piece
    of the scan at its own density."""
    from scipy.spatial import cKDTree

    centre = int(rng.integers(len(points)))
    if len(points) <= n:
        return points, centre
    _, idx = cKDTree(points).query(points[centre], k=n)
    return points[np.sort(idx)], centre


def nearest_distances(points: np.ndarray, queries: np.ndarray, *, exclude_self: bool = False) -> np.ndarray:
    """Distance from each query to its nearest point of ``points`` (to its nearest other
    point when the queries are the points themselves, ``exclude_self``): ``(Q,) float64``,
    not squared."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(queries, k=2 if exclude_self else 1, workers=PUUP_THREADS)
    return d[:, 1] if exclude_self else d


def score(out: np.ndarray, crop: np.ndarray, inputs: np.ndarray, spacing: float) -> dict:
    """The protocol's metrics of ``out (4N, 3)`` against ``crop (M, 3)``, distances in units
    of ``spacing`` (the crop's median NN spacing). ``inputs (N, 3)``: the method's input,
    to tell its copies from generated points."""
    to_crop = nearest_distances(crop, out) / spacing
    to_out = nearest_distances(out, crop) / spacing
    copied = nearest_distances(inputs, out) == 0.0
    precision = float(np.mean(to_crop <= F_THRESHOLD_SPACINGS))
    recall = float(np.mean(to_out <= F_THRESHOLD_SPACINGS))
    nn = nearest_distances(out, out, exclude_self=True)
    return {
        "accuracy": float(to_crop.mean()),
        "accuracy_generated": float(to_crop[~copied].mean()) if (~copied).any() else float("nan"),
        "completeness": float(to_out.mean()),
        "precision": precision,
        "recall": recall,
        "f_score": 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0,
        "nn_cv": float(nn.std() / nn.mean()),
        "copied_inputs": int(copied.sum()),
    }


def make_methods(names: list[str], model: Path | None, seed: int) -> dict:
    """Row label -> ``f(points (N, 3)) -> (4 N, 3) float64`` for each method key in ``names``."""
    import baselines

    methods = {}
    upsampler = None
    for name in names:
        if name == "midpoint":
            methods[METHODS[name]] = lambda p: baselines.midpoint_upsample(p, RATE * len(p), seed=seed)
        elif name == "ear":
            if not baselines.cgal_available():
                fail("--methods ear needs the cgal package (pip install cgal), or leave ear out of --methods")
            methods[METHODS[name]] = lambda p: baselines.ear_upsample(p, RATE * len(p), seed=seed)
        else:
            import puup

            upsampler = upsampler or puup.Upsampler(model, threads=PUUP_THREADS)
            mode = name.removeprefix("puup-")

            def run_puup(p, mode=mode):
                out = upsampler.upsample(p, rate=RATE, denoise=mode, seed=seed, carry_attributes=False).points
                return out if len(out) == RATE * len(p) else baselines.reduce_to_count(out, RATE * len(p), seed=seed)

            methods[METHODS[name]] = run_puup
    return methods


def parse_methods(text: str) -> list[str]:
    import difflib

    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if n not in METHODS:
            close = difflib.get_close_matches(n, list(METHODS), n=1)
            fail(f"--methods: unknown method {n!r}{f' (did you mean {close[0]!r}?)' if close else ''}; "
                 f"choose from {', '.join(METHODS)}")
    if not names:
        fail(f"--methods is empty; choose from {', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def best_cells(rows: dict[str, dict]) -> dict[str, set[str]]:
    """Metric -> the row labels whose value, as printed, is the best of the column (ties all win)."""
    best = {}
    for key, (_, higher, digits) in METRICS.items():
        shown = {label: round(r[key], digits) for label, r in rows.items() if np.isfinite(r[key])}
        if shown:
            target = max(shown.values()) if higher else min(shown.values())
            best[key] = {label for label, v in shown.items() if v == target}
    return best


def print_table(rows: dict[str, dict], extra: dict | None = None) -> None:
    """One markdown row per method (``rows``: label -> metrics), the best of each metric
    column in bold; ``extra``: header -> ``format(row) -> str`` of unranked columns."""
    best = best_cells(rows)
    extra = extra or {}
    print("| method | " + " | ".join(h for h, _, _ in METRICS.values()) + "".join(f" | {h}" for h in extra) + " |")
    print("|---" * (1 + len(METRICS) + len(extra)) + "|")
    for label, r in rows.items():
        cells = []
        for key, (_, _, digits) in METRICS.items():
            text = f"{r[key]:.{digits}f}" if np.isfinite(r[key]) else "–"
            cells.append(f"**{text}**" if label in best.get(key, ()) else text)
        print(f"| {label} | " + " | ".join(cells) + "".join(f" | {cell(r)}" for cell in extra.values()) + " |", flush=True)


def load_average() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def quality(scans: list[Path], args: argparse.Namespace) -> None:
    from puup.io import read_points

    names = parse_methods(args.methods)
    if args.crop < 8:
        fail(f"--crop must be at least 8 points (a quarter of it feeds the methods), got {args.crop}")
    methods = make_methods(names, args.model, args.seed)
    root = Path(__file__).resolve().parents[1]
    where = os.path.relpath(os.getcwd(), root)
    command = ("" if where == "." else f"cd {where} && ") + "python " + shlex.join(sys.argv)
    started = time.perf_counter()
    print(f"Real scans, self-supervised protocol (issue 12, goal 3), {datetime.date.today().isoformat()}, "
          f"{cpu_name()}, {os.cpu_count()} CPUs\n")
    print(f"- command: `{command}`")
    print(f"- load average at start (1, 5, 15 min): {load_average()}")
    print(f"- seeds: crop centre and input quarter `numpy.random.default_rng({args.seed})` (one generator, "
          f"centre drawn first); every method's seed={args.seed}")
    print(f"- crop: the {args.crop:,} points nearest the centre (the whole scan if smaller); input: a random "
          f"{INPUT_FRACTION:.0%} of the crop; x{RATE}; reference: the full crop; distances in crop spacings s "
          f"(median NN distance); F at {F_THRESHOLD_SPACINGS:g} s\n")
    record = {"command": command, "seed": args.seed, "crop": args.crop, "load_start": os.getloadavg(), "scans": {}}
    per_scan = {}
    for scan in scans:
        cloud = read_points(scan)
        rng = np.random.default_rng(args.seed)
        crop, centre = crop_nearest(cloud.points, args.crop, rng=rng)
        keep = np.sort(rng.choice(len(crop), int(len(crop) * INPUT_FRACTION), replace=False))
        inputs = crop[keep]
        spacing = float(np.median(nearest_distances(crop, crop, exclude_self=True)))
        if not spacing > 0:
            fail(f"{scan.name}: the crop's median nearest-neighbour spacing is {spacing}; deduplicate the scan")
        rows = {}
        for label, method in methods.items():
            print(f"{scan.name}: {label} on {len(inputs):,} points ...", file=sys.stderr, flush=True)
            t = time.perf_counter()
            out = np.asarray(method(inputs), dtype=np.float64)
            seconds = time.perf_counter() - t
            if out.shape != (RATE * len(inputs), 3):
                raise RuntimeError(f"{label} returned {out.shape}, expected ({RATE * len(inputs)}, 3)")
            rows[label] = score(out, crop, inputs, spacing) | {"seconds": seconds}
        per_scan[scan.name] = rows
        record["scans"][scan.name] = {"points": len(cloud.points), "dropped_nonfinite": cloud.n_dropped, "crop": len(crop),
                                      "centre_index": centre, "spacing": spacing, "input": len(inputs),
                                      "output": RATE * len(inputs), "methods": rows}  # fmt: skip
        print(f"### {scan.name}\n")
        print(f"{len(cloud.points):,} finite points ({cloud.n_dropped:,} non-finite dropped); crop {len(crop):,} around "
              f"point {centre:,}; s = {spacing:.4g} (scan units); input {len(inputs):,} → {RATE * len(inputs):,}\n")
        print_table(rows, {"copied inputs": lambda r: f"{r['copied_inputs']:,}", "seconds": lambda r: f"{r['seconds']:.1f}"})
        print()
    labels = list(methods)
    print(f"### Summary over {len(per_scan)} scans\n")
    print("Wins per metric (scans where the method has the column's best value as printed; ties count for each):\n")
    print("| method | " + " | ".join(h for h, _, _ in METRICS.values()) + " |")
    print("|---" * (1 + len(METRICS)) + "|")
    wins = {label: {key: 0 for key in METRICS} for label in labels}
    for rows in per_scan.values():
        for key, winners in best_cells(rows).items():
            for label in winners:
                wins[label][key] += 1
    for label in labels:
        print(f"| {label} | " + " | ".join(str(wins[label][key]) for key in METRICS) + " |")
    print("\nMeans over scans:\n")
    means = {label: {key: float(np.nanmean([rows[label][key] for rows in per_scan.values()])) for key in METRICS} for label in labels}
    print_table(means)
    baseline_labels = [METHODS[n] for n in ("midpoint", "ear") if n in names]
    if baseline_labels:
        print("\nIssue 12, goal 3 (puup beats the baselines on F and completeness, accuracy no worse than theirs):\n")
        for name in (n for n in names if n.startswith("puup")):
            p = METHODS[name]
            for scan, rows in per_scan.items():
                base = [rows[b] for b in baseline_labels]
                f = all(rows[p]["f_score"] > b["f_score"] for b in base)
                c = all(rows[p]["completeness"] < b["completeness"] for b in base)
                a = all(rows[p]["accuracy"] <= b["accuracy"] for b in base)
                print(f"- [{'x' if f and c and a else ' '}] {p}, {scan}: F {'yes' if f else 'no'}, "
                      f"completeness {'yes' if c else 'no'}, accuracy {'yes' if a else 'no'}")
    record["load_end"] = os.getloadavg()
    print(f"\n- load average at end (1, 5, 15 min): {load_average()}; {time.perf_counter() - started:.0f} s in all")
    if args.out:
        args.out.write_text(json.dumps(record, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=Path, default=SCANS, help="folder of scans")
    parser.add_argument("--model", type=Path, default=None, help="ONNX model [default: bundled]")
    parser.add_argument("--iters", type=int, default=None, help="passes of the model (timing only)")
    parser.add_argument("--quality", action="store_true", help="run issue 12's self-supervised quality protocol instead of the timing")
    parser.add_argument("--crop", type=int, default=CROP_POINTS, help="points per crop (quality)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the crop, the input quarter and the methods (quality)")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)} (quality)")
    parser.add_argument("--out", type=Path, default=None, help="also write the quality results as JSON")
    args = parser.parse_args()
    if not args.scans.is_dir():
        fail(f"scans folder {args.scans} does not exist; pass --scans DIR")
    suffixes = QUALITY_READABLE if args.quality else READABLE
    scans = sorted(p for p in args.scans.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    if not scans:
        fail(f"scans folder {args.scans} has no {', '.join(suffixes)} files")
    if args.quality:
        quality(scans, args)
    else:
        extra = (["--model", str(args.model)] if args.model else []) + (["--iters", str(args.iters)] if args.iters else [])
        timing(scans, extra)


if __name__ == "__main__":
    main()
