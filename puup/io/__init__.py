"""Read and write point sets (PLY, XYZ/TXT/PTS, PCD, LAS/LAZ) and triangle meshes.

One module per format (`ply`, `text`, `pcd`, `las`, `mesh`) and a registry from file
suffix to reader and writer: `POINT_FORMATS` here, `MESH_FORMATS` in `mesh`.
`read_points`, `write_points`, `read_mesh` and `write_mesh` dispatch through them.

PLY, XYZ and PCD are parsed with numpy alone; LAS and LAZ go through laspy (and lazrs for
LAZ), imported only when such a file is read or written (``pip install 'puup[las]'``);
meshes are read through open3d, imported only then. Coordinates always come back as
float64 (whatever the file stores), so georeferenced scans keep their millimetres, and
rows with a NaN or infinite coordinate are dropped and counted. Every problem with a
user's file raises `InputError` with one line naming the file and what to do. Every file
is written to a temporary file that is renamed over the target (`_atomic`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from puup.errors import InputError
from puup.io import las, pcd, ply, text
from puup.io._atomic import atomic_output, atomic_path, check_output_target, publish_file, write_atomically
from puup.io._columns import ATTRIBUTE_DTYPES, PointCloud, validate_points
from puup.io.las import LAS_COARSEST_SCALE, LAS_DEFAULT_VERSION, LAS_FINEST_SCALE
from puup.io.mesh import (
    MESH_FORMATS, MESH_OUTPUT_SUFFIXES, MESH_SUFFIXES, Mesh, MeshFormat,
    check_mesh_output, count_mesh_faces, mesh_output_format, read_mesh, write_mesh,
)  # fmt: skip
from puup.io.pcd import PCD_FLOAT32_TOLERANCE, pcd_coordinate_type
from puup.io.text import TEXT_COMMENTS, TEXT_NORMAL_TOLERANCE, TEXT_WRITE_CHUNK

__all__ = [
    "ATTRIBUTE_DTYPES", "LAS_COARSEST_SCALE", "LAS_DEFAULT_VERSION", "LAS_FINEST_SCALE", "MESH_FORMATS",
    "MESH_OUTPUT_SUFFIXES", "MESH_SUFFIXES", "PCD_FLOAT32_TOLERANCE", "POINT_FORMATS", "POINT_SUFFIXES",
    "TEXT_COMMENTS", "TEXT_NORMAL_TOLERANCE", "TEXT_WRITE_CHUNK", "Mesh", "MeshFormat", "PointCloud",
    "PointFormat", "atomic_output", "atomic_path", "check_mesh_output", "check_point_file", "check_point_input",
    "check_point_output", "count_mesh_faces", "mesh_output_format", "pcd_coordinate_type", "point_format",
    "publish_file", "read_mesh", "read_points", "write_mesh", "write_points",
]  # fmt: skip


def _no_output_check(path: Path, points: np.ndarray | None, source: dict | None) -> None:
    """Formats that can write any finite points with numpy alone need no check."""


class PointFormat(NamedTuple):
    """A point format of the registry: its ``name`` (`PointCloud.format`), ``read(path) ->
    PointCloud``, ``write(path, points, attributes, source)`` returning a function that
    writes the file (arrays already checked by `write_points`), and ``check(path, points,
    source)``, which raises InputError when the format cannot be written there: a missing
    package, or (given ``points``) coordinates it cannot hold."""

    name: str
    read: Callable[[Path], PointCloud]
    write: Callable[[Path, np.ndarray, dict[str, np.ndarray], dict | None], Callable[[BinaryIO], None]]
    check: Callable[[Path, np.ndarray | None, dict | None], None] = _no_output_check


_PLY = PointFormat("ply", ply.read_ply, ply.ply_writer)
_TEXT = PointFormat("xyz", text.read_text, text.text_writer)
_PCD = PointFormat("pcd", pcd.read_pcd, pcd.pcd_writer)
_LAS = PointFormat("las", las.read_las, las.las_writer, las.check_las_output)
# File extension → point format; `.txt` and `.pts` are the same whitespace text as `.xyz`,
# `.laz` is LAS compressed with LASzip.
POINT_FORMATS = {".ply": _PLY, ".xyz": _TEXT, ".txt": _TEXT, ".pts": _TEXT, ".pcd": _PCD, ".las": _LAS, ".laz": _LAS}
POINT_SUFFIXES = {suffix: fmt.name for suffix, fmt in POINT_FORMATS.items()}


def _point_format_of(path: Path) -> PointFormat:
    fmt = POINT_FORMATS.get(path.suffix.lower())
    if fmt is None:
        suffix = f"unsupported extension {path.suffix!r}" if path.suffix else "no extension"
        raise InputError(f"point file {path} has {suffix}; use one of {', '.join(POINT_SUFFIXES)}")
    return fmt


def point_format(path: str | Path) -> str:
    """Return the point format of ``path`` from its extension: ``'ply'``, ``'xyz'``, ``'pcd'`` or ``'las'``.

    Raises InputError for any other extension, listing the supported ones.
    """
    return _point_format_of(Path(path)).name


def check_point_file(path: str | Path) -> None:
    """InputError when ``path`` is a directory or does not exist (before reading it)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path} is a directory; give a point file ({', '.join(POINT_SUFFIXES)})")
    if not path.is_file():
        raise InputError(f"point file {path} does not exist; check the path")


