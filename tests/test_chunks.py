"""puup.chunks: grid and plan, the index (streaming readers), ownership, quality and seam
against a whole-cloud run, determinism over workers, resume, a killed worker, and errors."""

from __future__ import annotations

import functools
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from io_files import QUADS, pcd_bytes, ply_bytes
from puup import chunks, defaults
from puup.chunks import Grid, UpsampleOptions
from puup.cli import app
from puup.errors import InputError, PuupError
from puup.io import read_points, write_points
from puup.model import default_model_path


def terrain(n: int, seed: int, *, width: float = 100.0, depth: float = 100.0) -> np.ndarray:
    """A LiDAR-like patch of ground: uniform in xy (metres, georeferenced), a smooth height field."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 1, size=(n, 2)) * [width, depth]
    z = 3 * np.sin(xy[:, 0] / 12) * np.cos(xy[:, 1] / 17) + 0.02 * xy[:, 0]
    return np.column_stack([xy + [500_000.0, 4_000_000.0], z + 100.0])


def colours(n: int) -> dict:
    rng = np.random.default_rng(5)
    return {"colors": rng.integers(0, 256, size=(n, 3), dtype=np.uint8), "intensity": rng.uniform(0, 900, n).astype(np.float32)}


@pytest.fixture
def cloud_file(tmp_path):
    """A 1,500-point terrain with colours and intensity, as binary PLY."""
    points = terrain(1500, 0)
    return write_points(tmp_path / "scan.ply", points, attributes=colours(len(points)))


@pytest.fixture(scope="module")
def tiny_path(tiny_model):
    return tiny_model[1]


def run(src: Path, out: Path, model: Path, **kwargs) -> chunks.ChunkedResult:
    kwargs.setdefault("chunk_size", 50.0)
    kwargs.setdefault("buffer", 20.0)
    return chunks.upsample_file_chunked(src, out, model_path=model, **kwargs)


# ------------------------------------------------------------------ grid and plan


def test_grid_hand_case():
    bounds = np.array([[0.5, 0.0, 0.0], [9.5, 4.0, 1.0]])
    grid = chunks.make_grid(bounds, 2.0, 2)
    assert grid == Grid((0.0, 0.0), 2.0, (5, 3))
    pts = np.array([[0.5, 0.0, 0], [1.99, 3.99, 0], [2.0, 2.0, 0], [9.5, 4.0, 0], [-100.0, 50.0, 0]])
    # cells (0,0) (0,1) (1,1) (4,2) and, clipped into the edge cells, (0,2)
    assert chunks.Grid.cell_of(grid, pts).tolist() == [0, 1, 4, 14, 2]
    lo, hi = grid.core_bounds((0, 1))
    assert lo.tolist() == [-np.inf, 2.0] and hi.tolist() == [2.0, 4.0]
    lo, hi = grid.core_bounds((4, 2))
    assert lo.tolist() == [8.0, 4.0] and hi.tolist() == [np.inf, np.inf]


def test_grid_is_aligned_to_multiples_of_the_size():
    grid = chunks.make_grid(np.array([[636_001.7, 848_935.2, 406.0], [637_179.2, 849_497.9, 520.5]]), 200.0, 2)
    assert grid.origin == (636_000.0, 848_800.0) and grid.shape == (6, 4)


@pytest.mark.parametrize("value,want", [(0.96, 1.0), (1.0, 1.0), (1.3, 1.2), (1.36, 1.5), (3.4, 3.0), (1230.0, 1200.0), (0.009, 0.01)])
def test_round_nice(value, want):
    assert chunks._round_nice(value) == pytest.approx(want)


def test_default_chunk_size_targets_the_point_count(monkeypatch):
    monkeypatch.setattr(defaults, "CHUNK_TARGET_POINTS", 10_000)
    bounds = np.array([[0.0, 0.0, 0.0], [1000.0, 1000.0, 50.0]])
    # 1M points over 1 km^2: 10k points in 100 m x 100 m
    assert chunks.default_chunk_size(bounds, 1_000_000, 2) == 100.0
    assert chunks.default_chunk_size(bounds, 4_000_000, 2) == 50.0
    assert chunks.default_chunk_size(bounds, 5_000, 2) == 1000.0  # smaller than one chunk: one chunk


@pytest.mark.parametrize(
    "extent,is_las,want", [((100, 80, 10), False, 2), ((100, 80, 30), False, 3), ((1, 1, 1), False, 3), ((1, 1, 1), True, 2)]
)
def test_choose_axes(extent, is_las, want):
    assert chunks.choose_axes(np.array([[0, 0, 0], extent], float), is_las=is_las) == want


def test_make_grid_errors():
    bounds = np.array([[0.0, 0, 0], [1000.0, 1000, 0]])
    with pytest.raises(InputError, match="--chunk-size must be a number > 0, got 0"):
        chunks.make_grid(bounds, 0.0, 2)
    with pytest.raises(InputError, match="more than 10,000,000; the size is in the cloud's own units"):
        chunks.make_grid(bounds, 0.1, 2)
    # extreme coordinates (a corrupt file): one-line errors, not numpy's int overflow
    with pytest.raises(InputError, match=r"into 2e\+298 cells, more than 10,000,000"):
        chunks.make_grid(np.array([[-1e300, 0, 0], [1e300, 1, 1]]), 100.0, 2)
    with pytest.raises(InputError, match=r"into over 1e308 cells"):
        chunks.make_grid(np.array([[0.0, 0, 0], [1e300, 1, 1]]), 1e-300, 2)


def test_coordinates_near_the_float64_limit_are_one_line_errors(tmp_path):
    points = terrain(300, 1)
    points[0, 0], points[1, 0] = -1.5e308, 1.5e308  # finite, but their difference is not
    src = write_points(tmp_path / "a.ply", points)
    work = tmp_path / "w"
    work.mkdir()
    with pytest.raises(InputError, match=r"^the cloud's coordinates span more than float64 can hold"):
        chunks.build_index(src, work)


# ------------------------------------------------------------------ the index


def _sorted_rows(points, attributes):
    order = np.lexsort(points.T[::-1])
    return points[order], {k: v[order] for k, v in attributes.items()}


@pytest.mark.parametrize("suffix", [".ply", ".las", ".laz", ".xyz", ".pcd"])
def test_index_holds_every_point_sorted_by_cell(tmp_path, monkeypatch, suffix):
    points = terrain(1200, 1)
    attributes = {} if suffix == ".xyz" else colours(len(points))
    src = write_points(tmp_path / f"in{suffix}", points, attributes=attributes)
    want = read_points(src)
    monkeypatch.setattr(defaults, "CHUNK_READ_POINTS", 500)  # several blocks per pass
    real_read = chunks.read_points

    def no_whole_read(path):  # streamed: the input itself is never read whole
        assert Path(path) != src, f"{src} was read whole"
        return real_read(path)

    monkeypatch.setattr(chunks, "read_points", no_whole_read)
    work = tmp_path / "work"
    work.mkdir()
    index = chunks.build_index(src, work, chunk_size=30.0)
    assert index.grid.axes == 2 and index.n_points == len(points)
    table = np.asarray(index.table())
    got = chunks.table_points(table)
    cells = index.grid.cell_of(got)
    assert np.all(np.diff(cells) >= 0)
    assert np.array_equal(np.repeat(np.arange(index.grid.n_cells), np.diff(index.offsets)), cells)
    got_sorted, got_attr = _sorted_rows(got, chunks.table_attributes(table))
    want_sorted, want_attr = _sorted_rows(want.points, want.attributes)
    assert np.array_equal(got_sorted, want_sorted)
    assert sorted(got_attr) == sorted(want_attr)
    for key in want_attr:
        assert np.array_equal(got_attr[key], want_attr[key]), key
    if suffix in (".las", ".laz"):
        assert index.source["las_scale"] == want.source["las_scale"]
        assert index.source["las_color_depth"] == want.source["las_color_depth"]
    assert chunks.load_index(work).offsets.tolist() == index.offsets.tolist()


def test_las_colour_depth_is_decided_over_the_whole_file(tmp_path, monkeypatch):
    # 16-bit colours where the first block happens to be dark (all <= 255): read_points takes the
    # high byte for every point, and so must the blockwise reader.
    import laspy

    points = terrain(1000, 2)
    header = laspy.LasHeader(version="1.2", point_format=2)
    header.scales, header.offsets = [0.001] * 3, np.floor(points.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    rgb = np.full((1000, 3), 200, np.uint16)
    rgb[600:] = 40_000
    las.red, las.green, las.blue = rgb.T
    src = tmp_path / "deep.las"
    las.write(str(src))
    monkeypatch.setattr(defaults, "CHUNK_READ_POINTS", 500)
    work = tmp_path / "w"
    work.mkdir()
    index = chunks.build_index(src, work, chunk_size=1000.0)
    got = np.sort(chunks.table_attributes(np.asarray(index.table()))["colors"][:, 0])
    assert np.array_equal(got, np.sort(read_points(src).attributes["colors"][:, 0]))
    assert index.source["las_color_depth"] == 16


# Lines (and rows) per block in the streaming tests: files of a few hundred points span many blocks.
SMALL_BLOCK = 7


def _rows_text(rows, *, sep=" ") -> str:
    return "".join(sep.join(repr(float(v)) if v != int(v) else str(int(v)) for v in row) + "\n" for row in rows)


def _normals(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return np.round(v / np.linalg.norm(v, axis=1, keepdims=True), 6)


def _text_case(name: str) -> tuple[str, str]:
    """(file name, text) of the streaming cases: 300 terrain points and extra columns."""
    xyz = terrain(300, 3)
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, size=(300, 3))
    if name == "xyz3":
        return "a.xyz", _rows_text(xyz)
    if name == "intensity4":
        return "a.txt", _rows_text(np.column_stack([xyz, rng.uniform(0, 900, 300)]))
    if name == "normals6":
        return "a.xyz", _rows_text(np.column_stack([xyz, _normals(300, 5)]))
    if name == "colours6":
        return "a.xyz", _rows_text(np.column_stack([xyz, rgb]))
    if name == "late_non_unit":  # unit normals, but row 250 (block 36) is not: the columns are ignored
        extra = _normals(300, 6)
        extra[250] = [0.5, 0.5, 0.5]
        return "a.xyz", _rows_text(np.column_stack([xyz, extra]))
    if name == "late_fraction":  # 0 0 1 (whole numbers: colours) until row 280 starts real normals
        extra = np.tile([0.0, 0.0, 1.0], (300, 1))
        extra[280:] = _normals(20, 7)
        return "a.xyz", _rows_text(np.column_stack([xyz, extra]))
    if name == "late_byte_overflow":  # colours, but row 290 holds a 300: the columns are ignored
        extra = rgb.astype(float)
        extra[290, 1] = 300
        return "a.xyz", _rows_text(np.column_stack([xyz, extra]))
    if name == "commas_comments":  # CloudCompare-like: a header comment, commas, comments between rows
        lines = _rows_text(np.column_stack([xyz, rgb]), sep=",").splitlines(keepends=True)
        for at in (0, 40, 41, 200):
            lines.insert(at, "// X,Y,Z,R,G,B\n" if at == 0 else "# scan line break, 2024\n\n")
        return "a.txt", "".join(lines)
    if name == "pts_count":  # comments and a blank line, then the count line, then x y z intensity r g b
        rows = np.column_stack([xyz, rng.integers(-2048, 2048, 300), rgb])
        return "a.pts", "# Leica\n\n// export\n300\n" + _rows_text(rows)
    if name == "pts_late_count":  # the count line after more comment lines than one block holds
        return "a.pts", "# c\n" * 20 + "300\n" + _rows_text(np.column_stack([xyz, rng.uniform(0, 1, 300)]))
    if name == "non_finite":  # rows with NaN or inf coordinates are dropped, and counted
        rows = np.column_stack([xyz, rgb]).astype(object)
        for i in (3, 70, 71, 72, 73, 74, 75, 76, 77, 299):
            rows[i, i % 3] = "nan" if i % 2 else "-inf"
        return "a.xyz", "".join(" ".join(str(v) for v in row) + "\n" for row in rows)
    raise KeyError(name)


def _pcd_case(name: str) -> bytes:
    """A PCD file of the streaming cases: 300 terrain points with packed or float colours."""
    xyz = terrain(300, 8)
    rng = np.random.default_rng(9)
    columns = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    kind, colour = name.split("_")
    if colour == "rgb":  # packed 0xAARRGGBB, with an intensity field
        fields = [("x", "F", 8, 1), ("y", "F", 8, 1), ("z", "F", 8, 1), ("rgb", "U", 4, 1), ("intensity", "F", 4, 1)]
        columns["rgb"] = rng.integers(0, 2**32, 300, dtype=np.uint32)
        columns["intensity"] = rng.uniform(0, 900, 300)
    else:  # float red green blue in 0..1, but for one row of a late block: read as 0..255 throughout
        fields = [("x", "F", 8, 1), ("y", "F", 8, 1), ("z", "F", 8, 1)]
        fields += [(c, "F", 4, 1) for c in ("red", "green", "blue")]
        for i, c in enumerate(("red", "green", "blue")):
            columns[c] = rng.uniform(0, 1, 300)
            columns[c][260] = 1.0 if i else 37.0
    columns["x"][[5, 150]] = np.nan  # dropped, and counted
    return pcd_bytes(kind, fields, columns)


def _index_files(work: Path) -> dict:
    meta = json.loads((work / chunks.INDEX_META_NAME).read_text())
    meta.pop("seconds")
    files = {"index": chunks.INDEX_NAME, "offsets": chunks.OFFSETS_NAME}
    return {key: (work / name).read_bytes() for key, name in files.items()} | {"meta": meta}


def _forbid_whole_reads(monkeypatch, src: Path) -> None:
    """Make every whole-file read of ``src`` (read_points, the text, PCD and PLY readers' bytes) fail."""
    from puup.io import pcd, ply, text

    def guard(real):
        def read(path, *args):
            assert Path(path) != src, f"{src} was read whole"
            return real(path, *args)

        return read

    monkeypatch.setattr(chunks, "read_points", guard(chunks.read_points))
    monkeypatch.setattr(text, "read_point_bytes", guard(text.read_point_bytes))
    monkeypatch.setattr(pcd, "read_point_bytes", guard(pcd.read_point_bytes))
    monkeypatch.setattr(ply, "read_point_bytes", guard(ply.read_point_bytes))


def _build_both_ways(tmp_path: Path, src: Path, monkeypatch) -> tuple[dict, dict]:
    """The index files of `build_index` through `_stage_whole`, and streamed in SMALL_BLOCK blocks."""
    whole, streamed = tmp_path / "whole", tmp_path / "streamed"
    whole.mkdir(), streamed.mkdir()
    with monkeypatch.context() as m:
        m.setattr(chunks, "stream_points", lambda path, scratch: None)
        chunks.build_index(src, whole, chunk_size=20.0)
    with monkeypatch.context() as m:
        m.setattr(defaults, "CHUNK_READ_POINTS", SMALL_BLOCK)
        _forbid_whole_reads(m, src)
        chunks.build_index(src, streamed, chunk_size=20.0)
    assert sorted(p.name for p in streamed.iterdir()) == sorted(p.name for p in whole.iterdir())  # scratch removed
    return _index_files(whole), _index_files(streamed)


@pytest.mark.parametrize(
    "case",
    ["xyz3", "intensity4", "normals6", "colours6", "late_non_unit", "late_fraction", "late_byte_overflow",
     "commas_comments", "pts_count", "pts_late_count", "non_finite"],
)  # fmt: skip
def test_streamed_text_index_is_the_whole_read_index(tmp_path, monkeypatch, case):
    name, body = _text_case(case)
    src = tmp_path / name
    src.write_text(body)
    whole, streamed = _build_both_ways(tmp_path, src, monkeypatch)
    assert streamed == whole
    want = read_points(src)
    assert whole["meta"]["n_points"] == len(want.points) and whole["meta"]["n_dropped"] == want.n_dropped
    expected_attributes = {
        "xyz3": [], "intensity4": ["intensity"], "normals6": ["normals"], "colours6": ["colors"],
        "late_non_unit": [], "late_fraction": ["normals"], "late_byte_overflow": [], "commas_comments": ["colors"],
        "pts_count": ["colors", "intensity"], "pts_late_count": ["intensity"], "non_finite": ["colors"],
    }[case]  # fmt: skip
    assert sorted(whole["meta"]["attributes"]) == expected_attributes == sorted(want.attributes)


@pytest.mark.parametrize("case", ["ascii_rgb", "binary_rgb", "ascii_float", "binary_float"])
def test_streamed_pcd_index_is_the_whole_read_index(tmp_path, monkeypatch, case):
    src = tmp_path / "a.pcd"
    src.write_bytes(_pcd_case(case))
    whole, streamed = _build_both_ways(tmp_path, src, monkeypatch)
    assert streamed == whole
    want = read_points(src)
    assert whole["meta"]["n_dropped"] == want.n_dropped == 2
    if case.endswith("float"):  # red's 37 in row 260 makes all of red 0..255; green and blue stay 0..1
        colors = want.attributes["colors"]
        assert colors[:, 0].max() == 37 and np.sort(colors[:, 0])[-2] <= 1 and colors[:, 1].max() > 200


def test_compressed_pcd_is_read_whole(tmp_path, monkeypatch):
    points = terrain(200, 10)
    fields = [("x", "F", 8, 1), ("y", "F", 8, 1), ("z", "F", 8, 1)]
    src = tmp_path / "a.pcd"
    src.write_bytes(pcd_bytes("binary_compressed", fields, {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}))
    assert chunks.stream_points(src, tmp_path) is None
    monkeypatch.setattr(defaults, "CHUNK_READ_POINTS", SMALL_BLOCK)
    work = tmp_path / "w"
    work.mkdir()
    assert chunks.build_index(src, work, chunk_size=20.0).n_points == 200


def _ply_case(name: str) -> bytes:
    """A PLY file of the streaming cases: 300 terrain points, in the encoding the name starts with."""
    xyz = terrain(300, 14)
    rng = np.random.default_rng(15)
    fmt = {"ascii": "ascii", "little": "binary_little_endian", "big": "binary_big_endian"}[name.split("_")[0]]
    kind = name.split("_", 1)[1]
    props = [("double", "x"), ("double", "y"), ("double", "z")]
    columns = [xyz[:, 0], xyz[:, 1], xyz[:, 2]]
    faces, faces_first = None, False
    if kind in ("xyz", "faces_before", "faces_after", "crlf", "blank_lines", "lists"):
        props += [("uchar", "red"), ("uchar", "green"), ("uchar", "blue"), ("float", "intensity")]
        columns += [*rng.integers(0, 256, (3, 300)), rng.uniform(0, 900, 300).astype(np.float32)]
        faces, faces_first = (QUADS * 3, kind != "faces_after") if kind != "xyz" else (None, False)
    if kind in ("normals", "non_finite"):
        normals = _normals(300, 16).astype(np.float32)
        props += [("float", "nx"), ("float", "ny"), ("float", "nz")]
        columns += list(normals.T)
    if kind in ("float_late", "lists_float_late", "non_finite"):  # float colours in 0..1, but red 37 in row 296
        # (the last block of 7): read as 0..255 throughout
        props += [("float", "red"), ("float", "green"), ("float", "blue")]
        for i in range(3):
            values = rng.uniform(0, 1, 300).astype(np.float32)
            values[296] = 37.0 if i == 0 else 1.0
            columns.append(values)
    if kind in ("float_early", "float_peak_one"):  # red > 1 only in the first block; or exactly 1.0 at most
        props += [("float", "red"), ("float", "green"), ("float", "blue")]
        columns += [rng.uniform(0, 1, 300).astype(np.float32) for _ in range(3)]
        columns[-3][2] = 200.0 if kind == "float_early" else 1.0
    if kind in ("non_finite",):  # dropped, and counted; rows 70..76 are a whole block of 7
        columns[0] = columns[0].copy()
        columns[0][[3, *range(70, 77), 299]] = np.nan
        columns[1][150] = np.inf
    rows = [tuple(row) for row in zip(*columns)]
    if kind.startswith("lists"):  # a list property between x and y, and faces first
        props.insert(1, ("list uchar float", "texcoords"))
        rows = [(r[0], [0.25] * (i % 3), *r[1:]) for i, r in enumerate(rows)]
        faces, faces_first = QUADS * 3, True
    data = ply_bytes(fmt, props, rows, faces=faces, faces_first=faces_first)
    if kind == "crlf":
        data = data.replace(b"\n", b"\r\n")
    if kind == "blank_lines":  # blank lines between vertex lines: not counted as vertices
        head, body = data.split(b"end_header\n")
        lines = body.splitlines(keepends=True)
        for at in (len(QUADS) * 3 + 5, len(QUADS) * 3 + 100, len(QUADS) * 3 + 101):
            lines.insert(at, b"\n" if at % 2 else b"  \t \n")
        data = head + b"end_header\n" + b"".join(lines)
    return data


@pytest.mark.parametrize(
    "case",
    ["ascii_xyz", "ascii_normals", "ascii_faces_before", "ascii_faces_after", "ascii_crlf", "ascii_blank_lines",
     "ascii_lists", "ascii_float_late", "ascii_float_early", "ascii_float_peak_one", "ascii_lists_float_late",
     "ascii_non_finite", "little_xyz", "little_faces_after", "little_float_late", "little_non_finite",
     "big_normals", "big_float_late", "big_float_early"],
)  # fmt: skip
def test_streamed_ply_index_is_the_whole_read_index(tmp_path, monkeypatch, case):
    src = tmp_path / "a.ply"
    src.write_bytes(_ply_case(case))
    whole, streamed = _build_both_ways(tmp_path, src, monkeypatch)
    assert streamed == whole
    want = read_points(src)
    assert whole["meta"]["n_points"] == len(want.points) and whole["meta"]["n_dropped"] == want.n_dropped
    assert sorted(whole["meta"]["attributes"]) == sorted(want.attributes)
    colors = want.attributes.get("colors")
    if case.endswith("float_late"):  # red's 37 in row 296 makes all of red 0..255; green and blue stay 0..1
        assert colors[:, 0].max() == 37 and np.sort(colors[:, 0])[-2] <= 1 and colors[:, 1].max() > 200
    if case.endswith("float_early"):  # one red of 200 in the first block: the blocks after it are 0..255 too
        assert colors[:, 0].max() == 200 and np.sort(colors[:, 0])[-2] <= 1
    if case.endswith("non_finite"):
        assert want.n_dropped == 10


@pytest.mark.parametrize("case", ["binary_faces_first", "binary_vertex_list", "long_header"])
def test_ply_that_streaming_leaves_is_read_whole(tmp_path, monkeypatch, case):
    xyz = terrain(200, 17)
    props = [("double", "x"), ("double", "y"), ("double", "z")]
    rows = [tuple(p) for p in xyz]
    if case == "binary_vertex_list":
        props.append(("list uchar float", "texcoords"))
        rows = [(*r, [0.5]) for r in rows]
    data = ply_bytes("binary_little_endian", props, rows, faces=QUADS, faces_first=case != "binary_vertex_list")
    if case == "long_header":  # comments past PLY_HEADER_LIMIT bytes, in an ascii file
        from puup.io.ply import PLY_HEADER_LIMIT

        data = ply_bytes("ascii", props, rows)
        data = data.replace(b"comment", b"comment " + b"x" * PLY_HEADER_LIMIT + b"\ncomment", 1)
    src = tmp_path / "a.ply"
    src.write_bytes(data)
    assert chunks.stream_points(src, tmp_path) is None
    monkeypatch.setattr(defaults, "CHUNK_READ_POINTS", SMALL_BLOCK)
    work = tmp_path / "w"
    work.mkdir()
    assert chunks.build_index(src, work, chunk_size=20.0).n_points == 200


def _ply_ascii(
    rows: list[str], *, count: int | None = None, names: str = "x y z", faces: int = 0, lists: bool = False
) -> tuple[bytes, int]:
    """(an ascii PLY of the vertex ``rows`` (lines), declaring ``count`` vertices [default: as many
    as rows] of double properties ``names`` (a list property second with ``lists``) after
    ``faces`` triangles, the file line number of rows[0])."""
    head = ["ply", "format ascii 1.0", "comment streamed"]
    if faces:
        head += [f"element face {faces}", "property list uchar int vertex_indices"]
    head += [f"element vertex {len(rows) if count is None else count}"]
    head += [f"property double {name}" for name in names.split()]
    if lists:
        head.insert(len(head) - len(names.split()) + 1, "property list uchar float uv")
    head.append("end_header")
    text = "\n".join(head) + "\n" + "3 0 1 2\n" * faces + "".join(rows)
    return text.encode(), len(head) + faces + 1


def _ply_bad_files() -> dict[str, tuple[bytes, int | None]]:
    """(file, the line the error names) of the PLY error cases; 40 vertex lines unless said."""
    rows = _rows_text(terrain(40, 18)).splitlines(keepends=True)
    lists = [r.split(" ", 1)[0] + f" {i % 3}" + " 0.5" * (i % 3) + " " + r.split(" ", 1)[1] for i, r in enumerate(rows)]
    colours = [r.rstrip() + f" 0.{i} 0.5 1\n" for i, r in enumerate(rows)]

    def at(i: int, line: str, base=rows) -> list[str]:  # ``line`` instead of row i (0-based)
        return base[:i] + [line] + base[i + 1 :]

    def line_of(i: int, case: tuple[bytes, int]) -> tuple[bytes, int]:
        return case[0], case[1] + i

    xyz = terrain(40, 19)
    doubles = [("double", "x"), ("double", "y"), ("double", "z")]
    floats = doubles + [("float", "red"), ("float", "green"), ("float", "blue")]
    binary = ply_bytes("binary_little_endian", doubles, [tuple(p) for p in xyz])
    camera = b"ply\nformat binary_little_endian 1.0\nelement camera 3\nproperty double fx\nelement vertex 1\n"
    nan_rows = [(np.nan, 1.0, 2.0, 0.5, 0.5, 0.5)] * 40
    return {
        "ply_bad_token_block_3": line_of(17, _ply_ascii(at(17, "1 2 x3\n"))),
        "ply_bad_token_after_faces": line_of(30, _ply_ascii(at(30, "1 2 3e\n"), faces=11)),
        "ply_columns_change_block_3": line_of(16, _ply_ascii(at(16, "1 2 3 4\n"))),
        "ply_cr_inside_a_line": line_of(22, _ply_ascii(at(22, "1 2 3\r4 5 6\n"))),  # numpy: two lines; the scan: 6 values
        "ply_cr_numpy_only_refuses": (_ply_ascii(at(22, "1 2\r3\n"))[0], None),  # numpy: two lines; the scan: 3 values
        "ply_numpy_only_refuses": (_ply_ascii(at(25, "1 2 1_000\n"))[0], None),  # float() reads it, numpy does not
        "ply_truncated": (_ply_ascii(rows[:33], count=40)[0], None),
        "ply_truncated_after_faces": (_ply_ascii(rows[:20], count=40, faces=30)[0], None),
        "ply_truncated_and_bad_token": (_ply_ascii(at(3, "1 x 3\n")[:33], count=40)[0], None),  # the count first
        "ply_blank_lines_short": (_ply_ascii(rows[:37] + ["\n"] * 3, count=40)[0], None),
        "ply_wrong_value_count": _ply_ascii(rows, names="x y z a"),
        "ply_wrong_value_count_then_bad_token": line_of(30, _ply_ascii(at(30, "1 2 zz\n"), names="x y z a")),
        "ply_float_colours_bad_token": line_of(36, _ply_ascii(at(36, "1 2 3 0.5 x 0.5\n", colours), names="x y z red green blue")),
        "ply_float_colours_truncated": (_ply_ascii(colours[:39], count=40, names="x y z red green blue", faces=2)[0], None),
        "ply_lists_bad_row": line_of(26, _ply_ascii(at(26, "1 5 0.5 2 3\n", lists), lists=True)),
        "ply_lists_truncated_and_bad_row": (_ply_ascii(at(2, "1 x\n", lists)[:30], count=40, lists=True)[0], None),
        # a carriage return splits a row for the walk (splitlines), not for the line count
        "ply_lists_cr_splits_a_row": line_of(20, _ply_ascii(at(20, "1 0 2\r3\n", lists), lists=True)),
        "ply_lists_cr_leaves_too_few_lines": (_ply_ascii(lists[:38] + [lists[38].rstrip() + "\r" + lists[39]], lists=True, count=40)[0], None),
        "ply_all_non_finite": (_ply_ascii(["nan 1 2\n"] * 30, faces=3)[0], None),
        "ply_no_vertices": (_ply_ascii([], faces=3)[0], None),
        "ply_no_xyz": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", None),
        "ply_no_end_header": (b"ply\nformat ascii 1.0\nelement vertex 1\n" + b"property float x\n" * 50, None),
        "ply_not_ply": (b"PLY?\nformat ascii 1.0\nend_header\n" + b"1 2 3\n" * 50, None),
        "ply_blank": (b"  \n\t\n" * 20, None),
        "ply_binary_truncated": (binary[:-100], None),
        "ply_binary_truncated_before_vertices": (camera + b"property double x\nproperty double y\nproperty double z\nend_header\n" + b"\0" * 20, None),
        "ply_binary_no_vertices": (ply_bytes("binary_little_endian", doubles, []), None),
        "ply_binary_all_non_finite": (ply_bytes("binary_big_endian", floats, nan_rows), None),
    }  # fmt: skip


@pytest.mark.parametrize("case", list(_ply_bad_files()))
def test_streamed_ply_errors_are_read_points_errors(tmp_path, monkeypatch, case):
    data, line = _ply_bad_files()[case]
    message = _assert_streamed_error(tmp_path, monkeypatch, "a.ply", data)
    if line:  # the line number counts the header, the items before and the blocks before
        assert f" line {line}" in message


def _bad_files() -> dict[str, tuple[str, bytes]]:
    rows = _rows_text(terrain(40, 11)).splitlines(keepends=True)

    def with_line(number: int, line: str, base=rows) -> bytes:  # ``line`` as line ``number`` (1-based)
        return "".join(base[: number - 1] + [line] + base[number - 1 :]).encode()

    xyz = terrain(40, 12)
    good_pcd = _rows_text(np.column_stack([xyz, np.arange(40)])).splitlines(keepends=True)
    fields = [("x", "F", 8, 1), ("y", "F", 8, 1), ("z", "F", 8, 1), ("rgb", "U", 4, 1)]
    columns = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "rgb": np.arange(40)}
    pcd = pcd_bytes("ascii", fields, columns).split(b"DATA ascii\n")[0] + b"DATA ascii\n"  # the header
    return {
        "bad_token_block_3": ("a.xyz", with_line(17, "1 2 x3\n")),
        "columns_change_block_3": ("a.xyz", with_line(16, "1 2 3 4\n")),
        "wider_from_block_3": ("a.xyz", "".join(rows[:14] + [r.rstrip() + " 1\n" for r in rows[14:]]).encode()),
        "numpy_only_refuses": ("a.xyz", with_line(18, "1 2 1_000\n")),  # float() reads it, numpy does not
        "pts_count_mismatch": ("a.pts", b"# c\n41\n" + "".join(rows).encode()),
        "two_columns": ("a.xyz", b"".join(b"1 2\n" for _ in range(30)) + b"1 x\n"),
        "too_few_columns": ("a.xyz", b"".join(b"1 2\n" for _ in range(30))),
        "no_points": ("a.txt", b"# only\n// comments\n" * 20),
        "blank": ("a.xyz", b"  \n\t\n" * 20),
        "blank_with_cr": ("a.xyz", b"\n" * 20 + b"\r\r\n" + b"\n" * 20),
        "all_non_finite": ("a.xyz", b"nan 1 2\n" * 30),
        "pcd_bad_token_block_2": ("a.pcd", pcd + "".join(good_pcd[:10] + ["1 2 3 zz\n"] + good_pcd[10:]).encode()),
        "pcd_truncated": ("a.pcd", pcd + "".join(good_pcd[:33]).encode()),
        "pcd_width": ("a.pcd", pcd + _rows_text(xyz).encode()),
        "pcd_binary_truncated": ("a.pcd", _pcd_case("binary_rgb")[:-100]),
        "pcd_all_non_finite": ("a.pcd", pcd + b"".join(b"nan 1 2 3\n" for _ in range(40))),
    }


