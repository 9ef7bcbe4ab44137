"""Hostile and mistaken inputs to every command (issue 15): one table, one assertion each.

Every row runs a command through typer's CliRunner and checks the exit code, that stderr
is one line (``Error:`` for exit 2, ``Failed:`` for exit 1) containing the offending
value, and that no file anywhere in the folder of inputs and outputs was created,
changed or removed. Rows that combine an output problem with a broken ``--model`` show
that outputs are checked before the model is read. The signal test, the telemetry test
and the inputs that work (16 points, far from the origin) follow the table.
"""

from __future__ import annotations

import hashlib
import os
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from typer.testing import CliRunner

from puup.cli import app

onnx = pytest.importorskip("onnx")
from model_files import repeat_model  # noqa: E402

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data"


def sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def xyz_text(points) -> str:
    return "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in np.asarray(points, dtype=float).tolist())


PLY_XYZ = "property float x\nproperty float y\nproperty float z\n"
PCD_XYZ = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"


def las_file(n: int = 10, version: str = "1.2") -> bytes:
    """A LAS file of ``n`` points written by laspy (format 0 for 1.2, 6 for 1.4)."""
    import io

    import laspy

    header = laspy.LasHeader(version=version, point_format=0 if version < "1.4" else 6)
    header.scales = [0.01] * 3
    las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(n, header=header))
    las.X = np.arange(n)
    buffer = io.BytesIO()
    las.write(buffer)
    return buffer.getvalue()


def patched(data: bytes, offset: int, fmt: str, value: int) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, offset, value)
    return bytes(out)


