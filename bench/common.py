"""Helpers shared by the benchmark scripts: picking val meshes, exiting on bad options."""

from __future__ import annotations

import difflib
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NoReturn

from puup.io import MESH_SUFFIXES


def fail(message: str) -> NoReturn:
    """Exit 2 with ``Error: message`` on stderr (a bad option or file the user can fix)."""
    print(f"Error: {message}", file=sys.stderr)
    raise SystemExit(2)


def list_meshes(folder: Path) -> list[Path]:
    """The mesh files of ``folder``, sorted by name (the index of a shape seeds its samples)."""
    if not folder.is_dir():
        fail(f"mesh folder {folder} does not exist; pass --meshes DIR")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        fail(f"mesh folder {folder} has no {', '.join(MESH_SUFFIXES)} files")
    return files


def select_shapes(files: list[Path], names: str | None) -> list[tuple[int, Path]]:
    """``(index in files, path)`` of the shapes named in ``names`` ("a,b": stems or file
    names), or of all; exits 2 naming an unknown shape."""
    if names is None:
        return list(enumerate(files))
    by_name = {p.stem: i for i, p in enumerate(files)} | {p.name: i for i, p in enumerate(files)}
    chosen = []
    for name in (n.strip() for n in names.split(",") if n.strip()):
        if name not in by_name:
            close = difflib.get_close_matches(name, [p.stem for p in files], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            fail(f"--shapes: no mesh {name!r} in {files[0].parent}{hint}")
        if by_name[name] not in chosen:
            chosen.append(by_name[name])
    if not chosen:
        fail("--shapes is empty; name at least one mesh, e.g. --shapes ball")
    return [(i, files[i]) for i in chosen]


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (for the benchmarks' "measured on" line)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# Runs `puup` in a fresh interpreter and, at exit, writes that process's peak resident set
# (VmHWM of /proc/self/status) to stderr. VmHWM starts afresh at exec; the rusage of a
# forked child does not: it counts the parent's pages too, so a benchmark that has loaded
# torch would report its own size as the command's.
_PEAK_WRAPPER = (
    "import atexit, sys\n"
    "def _peak():\n"
    "    with open('/proc/self/status') as f:\n"
    "        sys.stderr.write('\\n' + next(l for l in f if l.startswith('VmHWM:')))\n"
    "atexit.register(_peak)\n"
    "from puup.cli import app\n"
    "sys.argv[0] = 'puup'\n"
    "app()\n"
)


def run_puup_json(args: list[str]) -> tuple[dict, float, float]:
    """``puup ARGS --json`` in a fresh process: (its JSON summary, wall seconds, peak RSS MiB).
    Exits with the command's stderr if it fails."""
    cmd = [sys.executable, "-c", _PEAK_WRAPPER, *args, "--json"]
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        code = subprocess.run(cmd, stdout=out, stderr=err, text=True).returncode
        wall = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        log = err.read()
        if code != 0:
            raise SystemExit(f"puup {' '.join(args)} failed: {log.strip()}")
        summary = json.loads(out.read())
    peak = [line for line in log.splitlines() if line.startswith("VmHWM:")]
    if not peak:
        raise SystemExit(f"puup {' '.join(args)}: no VmHWM line on stderr (not Linux?)")
    return summary, wall, int(peak[-1].split()[1]) / 1024