@pytest.mark.parametrize("case", list(_bad_files()))
def test_streamed_errors_are_read_points_errors(tmp_path, monkeypatch, case):
    name, data = _bad_files()[case]
    message = _assert_streamed_error(tmp_path, monkeypatch, name, data)
    lines = {"bad_token_block_3": 17, "columns_change_block_3": 16, "wider_from_block_3": 15, "pcd_bad_token_block_2": 22}
    line = lines.get(case)
    if line:  # the line number counts the lines of the blocks before
        assert f" line {line}" in message


def _assert_streamed_error(tmp_path: Path, monkeypatch, name: str, data: bytes) -> str:
    """build_index of ``data``, streamed in SMALL_BLOCK blocks, raises read_points' InputError
    and leaves nothing in its work folder; returns the message."""
    src = tmp_path / name
    src.write_bytes(data)
    with pytest.raises(InputError) as whole:
        read_points(src)
    monkeypatch.setattr(defaults, "CHUNK_READ_POINTS", SMALL_BLOCK)
    _forbid_whole_reads(monkeypatch, src)
    work = tmp_path / "w"
    work.mkdir()
    with pytest.raises(InputError) as streamed:
        chunks.build_index(src, work, chunk_size=20.0)
    assert str(streamed.value) == str(whole.value)
    assert list(work.iterdir()) == []
    return str(streamed.value)


