"""Fuzz the point readers: seeded mutants of small valid files of every format, each read
under a memory cap and a time cap in a worker process.

    python bench/fuzz.py                       # 1,000 mutants of each of the 11 seed files
    python bench/fuzz.py --mutants 200 --formats ply-ascii,las
    python bench/fuzz.py --reproduce las 17    # write mutant 17 of the LAS seed to ./fuzz_las_17.las

Every mutant must end in one of two ways: a `PointCloud` of finite points, or puup's
`InputError` with one line. Anything else is counted against the readers: a crash (the
worker died), a hang (no answer within --timeout s), a MemoryError (more than
--memory-mib MiB above the worker's own size: a small file must never need that much), an
InputError of several lines, or any other exception. tests/test_fuzz.py runs a few hundred
mutants of each format; the counts of a long run are in docs/benchmarks.md.

Mutations (1-3 per mutant, positions biased towards the header): byte overwrites,
truncation, random insertions and deletions, a duplicated slice, a header number replaced
by an extreme one (0, -1, 2^31 - 1, 2^32, 10^12, 10^30, ...), an extreme binary integer
written over a field near the start, and hostile tokens (nan, inf, 1e400, [/x], list, ²).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# Outcomes that are not the readers' fault; every other outcome is counted as a failure.
GOOD = ("ok", "input_error")
BAD = ("crash", "hang", "memory", "multiline", "other")
# Bytes from the start treated as "the header" when a mutation picks where to strike.
HEADER_BYTES = 400
# Extreme numbers written over the header's numbers (counts, sizes, versions).
EXTREME_NUMBERS = [b"0", b"1", b"-1", b"2", b"255", b"65536", b"2147483647", b"4294967296", b"1000000000000",
                   b"1" + b"0" * 30, b"9" * 400, b"1e9", b"nan"]  # fmt: skip
# Extreme binary integers written over a field near the start (LAS header fields, PCD sizes).
EXTREME_INTS = [0, 1, 0x7F, 0xFF, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 2**63 - 1, 2**64 - 1]
# Tokens inserted anywhere: values the parsers must refuse or drop, and rich markup.
HOSTILE_TOKENS = [b" nan ", b" inf ", b" -inf ", b" 1e400 ", b"[/x]", b"[bold]", b" list ", b"\xc2\xb2", b"\x00",
                  b"\n", b"\r", b" end_header\n", b"\nDATA ascii\n", b"property list uchar float x\n"]  # fmt: skip


def seed_files() -> dict[str, tuple[str, bytes]]:
    """Small valid files of every format the readers take: name -> (suffix, bytes)."""
    from puup.io import write_points

    rng = np.random.default_rng(0)
    points = rng.normal(size=(40, 3))
    colors = rng.integers(0, 256, size=(40, 3)).astype(np.uint8)
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    intensity = rng.uniform(0, 100, size=40).astype(np.float32)
    ascii_rows = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in points[:20])
    files = {
        "ply-ascii": (".ply", (
            "ply\nformat ascii 1.0\ncomment fuzz seed\nelement vertex 20\nproperty float x\nproperty float y\n"
            "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
            + ascii_rows + "3 0 1 2\n"
        ).encode()),
        "pcd-ascii": (".pcd", (
            "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 20\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 20\nDATA ascii\n" + ascii_rows
        ).encode()),
        "xyz": (".xyz", ascii_rows.encode()),
        # A count line, then x y z intensity r g b (Leica PTS).
        "pts": (".pts", ("20\n" + "".join(
            f"{x:.4f} {y:.4f} {z:.4f} 7 {r} {g} {b}\n" for (x, y, z), (r, g, b) in zip(points[:20], colors[:20])
        )).encode()),
        # A face element before the vertices, with a list property (the slow path).
        "ply-mesh": (".ply", (ROOT / "tests" / "data" / "cube_faces.ply").read_bytes()),
        # Written by open3d: LZF with back references, which puup's own writer never makes.
        "pcd-compressed": (".pcd", (ROOT / "tests" / "data" / "tiny_o3d_compressed.pcd").read_bytes()),
    }
    with tempfile.TemporaryDirectory(prefix="puup-fuzz-seeds-") as tmp:
        attributes = {"colors": colors, "normals": normals, "intensity": intensity}
        for name, suffix, attrs in (
            ("ply-binary", ".ply", attributes), ("pcd-binary", ".pcd", attributes),
            ("las", ".las", {"colors": colors, "intensity": intensity}), ("laz", ".laz", {"intensity": intensity}),
        ):  # fmt: skip
            path = write_points(Path(tmp) / f"seed{suffix}", points * 10 + 100, attributes=attrs)
            files[name] = (suffix, path.read_bytes())
        big_endian = files["ply-binary"][1].replace(b"binary_little_endian", b"binary_big_endian", 1)
        header, body = big_endian.split(b"end_header\n", 1)
        # the same values, byte-swapped record by record: 3 doubles, 3 floats, 3 uchars, 1 float
        record = np.dtype([("xyz", "<f8", 3), ("n", "<f4", 3), ("c", "u1", 3), ("i", "<f4")])
        swapped = np.frombuffer(body, dtype=record).astype(record.newbyteorder(">"))
        files["ply-binary-be"] = (".ply", header + b"end_header\n" + swapped.tobytes())
    return files


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """One seeded mutant of ``data`` (see the module docstring for the mutations)."""
    out = bytearray(data)

    def position(extra: int = 0) -> int:
        top = HEADER_BYTES if rng.random() < 0.5 else len(out)
        return int(rng.integers(0, max(1, min(top, len(out)) + extra)))

    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(8))
        if op == 0:  # overwrite 1-8 bytes
            for _ in range(int(rng.integers(1, 9))):
                if out:
                    out[position()] = int(rng.integers(256))
        elif op == 1:  # truncate
            del out[int(rng.integers(0, len(out) + 1)) :]
        elif op == 2:  # insert random bytes
            at = position(1)
            out[at:at] = rng.integers(0, 256, size=int(rng.integers(1, 65))).astype(np.uint8).tobytes()
        elif op == 3:  # delete a range
            at = position()
            del out[at : at + int(rng.integers(1, 65))]
        elif op == 4:  # a header number replaced by an extreme one
            runs = [m for m in re.finditer(rb"-?\d+(\.\d+)?", bytes(out[:1024]))]
            if runs:
                run = runs[int(rng.integers(len(runs)))]
                out[run.start() : run.end()] = EXTREME_NUMBERS[int(rng.integers(len(EXTREME_NUMBERS)))]
        elif op == 5:  # an extreme binary integer over a field near the start
            width = int(rng.choice([1, 2, 4, 8]))
            value = EXTREME_INTS[int(rng.integers(len(EXTREME_INTS)))] & ((1 << (8 * width)) - 1)
            at = int(rng.integers(0, max(1, min(HEADER_BYTES, len(out)))))
            out[at : at + width] = value.to_bytes(width, "little")
        elif op == 6:  # a hostile token
            at = position(1)
            out[at:at] = HOSTILE_TOKENS[int(rng.integers(len(HOSTILE_TOKENS)))]
        else:  # a slice duplicated elsewhere
            if out:
                start = int(rng.integers(len(out)))
                piece = out[start : start + int(rng.integers(1, 257))]
                at = position(1)
                out[at:at] = piece
    return bytes(out)


def mutant(name: str, data: bytes, seed: int, index: int) -> bytes:
    """Mutant ``index`` of seed file ``name``: the same bytes for the same (seed, name, index)."""
    key = int.from_bytes(name.encode(), "little") % (2**32)
    return mutate(data, np.random.default_rng([seed, key, index]))


# ----------------------------------------------------------------------------- the worker


def _vm_size() -> int:
    """This process's virtual memory size in bytes (what RLIMIT_AS limits)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def _classify(path: Path) -> tuple[str, str]:
    """Read ``path`` and say how it ended: (outcome, detail)."""
    from puup.errors import InputError
    from puup.io import read_points

    try:
        cloud = read_points(path)
    except InputError as exc:
        message = str(exc)
        return ("multiline" if "\n" in message else "input_error"), message[:300]
    except MemoryError as exc:
        return "memory", repr(exc)[:300]
    except Exception as exc:  # noqa: BLE001 - any other exception is what the fuzzer looks for
        return "other", f"{type(exc).__name__}: {exc}"[:300]
    points = cloud.points
    n = len(points)
    if points.ndim != 2 or points.shape[1] != 3 or n == 0 or not np.isfinite(points).all():
        return "other", f"points of shape {points.shape}, finite: {bool(np.isfinite(points).all())}"
    if any(len(v) != n for v in cloud.attributes.values()):
        return "other", "attributes not aligned with the points"
    return "ok", f"{n} points"


