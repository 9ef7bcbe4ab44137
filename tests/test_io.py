"""Tests for puup.io: reading and writing point sets (PLY, XYZ/TXT/PTS, PCD) and meshes."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from puup import io as pio
from puup.errors import InputError
from puup.io import POINT_SUFFIXES, PointCloud, point_format, read_mesh, read_points, write_points

DATA = Path(__file__).parent / "data"
SCANS = Path("/work/shared/data/scans")


def assert_same(actual: np.ndarray, expected: np.ndarray) -> None:
    """Exact equality with the same shape and dtype (NaNs compare equal)."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, f"shape {actual.shape} != {expected.shape}"
    assert actual.dtype == expected.dtype, f"dtype {actual.dtype} != {expected.dtype}"
    np.testing.assert_array_equal(actual, expected)


def assert_pcd_aware_same(actual: np.ndarray, expected: np.ndarray, suffix: str) -> None:
    """Exact, except PCD written as F 4: then within float32 of the coordinates."""
    if suffix == ".pcd" and pio.pcd_coordinate_type(expected) == "<f4":
        assert actual.dtype == np.float64
        np.testing.assert_array_equal(actual, expected.astype(np.float32).astype(np.float64))
    else:
        assert_same(actual, expected)


def test_pcd_coordinates_float32_unless_precision_needs_float64(tmp_path):
    unit = np.random.default_rng(0).uniform(-1, 1, size=(100, 3))
    geo = np.array([5e5, 4.2e6, 100.0]) + np.random.default_rng(1).uniform(0, 100, size=(100, 3))
    assert b"SIZE 4 4 4" in write_points(tmp_path / "u.pcd", unit).read_bytes()[:300]
    assert b"SIZE 8 8 8" in write_points(tmp_path / "g.pcd", geo).read_bytes()[:300]
    assert_same(read_points(tmp_path / "g.pcd").points, geo)
    np.testing.assert_allclose(read_points(tmp_path / "u.pcd").points, unit, atol=1e-7)


def import_open3d():
    from puup._open3d import import_open3d as _import

    return _import()