def _memory_case(kind: str, n: int) -> tuple[str, bytes]:
    """(file name, bytes) of ``n`` points for the memory test."""
    xyz = terrain(n, 13)
    rgb = np.random.default_rng(1).integers(0, 256, (n, 3))
    if kind == "xyz":
        return "a.xyz", _rows_text(np.column_stack([xyz, rgb])).encode()
    doubles = [("double", "x"), ("double", "y"), ("double", "z")]
    if kind == "ply_ascii":
        uchars = doubles + [("uchar", c) for c in ("red", "green", "blue")]
        return "a.ply", ply_bytes("ascii", uchars, np.column_stack([xyz, rgb]).tolist())
    floats = doubles + [("float", c) for c in ("red", "green", "blue")]
    rows = np.column_stack([xyz, rgb / 255]).tolist()
    if kind == "ply_ascii_float":
        return "a.ply", ply_bytes("ascii", floats, rows)
    normals = [("float", "nx"), ("float", "ny"), ("float", "nz")]
    return "a.ply", ply_bytes("binary_big_endian", floats + normals, np.column_stack([rows, _normals(n, 2)]).tolist())


@pytest.mark.parametrize("kind", ["xyz", "ply_ascii", "ply_ascii_float", "ply_binary_float"])
def test_streaming_bounds_the_memory(tmp_path, monkeypatch, kind):
    """Peak Python allocations while streaming do not grow with the file (the whole read's do)."""
    import tracemalloc

    def peak_bytes(n: int, stream: bool) -> int:
        name, data = _memory_case(kind, n)
        src = tmp_path / f"{n}{name}"
        src.write_bytes(data)
        work = tmp_path / f"w{n}{stream}"
        work.mkdir()
        with monkeypatch.context() as m:
            m.setattr(defaults, "CHUNK_READ_POINTS", 1000)
            if not stream:
                m.setattr(chunks, "stream_points", lambda path, scratch: None)
            tracemalloc.start()
            try:
                chunks.build_index(src, work, chunk_size=1000.0)
                return tracemalloc.get_traced_memory()[1]
            finally:
                tracemalloc.stop()

    small, big = peak_bytes(5_000, True), peak_bytes(40_000, True)
    assert big < 1.5 * small, (small, big)
    assert big < peak_bytes(40_000, False) / 4


