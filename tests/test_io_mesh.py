"""Tests for puup.io.mesh: reading meshes (OFF, OBJ, PLY, STL), writing them (PLY, OBJ, STL), face counts."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import assert_close
from io_files import DATA, georeferenced_points, import_open3d
from puup.errors import InputError
from puup.io import MESH_FORMATS, Mesh, check_point_input, read_mesh, write_mesh, write_points

TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)


@pytest.fixture(scope="module")
def sphere_mesh() -> Mesh:
    """A closed, jittered sphere of 382 vertices whose float64 coordinates hold float32
    values, as Poisson's do (open3d reads OBJ vertices as float32, and rounds numbers
    written with an exponent, such as 3.47e-05, off by one float32 step: none here)."""
    sphere = import_open3d().geometry.TriangleMesh.create_sphere(1.0, 20)
    vertices = np.asarray(sphere.vertices, dtype=np.float64) + [2.0, 3.0, 4.0]
    vertices = vertices + np.random.default_rng(0).normal(scale=1e-3, size=vertices.shape)
    return Mesh(vertices.astype(np.float32).astype(np.float64), np.asarray(sphere.triangles, dtype=np.int64))


# ----------------------------------------------------------------------------------------
# Reading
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



# ----------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl", ".PLY"])
def test_write_mesh_by_extension_reads_back(tmp_path, sphere_mesh, suffix):
    r = sphere_mesh
    path = write_mesh(tmp_path / f"m{suffix}", r.vertices, r.faces)
    back = read_mesh(path)  # open3d may renumber vertices (OBJ), and merges STL's copies
    assert len(back.faces) == len(r.faces) and len(back.vertices) == len(r.vertices)
    exact = suffix.lower() != ".stl"  # PLY doubles and OBJ's 17 digits; STL stores float32
    assert_close(back.vertices[back.faces], r.vertices[r.faces], atol=0 if exact else 1e-6)
    if suffix == ".obj":
        lines = path.read_text().splitlines()
        assert_close(np.array([[float(x) for x in l.split()[1:]] for l in lines if l.startswith("v ")]), r.vertices)
        assert_close(np.array([[int(x) for x in l.split()[1:]] for l in lines if l.startswith("f ")]), r.faces + 1)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_write_mesh_refuses_to_overwrite_without_force(tmp_path):
    path = tmp_path / "m.ply"
    path.write_bytes(b"old")
    with pytest.raises(InputError, match="exists; pass --force"):
        write_mesh(path, TETRA_V, TETRA_F)
    assert path.read_bytes() == b"old"
    write_mesh(path, TETRA_V, TETRA_F, force=True)
    assert len(read_mesh(path).faces) == 4


@pytest.mark.parametrize(
    ("name", "match"),
    [("m.off", r"extension '\.off'; give a mesh file name ending in \.ply, \.obj, \.stl"), ("m", "has no extension"),
     ("missing/m.ply", "output folder .*missing does not exist")],
)
def test_write_mesh_bad_targets(tmp_path, name, match):
    with pytest.raises(InputError, match=match):
        write_mesh(tmp_path / name, TETRA_V, TETRA_F)
    assert list(tmp_path.iterdir()) == []


def test_write_mesh_to_a_directory_is_refused(tmp_path):
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(InputError, match="is a directory"):
        write_mesh(tmp_path / "d.ply", TETRA_V, TETRA_F)


def test_write_mesh_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match="faces is empty"):
        write_mesh(tmp_path / "m.ply", TETRA_V, np.zeros((0, 3), int))
    with pytest.raises(ValueError, match=r"faces index vertices 0\.\.3, got 1\.\.4"):
        write_mesh(tmp_path / "m.ply", TETRA_V, TETRA_F + 1)
    with pytest.raises(ValueError, match="vertices must be finite"):
        write_mesh(tmp_path / "m.ply", TETRA_V * np.nan, TETRA_F)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("existing", [False, True])
def test_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch, existing):
    path = tmp_path / "m.ply"
    if existing:
        path.write_bytes(b"old")

    def broken_writer(vertices, faces):
        def write(file):
            file.write(b"ply\npartial")
            raise OSError("disk full")

        return write

    monkeypatch.setitem(MESH_FORMATS, ".ply", MESH_FORMATS[".ply"]._replace(write=broken_writer))
    with pytest.raises(OSError, match="disk full"):
        write_mesh(path, TETRA_V, TETRA_F, force=True)
    assert [p.name for p in tmp_path.iterdir()] == (["m.ply"] if existing else [])
    if existing:
        assert path.read_bytes() == b"old"



# ----------------------------------------------------------------------------------------
# Mesh files given as point clouds
# ----------------------------------------------------------------------------------------


def test_mesh_files_are_not_point_clouds(tmp_path):
    ply_mesh = write_mesh(tmp_path / "tetra.ply", TETRA_V, TETRA_F)
    with pytest.raises(InputError, match=r"tetra\.ply looks like a mesh \(4 faces\); give a point cloud"):
        check_point_input(ply_mesh)
    obj = write_mesh(tmp_path / "tetra.obj", TETRA_V, TETRA_F)
    with pytest.raises(InputError, match=r"tetra\.obj looks like a mesh \(4 faces\); give a point cloud"):
        check_point_input(obj)
    cloud = write_points(tmp_path / "cloud.ply", georeferenced_points(200))
    check_point_input(cloud)  # a PLY of vertices only is a point cloud
    with pytest.raises(InputError, match="does not exist"):
        check_point_input(tmp_path / "nope.xyz")
    with pytest.raises(InputError, match="is a directory"):
        check_point_input(tmp_path)

