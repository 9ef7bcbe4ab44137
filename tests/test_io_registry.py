"""Tests for puup.io itself: the registry, dispatch by suffix, errors every format shares, atomic writes."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from io_files import (
    DATA, PLY_XYZ, assert_pcd_aware_same, assert_same, georeferenced_points, import_open3d, pcd_bytes, ply_bytes,
)  # fmt: skip
from puup.errors import InputError
from puup.io import (
    MESH_FORMATS, MESH_OUTPUT_SUFFIXES, MESH_SUFFIXES, POINT_FORMATS, POINT_SUFFIXES, PointCloud, _atomic,
    point_format, read_mesh, read_points, write_mesh, write_points,
)  # fmt: skip

HAS_LASPY = importlib.util.find_spec("laspy") is not None
HAS_LAZRS = importlib.util.find_spec("lazrs") is not None


# ----------------------------------------------------------------------------------------
# The registry
# ----------------------------------------------------------------------------------------


def needs_readers(suffix: str):
    """Skip marks for the suffixes whose reader needs an optional package."""
    if suffix == ".las":
        return [pytest.mark.skipif(not HAS_LASPY, reason="laspy is not installed")]
    if suffix == ".laz":
        return [pytest.mark.skipif(not (HAS_LASPY and HAS_LAZRS), reason="laspy/lazrs missing")]
    return []


@pytest.mark.parametrize("suffix", [pytest.param(s, marks=needs_readers(s)) for s in POINT_FORMATS])
def test_every_point_suffix_in_the_registry_round_trips(tmp_path, suffix):
    fmt = POINT_FORMATS[suffix]
    assert POINT_SUFFIXES[suffix] == fmt.name == point_format(f"a{suffix.upper()}")
    points = np.array([[0.5, 1.25, -2.0], [3.0, 4.5, 5.75], [-1.0, 0.0, 8.0]])  # exact in float32
    cloud = read_points(write_points(tmp_path / f"a{suffix}", points))
    assert cloud.format == fmt.name
    if fmt.name == "las":  # an int32 grid of 1e-8 steps here (its rule: tests/test_io_las.py)
        np.testing.assert_allclose(cloud.points, points, rtol=0, atol=1e-8)
    else:
        assert_same(cloud.points, points)


@pytest.mark.parametrize("suffix", [s for s, fmt in MESH_FORMATS.items() if fmt.write is not None])
def test_every_writable_mesh_suffix_in_the_registry_round_trips(tmp_path, suffix):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
    path = write_mesh(tmp_path / f"m{suffix}", vertices, faces)
    mesh = read_mesh(path)
    assert_same(mesh.vertices[mesh.faces], vertices[faces])
    assert MESH_FORMATS[suffix].count_faces(path) == 4


def test_mesh_registry_reads_off_and_writes_the_rest(tmp_path):
    assert MESH_SUFFIXES == (".off", ".obj", ".ply", ".stl")
    assert MESH_OUTPUT_SUFFIXES == (".ply", ".obj", ".stl")
    assert MESH_FORMATS[".off"].write is None
    path = tmp_path / "tetra.off"
    path.write_text("OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n")
    mesh = read_mesh(path)
    assert mesh.vertices.shape == (4, 3) and mesh.faces.shape == (4, 3)
    assert MESH_FORMATS[".off"].count_faces(path) == 4


POINTS_LISTED = r"use one of \.ply, \.xyz, \.txt, \.pts, \.pcd, \.las, \.laz$"


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda d: read_points(d / "a.e57"), r"point file .*a\.e57 has unsupported extension '\.e57'; " + POINTS_LISTED),
        (lambda d: write_points(d / "a.e57", np.zeros((1, 3))), r"point file .*a\.e57 has unsupported extension '\.e57'; "),
        (lambda d: write_points(d / "noext", np.zeros((1, 3))), r"point file .*noext has no extension; " + POINTS_LISTED),
        (lambda d: read_mesh(d / "a.e57"), r"mesh file .*a\.e57 has unsupported extension '\.e57'; use one of \.off, \.obj, \.ply, \.stl$"),
        (lambda d: write_mesh(d / "a.off", np.eye(3), [[0, 1, 2]]), r"output .*a\.off has extension '\.off'; give a mesh file name ending in \.ply, \.obj, \.stl$"),
    ],
    ids=["read_points", "write_points", "no-extension", "read_mesh", "write_mesh"],
)  # fmt: skip
def test_unknown_suffix_is_an_error_listing_the_registry(tmp_path, call, match):
    (tmp_path / "a.e57").write_bytes(b"ASTM-E57")
    with pytest.raises(InputError, match=match):
        call(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.e57"]


def test_write_points_dispatches_through_the_registry(tmp_path, monkeypatch):
    calls = []

    def fake_writer(path, points, attributes, source):
        calls.append((path.name, points.dtype, sorted(attributes), source))
        return lambda file: file.write(b"fake")

    monkeypatch.setitem(POINT_FORMATS, ".xyz", POINT_FORMATS[".xyz"]._replace(write=fake_writer))
    points, intensity = np.zeros((2, 3), np.float32), np.ones(2)
    path = write_points(tmp_path / "a.xyz", points, attributes={"intensity": intensity}, source={"k": 1})
    assert calls == [("a.xyz", np.float64, ["intensity"], {"k": 1})]
    assert path.read_bytes() == b"fake"
    assert write_points(tmp_path / "a.txt", np.zeros((1, 3))).read_text() == "0.0 0.0 0.0\n"  # .txt keeps its writer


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
# Real scans
# ----------------------------------------------------------------------------------------

SCAN_NAMES = ["table_scene_mug_stereo.pcd", "milk.pcd", "bunny_scan.pts", "hippo.ply"]



@pytest.mark.parametrize("name", SCAN_NAMES)
def test_real_scans_match_open3d(shared_data, name):
    path = shared_data / "scans" / name
    if not path.is_file():
        pytest.skip(f"{path} is not here")
    cloud = read_points(path)
    ref = import_open3d().io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
    assert_same(cloud.points, np.asarray(ref.points))
    if ref.has_colors():
        assert_same(cloud.attributes["colors"], np.rint(np.asarray(ref.colors) * 255).astype(np.uint8))
    if ref.has_normals():
        np.testing.assert_allclose(cloud.attributes["normals"], np.asarray(ref.normals), rtol=0, atol=1e-7)


def test_reading_points_does_not_import_open3d():
    code = (
        "import sys; from puup.io import read_points, write_points; "
        f"pc = read_points({str(DATA / 'tiny_o3d_compressed.pcd')!r}); "
        "assert 'open3d' not in sys.modules, 'open3d imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])



# ----------------------------------------------------------------------------------------
# Read errors every format shares
# ----------------------------------------------------------------------------------------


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



# ----------------------------------------------------------------------------------------
# Write errors and atomicity
# ----------------------------------------------------------------------------------------


def test_write_refuses_overwrite_without_force(tmp_path):
    path = write_points(tmp_path / "a.ply", np.zeros((2, 3)))
    before = path.read_bytes()
    with pytest.raises(InputError, match=r"output .*a\.ply exists; pass force=True to overwrite"):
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

    for name, fmt in POINT_FORMATS.items():
        monkeypatch.setitem(POINT_FORMATS, name, fmt._replace(write=failing_writer))
    with pytest.raises(OSError, match="disk full"):
        write_points(path, np.zeros((4, 3)), force=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ([path.name] if existing else [])
    if existing:
        assert path.read_bytes() == b"original"


def test_write_unwritable_folder(tmp_path, monkeypatch):
    def refuse(**kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(_atomic.tempfile, "mkstemp", refuse)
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