def test_a_block_wider_than_the_scan_says_is_still_an_error(tmp_path, monkeypatch):
    """The backstop behind parse_text_table's scan (which always finds the changed line itself)."""
    from puup.io import text

    monkeypatch.setattr(text, "scan_text_lines", lambda *args, **kwargs: (None, 0))
    with pytest.raises(InputError, match="has lines of 4 values after line 7 but earlier lines have 3"):
        text.parse_text_table(tmp_path / "a.xyz", "1 2 3 4\n", line_offset=7, n_columns=3)


def test_plan_partitions_the_points(tmp_path, cloud_file, tiny_path):
    work = tmp_path / "w"
    work.mkdir()
    index = chunks.build_index(cloud_file, work, chunk_size=40.0)
    specs = chunks.plan_chunks(index, buffer=15.0, model_path=tiny_path, options=UpsampleOptions(), work_dir=work, part_suffix=".ply")
    assert [s.chunk_id for s in specs] == list(range(len(specs))) and len(specs) == 9
    cores = np.concatenate([np.arange(*s.core_rows) for s in specs])
    assert np.array_equal(np.sort(cores), np.arange(index.n_points))  # every point in exactly one core
    table = np.asarray(index.table())
    all_points = chunks.table_points(table)
    for spec in specs:
        rows, is_core = chunks.load_chunk(spec)
        pts = chunks.table_points(rows)
        lo, hi = np.asarray(spec.halo_lo), np.asarray(spec.halo_hi)
        inside = np.all((all_points[:, :2] >= lo) & (all_points[:, :2] < hi), axis=1)
        assert len(pts) == inside.sum()  # the halo is exactly the points within the buffer
        assert is_core.sum() == spec.core_rows[1] - spec.core_rows[0]


