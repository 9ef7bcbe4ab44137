"""Tests for puup.io.pcd: PCD files in ascii, binary and binary_compressed, and LZF."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from io_files import DATA, PcdField, assert_same, compress_lzf, import_open3d, pcd_bytes
from puup.errors import InputError
from puup.io import pcd, read_points, write_points


def test_pcd_coordinates_float32_unless_precision_needs_float64(tmp_path):
    unit = np.random.default_rng(0).uniform(-1, 1, size=(100, 3))
    geo = np.array([5e5, 4.2e6, 100.0]) + np.random.default_rng(1).uniform(0, 100, size=(100, 3))
    assert b"SIZE 4 4 4" in write_points(tmp_path / "u.pcd", unit).read_bytes()[:300]
    assert b"SIZE 8 8 8" in write_points(tmp_path / "g.pcd", geo).read_bytes()[:300]
    assert_same(read_points(tmp_path / "g.pcd").points, geo)
    np.testing.assert_allclose(read_points(tmp_path / "u.pcd").points, unit, atol=1e-7)



# ----------------------------------------------------------------------------------------
# LZF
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
    assert pcd.decompress_lzf(packed, len(data)) == data
    assert pcd.decompress_lzf_naive(packed, len(data)) == data


def test_lzf_hand_computed_overlapping_back_reference():
    # literal 'ab', then copy 7 bytes from 2 back (overlapping): 'ababababa'
    stream = bytes([1]) + b"ab" + bytes([(5 << 5) | 0, 1])
    assert pcd.decompress_lzf(stream, 9) == b"ababababa"
    assert pcd.decompress_lzf_naive(stream, 9) == b"ababababa"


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
        pcd.decompress_lzf(stream, size)


def test_lzf_naive_rejects_wrong_size():
    with pytest.raises(ValueError, match="decodes to 2 bytes, not 5"):
        pcd.decompress_lzf_naive(bytes([1]) + b"ab", 5)



# ----------------------------------------------------------------------------------------
# PCD
# ----------------------------------------------------------------------------------------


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



def test_organised_stereo_scan_drops_nan_pixels(shared_data):
    path = shared_data / "scans" / "table_scene_mug_stereo.pcd"
    if not path.is_file():
        pytest.skip(f"{path} is not here")
    cloud = read_points(path)
    assert len(cloud.points) + cloud.n_dropped == 640 * 480
    assert cloud.n_dropped > 0
    assert cloud.attributes["colors"].shape == (len(cloud.points), 3)


# ----------------------------------------------------------------------------------------
# Read errors
# ----------------------------------------------------------------------------------------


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

