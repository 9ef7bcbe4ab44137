"""Triangle meshes: OFF, OBJ, PLY and STL read through open3d; PLY, OBJ and STL written.

`MESH_FORMATS` maps each suffix to its reader, writer (None: read only) and face counter;
`read_mesh`, `write_mesh` and `count_mesh_faces` dispatch through it. open3d is imported
only when a mesh is read (``puup --help`` stays instant); writing needs numpy alone.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from puup.errors import InputError
from puup.checks import check_mesh
from puup.io._atomic import check_output_target, write_atomically
from puup.io.ply import count_ply_faces


class Mesh(NamedTuple):
    """A triangle mesh: ``vertices (V, 3) float64``, ``faces (F, 3) int64`` indices into vertices."""

    vertices: np.ndarray
    faces: np.ndarray


class MeshFormat(NamedTuple):
    """A mesh format of the registry: its ``name``, ``read(path) -> Mesh``, ``write(vertices,
    faces)`` returning a function that writes the file (None: puup does not write it), and
    ``count_faces(path) -> int``, the faces the file declares or holds."""

    name: str
    read: Callable[[Path], Mesh]
    write: Callable[[np.ndarray, np.ndarray], Callable[[BinaryIO], None]] | None
    count_faces: Callable[[Path], int]


def _load_open3d_mesh(path: Path):
    """The file as an open3d TriangleMesh, as stored (no merging or cleaning). open3d's
    warnings would reach stdout, which carries results: import_open3d sets it to errors only."""
    from puup._open3d import import_open3d

    o3d = import_open3d()
    return o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)


def _read_open3d_mesh(path: Path) -> Mesh:
    """Read a mesh through open3d, its repeated vertices merged; InputError when it has no faces."""
    mesh = _load_open3d_mesh(path)
    # STL and UV-split OBJ files repeat vertices per face; merge them so the surface is
    # connected (geodesic distances and patch growing walk across shared vertices).
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    if len(faces) == 0 or len(vertices) < 3:
        raise InputError(f"mesh file {path} has no faces; give a triangle mesh, not a point set")
    return Mesh(vertices, faces)


def _count_open3d_faces(path: Path) -> int:
    """Triangles of a mesh file read through open3d (0 when it has none)."""
    return len(_load_open3d_mesh(path).triangles)


def _ply_mesh_writer(vertices: np.ndarray, faces: np.ndarray) -> Callable[[BinaryIO], None]:
    """Binary little-endian PLY: double x y z (no precision lost), uchar-counted int indices."""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by puup reconstruct\n"
        f"element vertex {len(vertices)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    table = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    table["n"] = 3
    table["v"] = faces

    def write(file: BinaryIO) -> None:
        file.write(header)
        file.write(np.ascontiguousarray(vertices, dtype="<f8").tobytes())
        file.write(table.tobytes())

    return write


def _obj_mesh_writer(vertices: np.ndarray, faces: np.ndarray) -> Callable[[BinaryIO], None]:
    """Wavefront OBJ: ``v x y z`` with 17 significant digits (read back bit-exact), ``f a b c`` 1-based."""

    def write(file: BinaryIO) -> None:
        file.write(b"# written by puup reconstruct\n")
        np.savetxt(file, vertices, fmt="v %.17g %.17g %.17g")
        np.savetxt(file, faces + 1, fmt="f %d %d %d")

    return write


def _stl_mesh_writer(vertices: np.ndarray, faces: np.ndarray) -> Callable[[BinaryIO], None]:
    """Binary STL: float32 facet normals and corners (the format stores nothing wider)."""
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)  # degenerate: 0 0 0
    table = np.zeros(len(faces), dtype=[("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])
    table["normal"] = normals
    table["corners"] = corners

    def write(file: BinaryIO) -> None:
        file.write(b"binary STL written by puup reconstruct".ljust(80, b" "))
        file.write(struct.pack("<I", len(faces)))
        file.write(table.tobytes())

    return write


# Suffix → mesh format. PLY faces are counted from the header alone (no body is read).
MESH_FORMATS = {
    ".off": MeshFormat("off", _read_open3d_mesh, None, _count_open3d_faces),
    ".obj": MeshFormat("obj", _read_open3d_mesh, _obj_mesh_writer, _count_open3d_faces),
    ".ply": MeshFormat("ply", _read_open3d_mesh, _ply_mesh_writer, count_ply_faces),
    ".stl": MeshFormat("stl", _read_open3d_mesh, _stl_mesh_writer, _count_open3d_faces),
}
MESH_SUFFIXES = tuple(MESH_FORMATS)
# The suffixes write_mesh takes, PLY (what `puup reconstruct` writes by default) first.
MESH_OUTPUT_SUFFIXES = tuple(sorted((s for s, f in MESH_FORMATS.items() if f.write), key=lambda s: s != ".ply"))


def read_mesh(path: str | Path) -> Mesh:
    """Read a triangle mesh (OFF, OBJ, PLY, STL) through open3d.

    Faces of more than three corners come back triangulated, and vertices a file repeats
    per face (STL, UV-split OBJ) merged. Returns a `Mesh` (``(V, 3) float64``, ``(F, 3) int64``).
    Raises InputError when the file is missing, unreadable, or has no faces.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh file {path} does not exist; check the path")
    return _mesh_format_of(path).read(path)