def worker(seed_path: Path, name: str, seed: int, start: int, stop: int, memory_mib: int) -> None:
    """Read mutants start..stop-1 of one seed file, one JSON line each on stdout."""
    import resource

    import puup.io  # noqa: F401 - imported before the cap: the cap is for the reading
    try:
        import laspy  # noqa: F401
    except ImportError:
        pass
    cap = _vm_size() + memory_mib * 2**20
    resource.setrlimit(resource.RLIMIT_AS, (cap, resource.getrlimit(resource.RLIMIT_AS)[1]))
    data = seed_path.read_bytes()
    with tempfile.TemporaryDirectory(prefix="puup-fuzz-") as tmp:
        path = Path(tmp) / f"mutant{seed_path.suffix}"
        for index in range(start, stop):
            path.write_bytes(mutant(name, data, seed, index))
            outcome, detail = _classify(path)
            sys.stdout.write(json.dumps({"index": index, "outcome": outcome, "detail": detail}) + "\n")
            sys.stdout.flush()


# ----------------------------------------------------------------------------- the driver


def _start_worker(seed_path: Path, name: str, seed: int, start: int, stop: int, memory_mib: int):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # fmt: skip
    argv = [sys.executable, str(Path(__file__).resolve()), "--worker", str(seed_path), name, str(seed), str(start),
            str(stop), str(memory_mib)]  # fmt: skip
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)