@pytest.mark.parametrize("buffer,match", [(0.0, "--buffer must be a number > 0, got 0"), (41.0, "--buffer 41 is larger than --chunk-size 40")])
def test_plan_rejects_bad_buffers(tmp_path, cloud_file, tiny_path, buffer, match):
    work = tmp_path / "w"
    work.mkdir()
    index = chunks.build_index(cloud_file, work, chunk_size=40.0)
    with pytest.raises(InputError, match=match):
        chunks.plan_chunks(index, buffer=buffer, model_path=tiny_path, options=UpsampleOptions(), work_dir=work, part_suffix=".ply")


def test_patch_radius_matches_the_density(tmp_path):
    # 4,000 points on 100 m x 100 m: 256 neighbours cover pi r^2 = 256 / 0.4 m^-2, r = 14.3 m
    src = write_points(tmp_path / "t.ply", terrain(4000, 3))
    work = tmp_path / "w"
    work.mkdir()
    radius = chunks.estimate_patch_radius(chunks.build_index(src, work, chunk_size=50.0), 256)
    assert radius == pytest.approx(14.3, rel=0.1)
    with pytest.raises(InputError, match="--chunk-size 2 is too small for this cloud"):
        shutil.rmtree(work)
        work.mkdir()
        chunks.estimate_patch_radius(chunks.build_index(src, work, chunk_size=2.0), 256)


