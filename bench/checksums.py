"""Checksums of the outputs of every puup command on the bundled example and two shared scans.

A refactor must not change what puup writes: run this before and after, and compare.

    python bench/checksums.py > before.txt
    ... change the code ...
    python bench/checksums.py > after.txt && diff before.txt after.txt

Each line is ``sha256  case``: the written file's bytes, or a command's stdout (``eval
--json``, ``info --json``) with run-time fields (seconds, paths) removed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCANS = ROOT.parent / "shared" / "data" / "scans"
# JSON keys whose values depend on the run (time, absolute paths), not on the computation.
VOLATILE_KEYS = ("seconds", "path", "input", "output", "model", "pred", "mesh", "gt", "time")


def _strip_volatile(obj):
    if isinstance(obj, dict):
        return {k: _strip_volatile(v) for k, v in obj.items()
                if not any(k == key or k.endswith("_" + key) or k.startswith(key + "_") for key in VOLATILE_KEYS)}
    if isinstance(obj, list):
        return [_strip_volatile(v) for v in obj]
    return obj


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def cases(tmp: Path) -> list[tuple[str, list[str], Path | None]]:
    """(name, puup arguments, output file or None for stdout)."""
    milk = ROOT / "examples" / "milk.pcd"
    hippo, bunny, autzen = SCANS / "hippo.ply", SCANS / "bunny_scan.pts", SCANS / "autzen_trim.las"
    for path in (milk, hippo, bunny, autzen):
        if not path.is_file():
            raise SystemExit(f"Error: {path} is missing; this benchmark needs the shared data beside the checkout")
    t = tmp
    # the val mesh's own vertices as a small input with a true surface to score against
    knight = SCANS.parent / "meshes" / "val" / "knight.off"
    knight_xyz = t / "knight.xyz"
    lines = knight.read_text().split("\n")
    n_vertices = int(lines[1].split()[0])
    knight_xyz.write_text("\n".join(lines[2:2 + n_vertices]) + "\n")
    return [
        ("upsample milk.pcd", ["upsample", str(milk), "-o", str(t / "milk_x4.pcd")], t / "milk_x4.pcd"),
        ("upsample milk.pcd --iters 2", ["upsample", str(milk), "--iters", "2", "-o", str(t / "milk_x16.pcd")], t / "milk_x16.pcd"),
        ("upsample milk.pcd --rate 2.5 -o .ply", ["upsample", str(milk), "--rate", "2.5", "-o", str(t / "milk_x2.5.ply")], t / "milk_x2.5.ply"),
        ("upsample milk.pcd --precision int8", ["upsample", str(milk), "--precision", "int8", "-o", str(t / "milk_int8.pcd")], t / "milk_int8.pcd"),
        ("upsample milk.pcd --spread 0", ["upsample", str(milk), "--spread", "0", "-o", str(t / "milk_s0.pcd")], t / "milk_s0.pcd"),
        ("upsample milk.pcd --no-refine -o .xyz", ["upsample", str(milk), "--no-refine", "-o", str(t / "milk_raw.xyz")], t / "milk_raw.xyz"),
        ("upsample hippo.ply", ["upsample", str(hippo), "-o", str(t / "hippo_x4.ply")], t / "hippo_x4.ply"),
        ("upsample bunny_scan.pts", ["upsample", str(bunny), "-o", str(t / "bunny_x4.pts")], t / "bunny_x4.pts"),
        ("upsample autzen_trim.las", ["upsample", str(autzen), "-o", str(t / "autzen_x4.las")], t / "autzen_x4.las"),
        ("reconstruct milk_x4.pcd", ["reconstruct", str(t / "milk_x4.pcd"), "-o", str(t / "milk_mesh.ply")], t / "milk_mesh.ply"),
        ("reconstruct hippo_x4.ply -o .obj", ["reconstruct", str(t / "hippo_x4.ply"), "-o", str(t / "hippo_mesh.obj")], t / "hippo_mesh.obj"),
        ("upsample milk.pcd --reconstruct", ["upsample", str(milk), "--reconstruct", "-o", str(t / "milkr_x4.ply")], t / "milkr_x4_mesh.ply"),
        ("upsample knight.xyz", ["upsample", str(knight_xyz), "-o", str(t / "knight_x4.xyz")], t / "knight_x4.xyz"),
        ("eval knight_x4.xyz --mesh knight.off --gt knight.xyz --json",
         ["eval", str(t / "knight_x4.xyz"), "--mesh", str(knight), "--gt", str(knight_xyz), "--json"], None),
        ("info --json", ["info", "--json"], None),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--puup", default=shutil.which("puup"), help="the puup executable")
    parser.add_argument("--upsample-args", default="", help="extra flags for every upsample command, e.g. '--denoise off' "
                        "(to compare with a release that had no such step)")
    args = parser.parse_args()
    extra = args.upsample_args.split()
    if not args.puup:
        raise SystemExit("Error: no puup on PATH; install the project (pip install -e .) or pass --puup")
    with tempfile.TemporaryDirectory(prefix="puup-checksums-") as tmp:
        for name, argv, out in cases(Path(tmp)):
            command = [args.puup, *argv] + (["--quiet"] if argv[0] != "info" else []) + (extra if argv[0] == "upsample" else [])
            run = subprocess.run(command, capture_output=True, timeout=1800)
            if run.returncode != 0:
                print(f"FAILED ({run.returncode})  {name}: {run.stderr.decode(errors='replace').strip()[-300:]}")
                continue
            if out is not None:
                digest = _sha(out.read_bytes())
            else:
                digest = _sha(json.dumps(_strip_volatile(json.loads(run.stdout)), sort_keys=True).encode())
            print(f"{digest}  {name}", flush=True)
    sys.exit(0)


if __name__ == "__main__":
    main()