def build_world(d: Path) -> None:
    """Every input file of the table, in one folder."""
    from puup.io import write_points

    (d / "out").mkdir()
    (d / "ro").mkdir()
    (d / "modeldir").mkdir()
    (d / "meshes").mkdir()
    (d / "pred_dir").mkdir()
    text = {
        "good.xyz": xyz_text(sphere(600)),
        "scan.abc": xyz_text(sphere(20)),
        "taken.xyz": xyz_text(sphere(600, 1)),
        "taken_x4.xyz": "0 0 0\n",
        "empty.xyz": "",
        "blank.xyz": "  \n\n\t\n",
        "one.xyz": "1 2 3\n",
        "fifteen.xyz": xyz_text(sphere(15)),
        "same.xyz": "1 2 3\n" * 16,
        "allnan.xyz": "nan nan nan\n" * 20,
        "allinf.xyz": "inf 1 2\n-inf 3 4\n" * 10,
        "word.xyz": "0 0 0\n1 1 1\nabc 2 2\n",
        "markup.xyz": "0 0 0\n[/x] 1 1\n",
        "br[bold].xyz": "",
        "cols.xyz": "0 0 0\n1 1 1\n2 2\n",
        "two.xyz": "0 0\n1 1\n",
        "count.pts": "100\n" + xyz_text(sphere(20)),
        "few.xyz": xyz_text(sphere(50)),
        "line.xyz": "".join(f"{t} {2 * t} {3 * t}\n" for t in np.linspace(0, 1, 200)),
        "point.xyz": "1 2 3\n" * 200,
        "big12.ply": "ply\nformat ascii 1.0\nelement vertex 1000000000000\n" + PLY_XYZ + "end_header\n0 0 0\n1 1 1\n",
        "big30.ply": "ply\nformat ascii 1.0\nelement vertex 1" + "0" * 30 + "\n" + PLY_XYZ + "end_header\n0 0 0\n",
        "listx.ply": ("ply\nformat ascii 1.0\nelement vertex 2\nproperty list uchar float x\nproperty float y\n"
                      "property float z\nend_header\n1 0 0 0\n1 1 1 1\n"),
        "novertex.ply": "ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
        "badformat.ply": "ply\nformat ascii_v2 1.0\nelement vertex 1\n" + PLY_XYZ + "end_header\n0 0 0\n",
        "markup.ply": "ply\nformat ascii 1.0\n[/x]\nelement vertex 1\n" + PLY_XYZ + "end_header\n0 0 0\n",
        "big12.pcd": PCD_XYZ + "WIDTH 1000000000000\nHEIGHT 1\nPOINTS 1000000000000\nDATA ascii\n0 0 0\n",
        "nodata.pcd": PCD_XYZ + "WIDTH 1\nHEIGHT 1\nPOINTS 1\n",
        "type.pcd": "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 1\nDATA ascii\n0 0 0\n",
        "markup.pcd": "VERSION 0.7\n[/x] 1\nFIELDS x y z\n",
        "pointsonly.off": "OFF\n4 0 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n",
    }
    for name, content in text.items():
        (d / name).write_text(content)
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, e in quads for t in ((a, b, c), (a, c, e))]
    (d / "cube.off").write_text("OFF\n8 12 0\n" + xyz_text(cube) + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces))
    rng = np.random.default_rng(3)
    on_cube = rng.uniform(0, 1, size=(300, 3))
    on_cube[np.arange(300), rng.integers(0, 3, 300)] = rng.integers(0, 2, 300)  # each point on a face
    (d / "cube_pts.xyz").write_text(xyz_text(on_cube))
    (d / "cube_mm.xyz").write_text(xyz_text(on_cube * 1000))
    (d / "mesh.ply").write_bytes((DATA / "cube_faces.ply").read_bytes())
    (d / "existing.ply").write_bytes(b"keep me\n")
    (d / "out" / "y_mesh.ply").write_bytes(b"an earlier mesh\n")
    (d / "ro" / "scan.xyz").write_text(xyz_text(sphere(600)))
    (d / "wide.xyz").write_text(xyz_text(np.array([[0, 0, 0], [1e8, 0, 0]]).repeat(10, axis=0) + sphere(20)))
    binary = write_points(d / "trunc_src.ply", sphere(50)).read_bytes()
    (d / "trunc_src.ply").unlink()
    (d / "trunc.ply").write_bytes(binary[:-100])
    header = ("VERSION 0.7\nFIELDS x y z w\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1000000000000\n"
              "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n")
    (d / "count.pcd").write_bytes(header.encode() + bytes(16))
    n = 357913941  # n * 12 bytes = 4,294,967,292: the largest raw size uint32 holds
    comp = PCD_XYZ + f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary_compressed\n"
    (d / "comp.pcd").write_bytes(comp.encode() + struct.pack("<II", 40, n * 12) + b"\x1f" + bytes(39))
    (d / "trunc.pcd").write_bytes((PCD_XYZ + "WIDTH 50\nHEIGHT 1\nPOINTS 50\nDATA binary\n").encode() + bytes(300))
    las = las_file(10)
    (d / "ver.las").write_bytes(patched(las, 25, "<B", 9))
    (d / "vlrs.las").write_bytes(patched(las, 100, "<I", 5_000_000))
    (d / "short.las").write_bytes(las[:-60])
    (d / "junk.las").write_bytes(b"this is not a LAS file" * 20)
    las14 = las_file(10, "1.4")
    (d / "evlr.las").write_bytes(patched(patched(las14, 235, "<Q", len(las14)), 243, "<I", 10**9))
    (d / "good.las").write_bytes(las_file(600))
    laz = write_points(d / "trunc_src.laz", sphere(5000) * 10).read_bytes()
    (d / "trunc_src.laz").unlink()
    (d / "trunc.laz").write_bytes(laz[: len(laz) // 2])
    (d / "garbage.onnx").write_bytes(b"this is not a protobuf" * 10)
    repeat_model(d / "good.onnx")
    repeat_model(d / "rows.onnx", repeats=3)
    repeat_model(d / "flat.onnx", flat=True)
    repeat_model(d / "nan.onnx", fill=float("nan"))
    repeat_model(d / "inf.onnx", fill=float("inf"))
    repeat_model(d / "rate.onnx", metadata={"rate": 10**6})
    repeat_model(d / "training.onnx", metadata={"training": "abc"})
    repeat_model(d / "norate.onnx", metadata={"rate": None})
    repeat_model(d / "ratestr.onnx", metadata={"rate": "four"})


def snapshot(d: Path) -> dict[str, str]:
    """Every file and folder under ``d``: relative path -> sha1 of the bytes (or 'dir')."""
    out = {}
    for path in sorted(d.rglob("*")):
        out[str(path.relative_to(d))] = "dir" if path.is_dir() else hashlib.sha1(path.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    pytest.importorskip("laspy")
    d = tmp_path_factory.mktemp("world")
    build_world(d)
    return d


# ------------------------------------------------------------------ the setups some rows need


def no_lazrs(d, monkeypatch):
    import laspy

    monkeypatch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))


def no_laspy(d, monkeypatch):
    monkeypatch.setitem(sys.modules, "laspy", None)  # `import laspy` raises ImportError


def no_torch(d, monkeypatch):
    monkeypatch.setitem(sys.modules, "training.loop", None)


def no_openvino(d, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # `import openvino` raises ImportError


def needs_openvino(d, monkeypatch):
    pytest.importorskip("openvino")


def read_only(d, monkeypatch):
    """The folder ``ro`` cannot be written: chmod, and (as root, whom chmod does not stop)
    os.access answering as the kernel would for another user."""
    os.chmod(d / "ro", 0o555)
    if os.geteuid() == 0:
        import puup.io._atomic as atomic

        real = os.access

        def access(path, mode, **kw):
            return False if Path(path) == d / "ro" and mode & os.W_OK else real(path, mode, **kw)

        monkeypatch.setattr(atomic.os, "access", access)


def disk_full(d, monkeypatch):
    from puup.io import POINT_FORMATS

    def full_writer(path, points, attributes, source):
        def write(file):
            file.write(b"12.0 3.0 4")  # some bytes reach the temporary file, then the disk fills
            raise OSError(28, "No space left on device", os.readlink(f"/proc/self/fd/{file.fileno()}"))

        return write

    monkeypatch.setitem(POINT_FORMATS, ".xyz", POINT_FORMATS[".xyz"]._replace(write=full_writer))


def no_memory(d, monkeypatch):
    import puup.pipeline

    monkeypatch.setattr(puup.pipeline, "available_memory", lambda: 2**10)


@dataclass
class Case:
    """One row: ``argv`` with ``{d}`` for the folder; ``code``; ``says``: substrings of the one line."""

    id: str
    argv: str
    code: int
    says: tuple[str, ...]
    setup: Callable | None = None
    item: str = ""  # the issue's item, when the row is one of its findings
    not_says: tuple[str, ...] = field(default=())


U = "upsample {d}/good.xyz"
BAD_MODEL = "--model {d}/garbage.onnx"
CASES = [
    # ---------------------------------------------------------------- upsample: the input file
    Case("missing-input", "upsample {d}/nope.xyz", 2, ("nope.xyz", "does not exist")),
    Case("input-folder-without-point-files", "upsample {d}/modeldir", 2, ("folder {d}/modeldir has no point files",)),
    Case("unknown-extension", "upsample {d}/scan.abc", 2, ("'.abc'",)),
    Case("mesh-extension", "upsample {d}/cube.off", 2, ("cube.off has unsupported extension '.off'",)),
    Case("empty", "upsample {d}/empty.xyz", 2, ("empty.xyz is empty",)),
    Case("whitespace-only", "upsample {d}/blank.xyz", 2, ("blank.xyz is empty",)),
    Case("one-point", "upsample {d}/one.xyz", 2, ("has 1 finite points", "at least 16")),
    Case("fifteen-points", "upsample {d}/fifteen.xyz", 2, ("has 15 finite points",)),
    Case("identical-points", "upsample {d}/same.xyz", 2, ("all points are at one location",)),
    Case("all-nan", "upsample {d}/allnan.xyz", 2, ("no finite points", "all 20")),
    Case("all-inf", "upsample {d}/allinf.xyz", 2, ("no finite points", "all 20")),
    Case("not-a-number", "upsample {d}/word.xyz", 2, ("line 3", "'abc' is not a number")),
    Case("xyz-markup-token", "upsample {d}/markup.xyz", 2, ("line 2", "'[/x]'"), item="2"),
    Case("path-markup", "upsample {d}/br[bold].xyz", 2, ("br[bold].xyz is empty",), item="2"),
    Case("missing-path-markup", "upsample {d}/scan[bold].ply", 2, ("scan[bold].ply", "does not exist"), item="2"),
    Case("ragged-columns", "upsample {d}/cols.xyz", 2, ("line 3 has 2 values", "earlier lines have 3")),
    Case("two-columns", "upsample {d}/two.xyz", 2, ("has 2 column(s)",)),
    Case("pts-count-lie", "upsample {d}/count.pts", 2, ("declares 100 points", "has 20 point lines")),
    Case("ply-ascii-1e12", "upsample {d}/big12.ply", 2, ("declares 1,000,000,000,000 vertices", "only 2 lines"), item="3"),
    Case("ply-ascii-1e30", "upsample {d}/big30.ply", 2, ("declares 1," + "000," * 9 + "000 vertices",), item="3"),
    Case("ply-list-x", "upsample {d}/listx.ply", 2, ("'x' is a list",), item="4"),
    Case("ply-no-vertex", "upsample {d}/novertex.ply", 2, ("no vertex element",)),
    Case("ply-bad-format", "upsample {d}/badformat.ply", 2, ("'format ascii_v2 1.0'",)),
    Case("ply-header-markup", "upsample {d}/markup.ply", 2, ("unexpected line '[/x]'",), item="2"),
    Case("ply-truncated", "upsample {d}/trunc.ply", 2, ("trunc.ply is truncated", "50 vertex items")),
    Case("pcd-ascii-1e12", "upsample {d}/big12.pcd", 2, ("declares 1,000,000,000,000 points", "only 1 lines"), item="3"),
    Case("pcd-huge-count", "upsample {d}/count.pcd", 2, ("4,000,000,000,012 bytes", "only 16 bytes"), item="3"),
    Case("pcd-compressed-4gb", "upsample {d}/comp.pcd", 2, ("4,294,967,292 bytes", "at most 3,520"), item="3"),
    Case("pcd-no-data", "upsample {d}/nodata.pcd", 2, ("no DATA line",)),
    Case("pcd-bad-size", "upsample {d}/type.pcd", 2, ("field 'z' has unsupported TYPE F SIZE 3",)),
    Case("pcd-header-markup", "upsample {d}/markup.pcd", 2, ("unexpected line '[/x] 1'",), item="2"),
    Case("pcd-truncated", "upsample {d}/trunc.pcd", 2, ("declares 50 points (600 bytes)", "only 300 bytes")),
    Case("las-version-byte", "upsample {d}/ver.las", 2, ("version 1.9",), item="4"),
    Case("las-millions-of-vlrs", "upsample {d}/vlrs.las", 2, ("5,000,000 VLRs",), item="3"),
    Case("las-truncated", "upsample {d}/short.las", 2, ("declares 10 points but only 7 follow",)),
    Case("las-junk", "upsample {d}/junk.las", 2, ("Invalid file signature",)),
    Case("las-1e9-evlrs", "upsample {d}/evlr.las", 2, ("1,000,000,000 EVLRs",), item="3"),
    Case("laz-truncated", "upsample {d}/trunc.laz", 2, ("trunc.laz could not be read",)),
    Case("las-without-laspy", "upsample {d}/good.las", 2, ("pip install 'puup[las]'",), no_laspy, item="2"),
    # ---------------------------------------------------------------- upsample: options
    Case("rate-not-a-number", U + " --rate abc", 2, ("--rate", "valid number", "got 'abc'"), item="5"),
    Case("rate-below-1", U + " --rate 0.5", 2, ("--rate must be a number >= 1, got 0.5",)),
    Case("rate-nan", U + " --rate nan", 2, ("--rate must be a number >= 1, got nan",)),
    Case("rate-inf", U + " --rate inf", 2, ("got inf",)),
    Case("rate-1e9", U + " --rate 1e9 -o {d}/out/x.ply", 2, ("--rate 1e+09 makes 600,000,000,000 points in 15 passes", "TiB",
                                                           "--no-memory-check"), item="6"),
    Case("rate-4-no-memory", U + " --rate 4 -o {d}/out/x.ply", 2, ("--rate 4 makes 2,400 points", "0.0 GiB is available"), no_memory, item="6"),
    Case("iters-0", U + " --iters 0", 2, ("--iters must be >= 1, got 0",)),
    Case("rate-iters-conflict", U + " --rate 20 --iters 1", 2, ("--rate 20 needs 3 passes", "--iters is 1")),
    Case("threads-0", U + " --threads 0", 2, ("--threads", "greater than or equal to 1, got '0'"), item="5"),
    Case("spread-negative", U + " --spread -1", 2, ("--spread", "greater than or equal to 0, got '-1'"), item="5"),
    Case("precision-unknown", U + " --precision fp16", 2, ("--precision must be one of fp32, int8, bf16, got 'fp16'",)),
    Case("device-unknown", U + " --device tpu", 2, ("--device must be one of cpu, cuda, got 'tpu'",)),
    Case("engine-unknown", U + " --engine tensorrt", 2, ("--engine must be one of onnxruntime, openvino, got 'tensorrt'",)),
    Case("engine-typo", U + " --engine OpenVino", 2, ("got 'OpenVino'; did you mean 'openvino'?",)),
    Case("engine-without-openvino", U + " --engine openvino", 2, ("--engine openvino needs the openvino package",
                                                                  "pip install 'puup[openvino]'"), no_openvino),
    Case("engine-openvino-cuda", U + " --engine openvino --device cuda", 2, ("--engine openvino runs on the CPU only",
                                                                             "--device cuda")),
    Case("engine-openvino-int8", U + " --engine openvino --precision int8", 2, ("--engine openvino runs fp32 models only",
                                                                                "is int8"), needs_openvino),
    Case("precision-bf16-onnxruntime", U + " --precision bf16", 2, ("--precision bf16 runs on OpenVINO only",
                                                                   "add --engine openvino")),
    Case("precision-bf16-without-openvino", U + " --precision bf16 --engine openvino", 2, (
        "--engine openvino needs the openvino package", "pip install 'puup[openvino]'"), no_openvino),
    Case("seed-not-an-int", U + " --seed abc", 2, ("--seed", "valid integer", "got 'abc'")),
    Case("unknown-option", U + " --frobnicate", 2, ("No such option: --frobnicate",)),
    # ---------------------------------------------------------------- upsample: the model file
    Case("model-missing", U + " --model {d}/nope.onnx", 2, ("--model", "nope.onnx does not exist",)),
    Case("model-is-folder", U + " --model {d}/modeldir", 2, ("modeldir is a folder",), item="10"),
    Case("model-garbage", U + " " + BAD_MODEL, 2, ("garbage.onnx is not a loadable ONNX model",)),
    Case("model-no-rate-key", U + " --model {d}/norate.onnx", 2, ("metadata key 'rate' is missing",)),
    Case("model-rate-string", U + " --model {d}/ratestr.onnx", 2, ("metadata key 'rate' should be int, got 'four'",)),
    Case("model-row-count", U + " --model {d}/rows.onnx", 2, ("rows.onnx", "48", "'rate' (4)"), item="4"),
    Case("model-2d-output", U + " --model {d}/flat.onnx", 2, ("flat.onnx", "(1, 192)", "'patch_size' (16)"), item="4"),
    Case("model-nan-output", U + " --model {d}/nan.onnx", 2, ("nan.onnx gives 192 NaN or infinite values",), item="4"),
    Case("model-inf-output", U + " --model {d}/inf.onnx", 2, ("inf.onnx gives 192 NaN or infinite values",), item="4"),
    Case("model-rate-1e6", U + " --model {d}/rate.onnx", 2, ("'rate' (1000000)", "16000000"), item="4"),
    Case("model-training-type", U + " --model {d}/training.onnx", 2, ("metadata key 'training' should be dict, got 'abc'",), item="4"),
    Case("precision-mismatch", U + " --model {d}/good.onnx --precision int8", 2, ("--precision int8", "good.onnx is fp32")),
    # ---------------------------------------------------------------- upsample: outputs (before the model is read)
    Case("output-folder-missing", U + " -o {d}/nofolder/x.ply " + BAD_MODEL, 2, ("folder", "nofolder does not exist"), item="7"),
    Case("output-exists", U + " -o {d}/existing.ply " + BAD_MODEL, 2, ("existing.ply exists; pass --force",), item="7"),
    Case("output-is-folder", U + " -o {d}/out " + BAD_MODEL, 2, ("-o", "out is a folder", "out/good"), item="10"),
    Case("output-extension", U + " -o {d}/out/x.abc " + BAD_MODEL, 2, ("'.abc'",), item="7"),
    Case("output-is-input", U + " -o {d}/good.xyz --force " + BAD_MODEL, 2, ("good.xyz is the input file",)),
    Case("output-read-only", U + " -o {d}/ro/x.ply " + BAD_MODEL, 2, ("cannot write to folder", "/ro"), read_only, item="7"),
    Case("default-output-read-only", "upsample {d}/ro/scan.xyz " + BAD_MODEL, 2, ("cannot write to folder",), read_only, item="7"),
    Case("laz-without-lazrs", U + " -o {d}/out/x.laz " + BAD_MODEL, 2, ("needs the lazrs package", "'puup[las]'"), no_lazrs, item="7"),
    Case("las-span-too-large", "upsample {d}/wide.xyz -o {d}/out/x.las", 2, ("the points span 100,000,00", "write .ply"),
         item="7"),
    Case("default-output-exists", "upsample {d}/taken.xyz", 2, ("taken_x4.xyz exists; pass --force",)),
    Case("mesh-output-exists", U + " -o {d}/out/y.ply --reconstruct --rate 2 " + BAD_MODEL, 2, ("y_mesh.ply exists",), item="7"),
    Case("disk-full", U + " -o {d}/out/full.xyz", 1, ("could not write", "out/full.xyz", "No space left on device"), disk_full,
         item="10", not_says=(".tmp",)),
    # ---------------------------------------------------------------- reconstruct
    Case("rec-missing", "reconstruct {d}/nope.xyz", 2, ("nope.xyz does not exist",)),
    Case("rec-mesh-input", "reconstruct {d}/mesh.ply", 2, ("looks like a mesh (6 faces)",)),
    Case("rec-too-few", "reconstruct {d}/few.xyz", 2, ("has 50 finite points", "at least 100")),
    Case("rec-collinear", "reconstruct {d}/line.xyz", 2, ("all 200 points are collinear",)),
    Case("rec-one-location", "reconstruct {d}/point.xyz", 2, ("all 200 points are at one location",)),
    Case("rec-depth-13", "reconstruct {d}/good.xyz --depth 13", 2, ("--depth must be an integer in 1..12, got 13",)),
    Case("rec-depth-abc", "reconstruct {d}/good.xyz --depth abc", 2, ("--depth", "valid integer", "got 'abc'")),
    Case("rec-scale-0.5", "reconstruct {d}/good.xyz --scale 0.5", 2, ("--scale must be a number >= 1", "0.5")),
    Case("rec-trim-1", "reconstruct {d}/good.xyz --trim-quantile 1", 2, ("--trim-quantile must be in [0, 1)", "got 1.0")),
    Case("rec-orient-k-2", "reconstruct {d}/good.xyz --orient-k 2", 2, ("--orient-k must be an integer >= 3, got 2",)),
    Case("rec-threads-0", "reconstruct {d}/good.xyz --threads 0", 2, ("--threads must be an integer >= 1, got 0",)),
    Case("rec-keep-no-normals", "reconstruct {d}/good.xyz --normals keep -o {d}/out/m.ply", 2, ("good.xyz has no normals",)),
    Case("rec-normals-typo", "reconstruct {d}/good.xyz --normals estimat", 2, ("'estimat'", "did you mean 'estimate'")),
    Case("rec-output-extension", "reconstruct {d}/good.xyz -o {d}/out/m.xyz", 2, ("m.xyz has extension '.xyz'",)),
    Case("rec-output-exists", "reconstruct {d}/good.xyz -o {d}/existing.ply", 2, ("existing.ply exists; pass --force",)),
    Case("rec-output-folder", "reconstruct {d}/good.xyz -o {d}/out", 2, ("out is a directory",)),
    Case("rec-output-no-folder", "reconstruct {d}/good.xyz -o {d}/nofolder/m.ply", 2, ("nofolder does not exist",)),
    Case("rec-output-read-only", "reconstruct {d}/good.xyz -o {d}/ro/m.ply", 2, ("cannot write to folder",), read_only, item="7"),
    # ---------------------------------------------------------------- eval
    Case("eval-missing-pred", "eval {d}/nope.xyz --mesh {d}/cube.off", 2, ("nope.xyz does not exist",)),
    Case("eval-no-mesh", "eval {d}/cube_pts.xyz", 2, ("give the ground-truth surface", "--mesh")),
    Case("eval-missing-mesh", "eval {d}/cube_pts.xyz --mesh {d}/nope.off", 2, ("nope.off does not exist",)),
    Case("eval-mesh-without-faces", "eval {d}/cube_pts.xyz --mesh {d}/pointsonly.off", 2, ("pointsonly.off has no faces",)),
    Case("eval-disks-0", "eval {d}/cube_pts.xyz --mesh {d}/cube.off --disks 0", 2, ("--disks", "greater than or equal to 1, got '0'"), item="5"),
    Case("eval-folder-no-mesh-dir", "eval {d}/pred_dir", 2, ("pred_dir is a folder", "--mesh-dir")),
    Case("eval-file-with-mesh-dir", "eval {d}/cube_pts.xyz --mesh-dir {d}/meshes", 2, ("is a file",)),
    # ---------------------------------------------------------------- info
    Case("info-folder", "info {d}/modeldir", 2, ("modeldir is a folder",), item="10"),
    Case("info-missing", "info {d}/nope.onnx", 2, ("nope.onnx does not exist",)),
    Case("info-garbage", "info {d}/garbage.onnx", 2, ("MODEL", "garbage.onnx is not a loadable ONNX model"), not_says=("--model",)),
    Case("info-training-type", "info {d}/training.onnx", 2, ("metadata key 'training' should be dict, got 'abc'",), item="4"),
    Case("info-rate-type", "info {d}/ratestr.onnx", 2, ("metadata key 'rate' should be int, got 'four'",)),
    # ---------------------------------------------------------------- train (what the command line checks, no torch work)
    Case("train-missing-folder", "train {d}/nomeshes", 2, ("DATA", "nomeshes is not a folder")),
    Case("train-noise-fraction", "train {d}/meshes --noise-fraction 2", 2, ("--noise-fraction in [0, 1], got 0.0, 2.0",)),
    Case("train-noise-negative", "train {d}/meshes --noise -1", 2, ("--noise must be >= 0", "got -1.0, 0.5")),
    Case("train-fractions", "train {d}/meshes --nonuniform 0.8 --fps-inputs 0.5", 2, ("got 0.5 with --nonuniform 0.8", "sum to at most 1")),
    Case("train-loss", "train {d}/meshes --loss l2", 2, ("--loss must be one of emd, chamfer, got 'l2'",)),
    Case("train-repulsion-h", "train {d}/meshes --repulsion-h 0", 2, ("--repulsion-h must be > 0, got 0.0",)),
    Case("train-val-missing", "train {d}/meshes --val {d}/noval", 2, ("--val", "noval is not a folder")),
    Case("train-init-missing", "train {d}/meshes --init {d}/nope.pt", 2, ("--init", "nope.pt is not a file")),
    Case("train-val-noise", "train {d}/meshes --val-noise 0.01,abc", 2, ("--val-noise", "'0.01,abc'")),
    Case("train-steps-abc", "train {d}/meshes --steps abc", 2, ("--steps", "valid integer", "got 'abc'"), item="5"),
    Case("train-without-torch", "train {d}/meshes", 2, ("pip install torch==2.13.0 'puup[train]'",), no_torch, item="2"),
]


def test_the_table_is_large_and_names_unique():
    assert len(CASES) >= 60
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(world, case, monkeypatch):
    if case.setup is not None:
        case.setup(world, monkeypatch)
    before = snapshot(world)
    try:
        res = runner.invoke(app, [a.replace("{d}", str(world)) for a in case.argv.split()])
    finally:
        os.chmod(world / "ro", 0o755)
    assert res.exit_code == case.code, res.stderr + res.stdout
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("Error: " if case.code == 2 else "Failed: "), lines[0]
    for text in case.says:
        assert text.replace("{d}", str(world)) in lines[0], lines[0]
    for text in case.not_says:
        assert text not in lines[0], lines[0]
    assert res.stdout == ""
    assert snapshot(world) == before


# ------------------------------------------------------------------ outside the table


def test_item_rows_cover_every_finding_of_the_issue():
    assert {"2", "3", "4", "5", "6", "7", "10"} <= {c.item for c in CASES}


def test_usage_errors_fit_one_line_of_a_narrow_terminal(world):
    res = CliRunner().invoke(app, ["upsample", str(world / "good.xyz"), "--rate", "abc"], terminal_width=40)
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1


def test_help_shows_every_default():
    def help_text(command: str) -> str:  # the help as words, whatever the wrapping
        res = runner.invoke(app, [command, "--help"])
        assert res.exit_code == 0
        return " ".join(res.stdout.replace("│", " ").split())

    for command in ("upsample", "reconstruct", "eval", "train"):
        assert "[default: " in help_text(command), command
    assert "[default: the model's rate ** iters]" in help_text("upsample")
    text = help_text("train")
    # train's recipe-dependent defaults are read from training/config.py and written as "Default: ..."
    for default in ("Default: the recipe's epochs over the patch set.", "Default: 0.001 (the recipe's).",
                    "Default: 100 (the recipe's).", "Default: 28 (the recipe's)."):
        assert default in text, default


def test_eval_warns_when_the_prediction_is_in_other_units(world):
    res = runner.invoke(app, ["eval", str(world / "cube_mm.xyz"), "--mesh", str(world / "cube.off"), "--disks", "20"])
    assert res.exit_code == 0, res.stderr
    assert "Warning: cube_mm: the prediction's bounding box is 1e+03x the size of the mesh's" in res.stderr
    same = runner.invoke(app, ["eval", str(world / "cube_pts.xyz"), "--mesh", str(world / "cube.off"), "--disks", "20"])
    assert same.exit_code == 0 and "Warning" not in same.stderr


def test_no_memory_check_starts_anyway(world, tmp_path, monkeypatch):
    no_memory(world, monkeypatch)
    out = tmp_path / "x.xyz"
    res = runner.invoke(app, ["upsample", str(world / "good.xyz"), "--rate", "1.5", "-o", str(out), "--no-memory-check",
                              "--quiet"])  # fmt: skip
    assert res.exit_code == 0, res.stderr
    assert len(out.read_text().splitlines()) == 900


@pytest.mark.parametrize(("offset", "n"), [((0, 0, 0), 16), ((1e6, 2e6, 0), 600), ((1e12, 1e12, 0), 600)])
def test_edge_inputs_that_work(tmp_path, offset, n):
    """16 points (the fewest), and clouds far from the origin: x4, within the input's extent."""
    from puup.io import read_points

    points = sphere(n) + offset
    src = tmp_path / "edge.xyz"
    src.write_text(xyz_text(points))
    res = runner.invoke(app, ["upsample", str(src), "--quiet"])
    assert res.exit_code == 0, res.stderr
    out = read_points(tmp_path / "edge_x4.xyz").points
    assert len(out) == 4 * n and np.isfinite(out).all()
    assert (out.min(axis=0) >= points.min(axis=0) - 0.5).all() and (out.max(axis=0) <= points.max(axis=0) + 0.5).all()


def _default_signals() -> None:
    # A suite started in the background by a non-interactive shell inherits SIGINT ignored,
    # and Python then installs no KeyboardInterrupt handler: give the child the terminal's default.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _puup(args: list[str], **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), **kw.pop("env", {})}
    return subprocess.Popen([sys.executable, "-m", "puup.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, preexec_fn=_default_signals, **kw)  # fmt: skip


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_during_the_write_leaves_the_folder_as_it_was(tmp_path, sig):
    """PUUP_TEST_HOLD_WRITE holds the write with the temporary file written; the signal
    arrives then, and the folder must be as before: no output, no .NAME.XXXX.tmp."""
    src = tmp_path / "in"
    src.mkdir()
    (src / "scan.xyz").write_text(xyz_text(sphere(200)))
    out = tmp_path / "out"
    out.mkdir()
    (out / "other.txt").write_text("untouched")
    before = snapshot(tmp_path)
    proc = _puup(["upsample", str(src / "scan.xyz"), "-o", str(out / "scan_x4.ply"), "--quiet"],
                 env={"PUUP_TEST_HOLD_WRITE": "60"})  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(out.glob(".scan_x4.ply.*.tmp")):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the write step was never reached"
        time.sleep(0.05)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    # SIGINT: KeyboardInterrupt, exit 130; SIGTERM: the process ends by the signal, as it would have
    assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGTERM), stderr
    assert snapshot(tmp_path) == before


def test_no_telemetry_warning_with_an_unwritable_home(world, tmp_path):
    """onnxruntime's telemetry would print a warning before puup's one line when HOME
    cannot be written; puup turns the telemetry off."""
    home = tmp_path / "home-is-a-file"
    home.write_text("")
    env = {k: v for k, v in os.environ.items() if k not in ("XDG_CACHE_HOME", "ORT_DISABLE_TELEMETRY")}
    env.update(HOME=str(home), PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    run = subprocess.run([sys.executable, "-m", "puup.cli", "info", str(world / "garbage.onnx")], env=env,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: MODEL {world}/garbage.onnx is not a loadable"), run.stderr
    assert run.stdout == ""