def fuzz_seed(
    name: str, suffix: str, data: bytes, *, mutants: int, seed: int = 0, timeout: float = 20.0, memory_mib: int = 256,
    examples: int = 5,
) -> tuple[Counter, dict[str, list[tuple[int, str]]]]:
    """Read ``mutants`` mutants of one seed file in worker processes (a new one after each
    crash or hang). Returns the count of each outcome and up to ``examples`` (index, detail)
    of each bad one."""
    counts: Counter = Counter()
    found: dict[str, list[tuple[int, str]]] = {}
    with tempfile.TemporaryDirectory(prefix="puup-fuzz-seed-") as tmp:
        seed_path = Path(tmp) / f"seed{suffix}"
        seed_path.write_bytes(data)
        next_index = 0
        while next_index < mutants:
            proc = _start_worker(seed_path, name, seed, next_index, mutants, memory_mib)
            buffer = b""
            # the first mutant also waits for the worker's imports
            deadline = time.monotonic() + timeout + 30
            while next_index < mutants:
                if b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    result = json.loads(line)
                    counts[result["outcome"]] += 1
                    if result["outcome"] in BAD:
                        found.setdefault(result["outcome"], []).append((result["index"], result["detail"]))
                    next_index = result["index"] + 1
                    deadline = time.monotonic() + timeout
                    continue
                ready, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
                chunk = os.read(proc.stdout.fileno(), 65536) if ready else None
                if chunk:
                    buffer += chunk
                    continue
                outcome = "hang" if chunk is None else "crash"
                if chunk is None:
                    proc.kill()
                code = proc.wait()
                counts[outcome] += 1
                found.setdefault(outcome, []).append((next_index, f"worker exit code {code}"))
                next_index += 1
                break
            proc.stdout.close()
            if proc.poll() is None:
                proc.wait(timeout=30)
    return counts, {k: v[:examples] for k, v in found.items()}


def fuzz_all(*, mutants: int, seed: int = 0, names: list[str] | None = None, jobs: int = 2, **options) -> dict:
    """`fuzz_seed` over every seed file (``jobs`` at a time): name -> (counts, examples)."""
    from concurrent.futures import ThreadPoolExecutor

    files = seed_files()
    names = names or list(files)
    unknown = sorted(set(names) - set(files))
    if unknown:
        raise SystemExit(f"Error: unknown format {unknown[0]!r}; choose from {', '.join(files)}")
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        runs = {n: pool.submit(fuzz_seed, n, *files[n], mutants=mutants, seed=seed, **options) for n in names}
        return {n: run.result() for n, run in runs.items()}


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        path, name, seed, start, stop, memory_mib = sys.argv[2:8]
        worker(Path(path), name, int(seed), int(start), int(stop), int(memory_mib))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mutants", type=int, default=1000, help="mutants per seed file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the mutations")
    parser.add_argument("--formats", default="", help="comma-separated seed files (default: all)")
    parser.add_argument("--timeout", type=float, default=20.0, help="seconds a mutant may take before it counts as a hang")
    parser.add_argument("--memory-mib", type=int, default=256, help="memory a read may take above the worker's own")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes at a time")
    parser.add_argument("--reproduce", nargs=2, metavar=("FORMAT", "INDEX"), help="write one mutant to ./ and exit")
    args = parser.parse_args()
    if args.reproduce:
        name, index = args.reproduce[0], int(args.reproduce[1])
        suffix, data = seed_files()[name]
        out = Path(f"fuzz_{name}_{index}{suffix}")
        out.write_bytes(mutant(name, data, args.seed, index))
        print(out)
        return
    t0 = time.perf_counter()
    names = [n for n in args.formats.split(",") if n] or None
    results = fuzz_all(mutants=args.mutants, seed=args.seed, names=names, jobs=args.jobs, timeout=args.timeout,
                       memory_mib=args.memory_mib)  # fmt: skip
    columns = (*GOOD, *BAD)
    print(f"| seed file | mutants | {' | '.join(columns)} |")
    print("|---|---:|" + "---:|" * len(columns))
    total: Counter = Counter()
    for name, (counts, _) in results.items():
        total.update(counts)
        print(f"| {name} | {sum(counts.values()):,} | " + " | ".join(f"{counts[c]:,}" for c in columns) + " |")
    print(f"| **all** | {sum(total.values()):,} | " + " | ".join(f"{total[c]:,}" for c in columns) + " |")
    print(f"\n{time.perf_counter() - t0:.0f} s, seed {args.seed}, timeout {args.timeout:g} s, "
          f"memory cap {args.memory_mib} MiB above the worker")  # fmt: skip
    for name, (_, examples) in results.items():
        for outcome, items in examples.items():
            for index, detail in items:
                print(f"{outcome}: {name} #{index}: {detail}  (python bench/fuzz.py --reproduce {name} {index})")
    sys.exit(1 if any(total[c] for c in BAD) else 0)


if __name__ == "__main__":
    main()