def georeferenced_points(n: int = 50, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 UTM-like coordinates whose millimetres float32 would lose."""
    rng = np.random.default_rng(seed)
    points = np.array([5e5, 4.2e6, 100.0]) + rng.uniform(0, 100, size=(n, 3))
    points[0] = [5e5 + 0.001, 4.2e6 + 0.001, -0.001]
    points[1] = [0.1, 1e-300, -123456789.123456789]
    return points


# ----------------------------------------------------------------------------------------
# Builders for hand-made files
# ----------------------------------------------------------------------------------------

PLY_STRUCT = {
    "char": "b", "uchar": "B", "short": "h", "ushort": "H", "int": "i", "uint": "I", "float": "f", "double": "d"
}  # fmt: skip
PLY_ORDER = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


def ply_bytes(fmt: str, props: list[tuple[str, str]], rows: list[tuple], *, faces=None, faces_first=False) -> bytes:
    """A PLY file: vertex ``props`` [(type, name)] ('list uchar float' for a list), optional faces."""
    head = ["ply", f"format {fmt} 1.0", "comment made by test_io", "obj_info tiny"]
    vert_head = [f"element vertex {len(rows)}"] + [f"property {t} {n}" for t, n in props]
    face_head = [f"element face {len(faces)}", "property list uchar int vertex_indices"] if faces is not None else []
    head += face_head + vert_head if faces_first else vert_head + face_head
    head.append("end_header")
    order = PLY_ORDER[fmt]

    def encode_row(row) -> bytes:
        if not order:
            tokens = []
            for (kind, _), value in zip(props, row):
                if kind.startswith("list"):
                    tokens += [str(len(value))] + [repr(float(v)) for v in value]
                else:
                    tokens.append(repr(float(value)) if kind in ("float", "double") else str(int(value)))
            return (" ".join(tokens) + "\n").encode()
        out = b""
        for (kind, _), value in zip(props, row):
            if kind.startswith("list"):
                _, count_type, item_type = kind.split()
                out += struct.pack(order + PLY_STRUCT[count_type], len(value))
                out += struct.pack(order + PLY_STRUCT[item_type] * len(value), *value)
            else:
                out += struct.pack(order + PLY_STRUCT[kind], value if kind in ("float", "double") else int(value))
        return out

    def encode_face(face) -> bytes:
        if not order:
            return (" ".join(map(str, [len(face), *face])) + "\n").encode()
        return struct.pack(order + "B" + "i" * len(face), len(face), *face)

    vert_body = b"".join(encode_row(r) for r in rows)
    face_body = b"".join(encode_face(f) for f in faces) if faces is not None else b""
    body = face_body + vert_body if faces_first else vert_body + face_body
    return ("\n".join(head) + "\n").encode() + body


def compress_lzf(data: bytes) -> bytes:
    """Greedy LZF compressor (3-byte hash → last position), for binary_compressed fixtures."""
    out = bytearray()
    literals = bytearray()
    last: dict[bytes, int] = {}

    def flush() -> None:
        for k in range(0, len(literals), 32):
            chunk = literals[k : k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        literals.clear()

    i, n = 0, len(data)
    while i < n:
        if i + 3 <= n:
            key = data[i : i + 3]
            ref = last.get(key)
            last[key] = i
            if ref is not None and i - ref <= 8192:
                length = 3
                while length < min(264, n - i) and data[ref + length] == data[i + length]:
                    length += 1
                flush()
                offset, code = i - ref - 1, length - 2
                if code < 7:
                    out.append((code << 5) | (offset >> 8))
                else:
                    out += bytes([(7 << 5) | (offset >> 8), code - 7])
                out.append(offset & 0xFF)
                i += length
                continue
        literals.append(data[i])
        i += 1
    flush()
    return bytes(out)


# A PCD field: (name, TYPE, SIZE, COUNT).
PcdField = tuple[str, str, int, int]


def pcd_bytes(data_kind: str, fields: list[PcdField], columns: dict[str, np.ndarray]) -> bytes:
    """A PCD v0.7 file with ``columns[name]`` (N,) or (N, COUNT) for each field."""
    n = len(columns["x"])
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in fields)}\nSIZE {' '.join(str(f[2]) for f in fields)}\n"
        f"TYPE {' '.join(f[1] for f in fields)}\nCOUNT {' '.join(str(f[3]) for f in fields)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data_kind}\n"
    ).encode()
    dtypes = [np.dtype(f"<{kind.lower()}{size}") for _, kind, size, _ in fields]
    arrays = [
        np.zeros((n, f[3]), dt) if f[0] == "_" else np.asarray(columns[f[0]], dtype=dt).reshape(n, f[3])
        for f, dt in zip(fields, dtypes)
    ]
    if data_kind == "ascii":
        lines = []
        for i in range(n):
            tokens = []
            for arr in arrays:
                tokens += [repr(float(v)) if arr.dtype.kind == "f" else str(int(v)) for v in arr[i]]
            lines.append(" ".join(tokens))
        return header + ("\n".join(lines) + "\n").encode()
    if data_kind == "binary":
        record = np.empty(n, dtype=[(f"f{i}", dt, (f[3],)) for i, (f, dt) in enumerate(zip(fields, dtypes))])
        for i, arr in enumerate(arrays):
            record[f"f{i}"] = arr
        return header + record.tobytes()
    raw = b"".join(arr.tobytes() for f, arr in zip(fields, arrays) if f[0] != "_")
    packed = compress_lzf(raw)
    return header + struct.pack("<II", len(packed), len(raw)) + packed


# ----------------------------------------------------------------------------------------
# point_format
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "fmt"), [*POINT_SUFFIXES.items(), (".PLY", "ply"), (".Pcd", "pcd")])
def test_point_format_from_extension(name, fmt):
    assert point_format(f"scan{name}") == fmt


@pytest.mark.parametrize("name", ["scan.e57", "scan.obj", "scan"])
def test_point_format_rejects_unsupported(name):
    supported = r"\.ply, \.xyz, \.txt, \.pts, \.pcd"
    with pytest.raises(InputError, match=rf"scan.*(unsupported extension|no extension).*{supported}"):
        point_format(name)


# ----------------------------------------------------------------------------------------
# Round trips
# ----------------------------------------------------------------------------------------


# LAS stores coordinates on an int32 grid: its round trips are in tests/test_io_las.py.
@pytest.mark.parametrize("suffix", [s for s, fmt in POINT_SUFFIXES.items() if fmt != "las"])
@pytest.mark.parametrize("n", [1, 7, 300])
def test_round_trip_keeps_float64_exactly(tmp_path, suffix, n):
    points = georeferenced_points(max(n, 2))[:n]
    path = write_points(tmp_path / f"cloud{suffix}", points)
    cloud = read_points(path)
    assert isinstance(cloud, PointCloud)
    assert_pcd_aware_same(cloud.points, points, suffix)
    assert cloud.format == POINT_SUFFIXES[suffix]
    assert cloud.n_dropped == 0
    assert cloud.attributes == {}


def test_round_trip_of_millimetres_that_float32_loses(tmp_path):
    points = np.array([[5e5 + 0.001, 4.2e6 + 0.002, 0.003]])
    assert np.float32(points[0, 0]) != points[0, 0]  # the case worth testing
    for suffix in (".ply", ".pcd", ".xyz"):
        assert_same(read_points(write_points(tmp_path / f"g{suffix}", points)).points, points)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_round_trip_attributes(tmp_path, suffix):
    rng = np.random.default_rng(1)
    points = georeferenced_points(20)
    attributes = {
        "colors": rng.integers(0, 256, size=(20, 3), dtype=np.uint8),
        "normals": rng.normal(size=(20, 3)).astype(np.float32),
        "intensity": rng.uniform(0, 1000, size=20).astype(np.float32),
    }
    cloud = read_points(write_points(tmp_path / f"a{suffix}", points, attributes=attributes))
    assert_pcd_aware_same(cloud.points, points, suffix)
    assert sorted(cloud.attributes) == sorted(attributes)
    for key, value in attributes.items():
        assert_same(cloud.attributes[key], value)


def test_round_trip_pts_writes_count_line_and_intensity(tmp_path):
    points = georeferenced_points(5)
    intensity = np.array([0.1, 2.5, 1e-3, 7, 65535], dtype=np.float32)
    path = write_points(tmp_path / "a.pts", points, attributes={"intensity": intensity})
    lines = path.read_text().splitlines()
    assert lines[0] == "5"
    assert lines[1].split()[3] == "0.1"
    cloud = read_points(path)
    assert_same(cloud.points, points)
    assert_same(cloud.attributes["intensity"], intensity)


@pytest.mark.parametrize("suffix", [".xyz", ".txt"])
def test_xyz_writes_coordinates_only(tmp_path, suffix):
    points = georeferenced_points(4)
    normals = np.tile(np.float32([0, 0, 1]), (4, 1))
    path = write_points(tmp_path / f"a{suffix}", points, attributes={"normals": normals})
    assert all(len(line.split()) == 3 for line in path.read_text().splitlines())
    assert read_points(path).attributes == {}


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_written_files_read_back_in_open3d(tmp_path, suffix):
    points = georeferenced_points(10)
    colors = np.arange(30, dtype=np.uint8).reshape(10, 3) * 8
    normals = np.tile(np.float32([0.6, 0.0, 0.8]), (10, 1))
    path = write_points(tmp_path / f"a{suffix}", points, attributes={"colors": colors, "normals": normals})
    o3d = import_open3d()
    # open3d's legacy reader returns zeros for PCD SIZE 8 coordinates; its tensor reader
    # gets them right but misreads the SIZE 4 normals beside them: check each where it works.
    assert_pcd_aware_same(o3d.t.io.read_point_cloud(str(path)).point.positions.numpy().astype(np.float64), points, suffix)
    ref = o3d.io.read_point_cloud(str(path))
    if suffix == ".ply":
        assert_same(np.asarray(ref.points), points)
    assert_same(np.rint(np.asarray(ref.colors) * 255).astype(np.uint8), colors)
    np.testing.assert_array_equal(np.asarray(ref.normals), normals)


def test_integer_points_are_written_as_float64(tmp_path):
    points = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.int32)
    assert_same(read_points(write_points(tmp_path / "i.ply", points)).points, points.astype(np.float64))


# ----------------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------------

CUBE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
QUADS = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]


def test_ply_fixture_with_faces_comments_and_obj_info():
    cloud = read_points(DATA / "cube_faces.ply")
    assert_same(cloud.points, CUBE)
    assert_same(cloud.attributes["colors"][:3], np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8))
    assert set(cloud.attributes) == {"colors"}


@pytest.mark.parametrize("fmt", list(PLY_ORDER))
@pytest.mark.parametrize("faces", ["none", "after", "before"])
@pytest.mark.parametrize("coord_type", ["float", "double", "int", "short"])
def test_ply_formats_types_and_face_elements(tmp_path, fmt, faces, coord_type):
    rng = np.random.default_rng(2)
    if coord_type in ("float", "double"):
        coords = rng.uniform(-10, 10, size=(8, 3)) + 5e5
        if coord_type == "float":
            coords = coords.astype(np.float32).astype(np.float64)
    else:
        coords = rng.integers(-1000, 1000, size=(8, 3)).astype(np.float64)
    normals = rng.normal(size=(8, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(8, 3))
    props = [(coord_type, "x"), (coord_type, "y"), (coord_type, "z"), ("float", "nx"), ("float", "ny"),
             ("float", "nz"), ("uchar", "red"), ("uchar", "green"), ("uchar", "blue"), ("float", "intensity")]  # fmt: skip
    rows = [(*c, *nrm, *col, float(i)) for i, (c, nrm, col) in enumerate(zip(coords, normals, colors))]
    path = tmp_path / "mesh.ply"
    content = ply_bytes(fmt, props, rows, faces=None if faces == "none" else QUADS, faces_first=faces == "before")
    path.write_bytes(content)
    cloud = read_points(path)
    assert_same(cloud.points, coords)
    assert_same(cloud.attributes["normals"], normals)
    assert_same(cloud.attributes["colors"], colors.astype(np.uint8))
    assert_same(cloud.attributes["intensity"], np.arange(8, dtype=np.float32))


def test_read_arrays_are_writable_copies(tmp_path):
    props = [("float", "x"), ("float", "y"), ("float", "z"), ("uchar", "red"), ("uchar", "green"),
             ("uchar", "blue"), ("float", "intensity")]  # fmt: skip
    path = tmp_path / "a.ply"
    path.write_bytes(ply_bytes("binary_little_endian", props, [(0, 0, 0, 1, 2, 3, 4.0), (1, 1, 1, 5, 6, 7, 8.0)]))
    cloud = read_points(path)
    for array in (cloud.points, *cloud.attributes.values()):
        assert array.flags.writeable and array.flags.c_contiguous and array.flags.owndata


@pytest.mark.parametrize("fmt", list(PLY_ORDER))
def test_ply_list_property_inside_vertex_element(tmp_path, fmt):
    props = [("float", "x"), ("list uchar float", "texcoords"), ("float", "y"), ("float", "z")]
    rows = [(1.5, [0.1, 0.2], 2.5, 3.5), (4.0, [], 5.0, 6.0), (7.0, [1.0, 2.0, 3.0], 8.0, 9.0)]
    path = tmp_path / "lists.ply"
    path.write_bytes(ply_bytes(fmt, props, rows, faces=QUADS[:1], faces_first=True))
    assert_same(read_points(path).points, np.array([[1.5, 2.5, 3.5], [4, 5, 6], [7, 8, 9]]))


@pytest.mark.parametrize("fmt", list(PLY_ORDER))
def test_ply_float_colors_scale_to_uint8(tmp_path, fmt):
    props = [("double", "x"), ("double", "y"), ("double", "z"), ("float", "red"), ("float", "green"), ("float", "blue")]
    rows = [(0, 0, 0, 0.0, 0.5, 1.0), (1, 1, 1, 1.0, 0.2, 0.0)]
    path = tmp_path / "fc.ply"
    path.write_bytes(ply_bytes(fmt, props, rows))
    assert_same(read_points(path).attributes["colors"], np.array([[0, 128, 255], [255, 51, 0]], np.uint8))


def test_ply_scalar_intensity_name(tmp_path):
    props = [("float", "x"), ("float", "y"), ("float", "z"), ("float", "scalar_Intensity")]
    path = tmp_path / "cc.ply"
    path.write_bytes(ply_bytes("binary_little_endian", props, [(0, 0, 0, 3.0), (1, 1, 1, 4.0)]))
    assert_same(read_points(path).attributes["intensity"], np.float32([3, 4]))


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_written_by_open3d(tmp_path, fmt):
    o3d = import_open3d()
    rng = np.random.default_rng(3)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.uniform(size=(30, 3))))
    pc.colors = o3d.utility.Vector3dVector(rng.integers(0, 256, size=(30, 3)) / 255)
    path = tmp_path / "o3d.ply"
    if fmt == "binary_big_endian":  # open3d writes little-endian only: flip a file we wrote
        rows = [tuple(p) for p in np.asarray(pc.points)]
        path.write_bytes(ply_bytes(fmt, [("double", "x"), ("double", "y"), ("double", "z")], rows))
    else:
        o3d.io.write_point_cloud(str(path), pc, write_ascii=fmt == "ascii")
    ref = o3d.io.read_point_cloud(str(path))
    cloud = read_points(path)
    assert_same(cloud.points, np.asarray(ref.points))
    if ref.has_colors():
        assert_same(cloud.attributes["colors"], np.rint(np.asarray(ref.colors) * 255).astype(np.uint8))


# ----------------------------------------------------------------------------------------
# XYZ / TXT / PTS
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1 2 3\n4 5 6\n", [[1, 2, 3], [4, 5, 6]]),
        ("1,2,3\n4, 5, 6\n", [[1, 2, 3], [4, 5, 6]]),
        ("1\t2\t3\r\n4\t5\t6\r\n", [[1, 2, 3], [4, 5, 6]]),
        ("# exported\n\n//X,Y,Z\n1 2 3\n\n# gap\n4 5 6", [[1, 2, 3], [4, 5, 6]]),
        ("500000.001 4200000.002 -0.003\n", [[500000.001, 4200000.002, -0.003]]),
        ("1e3 -2.5E-2 +3\n", [[1000, -0.025, 3]]),
    ],
)
def test_xyz_text_variants(tmp_path, text, expected):
    path = tmp_path / "a.xyz"
    path.write_text(text, newline="")
    cloud = read_points(path)
    assert_same(cloud.points, np.array(expected, dtype=np.float64))
    assert cloud.format == "xyz"


def test_xyz_four_columns_are_intensity(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("1 2 3 10\n4 5 6 20.5\n")
    assert_same(read_points(path).attributes["intensity"], np.float32([10, 20.5]))


def test_xyz_six_columns_unit_vectors_are_normals(tmp_path):
    path = tmp_path / "a.xyz"
    path.write_text("1 2 3 0.6 0 0.8\n4 5 6 0 -0.707107 0.707107\n")
    cloud = read_points(path)
    assert_same(cloud.attributes["normals"], np.float32([[0.6, 0, 0.8], [0, -0.707107, 0.707107]]))
    assert "colors" not in cloud.attributes


def test_xyz_six_columns_integers_are_colors(tmp_path):
    path = tmp_path / "a.xyz"
    path.write_text("1 2 3 255 128 0\n4 5 6 0 0 1\n")
    cloud = read_points(path)
    assert_same(cloud.attributes["colors"], np.array([[255, 128, 0], [0, 0, 1]], np.uint8))
    assert "normals" not in cloud.attributes


def test_xyz_six_ambiguous_columns_are_ignored(tmp_path):
    path = tmp_path / "a.xyz"
    path.write_text("1 2 3 0.5 7.25 300\n4 5 6 1 2 3\n")
    cloud = read_points(path)
    assert cloud.attributes == {}
    assert_same(cloud.points, np.array([[1.0, 2, 3], [4, 5, 6]]))


def test_pts_count_line_and_leica_columns(tmp_path):
    path = tmp_path / "a.pts"
    path.write_text("2\n1 2 3 -100 10 20 30\n4 5 6 250 40 50 60\n")
    cloud = read_points(path)
    assert_same(cloud.points, np.array([[1.0, 2, 3], [4, 5, 6]]))
    assert_same(cloud.attributes["intensity"], np.float32([-100, 250]))
    assert_same(cloud.attributes["colors"], np.array([[10, 20, 30], [40, 50, 60]], np.uint8))


def test_pts_count_must_match_rows(tmp_path):
    path = tmp_path / "a.pts"
    path.write_text("3\n1 2 3\n4 5 6\n")
    with pytest.raises(InputError, match=r"a\.pts declares 3 points on line 1 but has 2 point lines"):
        read_points(path)


def test_xyz_30k_lines_read_exactly(tmp_path):
    path = tmp_path / "big.xyz"
    points = georeferenced_points(30_000)
    path.write_text("".join("%r %r %r\n" % tuple(p) for p in points.tolist()))
    assert_same(read_points(path).points, points)


# ----------------------------------------------------------------------------------------
# PCD and LZF
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"a",
        b"abc" * 5,
        b"\x00" * 10_000,
        bytes(range(256)) * 40,
        b"ab" * 3000 + bytes(np.random.default_rng(4).integers(0, 256, 5000, dtype=np.uint8)) + b"xyz" * 400,
        np.random.default_rng(5).normal(size=2000).astype(np.float32).tobytes(),
    ],
    ids=["empty", "one", "short", "zeros", "ramp", "mixed", "floats"],
)
def test_lzf_decompress_matches_naive_reference(data):
    packed = compress_lzf(data)
    assert pio._decompress_lzf(packed, len(data)) == data
    assert pio._decompress_lzf_naive(packed, len(data)) == data


def test_lzf_hand_computed_overlapping_back_reference():
    # literal 'ab', then copy 7 bytes from 2 back (overlapping): 'ababababa'
    stream = bytes([1]) + b"ab" + bytes([(5 << 5) | 0, 1])
    assert pio._decompress_lzf(stream, 9) == b"ababababa"
    assert pio._decompress_lzf_naive(stream, 9) == b"ababababa"


@pytest.mark.parametrize(
    ("stream", "size", "message"),
    [
        (bytes([4]) + b"ab", 5, "overruns"),
        (bytes([(1 << 5) | 0, 0]), 3, "outside the output"),
        (bytes([0]) + b"a" + bytes([0xE0]), 20, "ends inside a token"),
        (bytes([1]) + b"ab", 5, "decodes to 2 bytes, not 5"),
    ],
)
def test_lzf_rejects_corrupt_streams(stream, size, message):
    with pytest.raises(ValueError, match=message):
        pio._decompress_lzf(stream, size)


def test_lzf_naive_rejects_wrong_size():
    with pytest.raises(ValueError, match="decodes to 2 bytes, not 5"):
        pio._decompress_lzf_naive(bytes([1]) + b"ab", 5)


PCD_FIELDS: list[PcdField] = [
    ("x", "F", 4, 1), ("y", "F", 8, 1), ("z", "I", 4, 1), ("_", "U", 1, 1),
    ("normal_x", "F", 4, 1), ("normal_y", "F", 4, 1), ("normal_z", "F", 4, 1),
    ("rgb", "F", 4, 1), ("intensity", "U", 2, 1), ("histogram", "F", 4, 3), ("_", "U", 1, 3),
]  # fmt: skip


def pcd_columns(n: int = 12) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(6)
    packed = (rng.integers(0, 2**24, size=n, dtype=np.uint32)) | np.uint32(255 << 24)
    return {
        "x": rng.uniform(-5, 5, n).astype(np.float32),
        "y": rng.uniform(-5, 5, n) + 4.2e6,
        "z": rng.integers(-100, 100, n),
        "normal_x": np.full(n, 0.6, np.float32),
        "normal_y": np.zeros(n, np.float32),
        "normal_z": np.full(n, 0.8, np.float32),
        "rgb": packed.view(np.float32),
        "intensity": rng.integers(0, 65535, n),
        "histogram": rng.uniform(size=(n, 3)),
    }


@pytest.mark.parametrize("data_kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_data_kinds_sizes_types_and_padding(tmp_path, data_kind):
    columns = pcd_columns()
    fields = PCD_FIELDS
    if data_kind == "ascii":  # packed rgb as text is the uint32 integer (PCL, open3d)
        fields = [("rgb", "U", 4, 1) if f[0] == "rgb" else f for f in fields]
        columns = {**columns, "rgb": columns["rgb"].view(np.uint32)}
    path = tmp_path / "a.pcd"
    path.write_bytes(pcd_bytes(data_kind, fields, columns))
    cloud = read_points(path)
    expected = np.stack([columns["x"].astype(np.float64), columns["y"], columns["z"].astype(np.float64)], axis=1)
    assert_same(cloud.points, expected)
    packed = np.asarray(columns["rgb"]).view(np.uint32)
    colors = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)
    assert_same(cloud.attributes["colors"], colors)
    assert_same(cloud.attributes["normals"], np.tile(np.float32([0.6, 0, 0.8]), (12, 1)))
    assert_same(cloud.attributes["intensity"], columns["intensity"].astype(np.float32))
    assert cloud.format == "pcd"


@pytest.mark.parametrize("data_kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_nan_rows_dropped_with_attributes(tmp_path, data_kind):
    x = np.float32([0, np.nan, 2, 3])
    y = np.float32([0, 1, np.inf, 3])
    z = np.float32([0, 1, 2, 3])
    rgb = np.uint32([0x000001, 0x000002, 0x000003, 0x000004])
    fields = [("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1), ("rgba", "U", 4, 1)]
    path = tmp_path / "nan.pcd"
    path.write_bytes(pcd_bytes(data_kind, fields, {"x": x, "y": y, "z": z, "rgba": rgb}))
    cloud = read_points(path)
    assert cloud.n_dropped == 2
    assert_same(cloud.points, np.array([[0.0, 0, 0], [3, 3, 3]]))
    assert_same(cloud.attributes["colors"], np.array([[0, 0, 1], [0, 0, 4]], np.uint8))


def test_pcd_ascii_old_float_packed_rgb(tmp_path):
    packed = np.uint32([0x00FF8000, 0x00010203])
    text = "".join(f"{i} 0 0 {v!r}\n" for i, v in enumerate(packed.view(np.float32).tolist()))
    header = "VERSION .7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
    header += "POINTS 2\nDATA ascii\n"
    path = tmp_path / "old.pcd"
    path.write_text(header + text)
    assert_same(read_points(path).attributes["colors"], np.array([[255, 128, 0], [1, 2, 3]], np.uint8))


def test_pcd_fixture_written_by_open3d_compressed():
    path = DATA / "tiny_o3d_compressed.pcd"
    ref = import_open3d().io.read_point_cloud(str(path), remove_nan_points=True)
    cloud = read_points(path)
    assert cloud.n_dropped == 2
    assert_same(cloud.points, np.asarray(ref.points))
    assert_same(cloud.attributes["colors"], np.rint(np.asarray(ref.colors) * 255).astype(np.uint8))
    np.testing.assert_array_equal(cloud.attributes["normals"], np.asarray(ref.normals).astype(np.float32))


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_written_by_open3d(tmp_path, mode):
    o3d = import_open3d()
    rng = np.random.default_rng(8)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.uniform(-1, 1, size=(200, 3))))
    pc.colors = o3d.utility.Vector3dVector(rng.integers(0, 256, size=(200, 3)) / 255)
    pc.normals = o3d.utility.Vector3dVector(np.tile([0.0, 1.0, 0.0], (200, 1)))
    path = tmp_path / "o3d.pcd"
    o3d.io.write_point_cloud(str(path), pc, write_ascii=mode == "ascii", compressed=mode == "binary_compressed")
    assert f"DATA {mode}\n".encode() in path.read_bytes()[:400]
    ref = o3d.io.read_point_cloud(str(path))
    cloud = read_points(path)
    assert_same(cloud.points, np.asarray(ref.points))
    assert_same(cloud.attributes["colors"], np.rint(np.asarray(ref.colors) * 255).astype(np.uint8))
    np.testing.assert_array_equal(cloud.attributes["normals"], np.asarray(ref.normals).astype(np.float32))


# ----------------------------------------------------------------------------------------
# Real scans
# ----------------------------------------------------------------------------------------

SCAN_NAMES = ["table_scene_mug_stereo.pcd", "milk.pcd", "bunny_scan.pts", "hippo.ply"]


@pytest.mark.skipif(not SCANS.is_dir(), reason=f"{SCANS} is not here")
@pytest.mark.parametrize("name", SCAN_NAMES)
def test_real_scans_match_open3d(name):
    path = SCANS / name
    if not path.is_file():
        pytest.skip(f"{path} is not here")
    cloud = read_points(path)
    ref = import_open3d().io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
    assert_same(cloud.points, np.asarray(ref.points))
    if ref.has_colors():
        assert_same(cloud.attributes["colors"], np.rint(np.asarray(ref.colors) * 255).astype(np.uint8))
    if ref.has_normals():
        np.testing.assert_allclose(cloud.attributes["normals"], np.asarray(ref.normals), rtol=0, atol=1e-7)


@pytest.mark.skipif(not (SCANS / "table_scene_mug_stereo.pcd").is_file(), reason="scan is not here")
def test_organised_stereo_scan_drops_nan_pixels():
    cloud = read_points(SCANS / "table_scene_mug_stereo.pcd")
    assert len(cloud.points) + cloud.n_dropped == 640 * 480
    assert cloud.n_dropped > 0
    assert cloud.attributes["colors"].shape == (len(cloud.points), 3)


def test_reading_points_does_not_import_open3d():
    code = (
        "import sys; from puup.io import read_points, write_points; "
        f"pc = read_points({str(DATA / 'tiny_o3d_compressed.pcd')!r}); "
        "assert 'open3d' not in sys.modules, 'open3d imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])


# ----------------------------------------------------------------------------------------
# Non-finite rows
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_nan_rows_dropped_and_counted(tmp_path, fmt):
    props = [("double", "x"), ("double", "y"), ("double", "z"), ("float", "intensity")]
    rows = [(0, 0, 0, 1), (np.nan, 0, 0, 2), (1, 1, np.inf, 3), (2, -np.inf, 2, 4), (5, 5, 5, 5)]
    path = tmp_path / "nan.ply"
    path.write_bytes(ply_bytes(fmt, props, rows).replace(b"inf", b"inf"))
    cloud = read_points(path)
    assert cloud.n_dropped == 3
    assert_same(cloud.points, np.array([[0.0, 0, 0], [5, 5, 5]]))
    assert_same(cloud.attributes["intensity"], np.float32([1, 5]))


def test_xyz_nan_rows_dropped_and_counted(tmp_path):
    path = tmp_path / "nan.xyz"
    path.write_text("1 2 3\nnan 0 0\n4 inf 6\n7 8 9\n")
    cloud = read_points(path)
    assert cloud.n_dropped == 2
    assert_same(cloud.points, np.array([[1.0, 2, 3], [7, 8, 9]]))


@pytest.mark.parametrize("suffix", [".xyz", ".pcd", ".ply"])
def test_all_points_non_finite_is_an_error(tmp_path, suffix):
    path = tmp_path / f"nan{suffix}"
    if suffix == ".xyz":
        path.write_text("nan nan nan\n1 inf 2\n")
    elif suffix == ".pcd":
        nan = np.float32([np.nan, np.nan])
        path.write_bytes(pcd_bytes("binary", [(a, "F", 4, 1) for a in "xyz"], {"x": nan, "y": nan, "z": nan}))
    else:
        path.write_bytes(ply_bytes("binary_big_endian", [("float", a) for a in "xyz"], [(np.nan, 0, 0)] * 2))
    with pytest.raises(InputError, match=r"nan\.\w+ has no finite points \(all 2 have a NaN"):
        read_points(path)


# ----------------------------------------------------------------------------------------
# Read errors
# ----------------------------------------------------------------------------------------


PLY_XYZ = "property float x\nproperty float y\nproperty float z\n"


def test_read_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"point file .*nope\.ply does not exist; check the path"):
        read_points(tmp_path / "nope.ply")


def test_read_directory(tmp_path):
    folder = tmp_path / "scan.ply"
    folder.mkdir()
    with pytest.raises(InputError, match=r"scan\.ply is a directory; give a point file"):
        read_points(folder)


def test_read_unsupported_extension(tmp_path):
    path = tmp_path / "scan.e57"
    path.write_bytes(b"ASTM-E57")
    with pytest.raises(InputError, match=r"scan\.e57 has unsupported extension '\.e57'; use one of"):
        read_points(path)


@pytest.mark.parametrize("suffix", list(POINT_SUFFIXES))
@pytest.mark.parametrize("content", [b"", b"  \n\n"])
def test_read_empty_file(tmp_path, suffix, content):
    path = tmp_path / f"empty{suffix}"
    path.write_bytes(content)
    with pytest.raises(InputError, match=r"empty\.\w+ is empty; give a file with points"):
        read_points(path)


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("zero.xyz", b"# only a comment\n\n"),
        ("zero.pts", b"0\n"),
        ("zero.ply", b"ply\nformat ascii 1.0\nelement vertex 0\n" + PLY_XYZ.encode() + b"end_header\n"),
        ("zero.ply", b"ply\nformat binary_big_endian 1.0\nelement vertex 0\n" + PLY_XYZ.encode() + b"end_header\n"),
        ("zero.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 0\nHEIGHT 1\nPOINTS 0\nDATA binary\n"),
    ],
)
def test_read_zero_points(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(InputError, match=r"zero\.\w+ has no points; give a file with points"):
        read_points(path)


@pytest.mark.parametrize(
    ("content", "detail"),
    [
        ("PLY?\nformat ascii 1.0\nend_header\n", "it does not start with 'ply'"),
        ("ply\nformat ascii 1.0\nelement vertex 1\n" + PLY_XYZ, "no 'end_header' line"),
        ("ply\nformat utf8 1.0\nelement vertex 1\n" + PLY_XYZ + "end_header\n", "unknown format line"),
        ("ply\nelement vertex 1\n" + PLY_XYZ + "end_header\n", "no 'format' line"),
        ("ply\nformat ascii 1.0\nelement vertex many\n" + PLY_XYZ + "end_header\n", "bad element line"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float64x x\nend_header\n", "bad property line"),
        ("ply\nformat ascii 1.0\nproperty float x\nelement vertex 1\nend_header\n", "property before any element"),
        ("ply\nformat ascii 1.0\nelement vertex 1\n" + PLY_XYZ + "property float x\nend_header\n", "property 'x' appears twice"),
        ("ply\nformat ascii 1.0\nvertices 1\nend_header\n", "unexpected line 'vertices 1'"),
    ],
)
def test_read_ply_malformed_header(tmp_path, content, detail):
    path = tmp_path / "bad.ply"
    path.write_text(content)
    with pytest.raises(InputError, match=rf"PLY file .*bad\.ply has a malformed header \({detail}.*\); re-export"):
        read_points(path)


def test_read_ply_without_xyz(tmp_path):
    path = tmp_path / "noxyz.ply"
    path.write_text("ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n3 0 1 2\n")
    with pytest.raises(InputError, match=r"noxyz\.ply has no vertex element with x, y, z properties"):
        read_points(path)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("faces_first", [False, True])
def test_read_ply_truncated_binary(tmp_path, fmt, faces_first):
    rows = [tuple(p) for p in CUBE]
    content = ply_bytes(fmt, [("double", a) for a in "xyz"], rows, faces=QUADS, faces_first=faces_first)
    path = tmp_path / "cut.ply"
    cut = len(content) - 8 * 24 - 10 if faces_first else len(content) - len(QUADS) * 17 - 5
    path.write_bytes(content[:cut])
    with pytest.raises(InputError, match=r"PLY file .*cut\.ply is truncated: its header declares \d+ (vertex|face)"):
        read_points(path)


def test_read_ply_truncated_scalar_element_before_vertices(tmp_path):
    header = "ply\nformat binary_little_endian 1.0\nelement camera 2\nproperty double fx\nelement vertex 1\n"
    path = tmp_path / "cut.ply"
    path.write_bytes((header + PLY_XYZ + "end_header\n").encode() + b"\x00" * 12)
    with pytest.raises(InputError, match=r"cut\.ply is truncated: its header declares 2 camera items \(16 bytes\)"):
        read_points(path)


def test_read_ply_negative_list_length(tmp_path):
    header = "ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list char int vertex_indices\n"
    path = tmp_path / "neg.ply"
    path.write_bytes((header + "element vertex 1\n" + PLY_XYZ + "end_header\n").encode() + b"\xff" + b"\x00" * 12)
    with pytest.raises(InputError, match=r"neg\.ply is truncated: its header declares 1 face items"):
        read_points(path)


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        ("1 0 2 3\n", r"lists\.ply is truncated: its header declares 2 vertices but only 1 lines"),
        ("1 0 2 3\n2 0.5 4 5 6\n", r"lists\.ply line 10 does not match the header's vertex properties"),
        ("1 0 2 3\n4 x 5 6\n", r"lists\.ply line 10 does not match the header's vertex properties"),
    ],
)
def test_read_ply_ascii_vertex_lists_errors(tmp_path, rows, match):
    props = "property float x\nproperty list uchar float uv\nproperty float y\nproperty float z\n"
    path = tmp_path / "lists.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 2\n" + props + "end_header\n" + rows)
    with pytest.raises(InputError, match=match):
        read_points(path)


def test_read_ply_truncated_ascii(tmp_path):
    path = tmp_path / "cut.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\n" + PLY_XYZ + "end_header\n1 2 3\n4 5 6\n")
    with pytest.raises(InputError, match=r"cut\.ply is truncated: its header declares 3 vertices but only 2 lines"):
        read_points(path)


def test_read_ply_ascii_non_numeric_names_file_line(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\n" + PLY_XYZ + "end_header\n1 2 3\n4 five 6\n7 8 9\n")
    with pytest.raises(InputError, match=r"bad\.ply line 9: 'five' is not a number"):
        read_points(path)


def test_read_ply_ascii_wrong_column_count(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 2\n" + PLY_XYZ + "end_header\n1 2 3 4\n5 6 7 8\n")
    with pytest.raises(InputError, match=r"bad\.ply line 8: 4 values but the header declares 3 vertex properties"):
        read_points(path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3\n4 5 6\n7 8 x9\n", r"bad\.xyz line 3: 'x9' is not a number; fix or remove that line"),
        ("# c\n1 2 3\n\n4 5\n", r"bad\.xyz line 4 has 2 values but earlier lines have 3; give every point"),
        ("1 2\n3 4\n", r"bad\.xyz has 2 column\(s\); give at least x y z"),
        ("30\n1 2 3\n", r"bad\.xyz line 2 has 3 values but earlier lines have 1"),
    ],
)
def test_read_xyz_bad_text(tmp_path, text, match):
    path = tmp_path / "bad.xyz"
    path.write_text(text)
    with pytest.raises(InputError, match=match):
        read_points(path)


PCD_HEAD = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n"


@pytest.mark.parametrize(
    ("content", "detail"),
    [
        ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n", "no DATA line"),
        ("ply\nformat ascii 1.0\n", "unexpected line 'ply'"),
        ("VERSION 0.7\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "no FIELDS line"),
        ("FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "FIELDS, SIZE, TYPE and COUNT have different"),
        ("FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "field 'z' has unsupported TYPE F SIZE 3"),
        (PCD_HEAD + "DATA binary_lzma\n", "DATA 'binary_lzma' is not one of"),
        ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nDATA ascii\n1 2 3\n", "no valid POINTS or WIDTH line"),
        ("FIELDS x y x\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "field 'x' appears twice"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS -1\nDATA ascii\n1 2 3\n", "POINTS -1 is negative"),
    ],
)
def test_read_pcd_malformed_header(tmp_path, content, detail):
    path = tmp_path / "bad.pcd"
    path.write_text(content)
    with pytest.raises(InputError, match=rf"PCD file .*bad\.pcd has a malformed header \({detail}.*\); re-export"):
        read_points(path)


def test_read_pcd_lowercase_type_and_width_height_only(tmp_path):
    path = tmp_path / "lower.pcd"
    path.write_text("VERSION .7\nFIELDS x y z\nSIZE 4 4 8\nTYPE f f f\nWIDTH 2\nHEIGHT 1\nDATA ascii\n1 2 3\n4 5 6.25\n")
    assert_same(read_points(path).points, np.array([[1.0, 2, 3], [4, 5, 6.25]]))


def test_read_pcd_without_xyz(tmp_path):
    path = tmp_path / "noxyz.pcd"
    path.write_text("VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n")
    with pytest.raises(InputError, match=r"noxyz\.pcd has no x, y, z fields"):
        read_points(path)


@pytest.mark.parametrize("data_kind", ["binary", "binary_compressed"])
@pytest.mark.parametrize("keep", [-1, -7])
def test_read_pcd_truncated_binary(tmp_path, data_kind, keep):
    columns = {a: np.arange(50, dtype=np.float32) for a in "xyz"}
    content = pcd_bytes(data_kind, [(a, "F", 4, 1) for a in "xyz"], columns)
    path = tmp_path / "cut.pcd"
    path.write_bytes(content[:keep])
    with pytest.raises(InputError, match=r"PCD file .*cut\.pcd is truncated: its header declares 50 points"):
        read_points(path)


def test_read_pcd_truncated_compressed_sizes(tmp_path):
    path = tmp_path / "cut.pcd"
    path.write_bytes((PCD_HEAD + "DATA binary_compressed\n").encode() + b"\x01\x00")
    with pytest.raises(InputError, match=r"cut\.pcd is truncated"):
        read_points(path)


@pytest.mark.parametrize(
    ("sizes", "payload", "match"),
    [
        ((4, 20), b"\x00" * 4, r"is corrupt: its compressed data holds 20 bytes but 2 points of these fields need 24"),
        ((3, 24), bytes([4]) + b"ab", r"is corrupt \(literal run .* overruns"),
    ],
)
def test_read_pcd_corrupt_compressed(tmp_path, sizes, payload, match):
    path = tmp_path / "bad.pcd"
    path.write_bytes((PCD_HEAD + "DATA binary_compressed\n").encode() + struct.pack("<II", *sizes) + payload)
    with pytest.raises(InputError, match=rf"PCD file .*bad\.pcd {match}"):
        read_points(path)


def test_read_pcd_ascii_wrong_column_count(tmp_path):
    path = tmp_path / "bad.pcd"
    path.write_text(PCD_HEAD + "DATA ascii\n1 2 3 4\n5 6 7 8\n")
    with pytest.raises(InputError, match=r"bad\.pcd line 10: 4 values but the header declares 3"):
        read_points(path)


def test_read_pcd_ascii_truncated_and_non_numeric(tmp_path):
    path = tmp_path / "bad.pcd"
    path.write_text(PCD_HEAD + "DATA ascii\n1 2 3\n")
    with pytest.raises(InputError, match=r"bad\.pcd is truncated: its header declares 2 points but only 1 lines"):
        read_points(path)
    path.write_text(PCD_HEAD + "DATA ascii\n1 2 3\n4 5 ?\n")
    with pytest.raises(InputError, match=r"bad\.pcd line 11: '\?' is not a number"):
        read_points(path)


# ----------------------------------------------------------------------------------------
# Write errors and atomicity
# ----------------------------------------------------------------------------------------


def test_read_text_numpy_rejects_what_python_accepts(tmp_path):
    path = tmp_path / "odd.xyz"
    path.write_text("1_0 2 3\n")  # float() takes digit underscores, np.loadtxt does not
    with pytest.raises(InputError, match=r"odd\.xyz could not be parsed \(.*\); check it is a point file"):
        read_points(path)


def test_write_refuses_overwrite_without_force(tmp_path):
    path = write_points(tmp_path / "a.ply", np.zeros((2, 3)))
    before = path.read_bytes()
    with pytest.raises(InputError, match=r"output .*a\.ply exists; pass --force to overwrite"):
        write_points(path, np.ones((3, 3)))
    assert path.read_bytes() == before
    write_points(path, np.ones((3, 3)), force=True)
    assert_same(read_points(path).points, np.ones((3, 3)))


@pytest.mark.parametrize("suffix", list(POINT_SUFFIXES))
@pytest.mark.parametrize("existing", [False, True])
def test_failed_write_leaves_no_partial_output(tmp_path, monkeypatch, suffix, existing):
    path = tmp_path / f"out{suffix}"
    if existing:
        path.write_bytes(b"original")

    def failing_writer(*args, **kwargs):
        def write(file):
            file.write(b"partial")
            raise OSError("disk full")

        return write

    for name in ("_ply_writer", "_pcd_writer", "_text_writer", "_las_writer"):
        monkeypatch.setattr(pio, name, failing_writer)
    with pytest.raises(OSError, match="disk full"):
        write_points(path, np.zeros((4, 3)), force=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ([path.name] if existing else [])
    if existing:
        assert path.read_bytes() == b"original"


def test_write_unwritable_folder(tmp_path, monkeypatch):
    def refuse(**kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(pio.tempfile, "mkstemp", refuse)
    with pytest.raises(InputError, match=r"cannot write to folder .* \(permission denied\); choose another output"):
        write_points(tmp_path / "a.ply", np.zeros((1, 3)))


def test_written_file_has_ordinary_permissions(tmp_path):
    mask = os.umask(0o022)
    try:
        path = write_points(tmp_path / "a.xyz", np.zeros((1, 3)))
    finally:
        os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["a.xyz"]


@pytest.mark.parametrize(
    ("points", "attributes", "error", "match"),
    [
        (np.zeros((5, 2)), None, ValueError, r"points must have shape \(N, 3\) with N >= 1, got \(5, 2\)"),
        (np.zeros((0, 3)), None, ValueError, r"got \(0, 3\)"),
        (np.zeros(3), None, ValueError, r"got \(3,\)"),
        (np.array([["a", "b", "c"]]), None, TypeError, r"points must be a float or integer array, got dtype <U1"),
        (np.array([[0, 0, 0], [np.nan, 0, 0]]), None, ValueError, r"must be finite, got 1 of 2 rows .* row 1"),
        (np.zeros((2, 3)), {"rgb": np.zeros((2, 3))}, ValueError, r"unknown attribute 'rgb'; use one of colors"),
        (np.zeros((2, 3)), {"normals": np.zeros((3, 3))}, ValueError, r"'normals' must have shape \(2, 3\).*\(3, 3\)"),
        (np.zeros((2, 3)), {"intensity": np.zeros((2, 1))}, ValueError, r"'intensity' must have shape \(2,\)"),
        (np.zeros((2, 3)), {"colors": np.zeros((2, 3))}, TypeError, r"'colors' must be uint8 .*float64"),
        (np.zeros((2, 3)), {"normals": np.zeros((2, 3), bool)}, TypeError, r"'normals' must be numeric"),
    ],
)
def test_write_validates_arrays(tmp_path, points, attributes, error, match):
    with pytest.raises(error, match=match):
        write_points(tmp_path / "a.ply", points, attributes=attributes)
    assert list(tmp_path.iterdir()) == []


def test_write_bad_targets(tmp_path):
    with pytest.raises(InputError, match=r"a\.e57 has unsupported extension"):
        write_points(tmp_path / "a.e57", np.zeros((1, 3)))
    with pytest.raises(InputError, match=r"output folder .*missing does not exist; create it first"):
        write_points(tmp_path / "missing" / "a.ply", np.zeros((1, 3)))
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(InputError, match=r"output .*d\.ply is a directory"):
        write_points(tmp_path / "d.ply", np.zeros((1, 3)), force=True)


# ----------------------------------------------------------------------------------------
# Meshes
# ----------------------------------------------------------------------------------------


def test_read_mesh_triangulates_quads():
    mesh = read_mesh(DATA / "cube_faces.ply")
    assert mesh.vertices.shape == (8, 3) and mesh.vertices.dtype == np.float64
    assert mesh.faces.shape == (12, 3) and mesh.faces.dtype == np.int64


def test_read_mesh_errors(tmp_path):
    with pytest.raises(InputError, match=r"mesh file .*nope\.obj does not exist"):
        read_mesh(tmp_path / "nope.obj")
    (tmp_path / "m.xyz").write_text("1 2 3\n")
    with pytest.raises(InputError, match=r"m\.xyz has unsupported extension '\.xyz'"):
        read_mesh(tmp_path / "m.xyz")
    path = write_points(tmp_path / "points.ply", np.eye(3))
    with pytest.raises(InputError, match=r"points\.ply has no faces; give a triangle mesh"):
        read_mesh(path)