def brute_force_radius(index: chunks.PointIndex, patch_size: int) -> float:
    """estimate_patch_radius by its definition: each picked cell's sampled points against
    every point of the cell and its neighbours."""
    table = np.asarray(index.table())
    counts = np.diff(index.offsets)
    cells = np.flatnonzero(counts)
    picks = cells[np.unique(np.linspace(0, len(cells) - 1, min(len(cells), defaults.CHUNK_RADIUS_CELLS)).astype(int))]
    radii = []
    for cell_id in picks:
        cell = tuple(int(v) for v in np.unravel_index(cell_id, index.grid.shape))
        rows = [table[index.offsets[c] : index.offsets[c + 1]] for c in chunks._neighbour_cells(cell, index.grid.shape)]
        points = chunks.table_points(np.concatenate(rows))
        if len(points) <= patch_size:
            continue
        own = chunks.table_points(table[index.offsets[cell_id] : index.offsets[cell_id + 1]])
        distances = np.linalg.norm(own[:: max(1, len(own) // defaults.CHUNK_RADIUS_POINTS), None] - points[None], axis=2)
        radii.append(np.sort(distances, axis=1)[:, patch_size])
    return float(np.median(np.concatenate(radii)))


@pytest.mark.parametrize(("chunk_size", "patch_size", "mixed"), [(12.0, 64, True), (20.0, 128, True), (50.0, 64, False)])
def test_patch_radius_equals_the_full_neighbourhood_definition(tmp_path, monkeypatch, chunk_size, patch_size, mixed):
    # uneven density (a dense strip), so some cells hold fewer points than a patch and
    # their search needs every neighbour point; others are bounded by their own points
    monkeypatch.setattr(defaults, "CHUNK_RADIUS_CELLS", 1000)  # every cell is measured
    points = np.concatenate([terrain(2500, 4), terrain(1500, 5, width=15.0)])
    src = write_points(tmp_path / "t.ply", points)
    work = tmp_path / "w"
    work.mkdir()
    index = chunks.build_index(src, work, chunk_size=chunk_size)
    counts = np.diff(index.offsets)
    assert (counts[counts > 0] <= patch_size).any() == mixed and (counts > patch_size).any()
    assert chunks.estimate_patch_radius(index, patch_size) == pytest.approx(brute_force_radius(index, patch_size), rel=1e-12)


def test_read_rows_reads_a_range_and_refuses_a_short_table(tmp_path):
    dtype = np.dtype([("x", "<f8"), ("i", "<u2")])
    table = np.zeros(10, dtype)
    table["x"], table["i"] = np.arange(10) * 1.5, np.arange(10)
    path = tmp_path / "t.bin"
    path.write_bytes(table.tobytes())
    np.testing.assert_array_equal(chunks.read_rows(path, dtype, 3, 7), table[3:7])
    assert len(chunks.read_rows(path, dtype, 4, 4)) == 0
    with pytest.raises(PuupError, match=r"ended after 10 of 12 records"):
        chunks.read_rows(path, dtype, 8, 12)


# ------------------------------------------------------------------ tasks: ownership, quality, seam


def test_every_new_point_is_owned_by_exactly_one_chunk(tmp_path, cloud_file, tiny_path):
    work = tmp_path / "w"
    work.mkdir()
    index = chunks.build_index(cloud_file, work, chunk_size=40.0)
    specs = chunks.plan_chunks(index, buffer=20.0, model_path=tiny_path, options=UpsampleOptions(), work_dir=work, part_suffix=".ply")
    inputs = chunks.table_points(np.asarray(index.table()))
    owner_of_row = np.repeat(np.arange(len(specs)), [s.core_rows[1] - s.core_rows[0] for s in specs])
    tree = cKDTree(inputs)
    total = 0
    for spec in specs:
        result = chunks.run_chunk(spec)
        kept = read_points(spec.part_path).points
        assert result.count == len(kept) and result.sha256 == chunks.file_sha256(spec.part_path)
        # the chunk kept exactly the new points whose nearest input point (in the whole cloud) is in its core
        assert np.all(owner_of_row[tree.query(kept)[1]] == spec.chunk_id)
        total += len(kept)
    assert total == pytest.approx(4 * len(inputs), rel=0.1)  # untrained model: the bundled one is within 1 %


def test_chunked_quality_and_seam_match_the_whole_cloud(tmp_path):
    """The bundled model on 3,000 points of terrain (150 m x 50 m, three 50 m chunks, the default buffer).

    Measured over seeds 0-3: Chamfer to a dense sampling of the surface, whole cloud
    3.509e-5-3.548e-5 (its own seed spread 1.1 %), chunked / whole 0.995-1.026, so the
    tolerance is 4 % at this size (the issue's 1 % is met at scale: docs/benchmarks.md).
    Mean spacing within one buffer of an inner border / away 1.008-1.016, within 2 m
    1.025-1.037 (whole cloud: 1.011-1.021 and 1.050-1.056).
    """
    from puup.metrics import chamfer_distance
    from puup.model import Model
    from puup.pipeline import upsample_points

    points = terrain(3000, 0, width=150, depth=50)
    reference = terrain(48_000, 1, width=150, depth=50)
    src = write_points(tmp_path / "t.ply", points)
    result = run(src, tmp_path / "t_x4.ply", default_model_path(), chunk_size=50.0, buffer=None)
    assert result.chunks == 3 and result.axes == "XY"
    assert result.buffer == pytest.approx(14.3, rel=0.1)  # one patch radius at 0.4 points / m^2
    chunked = read_points(result.output).points
    whole = upsample_points(points, Model()).points
    cd_chunked, cd_whole = chamfer_distance(chunked, reference), chamfer_distance(whole, reference)
    print(f"CD chunked {cd_chunked:.4g} whole {cd_whole:.4g}")
    assert cd_chunked == pytest.approx(cd_whole, rel=0.04)
    assert len(chunked) == pytest.approx(len(whole), rel=0.01)
    grid = chunks.make_grid(np.stack([points.min(axis=0), points.max(axis=0)]), 50.0, 2)
    for width in (result.buffer, 2.0):  # one buffer (the band), and about one input spacing
        seam = chunks.seam_spacing(chunked, grid, width)
        base = chunks.seam_spacing(whole, grid, width)
        print(f"band {width:.3g}: chunked near/away {seam.ratio:.3f}, whole {base.ratio:.3f}")
        assert 0.9 <= seam.ratio <= 1.1


def test_seam_spacing_hand_case():
    grid = Grid((0.0,), 10.0, (2,))
    line = np.array([[x, 0.0, 0.0] for x in (1.0, 3.0, 5.0, 9.0, 9.5, 10.0, 10.5, 15.0, 17.0, 19.0)])
    seam = chunks.seam_spacing(line, grid, 1.0)  # near the face at x = 10: 9.0, 9.5, 10.0, 10.5
    assert seam.near == pytest.approx(0.5) and seam.away == pytest.approx(2.0) and seam.fraction_near == 0.4
    with pytest.raises(ValueError, match="no points away from"):
        chunks.seam_spacing(line, grid, 100.0)


# ------------------------------------------------------------------ merge


@pytest.mark.parametrize("suffix", [".ply", ".las", ".laz", ".xyz", ".pts", ".pcd", "local.pcd"])
def test_merge_equals_one_write(tmp_path, suffix):
    points = terrain(900, 4)
    if suffix == "local.pcd":  # coordinates float32 keeps: PCD's F 4 (the georeferenced terrain needs F 8)
        points, suffix = points - points.min(axis=0), ".pcd"
    attributes = colours(len(points))
    source = read_points(write_points(tmp_path / "src.las", points, attributes=attributes)).source
    part_suffix = chunks.part_suffix(Path("x" + suffix))
    parts = []
    for i, rows in enumerate((slice(0, 300), slice(300, 300), slice(300, 900))):
        part = tmp_path / f"p{i}{part_suffix}"
        if len(points[rows]):
            write_points(part, points[rows], attributes={k: v[rows] for k, v in attributes.items()}, source=source)
        else:
            part.write_bytes(b"")
        parts.append(part)
    merged = chunks.merge_parts(parts, tmp_path / f"merged{suffix}")
    whole = write_points(tmp_path / f"whole{suffix}", points, attributes=attributes, source=source)
    assert merged.n_points == 900
    if suffix != ".laz":  # LAZ: the same points, compressed in other chunks
        assert merged.path.read_bytes() == whole.read_bytes()
    a, b = read_points(merged.path), read_points(whole)
    assert np.array_equal(a.points, b.points) and sorted(a.attributes) == sorted(b.attributes)
    assert a.source == b.source


def test_pcd_merge_streams(tmp_path, monkeypatch):
    # the output's PCD coordinate type is decided over every part, yet no part is read whole
    from puup.io.pcd import pcd_coordinate_type

    points = terrain(3000, 6) - [500_000.0, 4_000_000.0, 0.0]
    points[2000:] += [10_000.0, 0.0, 0.0]  # alone, the last part needs F 8 (far from 0 for its extent); the whole, F 4
    assert pcd_coordinate_type(points[2000:]) == "<f8" and pcd_coordinate_type(points) == "<f4"
    parts = []
    for i in range(3):
        parts.append(write_points(tmp_path / f"p{i}.ply", points[i * 1000 : (i + 1) * 1000], attributes=colours(1000)))
    monkeypatch.setattr(chunks, "read_points", None)  # the merge may not read parts whole
    monkeypatch.setattr(defaults, "CHUNK_READ_POINTS", 128)
    merged = chunks.merge_parts(parts, tmp_path / "m.pcd")
    whole = write_points(tmp_path / "w.pcd", points, attributes={k: np.concatenate([v] * 3) for k, v in colours(1000).items()})
    assert b"SIZE 4 4 4" in merged.path.read_bytes()[:300] and merged.path.read_bytes() == whole.read_bytes()


def test_merge_refuses_when_no_part_has_points(tmp_path):
    (tmp_path / "p.ply").write_bytes(b"")
    with pytest.raises(PuupError, match="no chunk produced any points"):
        chunks.merge_parts([tmp_path / "p.ply"], tmp_path / "out.ply")


# ------------------------------------------------------------------ runs: determinism, resume, faults


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory, tiny_path):
    """The in-process chunked output of a 1,500-point terrain, and its input."""
    folder = tmp_path_factory.mktemp("reference")
    points = terrain(1500, 0)
    src = write_points(folder / "scan.ply", points, attributes=colours(len(points)))
    result = run(src, folder / "scan_x4.ply", tiny_path)
    return src, result.output.read_bytes(), result


def test_in_process_run_writes_the_output_and_removes_its_work(reference_run):
    src, data, result = reference_run
    assert result.chunks == 4 and result.resumed_chunks == 0 and result.engine == "in-process"
    assert not chunks.work_dir_for(result.output).exists()
    cloud = read_points(result.output)
    assert len(cloud.points) == result.output_points and sorted(cloud.attributes) == ["colors", "intensity"]


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 single-threaded worker processes (the tests use its address, as --scheduler)."""
    distributed = pytest.importorskip("dask.distributed")
    import logging

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0", silence_logs=logging.ERROR) as c:
        yield c


def test_one_and_two_workers_give_the_same_bytes(tmp_path, reference_run, tiny_path, cluster):
    src, data, _ = reference_run
    one = run(src, tmp_path / "one.ply", tiny_path, workers=1)
    two = run(src, tmp_path / "two.ply", tiny_path, scheduler=cluster.scheduler_address)
    assert one.engine == "LocalCluster(1)" and len(one.worker_peak_rss_mib) == 1
    assert len(two.worker_peak_rss_mib) == 2  # both workers ran chunks and reported their peak memory
    assert one.output.read_bytes() == data and two.output.read_bytes() == data


def test_a_cluster_started_as_the_usage_doc_says_gives_the_same_bytes(tmp_path, reference_run, tiny_path):
    """docs/usage.md's remote-cluster commands (`dask scheduler`, `dask worker`), as separate
    processes that share only a scheduler file with this one, then `puup upsample --scheduler`."""
    distributed = pytest.importorskip("dask.distributed")
    import subprocess

    src, data, _ = reference_run
    address_file = tmp_path / "scheduler.json"
    common = ["--scheduler-file", str(address_file), "--no-dashboard"]
    scheduler = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", *common],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    worker = None
    try:
        for _ in range(600):  # the scheduler writes its address once it listens
            if address_file.is_file() and address_file.stat().st_size:
                break
            assert scheduler.poll() is None, "dask scheduler exited"
            time.sleep(0.05)
        worker = subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", "--nworkers", "2", "--nthreads", "1", "--local-directory", str(tmp_path), *common],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        address = json.loads(address_file.read_text())["address"]
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        out = tmp_path / "out.ply"
        cli = CliRunner().invoke(
            app, ["upsample", str(src), "-o", str(out), "--model", str(tiny_path), "--chunk-size", "50", "--buffer", "20",
                  "--scheduler", address, "--quiet"],
        )  # fmt: skip
        assert cli.exit_code == 0, cli.output
        assert out.read_bytes() == data
    finally:
        for process in (worker, scheduler):
            if process is not None:
                process.terminate()
                process.wait(timeout=30)


def _kill_first_attempt(spec, *, marker_dir: str):
    """Chunk 1's first attempt kills its own worker process (a crash, not an exception)."""
    marker = Path(marker_dir) / f"chunk-{spec.chunk_id}.tried"
    if spec.chunk_id == 1 and not marker.exists():
        marker.touch()
        os._exit(1)
    return chunks.run_chunk(spec)


def test_a_killed_worker_loses_and_duplicates_nothing(tmp_path, reference_run, tiny_path, cluster):
    import cloudpickle

    src, data, _ = reference_run
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    try:
        task = functools.partial(_kill_first_attempt, marker_dir=str(tmp_path))
        result = run(src, tmp_path / "out.ply", tiny_path, scheduler=cluster.scheduler_address, task=task)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert (tmp_path / "chunk-1.tried").exists()
    assert result.output.read_bytes() == data  # every chunk exactly once, in order


class Interrupt(RuntimeError):
    pass


def _fail_on(chunk_id: int, calls: list):
    """A task that records the chunks it is called for and raises on ``chunk_id``."""
    real = chunks.run_chunk

    def task(spec):
        calls.append(spec.chunk_id)
        if spec.chunk_id == chunk_id:
            raise Interrupt("simulated crash")
        return real(spec)

    return task


def test_resume_skips_finished_chunks_and_gives_the_same_bytes(tmp_path, reference_run, tiny_path):
    src, data, _ = reference_run
    out = tmp_path / "out.ply"
    calls: list = []
    with pytest.raises(PuupError, match=r"chunk 2 failed \(Interrupt: simulated crash\); 1 of 4 chunks failed"):
        run(src, out, tiny_path, task=_fail_on(2, calls))
    assert calls == [0, 1, 2, 3] and not out.exists()  # no output unless every chunk is present
    manifest = json.loads((chunks.work_dir_for(out) / chunks.MANIFEST_NAME).read_text())
    assert sorted(manifest["chunks"]) == ["0", "1", "3"]
    calls.clear()
    result = run(src, out, tiny_path, task=_fail_on(-1, calls))
    assert calls == [2] and result.resumed_chunks == 3
    assert out.read_bytes() == data


def test_a_corrupt_part_is_run_again(tmp_path, reference_run, tiny_path):
    src, data, _ = reference_run
    out = tmp_path / "out.ply"
    with pytest.raises(PuupError):
        run(src, out, tiny_path, task=_fail_on(3, []))
    (chunks.work_dir_for(out) / "part-000001.ply").write_bytes(b"garbage")
    calls: list = []
    run(src, out, tiny_path, task=_fail_on(-1, calls))
    assert calls == [1, 3] and out.read_bytes() == data


def test_resume_refuses_a_changed_input_or_other_arguments(tmp_path, cloud_file, tiny_path):
    out = tmp_path / "out.ply"
    with pytest.raises(PuupError):
        run(cloud_file, out, tiny_path, task=_fail_on(0, []))
    with pytest.raises(InputError, match=r"holds a run with other arguments \(buffer, seed\); rerun with the same"):
        run(cloud_file, out, tiny_path, buffer=25.0, options=UpsampleOptions(seed=3))
    os.utime(cloud_file, ns=(1, 1))
    with pytest.raises(InputError, match=r"input .*scan.ply changed since the run in .*out.ply.parts began"):
        run(cloud_file, out, tiny_path)
    assert not out.exists()


def test_check_workers_names_workers_without_puup_or_access(tmp_path):
    class FakeClient:
        def __init__(self, imports, access):
            self.answers = {exec: imports, os.access: access}

        def run(self, function, *args, on_error="raise"):
            return self.answers[function]

    ok = {"tcp://a:1": None, "tcp://b:1": None}
    chunks.check_workers(FakeClient(ok, {"tcp://a:1": True, "tcp://b:1": True}), tmp_path)
    with pytest.raises(InputError, match=r"Dask workers tcp://b:1 cannot import puup; install the same puup"):
        chunks.check_workers(FakeClient({"tcp://a:1": None, "tcp://b:1": ModuleNotFoundError("puup")}, {}), tmp_path)
    with pytest.raises(InputError, match=r"Dask workers tcp://a:1 cannot write .*; put the output on a file system"):
        chunks.check_workers(FakeClient(ok, {"tcp://a:1": False, "tcp://b:1": True}), tmp_path)


# ------------------------------------------------------------------ command line


def invoke(*args):
    return CliRunner().invoke(app, ["upsample", *map(str, args)])


def test_cli_chunked_run(tmp_path, cloud_file, tiny_path, reference_run):
    out = tmp_path / "out.ply"
    res = invoke(cloud_file, "-m", tiny_path, "--chunk-size", 50, "--buffer", 20, "-o", out)
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(out)
    assert "4 chunks (2 x 2 grid over XY: z extent small), chunk size 50, buffer 20" in res.stderr
    assert "Wrote " in res.stderr and out.read_bytes() == reference_run[1]


def test_cli_switches_to_chunks_above_the_budget(tmp_path, cloud_file, tiny_path, monkeypatch):
    monkeypatch.setattr(defaults, "CHUNK_POINT_BUDGET", 1000)
    res = invoke(cloud_file, "-m", tiny_path, "-o", tmp_path / "o.ply", "--json")
    assert res.exit_code == 0, res.output
    assert "has about 1,500 points, more than 1,000 (puup.defaults.CHUNK_POINT_BUDGET); upsampling it in chunks" in res.stderr
    summary = json.loads(res.stdout)
    assert summary["chunks"] >= 1 and summary["buffer"] <= summary["chunk_size"]


@pytest.mark.parametrize(
    "args,message",
    [
        (["--chunk-size", "0"], "Error: --chunk-size must be a number > 0, got 0"),
        (["--chunk-size", "50", "--buffer", "-1"], "Error: --buffer must be a number > 0, got -1"),
        (["--chunk-size", "10", "--buffer", "20"], "Error: --buffer 20 is larger than --chunk-size 10"),
        (["--workers", "2", "--scheduler", "tcp://127.0.0.1:9"], "Error: give --workers (a cluster on this machine) or --scheduler"),
        (["--scheduler", "tcp://127.0.0.1:9"], "Error: --scheduler tcp://127.0.0.1:9: no Dask scheduler answered within 1 s"),
        (["--chunk-size", "50", "--reconstruct"], "Error: --reconstruct does not run on a chunked cloud"),
        (["--chunk-size", "2"], "Error: --chunk-size 2 is too small for this cloud"),
    ],
)
def test_cli_errors(tmp_path, cloud_file, tiny_path, monkeypatch, args, message):
    pytest.importorskip("dask.distributed")
    monkeypatch.setattr(defaults, "CHUNK_SCHEDULER_TIMEOUT_S", 1.0)
    out = tmp_path / "o.ply"
    res = invoke(cloud_file, "-m", tiny_path, "-o", out, *args)
    assert res.exit_code == 2, res.output
    assert message in " ".join(res.stderr.split()) and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_failed_chunks_exit_1_and_resume(tmp_path, cloud_file, tiny_path, monkeypatch):
    out = tmp_path / "o.ply"
    monkeypatch.setattr(chunks, "run_chunk", _fail_on(1, []))
    res = invoke(cloud_file, "-m", tiny_path, "--chunk-size", 50, "--buffer", 20, "-o", out)
    assert res.exit_code == 1 and "Failed: chunk 1 failed (Interrupt: simulated crash)" in res.stderr
    assert not out.exists() and chunks.work_dir_for(out).is_dir()
    os.utime(cloud_file, ns=(1, 1))
    res = invoke(cloud_file, "-m", tiny_path, "--chunk-size", 50, "--buffer", 20, "-o", out)
    assert res.exit_code == 2 and "changed since the run in" in res.stderr


def test_without_dask_chunks_run_in_process_and_workers_ask_for_it(tmp_path, reference_run, tiny_path, monkeypatch):
    src, data, _ = reference_run
    for name in ("dask", "dask.distributed", "distributed"):
        monkeypatch.setitem(sys.modules, name, None)  # import dask.distributed now raises ImportError
    assert run(src, tmp_path / "a.ply", tiny_path).output.read_bytes() == data
    with pytest.raises(InputError, match=r"--workers and --scheduler need Dask: pip install 'puup\[dask\]'"):
        run(src, tmp_path / "b.ply", tiny_path, workers=2)
    assert not chunks.work_dir_for(tmp_path / "b.ply").exists()


def test_every_chunk_gets_the_denoise_option(tmp_path, cloud_file, tiny_path, monkeypatch):
    import puup.pipeline as pipeline

    seen = []
    real = pipeline.upsample_points

    def spy(*args, **kwargs):
        seen.append(kwargs.get("denoise"))
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "upsample_points", spy)
    chunks.upsample_file_chunked(cloud_file, tmp_path / "off.ply", model_path=tiny_path, chunk_size=60.0,
                                 options=chunks.UpsampleOptions(denoise="off"))
    assert len(seen) > 1 and set(seen) == {"off"}


# ------------------------------------------------------------------ tiling


def test_every_chunk_gets_the_tiling_option(tmp_path, cloud_file, tiny_path, monkeypatch):
    import puup.pipeline as pipeline

    seen = []
    real = pipeline.upsample_points

    def spy(*args, **kwargs):
        seen.append(kwargs.get("tiling"))
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "upsample_points", spy)
    result = run(cloud_file, tmp_path / "balls.ply", tiny_path, options=UpsampleOptions(tiling="balls"))
    assert result.tiling == "balls" and result.as_dict()["tiling"] == "balls"
    assert len(seen) == result.chunks == 4 and set(seen) == {"balls"}
    # one chunk of all 1,500 points, more than a cell patch: cells and balls give other points, auto the balls'
    one = {t: run(cloud_file, tmp_path / f"one_{t}.ply", tiny_path, chunk_size=200.0, options=UpsampleOptions(tiling=t))
           for t in ("cells", "balls", "auto")}
    assert [r.chunks for r in one.values()] == [1, 1, 1] and seen[4:] == ["cells", "balls", "auto"]
    data = {t: r.output.read_bytes() for t, r in one.items()}
    assert data["auto"] == data["balls"] != data["cells"]
    assert one["cells"].output_points == one["balls"].output_points == 4 * 1500


