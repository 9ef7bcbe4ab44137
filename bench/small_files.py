"""Small files (issue 13, goal 4): one `puup upsample DIR` process against one process per file.

    python bench/small_files.py [--files 22] [--points 2048]

Writes --files Poisson-disk samples of --points points (one per train mesh, in name order)
to a temporary folder, then times, with the load average before and after:
- one `puup upsample FOLDER -o OUT` process (interpreter start, imports, one onnxruntime
  session and warm-up, every file), wall seconds per file;
- one `puup upsample FILE` process per file, wall seconds per file.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import fail, list_meshes

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT.parent / "shared" / "data" / "meshes" / "train"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=22, help="number of files (default 22)")
    parser.add_argument("--points", type=int, default=2048, help="points per file (default 2048)")
    args = parser.parse_args()
    # the puup of this interpreter's environment first: `.venv/bin/python bench/...` without activating it
    # leaves that environment's bin off PATH
    puup = shutil.which("puup", path=str(Path(sys.executable).parent)) or shutil.which("puup")
    if puup is None:
        fail("no puup beside this Python or on PATH; install the project first (pip install -e .)")
    from puup.io import read_mesh, write_points
    from puup.sampling import normalise_mesh_vertices, sample_poisson_disk

    meshes = list_meshes(MESHES)[: args.files]
    if len(meshes) < args.files:
        fail(f"{MESHES} has {len(meshes)} meshes, fewer than --files {args.files}")
    with tempfile.TemporaryDirectory(prefix="puup-small-") as tmp:
        src, out, out2 = Path(tmp) / "in", Path(tmp) / "out", Path(tmp) / "out2"
        for d in (src, out, out2):
            d.mkdir()
        for i, path in enumerate(meshes):
            mesh = read_mesh(path)
            v = normalise_mesh_vertices(mesh.vertices)
            write_points(src / f"{path.stem}.xyz", sample_poisson_disk(v, mesh.faces, args.points, rng=np.random.default_rng(i)))
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        subprocess.run([puup, "upsample", str(src), "-o", str(out), "--quiet"], check=True, stdout=subprocess.DEVNULL)
        one = time.perf_counter() - t0
        t0 = time.perf_counter()
        for f in sorted(src.iterdir()):
            subprocess.run([puup, "upsample", str(f), "-o", str(out2 / f.name), "--quiet"], check=True, stdout=subprocess.DEVNULL)
        each = time.perf_counter() - t0
        load1 = os.getloadavg()
        same = all((out / f"{f.stem}_x4.xyz").read_bytes() == (out2 / f.name).read_bytes() for f in src.iterdir())
    print(f"{args.files} files of {args.points} points, x4 ({os.cpu_count()} CPUs; load average "
          f"{load0[0]:.2f} at start, {load1[0]:.2f} at end)")
    print("| mode | wall s | s per file |\n|---|---|---|")
    print(f"| one process, `puup upsample FOLDER` | {one:.1f} | {one / args.files:.2f} |")
    print(f"| one process per file | {each:.1f} | {each / args.files:.2f} |")
    print(f"outputs identical: {same}")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