def read_points(path: str | Path) -> PointCloud:
    """Read a point set from a PLY, XYZ/TXT/PTS, PCD or LAS/LAZ file.

    PLY: ascii, binary_little_endian and binary_big_endian; vertex properties x, y, z
    (any numeric type), optional nx ny nz, red green blue (uchar, or float in 0..1) and
    intensity / scalar_intensity; other elements (faces) are skipped.
    XYZ/TXT/PTS: whitespace- or comma-separated numbers, one point per line, the first
    three columns x y z; ``#`` and ``//`` lines are comments; a .pts file may start with a
    count line. Extra columns: 4 → intensity; 6 → normals when every row of columns 4-6
    has unit length, colours when all are integers in 0..255; 7 in .pts → intensity and
    colours (Leica PTS); anything else is ignored.
    PCD v0.7: DATA ascii, binary and binary_compressed (LZF); fields x y z, optional
    normal_x normal_y normal_z, rgb / rgba (packed) and intensity.
    LAS/LAZ (through laspy; LAZ needs lazrs), versions 1.1-1.4, point formats 0-10: x y z
    scaled by the header's scale and offset, intensity (uint16, values kept), red green
    blue when the point format has them (see `las._las_colors_to_uint8`); the header's grid,
    version, point format and VLRs (CRS) come back in ``source``. Other dimensions
    (classification, returns, GPS time) are not read.

    Returns a `PointCloud` with ``points (N, 3) float64`` and the attributes present,
    rows with a non-finite coordinate dropped (counted in ``n_dropped``).
    Raises InputError, naming the file, when it is missing, a directory, of an
    unsupported extension, empty, malformed, truncated, or has no finite points, and
    when a LAS/LAZ file needs laspy or lazrs and they are not installed.
    """
    path = Path(path)
    check_point_file(path)
    return _point_format_of(path).read(path)


def write_points(
    path: str | Path,
    points: np.ndarray,
    *,
    attributes: dict[str, np.ndarray] | None = None,
    source: dict | None = None,
    force: bool = False,
) -> Path:
    """Write a point set, choosing the format from the extension of ``path``.

    points: (N, 3) finite floats, N >= 1, written as float64 (no precision is lost).
    attributes: optional ``colors`` (N, 3) uint8, ``normals`` (N, 3) and ``intensity``
        (N,), both converted to float32.
    PLY: binary_little_endian, ``double`` x y z, then float nx ny nz, uchar red green
    blue, float intensity, for the attributes given. PCD: DATA binary, x y z F 4 (F 8 when float32 would move
    a point by more than PCD_FLOAT32_TOLERANCE of the extent), then
    normal_x normal_y normal_z F 4, rgb U 4 (packed 0xAARRGGBB, alpha 255), intensity F 4.
    XYZ/TXT: ``x y z`` per line, attributes not written. PTS: a count line, then
    ``x y z [intensity]``. Text uses the shortest repr that reads back bit-exact.
    LAS/LAZ: x y z as int32 on a grid, each within scale / 2 of the float64 given; colours
    as RGB uint16 (value x 257, or as is for a source that stored 8-bit colours), intensity
    rounded and clipped to uint16 (0..65535), normals not written; return number and
    number of returns 1, every other dimension 0.
    source: ``PointCloud.source`` of the file the points came from; LAS output keeps its
        scale, offset, version, point format family (with or without GPS time, changed to
        one with RGB when colours are given and without when not) and VLRs (CRS). Without
        it: offset floor(min), the scale rule of LAS_COARSEST_SCALE, LAS_DEFAULT_VERSION,
        point format 2 with colours, else 0. Ignored by the other formats.
    force: overwrite an existing file.

    The file is written to a temporary file in the same folder and renamed over ``path``,
    so a failed write leaves no partial output. Returns ``path``.
    Raises ValueError/TypeError for bad arrays, InputError for a bad target path
    (unsupported extension, existing file without ``force``, missing folder), for LAS
    coordinates that int32 cannot hold on the grid, and when laspy or lazrs is missing.
    """
    path = Path(path)
    points, attributes = validate_points(points, attributes)
    fmt = _point_format_of(path)
    check_point_output(path, force=force)
    write_atomically(path, fmt.write(path, points, attributes, source))
    return path


def check_point_output(
    path: str | Path, *, force: bool = False, points: np.ndarray | None = None, source: dict | None = None
) -> Path:
    """Raise InputError unless `write_points` can write ``path``: a point extension, not a
    directory, not an existing file (unless ``force``), in an existing folder that can be
    written, with the format's packages installed (laspy, and lazrs for .laz). Given
    ``points`` (N, 3) (and their ``source``), also that the format can hold coordinates
    spanning as far: LAS's int32 steps, checked on the input before the work. Returns ``path``."""
    path = Path(path)
    if path.is_dir():  # before the extension: a folder has none, and that is not the mistake
        raise InputError(f"output {path} is a directory; give a file name ending in {', '.join(POINT_SUFFIXES)}")
    fmt = _point_format_of(path)
    exists = f"output {path} exists; pass force=True to overwrite"
    check_output_target(path, POINT_SUFFIXES, force=force, exists_message=exists)
    fmt.check(path, points, source)
    return path


def check_point_input(path: str | Path) -> None:
    """Raise InputError when ``path`` is missing or is a mesh rather than a point cloud.

    A mesh is an .obj/.off/.stl file with faces, or a .ply whose header declares faces;
    the message says how many. Other extensions are left to `point_format`.
    """
    path = Path(path)
    check_point_file(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        return
    n_faces = count_mesh_faces(path)
    if n_faces:
        raise InputError(f"{path} looks like a mesh ({n_faces:,} faces); give a point cloud")