def test_the_manifest_holds_the_tiling_and_an_older_one_resumes_as_balls(tmp_path, reference_run, tiny_path):
    src, data, _ = reference_run
    out = tmp_path / "out.ply"
    manifest_path = chunks.work_dir_for(out) / chunks.MANIFEST_NAME
    with pytest.raises(PuupError):
        run(src, out, tiny_path, options=UpsampleOptions(tiling="balls"), task=_fail_on(2, []))
    assert json.loads(manifest_path.read_text())["arguments"]["tiling"] == "balls"
    with pytest.raises(InputError, match=r"holds a run with other arguments \(tiling\); rerun with the same"):
        run(src, out, tiny_path, options=UpsampleOptions(tiling="cells"))
    # a manifest written before puup recorded the tiling (or the noisy model) ran balls (and none)
    manifest = json.loads(manifest_path.read_text())
    for key in chunks.LATER_ARGUMENTS:
        del manifest["arguments"][key]
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(InputError, match=r"holds a run with other arguments \(tiling\)"):
        run(src, out, tiny_path)  # auto could cut its remaining chunks into cells
    calls: list = []
    result = run(src, out, tiny_path, options=UpsampleOptions(tiling="balls"), task=_fail_on(-1, calls))
    assert calls == [2] and result.resumed_chunks == 3 and result.tiling == "balls"
    assert out.read_bytes() == data


