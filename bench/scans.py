"""Time and peak memory of `puup upsample` on the real scans (issue 2).

    python bench/scans.py [--scans DIR] [--model PATH] [--iters 1]

Each scan runs in a fresh `puup upsample` process (no flags but -o, --force, --quiet
and --json), so the peak RSS is that of the whole command. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from common import run_puup_json

SCANS = Path(__file__).resolve().parents[2] / "shared" / "data" / "scans"
# Formats `puup upsample` reads (LAS is issue 6).
READABLE = (".ply", ".pcd", ".pts", ".xyz", ".txt")


def run_one(scan: Path, out_dir: Path, extra: list[str]) -> dict:
    out = out_dir / f"{scan.stem}_up{scan.suffix}"
    summary, wall, peak_mib = run_puup_json(["upsample", str(scan), "-o", str(out), "--force", "--quiet", *extra])
    return {"scan": scan.name, "input": summary["input_points"], "dropped": summary["dropped_nonfinite"],
            "output": summary["output_points"], "wall_s": wall, "peak_mib": peak_mib,
            "patches": sum(p["patches"] for p in summary["passes"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=Path, default=SCANS, help="folder of scans")
    parser.add_argument("--model", type=Path, default=None, help="ONNX model [default: bundled]")
    parser.add_argument("--iters", type=int, default=None, help="passes of the model")
    args = parser.parse_args()
    extra = (["--model", str(args.model)] if args.model else []) + (["--iters", str(args.iters)] if args.iters else [])
    scans = sorted(p for p in args.scans.iterdir() if p.suffix.lower() in READABLE)
    print("| scan | finite input points | dropped non-finite | output points | patches | wall s | input points/s | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for scan in scans:
            r = run_one(scan, Path(tmp), extra)
            print(f"| {r['scan']} | {r['input']:,} | {r['dropped']:,} | {r['output']:,} | {r['patches']:,} | "
                  f"{r['wall_s']:.1f} | {r['input'] / r['wall_s']:,.0f} | {r['peak_mib']:.0f} |")


if __name__ == "__main__":
    main()
