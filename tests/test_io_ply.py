"""Tests for puup.io.ply: PLY point sets in all three encodings, the header parser, face counts."""

from __future__ import annotations

import numpy as np
import pytest

from io_files import CUBE, DATA, PLY_ORDER, PLY_XYZ, QUADS, assert_same, import_open3d, ply_bytes
from puup.errors import InputError
from puup.io import read_points, write_points
from puup.io.ply import PLY_HEADER_LIMIT, count_ply_faces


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



# ----------------------------------------------------------------------------------------
# Read errors
# ----------------------------------------------------------------------------------------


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



# ----------------------------------------------------------------------------------------
# Face counts (is a .ply a mesh?)
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", list(PLY_ORDER))
@pytest.mark.parametrize("faces_first", [False, True])
def test_count_ply_faces_reads_the_header(tmp_path, fmt, faces_first):
    path = tmp_path / "cube.ply"
    rows = [tuple(p) for p in CUBE]
    path.write_bytes(ply_bytes(fmt, [("double", a) for a in "xyz"], rows, faces=QUADS, faces_first=faces_first))
    assert count_ply_faces(path) == len(QUADS)
    assert count_ply_faces(DATA / "cube_faces.ply") == 6
    assert count_ply_faces(write_points(tmp_path / "points.ply", CUBE)) == 0


@pytest.mark.parametrize(
    "content",
    [b"", b"not a ply\n", b"ply\nformat ascii 1.0\nelement face 3\n", b"ply\nelement face 3\nend_header\n",
     b"ply\nformat ascii 1.0\ncomment " + b"x" * PLY_HEADER_LIMIT + b"\nelement face 3\nend_header\n"],
    ids=["empty", "not-ply", "no-end-header", "no-format", "header-past-the-limit"],
)
def test_count_ply_faces_of_a_malformed_header_is_zero(tmp_path, content):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    assert count_ply_faces(path) == 0  # reading it as points reports what is wrong