def test_a_bad_tiling_is_refused_before_any_chunk(tmp_path, cloud_file, tiny_path, fixed_width_model):
    from model_files import repeat_model

    out = tmp_path / "out.ply"
    with pytest.raises(InputError, match=r"^tiling must be one of auto, balls, cells, got 'tiles'$"):
        run(cloud_file, out, tiny_path, options=UpsampleOptions(tiling="tiles"))
    with pytest.raises(InputError, match=r"^tiling cells needs a model that takes patches of 1024 points"):
        run(cloud_file, out, fixed_width_model, options=UpsampleOptions(tiling="cells"))
    fixed_noisy = repeat_model(tmp_path / "noisy.onnx")  # x4 like the tiny model; fixed patches of 16
    with pytest.raises(InputError, match=r"^noisy_model .*noisy.onnx: tiling cells needs a model that takes patches"):
        run(cloud_file, out, tiny_path, options=UpsampleOptions(tiling="cells", noisy_model=str(fixed_noisy)))
    assert not out.exists() and not chunks.work_dir_for(out).exists()


def test_cli_chunked_run_with_a_tiling(tmp_path, cloud_file, tiny_path):
    res = invoke(cloud_file, "-m", tiny_path, "--chunk-size", 50, "--buffer", 20, "-o", tmp_path / "o.ply", "--json",
                 "--tiling", "balls")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["tiling"] == "balls"
    res = invoke(cloud_file, "-m", tiny_path, "--chunk-size", 50, "-o", tmp_path / "p.ply", "--tiling", "tiles")
    assert res.exit_code == 2 and res.stderr.strip() == "Error: --tiling must be one of auto, balls, cells, got 'tiles'"
    assert not (tmp_path / "p.ply").exists() and not chunks.work_dir_for(tmp_path / "p.ply").exists()


# ------------------------------------------------------------------ the noisy model


def test_noisy_chunks_run_the_noisy_model_and_the_manifest_holds_it(tmp_path, tiny_path):
    from model_files import repeat_model

    noisy_path = repeat_model(tmp_path / "noisy.onnx")  # x4 like the tiny model; patches of 16
    points = terrain(1500, 0)
    points[:, 2] += np.random.default_rng(2).normal(0, 0.6, len(points))
    src = write_points(tmp_path / "noisy.ply", points)
    out = tmp_path / "out.ply"
    with_noisy = UpsampleOptions(noisy_model=str(noisy_path))
    with pytest.raises(PuupError):
        run(src, out, tiny_path, options=with_noisy, task=_fail_on(0, []))
    manifest = json.loads((chunks.work_dir_for(out) / chunks.MANIFEST_NAME).read_text())
    assert manifest["arguments"]["noisy_model"] == str(noisy_path.resolve())
    assert manifest["arguments"]["noisy_model_size"] == noisy_path.stat().st_size
    assert sorted(manifest["chunks"]) == ["1", "2", "3"] and all(e["noisy"] for e in manifest["chunks"].values())
    with pytest.raises(InputError, match=r"holds a run with other arguments \(noisy_model\); rerun with the same"):
        run(src, out, tiny_path)
    result = run(src, out, tiny_path, options=with_noisy)
    assert result.resumed_chunks == 3 and result.noisy_chunks == 4 and result.noisy_model == str(noisy_path)
    plain = run(src, tmp_path / "plain.ply", tiny_path)
    assert plain.noisy_chunks == 0 and plain.noisy_model is None
    assert plain.output.read_bytes() != out.read_bytes()


def test_clean_chunks_never_load_the_noisy_model(tmp_path, cloud_file, tiny_path, reference_run, monkeypatch):
    from model_files import repeat_model

    noisy_path = str(repeat_model(tmp_path / "noisy.onnx"))
    chunks._MODELS.clear()
    result = run(cloud_file, tmp_path / "out.ply", tiny_path, options=UpsampleOptions(noisy_model=noisy_path))
    assert result.noisy_chunks == 0 and not any(key[0] == noisy_path for key in chunks._MODELS)
    assert result.output.read_bytes() == reference_run[1]  # the same bytes as without a noisy model


def test_a_bad_noisy_model_is_refused_before_any_chunk(tmp_path, cloud_file, tiny_path):
    from model_files import repeat_model

    out = tmp_path / "out.ply"
    x2 = repeat_model(tmp_path / "x2.onnx", rate=2)
    with pytest.raises(InputError, match=r"^noisy_model .*x2.onnx upsamples x2 per pass, but model .* x4"):
        run(cloud_file, out, tiny_path, options=UpsampleOptions(noisy_model=str(x2)))
    with pytest.raises(InputError, match=r"^noisy_model .*nope.onnx does not exist; check the path$"):
        run(cloud_file, out, tiny_path, options=UpsampleOptions(noisy_model=str(tmp_path / "nope.onnx")))
    assert not out.exists() and not chunks.work_dir_for(out).exists()


def test_cli_chunked_run_with_a_noisy_model(tmp_path, tiny_path):
    from model_files import repeat_model

    noisy_path = repeat_model(tmp_path / "noisy.onnx")
    points = terrain(1500, 0)
    points[:, 2] += np.random.default_rng(2).normal(0, 0.6, len(points))
    src = write_points(tmp_path / "noisy.ply", points)
    res = invoke(src, "-m", tiny_path, "--noisy-model", noisy_path, "--chunk-size", 50, "--buffer", 20, "-o",
                 tmp_path / "o.ply", "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["noisy_model"] == str(noisy_path) and summary["noisy_chunks"] == summary["chunks"] == 4
    assert "4 chunks, 4 noisy: the noise-trained model noisy.onnx" in " ".join(res.stderr.split())
    res = invoke(src, "-m", tiny_path, "--noisy-model", tmp_path / "nope.onnx", "--chunk-size", 50, "-o", tmp_path / "p.ply")
    assert res.exit_code == 2 and res.stderr.strip() == f"Error: --noisy-model {tmp_path / 'nope.onnx'} does not exist; check the path"