def count_mesh_faces(path: str | Path) -> int:
    """Faces of a mesh file: those a PLY header declares (its body is not read), else the
    triangles open3d reads; 0 when it has none. InputError for an extension not in MESH_SUFFIXES."""
    path = Path(path)
    return _mesh_format_of(path).count_faces(path)


def _mesh_format_of(path: Path) -> MeshFormat:
    fmt = MESH_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise InputError(
            f"mesh file {path} has unsupported extension {path.suffix!r}; use one of {', '.join(MESH_SUFFIXES)}"
        )
    return fmt


def _output_format(path: Path) -> MeshFormat:
    fmt = MESH_FORMATS.get(path.suffix.lower())
    if fmt is None or fmt.write is None:
        got = f"extension {path.suffix!r}" if path.suffix else "no extension"
        raise InputError(f"output {path} has {got}; give a mesh file name ending in {', '.join(MESH_OUTPUT_SUFFIXES)}")
    return fmt


def mesh_output_format(path: str | Path) -> str:
    """``'ply'``, ``'obj'`` or ``'stl'`` from the extension; InputError for any other."""
    return _output_format(Path(path)).name


def check_mesh_output(path: str | Path, *, force: bool = False) -> Path:
    """Raise InputError unless a mesh can be written to ``path``: known extension, not a
    directory, not an existing file (unless ``force``), in an existing folder. Returns ``path``."""
    path = Path(path)
    if path.is_dir():  # before the extension: a folder has none, and that is not the mistake
        raise InputError(f"output {path} is a directory; give a file name ending in {', '.join(MESH_OUTPUT_SUFFIXES)}")
    _output_format(path)
    # The CLI shows this message as it is (`puup reconstruct` has --force and -o).
    exists = f"{path} exists; pass --force to overwrite or choose another -o"
    check_output_target(path, MESH_OUTPUT_SUFFIXES, force=force, exists_message=exists)
    return path


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray, *, force: bool = False) -> Path:
    """Write a triangle mesh as PLY (binary, double), OBJ (text) or STL (binary, float32).

    vertices: (V, 3) finite floats; faces: (F, 3) int indices, F >= 1. The format follows
    the extension. The mesh goes to a temporary file beside ``path`` that is renamed over
    it, so a failed write leaves no partial file. Returns ``path``.
    Raises InputError for a bad target (see `check_mesh_output`), ValueError for bad arrays.
    """
    path = check_mesh_output(path, force=force)
    vertices, faces = check_mesh(vertices, faces, allow_empty=True)
    if len(faces) == 0:
        raise ValueError("faces is empty: there is no mesh to write")
    if not np.isfinite(vertices).all():
        raise ValueError("vertices must be finite")
    write_atomically(path, _output_format(path).write(vertices, faces))
    return path
