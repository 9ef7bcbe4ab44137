"""Read and write point sets (PLY, XYZ/TXT/PTS, PCD, LAS/LAZ) and read meshes for evaluation.

PLY, XYZ and PCD are parsed with numpy alone; LAS and LAZ go through laspy (and lazrs for
LAZ), imported only when such a file is read or written (``pip install 'puup[las]'``).
Coordinates always come back as float64 (whatever the file stores), so georeferenced
scans keep their millimetres, and rows with a NaN or infinite coordinate are dropped and
counted. Every problem with a user's file raises `InputError` with one line naming the
file and what to do.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from puup.errors import InputError

MESH_SUFFIXES = (".off", ".obj", ".ply", ".stl")

# File extension → point format; `.txt` and `.pts` are the same whitespace text as `.xyz`,
# `.laz` is LAS compressed with LASzip.
POINT_SUFFIXES = {
    ".ply": "ply", ".xyz": "xyz", ".txt": "xyz", ".pts": "xyz", ".pcd": "pcd", ".las": "las", ".laz": "las",
}  # fmt: skip
# Per-point attributes read_points returns and write_points accepts, with their dtypes.
ATTRIBUTE_DTYPES = {"colors": np.uint8, "normals": np.float32, "intensity": np.float32}
# A 6-column text file holds normals when every row of columns 4-6 has unit length within
# this tolerance: normals written with 3 decimals are off by ~1e-3, colours never pass.
TEXT_NORMAL_TOLERANCE = 1e-2
# Lines of text files starting with these are comments (CloudCompare writes `//X,Y,Z`).
TEXT_COMMENTS = ("#", "//")
# Rows formatted per chunk when writing text, so memory stays bounded for huge clouds.
# PCD coordinates are written as float32 when that moves no point by more than this
# fraction of the cloud's extent (PCL's point types and open3d's legacy reader only read
# F 4); georeferenced clouds, where float32 would cost millimetres, get F 8.
PCD_FLOAT32_TOLERANCE = 1e-6
TEXT_WRITE_CHUNK = 65536
# LAS stores coordinates as int32 steps of a scale above an offset. Without the scale and
# offset of a source file, puup takes offset = floor(min) per axis and the finest power of
# ten that keeps the largest coordinate - offset within int32, but never coarser than
# LAS_COARSEST_SCALE (mm: what survey data needs; a larger extent is an error) nor finer
# than LAS_FINEST_SCALE (nm: finer steps only cost LAZ compression).
LAS_COARSEST_SCALE = 1e-3
LAS_FINEST_SCALE = 1e-9
# LAS version written without a source file: 1.2 (point formats 0-3) is the one every
# LAS reader accepts; a source's 1.3/1.4 file keeps its version.
LAS_DEFAULT_VERSION = "1.2"


class Mesh(NamedTuple):
    """A triangle mesh: ``vertices (V, 3) float64``, ``faces (F, 3) int64`` indices into vertices."""

    vertices: np.ndarray
    faces: np.ndarray


def read_mesh(path: str | Path) -> Mesh:
    """Read a triangle mesh (OFF, OBJ, PLY, STL) through open3d.

    Raises InputError when the file is missing, unreadable, or has no faces.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh file {path} does not exist; check the path")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(
            f"mesh file {path} has unsupported extension {path.suffix!r}; use one of {', '.join(MESH_SUFFIXES)}"
        )
    from puup._open3d import import_open3d

    o3d = import_open3d()
    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)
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


# ----------------------------------------------------------------------------------------
# Point sets: public API
# ----------------------------------------------------------------------------------------


class PointCloud(NamedTuple):
    """A point set read from a file.

    points: (N, 3) float64, finite only.
    attributes: per-point arrays aligned with points, only those the file has:
        ``colors`` (N, 3) uint8, ``normals`` (N, 3) float32, ``intensity`` (N,) float32.
    format: ``'ply'``, ``'xyz'`` (for .xyz, .txt, .pts), ``'pcd'`` or ``'las'`` (.las, .laz).
    n_dropped: rows dropped because a coordinate was NaN or infinite.
    source: what writing the same format back needs to stay faithful, or None. For LAS:
        ``las_scale`` and ``las_offset`` (3 floats each), ``las_point_format`` (int),
        ``las_version`` (``'1.2'``), ``las_global_encoding`` (int), ``las_color_depth``
        (8 or 16: how the file stored its colours), ``las_vlrs`` and ``las_evlrs`` (lists
        of ``(user_id, record_id, description, data bytes)``: the CRS and other records).
        Pass it to ``write_points(..., source=)``.
    """

    points: np.ndarray
    attributes: dict[str, np.ndarray]
    format: str
    n_dropped: int
    source: dict | None = None


def point_format(path: str | Path) -> str:
    """Return the point format of ``path`` from its extension: ``'ply'``, ``'xyz'``, ``'pcd'`` or ``'las'``.

    Raises InputError for any other extension, listing the supported ones.
    """
    path = Path(path)
    fmt = POINT_SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        suffix = f"unsupported extension {path.suffix!r}" if path.suffix else "no extension"
        raise InputError(f"point file {path} has {suffix}; use one of {', '.join(POINT_SUFFIXES)}")
    return fmt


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
    blue when the point format has them (see `_las_colors_to_uint8`); the header's grid,
    version, point format and VLRs (CRS) come back in ``source``. Other dimensions
    (classification, returns, GPS time) are not read.

    Returns a `PointCloud` with ``points (N, 3) float64`` and the attributes present,
    rows with a non-finite coordinate dropped (counted in ``n_dropped``).
    Raises InputError, naming the file, when it is missing, a directory, of an
    unsupported extension, empty, malformed, truncated, or has no finite points, and
    when a LAS/LAZ file needs laspy or lazrs and they are not installed.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path} is a directory; give a point file ({', '.join(POINT_SUFFIXES)})")
    if not path.is_file():
        raise InputError(f"point file {path} does not exist; check the path")
    fmt = point_format(path)
    if fmt == "las":
        return _read_las(path)  # laspy reads the file itself: no second copy of a big scan
    data = path.read_bytes()
    if not data.strip():
        raise InputError(f"point file {path} is empty; give a file with points")
    if fmt == "ply":
        columns = _read_ply(path, data)
    elif fmt == "pcd":
        columns = _read_pcd(path, data)
    else:
        columns = _read_text(path, data)
    return _finish_cloud(path, fmt, columns)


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
    points, attributes = _validate_points(points, attributes)
    fmt = point_format(path)
    if path.is_dir():
        raise InputError(f"output {path} is a directory; give a file name ending in {', '.join(POINT_SUFFIXES)}")
    if path.exists() and not force:
        raise InputError(f"output {path} exists; pass --force to overwrite")
    if not path.parent.is_dir():
        raise InputError(f"output folder {path.parent} does not exist; create it first")
    if fmt == "ply":
        writer = _ply_writer(points, attributes)
    elif fmt == "pcd":
        writer = _pcd_writer(points, attributes)
    elif fmt == "las":
        writer = _las_writer(path, points, attributes, source)
    else:
        writer = _text_writer(points, attributes, pts=path.suffix.lower() == ".pts")
    _write_atomically(path, writer)
    return path


# ----------------------------------------------------------------------------------------
# Shared helpers
# ----------------------------------------------------------------------------------------

# Columns parsed from a file: property name → (values (N,) or (N, k), the stored dtype).
_Columns = dict[str, tuple[np.ndarray, np.dtype]]

_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
_COLOR_NAMES = (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_INTENSITY_NAMES = ("intensity", "scalar_intensity")
_PACKED_COLOR_NAMES = ("rgb", "rgba")


def _finish_cloud(path: Path, fmt: str, columns: _Columns) -> PointCloud:
    """Turn parsed columns into a PointCloud: float64 points, typed attributes, finite rows."""
    lower = {name.lower(): value for name, value in columns.items()}
    points = np.stack([np.asarray(lower[axis][0], dtype=np.float64) for axis in "xyz"], axis=1)
    if len(points) == 0:
        raise InputError(f"point file {path} has no points; give a file with points")
    attributes: dict[str, np.ndarray] = {}
    for names in _NORMAL_NAMES:
        if all(name in lower for name in names):
            attributes["normals"] = np.stack([lower[n][0] for n in names], axis=1).astype(np.float32)
            break
    for names in _COLOR_NAMES:
        if all(name in lower for name in names):
            attributes["colors"] = np.stack([_to_uint8(*lower[n]) for n in names], axis=1)
            break
    else:
        for name in _PACKED_COLOR_NAMES:
            if name in lower and lower[name][0].dtype == np.uint32:
                attributes["colors"] = _unpack_rgb(lower[name][0])
                break
    for name in _INTENSITY_NAMES:
        if name in lower:
            attributes["intensity"] = np.asarray(lower[name][0], dtype=np.float32)
            break
    finite = np.isfinite(points).all(axis=1)
    n_dropped = int(len(points) - np.count_nonzero(finite))
    if n_dropped == len(points):
        raise InputError(
            f"point file {path} has no finite points (all {len(points):,} have a NaN or infinite coordinate)"
        )
    if n_dropped:
        points = points[finite]
        attributes = {key: value[finite] for key, value in attributes.items()}
    # Copies, so no array is a read-only view into the file's bytes.
    attributes = {key: np.array(value, order="C") for key, value in attributes.items()}
    return PointCloud(np.ascontiguousarray(points), attributes, fmt, n_dropped)


def _to_uint8(values: np.ndarray, stored: np.dtype) -> np.ndarray:
    """Colour channel (N,) of any stored dtype → (N,) uint8.

    uchar as is; ushort scaled by 255/65535; floats in 0..1 scaled by 255 (floats above 1
    are taken as 0..255); everything clipped to 0..255, NaN → 0.
    """
    stored = np.dtype(stored)
    if np.asarray(values).dtype == np.uint8:
        return np.asarray(values)
    values = np.asarray(values, dtype=np.float64)
    if stored == np.uint16:
        values = values / 257.0
    elif stored.kind == "f" and np.nanmax(values, initial=0.0) <= 1.0:
        values = values * 255.0
    return np.clip(np.rint(np.nan_to_num(values)), 0, 255).astype(np.uint8)


def _unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Packed colours (N,) uint32 ``0xAARRGGBB`` → (N, 3) uint8 red, green, blue."""
    packed = np.asarray(packed, dtype=np.uint32)
    return np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)


def _parse_text_table(
    path: Path,
    text: str,
    *,
    skiprows: int = 0,
    max_rows: int | None = None,
    comments: tuple[str, ...] | None = TEXT_COMMENTS,
    line_offset: int = 0,
) -> np.ndarray:
    """Parse whitespace-separated numbers into (R, C) float64, fast (np.loadtxt).

    text: the lines after the first ``line_offset`` lines of the file (for line numbers).
    On a bad row, re-scan line by line to raise an InputError naming the line number.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": caller checks
            table = np.loadtxt(
                io.StringIO(text), dtype=np.float64, comments=comments, skiprows=skiprows, max_rows=max_rows, ndmin=2
            )
    except ValueError as exc:
        _raise_bad_line(path, text, skiprows=skiprows, max_rows=max_rows, comments=comments, line_offset=line_offset)
        raise InputError(f"point file {path} could not be parsed ({exc}); check it is a point file") from exc
    return table


def _raise_bad_line(
    path: Path, text: str, *, skiprows: int, max_rows: int | None, comments: tuple[str, ...] | None, line_offset: int
) -> None:
    """Slow reference scan behind `_parse_text_table`: raise InputError at the first bad line."""
    n_columns = None
    n_rows = 0
    for number, line in enumerate(text.split("\n"), start=line_offset + 1):
        if number <= line_offset + skiprows:
            continue
        if max_rows is not None and n_rows >= max_rows:
            return
        if comments:
            for mark in comments:
                line = line.split(mark, 1)[0]
        tokens = line.split()
        if not tokens:
            continue
        for token in tokens:
            try:
                float(token)
            except ValueError:
                raise InputError(
                    f"point file {path} line {number}: {token[:40]!r} is not a number; fix or remove that line"
                ) from None
        if n_columns is None:
            n_columns = len(tokens)
        elif len(tokens) != n_columns:
            raise InputError(
                f"point file {path} line {number} has {len(tokens)} values but earlier lines have "
                f"{n_columns}; give every point the same columns"
            )
        n_rows += 1


def _current_umask() -> int:
    """The process umask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _binary_table_writer(header: str, fields: list, n: int) -> Callable[[BinaryIO], None]:
    """A writer of an ASCII ``header`` then ``n`` packed records of ``fields`` [(name, dtype code, values)]."""
    table = np.empty(n, dtype=[(name, code) for name, code, _ in fields])
    for name, _, values in fields:
        table[name] = values

    def write(file: BinaryIO) -> None:
        file.write(header.encode("ascii"))
        file.write(table.tobytes())

    return write


def _write_atomically(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """Run ``write`` on a temporary file beside ``path``, then rename it over ``path``.

    On any exception the temporary file is removed and the exception re-raised.
    """
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except PermissionError as exc:
        raise InputError(f"cannot write to folder {path.parent} (permission denied); choose another output") from exc
    try:
        with os.fdopen(fd, "wb") as file:
            write(file)
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        os.chmod(tmp, 0o666 & ~_current_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _validate_points(
    points: np.ndarray, attributes: dict[str, np.ndarray] | None
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Check points (N, 3) finite → float64, and attributes aligned with them → their dtypes."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(f"points must have shape (N, 3) with N >= 1, got {points.shape}")
    if points.dtype.kind not in "fiu":
        raise TypeError(f"points must be a float or integer array, got dtype {points.dtype}")
    points = points.astype(np.float64, copy=False)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ValueError(
            f"points must be finite, got {int(bad.sum())} of {len(points)} rows with NaN or inf "
            f"(first at row {int(np.argmax(bad))}) in points of shape {points.shape}"
        )
    checked: dict[str, np.ndarray] = {}
    for key, value in (attributes or {}).items():
        if key not in ATTRIBUTE_DTYPES:
            raise ValueError(f"unknown attribute {key!r}; use one of {', '.join(ATTRIBUTE_DTYPES)}")
        value = np.asarray(value)
        shape = (len(points),) if key == "intensity" else (len(points), 3)
        if value.shape != shape:
            raise ValueError(f"attribute {key!r} must have shape {shape} to match points, got {value.shape}")
        if key == "colors":
            if value.dtype != np.uint8:
                raise TypeError(f"attribute 'colors' must be uint8 (0..255), got dtype {value.dtype}")
        elif value.dtype.kind not in "fiu":
            raise TypeError(f"attribute {key!r} must be numeric, got dtype {value.dtype}")
        checked[key] = value.astype(ATTRIBUTE_DTYPES[key], copy=False)
    return points, checked


# ----------------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


class _PlyProperty(NamedTuple):
    name: str
    dtype: np.dtype  # scalar type, or list item type
    count_dtype: np.dtype | None  # list length type; None for a scalar property


class _PlyElement(NamedTuple):
    name: str
    count: int
    properties: list[_PlyProperty]


class _PlyHeader(NamedTuple):
    byte_order: str  # '' for ascii, '<' or '>' for binary
    elements: list[_PlyElement]
    body_offset: int  # bytes from the file start to the first data byte
    n_lines: int  # header lines, for line numbers in ascii errors


def _ply_header_error(path: Path, detail: str) -> InputError:
    return InputError(f"PLY file {path} has a malformed header ({detail}); re-export it or convert it to .xyz")


def _parse_ply_header(path: Path, data: bytes) -> _PlyHeader:
    """Parse the PLY header: format, elements and their (list) properties, data offset."""
    if not data.startswith(b"ply"):
        raise _ply_header_error(path, "it does not start with 'ply'")
    end = data.find(b"end_header")
    newline = data.find(b"\n", end)
    if end < 0 or newline < 0:
        raise _ply_header_error(path, "no 'end_header' line")
    lines = data[:newline].decode("ascii", errors="replace").splitlines()
    byte_order = None
    elements: list[_PlyElement] = []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        keyword = words[0]
        if keyword == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise _ply_header_error(path, f"unknown format line {line.strip()!r}")
            byte_order = _PLY_FORMATS[words[1]]
        elif keyword == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise _ply_header_error(path, f"bad element line {line.strip()!r}")
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif keyword == "property":
            if not elements:
                raise _ply_header_error(path, f"property before any element: {line.strip()!r}")
            if len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES:
                prop = _PlyProperty(words[4], np.dtype(_PLY_TYPES[words[3]]), np.dtype(_PLY_TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                prop = _PlyProperty(words[2], np.dtype(_PLY_TYPES[words[1]]), None)
            else:
                raise _ply_header_error(path, f"bad property line {line.strip()!r}")
            if any(p.name == prop.name for p in elements[-1].properties):
                raise _ply_header_error(path, f"property {prop.name!r} appears twice")
            elements[-1].properties.append(prop)
        elif keyword == "end_header":
            break
        else:
            raise _ply_header_error(path, f"unexpected line {line.strip()!r}")
    if byte_order is None:
        raise _ply_header_error(path, "no 'format' line")
    return _PlyHeader(byte_order, elements, newline + 1, len(lines))


def _read_ply(path: Path, data: bytes) -> _Columns:
    """Vertex properties of a PLY file as columns; other elements are skipped."""
    header = _parse_ply_header(path, data)
    index = next((i for i, e in enumerate(header.elements) if e.name == "vertex"), None)
    vertex = header.elements[index] if index is not None else None
    if vertex is None or not {"x", "y", "z"} <= {p.name.lower() for p in vertex.properties}:
        raise InputError(f"PLY file {path} has no vertex element with x, y, z properties; give a point file")
    before = header.elements[:index]
    if header.byte_order == "":
        return _read_ply_ascii(path, data, header, before, vertex)
    return _read_ply_binary(path, data, header, before, vertex)


def _read_ply_ascii(
    path: Path, data: bytes, header: _PlyHeader, before: list[_PlyElement], vertex: _PlyElement
) -> _Columns:
    text = data[header.body_offset :].decode("ascii", errors="replace")
    skip = sum(e.count for e in before)  # one line per item in ascii PLY
    first_line = header.n_lines + skip + 1
    if vertex.count == 0:
        values = [np.empty(0) for _ in vertex.properties]
    elif any(p.count_dtype is not None for p in vertex.properties):
        rows = text.splitlines()[skip : skip + vertex.count]
        values = _walk_ply_ascii_rows(path, rows, vertex, first_line)
    else:
        table = _parse_text_table(
            path, text, skiprows=skip, max_rows=vertex.count, comments=None, line_offset=header.n_lines
        )
        if table.shape[0] < vertex.count:
            raise InputError(
                f"PLY file {path} is truncated: its header declares {vertex.count:,} vertices but only "
                f"{table.shape[0]:,} lines follow; re-export the file"
            )
        if table.shape[1] != len(vertex.properties):
            raise InputError(
                f"PLY file {path} line {first_line}: {table.shape[1]} values but the header declares "
                f"{len(vertex.properties)} vertex properties; re-export the file"
            )
        values = [table[:, i] for i in range(table.shape[1])]
    return {p.name: (v, p.dtype) for p, v in zip(vertex.properties, values) if p.count_dtype is None}


def _walk_ply_ascii_rows(path: Path, rows: list[str], vertex: _PlyElement, first_line: int) -> list[np.ndarray]:
    """Slow path for ascii vertices with list properties: scalar values per property (None for lists)."""
    if len(rows) < vertex.count:
        raise InputError(
            f"PLY file {path} is truncated: its header declares {vertex.count:,} vertices but only "
            f"{len(rows):,} lines follow; re-export the file"
        )
    columns: list[list[float]] = [[] for _ in vertex.properties]
    for number, row in enumerate(rows, start=first_line):
        tokens = row.split()
        at = 0
        try:
            for prop, column in zip(vertex.properties, columns):
                if prop.count_dtype is None:
                    column.append(float(tokens[at]))
                    at += 1
                else:
                    at += 1 + int(tokens[at])
        except (ValueError, IndexError):
            raise InputError(
                f"PLY file {path} line {number} does not match the header's vertex properties; re-export the file"
            ) from None
    return [np.asarray(c, dtype=np.float64) for c in columns]


def _read_ply_binary(
    path: Path, data: bytes, header: _PlyHeader, before: list[_PlyElement], vertex: _PlyElement
) -> _Columns:
    order = header.byte_order
    offset = header.body_offset
    for element in before:
        offset = _skip_ply_binary_element(path, data, offset, element, order)
    if vertex.count == 0:
        return {p.name: (np.empty(0), p.dtype) for p in vertex.properties if p.count_dtype is None}
    if any(p.count_dtype is not None for p in vertex.properties):
        columns, _ = _walk_ply_binary_element(path, data, offset, vertex, order)
        return {p.name: (c, p.dtype) for p, c in zip(vertex.properties, columns) if p.count_dtype is None}
    record = np.dtype([(p.name, p.dtype.newbyteorder(order)) for p in vertex.properties])
    need = vertex.count * record.itemsize
    if len(data) - offset < need:
        raise _ply_truncated(path, vertex, need, len(data) - offset)
    table = np.frombuffer(data, dtype=record, count=vertex.count, offset=offset)
    return {p.name: (table[p.name], p.dtype) for p in vertex.properties}


def _ply_truncated(path: Path, element: _PlyElement, need: int | None, have: int) -> InputError:
    wanted = f" ({need:,} bytes)" if need is not None else ""
    return InputError(
        f"PLY file {path} is truncated: its header declares {element.count:,} {element.name} items{wanted} "
        f"but only {have:,} bytes follow; re-export the file"
    )


def _skip_ply_binary_element(path: Path, data: bytes, offset: int, element: _PlyElement, order: str) -> int:
    """Byte offset just past a binary element (walking its rows if it has list properties)."""
    if all(p.count_dtype is None for p in element.properties):
        end = offset + element.count * sum(p.dtype.itemsize for p in element.properties)
        if end > len(data):
            raise _ply_truncated(path, element, end - offset, len(data) - offset)
        return end
    return _walk_ply_binary_element(path, data, offset, element, order)[1]


def _walk_ply_binary_element(
    path: Path, data: bytes, offset: int, element: _PlyElement, order: str
) -> tuple[list[np.ndarray | None], int]:
    """Slow path: walk a binary element with list properties row by row.

    Returns the scalar properties' values (float64, None for list properties) and the
    byte offset just past the element.
    """
    start = offset
    codes = [struct.Struct(order + (p.count_dtype or p.dtype).char) for p in element.properties]
    item_sizes = [p.dtype.itemsize for p in element.properties]
    columns: list[list[float] | None] = [None if p.count_dtype else [] for p in element.properties]
    try:
        for _ in range(element.count):
            for code, size, column in zip(codes, item_sizes, columns):
                (value,) = code.unpack_from(data, offset)
                offset += code.size
                if column is None:
                    if value < 0:
                        raise struct.error("negative list length")
                    offset += int(value) * size
                else:
                    column.append(value)
    except struct.error:
        raise _ply_truncated(path, element, None, len(data) - start) from None
    if offset > len(data):
        raise _ply_truncated(path, element, None, len(data) - start)
    return [None if c is None else np.asarray(c, dtype=np.float64) for c in columns], offset


def _ply_writer(points: np.ndarray, attributes: dict[str, np.ndarray]) -> Callable[[BinaryIO], None]:
    fields = [("x", "<f8", points[:, 0]), ("y", "<f8", points[:, 1]), ("z", "<f8", points[:, 2])]
    if "normals" in attributes:
        fields += [(n, "<f4", attributes["normals"][:, i]) for i, n in enumerate(("nx", "ny", "nz"))]
    if "colors" in attributes:
        fields += [(n, "u1", attributes["colors"][:, i]) for i, n in enumerate(("red", "green", "blue"))]
    if "intensity" in attributes:
        fields.append(("intensity", "<f4", attributes["intensity"]))
    ply_names = {"<f8": "double", "<f4": "float", "u1": "uchar"}
    header = "".join(
        ["ply\n", "format binary_little_endian 1.0\n", "comment written by puup\n", f"element vertex {len(points)}\n"]
        + [f"property {ply_names[code]} {name}\n" for name, code, _ in fields]
        + ["end_header\n"]
    )
    return _binary_table_writer(header, fields, len(points))


# ----------------------------------------------------------------------------------------
# XYZ / TXT / PTS
# ----------------------------------------------------------------------------------------


def _read_text(path: Path, data: bytes) -> _Columns:
    """Columns of a whitespace- or comma-separated text point file (see `read_points`)."""
    text = data.decode("utf-8", errors="replace")
    if "," in text:
        text = text.replace(",", " ")
    is_pts = path.suffix.lower() == ".pts"
    skip, count = 0, None
    if is_pts:
        skip, count = _find_pts_count(text)
    table = _parse_text_table(path, text, skiprows=skip)
    if table.size == 0:
        raise InputError(f"point file {path} has no points; give a file with points")
    if table.shape[1] < 3:
        raise InputError(
            f"point file {path} has {table.shape[1]} column(s); give at least x y z on each line"
        )
    if count is not None and count != table.shape[0]:
        raise InputError(
            f"point file {path} declares {count:,} points on line {skip} but has {table.shape[0]:,} point lines; "
            "the file is truncated or its count line is wrong"
        )
    f8, u1 = np.dtype(np.float64), np.dtype(np.uint8)
    columns: _Columns = {axis: (table[:, i], f8) for i, axis in enumerate("xyz")}
    extra = table[:, 3:]
    if extra.shape[1] == 1:
        columns["intensity"] = (extra[:, 0], f8)
    elif extra.shape[1] == 3:
        if _are_unit_vectors(extra):
            columns.update({name: (extra[:, i], f8) for i, name in enumerate(("nx", "ny", "nz"))})
        elif _are_color_bytes(extra):
            columns.update({name: (extra[:, i], u1) for i, name in enumerate(("red", "green", "blue"))})
    elif extra.shape[1] == 4 and is_pts and _are_color_bytes(extra[:, 1:]):
        columns["intensity"] = (extra[:, 0], f8)
        columns.update({name: (extra[:, i + 1], u1) for i, name in enumerate(("red", "green", "blue"))})
    return columns


def _find_pts_count(text: str) -> tuple[int, int | None]:
    """(lines to skip, declared count) for a .pts file whose first data line is a lone integer."""
    for number, line in enumerate(io.StringIO(text), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith(TEXT_COMMENTS):
            continue
        if stripped.isdigit():
            return number, int(stripped)
        return 0, None
    return 0, None


def _are_unit_vectors(columns: np.ndarray) -> bool:
    """Whether (N, 3) text columns are unit normals, not integer colours."""
    norms = np.linalg.norm(columns, axis=1)
    integral = np.all(columns == np.rint(columns))
    return bool(not integral and np.all(np.abs(norms - 1.0) <= TEXT_NORMAL_TOLERANCE))


def _are_color_bytes(columns: np.ndarray) -> bool:
    """Whether (N, 3) text columns are integers in 0..255."""
    return bool(np.all(columns == np.rint(columns)) and np.all((columns >= 0) & (columns <= 255)))


def _text_writer(points: np.ndarray, attributes: dict[str, np.ndarray], *, pts: bool) -> Callable[[BinaryIO], None]:
    intensity = attributes.get("intensity") if pts else None

    def write(file: BinaryIO) -> None:
        if pts:
            file.write(f"{len(points)}\n".encode("ascii"))
        for start in range(0, len(points), TEXT_WRITE_CHUNK):
            chunk = points[start : start + TEXT_WRITE_CHUNK].tolist()
            if intensity is None:
                lines = ["%r %r %r\n" % tuple(row) for row in chunk]
            else:
                # str of float32 is its shortest exact form: 0.1, not 0.10000000149011612.
                values = intensity[start : start + TEXT_WRITE_CHUNK].astype(str).tolist()
                lines = ["%r %r %r %s\n" % (*row, v) for row, v in zip(chunk, values)]
            file.write("".join(lines).encode("ascii"))

    return write


# ----------------------------------------------------------------------------------------
# PCD
# ----------------------------------------------------------------------------------------

_PCD_TYPES = {
    ("F", 4): "f4", ("F", 8): "f8",
    ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
    ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
}  # fmt: skip
_PCD_DATA = ("ascii", "binary", "binary_compressed")


class _PcdField(NamedTuple):
    name: str
    dtype: np.dtype  # little-endian scalar type
    count: int


class _PcdHeader(NamedTuple):
    fields: list[_PcdField]
    n_points: int
    data: str  # one of _PCD_DATA
    body_offset: int
    n_lines: int


def _pcd_header_error(path: Path, detail: str) -> InputError:
    return InputError(f"PCD file {path} has a malformed header ({detail}); re-export it or convert it to .ply")


def _parse_pcd_header(path: Path, data: bytes) -> _PcdHeader:
    """Parse a PCD v0.7 header up to and including its DATA line."""
    entries: dict[str, list[str]] = {}
    offset = 0
    n_lines = 0
    while "DATA" not in entries:
        end = data.find(b"\n", offset)
        if end < 0:
            end = len(data)
        if offset >= len(data) or n_lines > 64:
            raise _pcd_header_error(path, "no DATA line")
        line = data[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        n_lines += 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA"):
            raise _pcd_header_error(path, f"unexpected line {line[:60]!r}")
        entries[key] = values
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in entries:
            raise _pcd_header_error(path, f"no {key} line")
    names = entries["FIELDS"]
    counts = entries.get("COUNT", ["1"] * len(names))
    if not (len(names) == len(entries["SIZE"]) == len(entries["TYPE"]) == len(counts)):
        raise _pcd_header_error(path, "FIELDS, SIZE, TYPE and COUNT have different lengths")
    duplicates = sorted({name for name in names if name != "_" and names.count(name) > 1})
    if duplicates:
        raise _pcd_header_error(path, f"field {duplicates[0]!r} appears twice")
    fields = []
    for name, size, kind, count in zip(names, entries["SIZE"], entries["TYPE"], counts):
        code = _PCD_TYPES.get((kind.upper(), int(size) if size.isdigit() else -1))
        if code is None or not count.isdigit() or int(count) < 1:
            raise _pcd_header_error(path, f"field {name!r} has unsupported TYPE {kind} SIZE {size} COUNT {count}")
        fields.append(_PcdField(name, np.dtype("<" + code), int(count)))
    data_kind = entries["DATA"][0] if entries["DATA"] else ""
    if data_kind not in _PCD_DATA:
        raise _pcd_header_error(path, f"DATA {data_kind!r} is not one of {', '.join(_PCD_DATA)}")
    try:
        if "POINTS" in entries:
            n_points = int(entries["POINTS"][0])
        else:
            n_points = int(entries["WIDTH"][0]) * int(entries.get("HEIGHT", ["1"])[0])
    except (KeyError, IndexError, ValueError):
        raise _pcd_header_error(path, "no valid POINTS or WIDTH line") from None
    if n_points < 0:
        raise _pcd_header_error(path, f"POINTS {n_points} is negative")
    return _PcdHeader(fields, n_points, data_kind, offset, n_lines)


def _read_pcd(path: Path, data: bytes) -> _Columns:
    """Fields of a PCD file as columns; packed rgb/rgba come back as uint32."""
    header = _parse_pcd_header(path, data)
    fields, n = header.fields, header.n_points
    names = [f.name for f in fields]
    for axis in "xyz":
        if axis not in names or fields[names.index(axis)].count != 1:
            raise InputError(f"PCD file {path} has no x, y, z fields; give a point file")
    if n == 0:
        raise InputError(f"point file {path} has no points; give a file with points")
    # '_' marks padding fields (possibly several): give them unique names.
    keys = [f"_pad{i}" if f.name == "_" else f.name for i, f in enumerate(fields)]
    values: dict[str, np.ndarray] = {}
    if header.data == "ascii":
        text = data[header.body_offset :].decode("ascii", errors="replace")
        table = _parse_text_table(path, text, max_rows=n, comments=("#",), line_offset=header.n_lines)
        width = sum(f.count for f in fields)
        if table.shape[0] < n:
            raise InputError(
                f"PCD file {path} is truncated: its header declares {n:,} points but only "
                f"{table.shape[0]:,} lines follow; re-export the file"
            )
        if table.shape[1] != width:
            raise InputError(
                f"PCD file {path} line {header.n_lines + 1}: {table.shape[1]} values but the header declares "
                f"{width}; re-export the file"
            )
        at = 0
        for key, field in zip(keys, fields):
            values[key] = table[:, at] if field.count == 1 else table[:, at : at + field.count]
            at += field.count
        for key, field in zip(keys, fields):
            if key in _PACKED_COLOR_NAMES and field.count == 1 and field.dtype.itemsize == 4:
                values[key] = _ascii_packed_rgb(values[key])
    elif header.data == "binary":
        record = np.dtype([(k, f.dtype, (f.count,)) if f.count > 1 else (k, f.dtype) for k, f in zip(keys, fields)])
        need = n * record.itemsize
        if len(data) - header.body_offset < need:
            raise _pcd_truncated(path, n, need, len(data) - header.body_offset)
        table = np.frombuffer(data, dtype=record, count=n, offset=header.body_offset)
        values = {k: table[k] for k in keys}
    else:
        # binary_compressed: uint32 compressed size, uint32 raw size, LZF data whose raw
        # bytes hold each non-padding field for all points in turn (structure of arrays).
        stored = [(k, f) for k, f in zip(keys, fields) if f.name != "_"]
        need = n * sum(f.dtype.itemsize * f.count for _, f in stored)
        start = header.body_offset
        if len(data) - start < 8:
            raise _pcd_truncated(path, n, None, len(data) - start)
        compressed_size, raw_size = struct.unpack_from("<II", data, start)
        if len(data) - start - 8 < compressed_size:
            raise _pcd_truncated(path, n, compressed_size + 8, len(data) - start)
        if raw_size != need:
            raise InputError(
                f"PCD file {path} is corrupt: its compressed data holds {raw_size:,} bytes but {n:,} points "
                f"of these fields need {need:,}; re-export the file"
            )
        try:
            raw = _decompress_lzf(data[start + 8 : start + 8 + compressed_size], raw_size)
        except ValueError as exc:
            raise InputError(f"PCD file {path} is corrupt ({exc}); re-export the file") from None
        at = 0
        for key, field in stored:
            column = np.frombuffer(raw, dtype=field.dtype, count=n * field.count, offset=at)
            values[key] = column if field.count == 1 else column.reshape(n, field.count)
            at += column.nbytes
    columns: _Columns = {}
    for key, field in zip(keys, fields):
        if key not in values or field.name == "_":
            continue
        column = values[key]
        if field.name in _PACKED_COLOR_NAMES:
            if field.count != 1 or field.dtype.itemsize != 4:
                continue  # not a packed 0xAARRGGBB colour: ignore it
            if header.data != "ascii":
                column = np.ascontiguousarray(column).view(np.uint32)
        columns[field.name] = (column, field.dtype)
    return columns


def _ascii_packed_rgb(values: np.ndarray) -> np.ndarray:
    """Packed colours written as text → (N,) uint32.

    PCL and open3d write them as the uint32 integer; old PCL wrote the float whose bits
    hold the colour, which for alpha 0 or 255 is tiny or negative, never a whole number >= 1.
    """
    values = np.nan_to_num(values)
    whole = (values == np.rint(values)) & (values >= 1) & (values < 2**32)
    as_float = values.astype(np.float32).view(np.uint32)
    return np.where(whole, values.astype(np.uint64), as_float).astype(np.uint32)


def _pcd_truncated(path: Path, n: int, need: int | None, have: int) -> InputError:
    wanted = f" ({need:,} bytes)" if need is not None else ""
    return InputError(
        f"PCD file {path} is truncated: its header declares {n:,} points{wanted} but only {have:,} bytes "
        "follow; re-export the file"
    )


def _decompress_lzf(data: bytes, size: int) -> bytes:
    """Decompress an LZF stream (as liblzf and PCL write it) into exactly ``size`` bytes.

    A control byte ``c < 32`` copies the next ``c + 1`` literal bytes; otherwise
    ``c >> 5`` (7 → plus the next byte) + 2 bytes are copied from ``((c & 31) << 8) +
    next byte + 1`` bytes back in the output, possibly overlapping what is being written.
    Raises ValueError on a corrupt or short stream.
    """
    out = bytearray(size)
    ip = op = 0
    n = len(data)
    try:
        while ip < n:
            ctrl = data[ip]
            ip += 1
            if ctrl < 32:
                end = op + ctrl + 1
                if end > size or ip + ctrl + 1 > n:
                    raise ValueError(f"literal run at input byte {ip - 1} overruns the data")
                out[op:end] = data[ip : ip + ctrl + 1]
                ip += ctrl + 1
            else:
                length = ctrl >> 5
                if length == 7:
                    length += data[ip]
                    ip += 1
                length += 2
                ref = op - ((ctrl & 0x1F) << 8) - data[ip] - 1
                ip += 1
                end = op + length
                if ref < 0 or end > size:
                    raise ValueError(f"back reference at input byte {ip - 2} points outside the output")
                if op - ref >= length:
                    out[op:end] = out[ref : ref + length]
                else:  # overlapping copy: the last (op - ref) bytes repeat
                    pattern = out[ref:op]
                    out[op:end] = (pattern * (length // len(pattern) + 1))[:length]
            op = end
    except IndexError:
        raise ValueError("the compressed stream ends inside a token") from None
    if op != size:
        raise ValueError(f"the compressed stream decodes to {op:,} bytes, not {size:,}")
    return bytes(out)


def _decompress_lzf_naive(data: bytes, size: int) -> bytes:
    """Byte-at-a-time reference for `_decompress_lzf` (tests compare the two)."""
    out = bytearray()
    ip = 0
    while ip < len(data):
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:
            for _ in range(ctrl + 1):
                out.append(data[ip])
                ip += 1
        else:
            length = ctrl >> 5
            if length == 7:
                length += data[ip]
                ip += 1
            ref = len(out) - ((ctrl & 0x1F) << 8) - data[ip] - 1
            ip += 1
            for k in range(length + 2):
                out.append(out[ref + k])
    if len(out) != size:
        raise ValueError(f"the compressed stream decodes to {len(out):,} bytes, not {size:,}")
    return bytes(out)


def pcd_coordinate_type(points: np.ndarray) -> str:
    """'<f4' when float32 keeps the coordinates within PCD_FLOAT32_TOLERANCE of the cloud's
    extent (what PCL and open3d's legacy reader expect), else '<f8' (georeferenced data)."""
    extent = float(np.ptp(points, axis=0).max()) if len(points) > 1 else 0.0
    error = float(np.abs(points.astype(np.float32).astype(np.float64) - points).max())
    return "<f4" if error <= PCD_FLOAT32_TOLERANCE * max(extent, np.finfo(np.float64).tiny) else "<f8"


def _pcd_writer(points: np.ndarray, attributes: dict[str, np.ndarray]) -> Callable[[BinaryIO], None]:
    coord = pcd_coordinate_type(points)
    fields = [("x", coord, points[:, 0]), ("y", coord, points[:, 1]), ("z", coord, points[:, 2])]
    if "normals" in attributes:
        fields += [(n, "<f4", attributes["normals"][:, i]) for i, n in enumerate(("normal_x", "normal_y", "normal_z"))]
    if "colors" in attributes:
        rgb = attributes["colors"].astype(np.uint32)
        fields.append(("rgb", "<u4", (255 << 24) | (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]))
    if "intensity" in attributes:
        fields.append(("intensity", "<f4", attributes["intensity"]))
    n = len(points)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(name for name, _, _ in fields)}\n"
        f"SIZE {' '.join(code[-1] for _, code, _ in fields)}\n"
        f"TYPE {' '.join(code[1].upper() for _, code, _ in fields)}\n"
        f"COUNT {' '.join('1' for _ in fields)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    return _binary_table_writer(header, fields, n)


# ----------------------------------------------------------------------------------------
# LAS / LAZ
# ----------------------------------------------------------------------------------------

# Records not copied from a source file, as (user_id, record ids): laspy writes its own
# extra-bytes (4) and LASzip records, and puup writes neither extra bytes nor waveforms
# (packet descriptors 100-354, waveform data 65535).
_LAS_SKIPPED_RECORDS = (
    ("LASF_Spec", range(4, 5)), ("LASF_Spec", range(100, 355)), ("LASF_Spec", range(65535, 65536)),
    ("laszip encoded", range(22204, 22205)),
)  # fmt: skip
# Global-encoding bits that describe waveform data, which puup does not write.
_LAS_WAVEFORM_ENCODING = 0b0110
_LAS_VERSIONS = ("1.1", "1.2", "1.3", "1.4")
_INT32 = np.iinfo(np.int32)


def _import_laspy(action: str, path: Path):
    """Import laspy, or raise InputError saying how to install it (and lazrs, for .laz)."""
    suffix = path.suffix.lower()
    try:
        import laspy
    except ImportError:
        raise InputError(f"{action} {suffix} needs laspy: pip install 'puup[las]'") from None
    if suffix == ".laz" and not laspy.LazBackend.detect_available():
        raise InputError(f"{action} .laz needs the lazrs package: pip install 'puup[las]'")
    return laspy


def _read_las(path: Path) -> PointCloud:
    """Read a LAS/LAZ file through laspy: scaled x y z, intensity, colours, and ``source``."""
    with open(path, "rb") as file:
        head = file.read(4096)
    if not head.strip() and len(head) < 4096:
        raise InputError(f"point file {path} is empty; give a file with points")
    laspy = _import_laspy("reading", path)
    try:
        with laspy.open(path) as reader:
            header = reader.header
            n_declared = header.point_count
            if n_declared == 0:
                raise InputError(f"point file {path} has no points; give a file with points")
            if not header.are_points_compressed:
                size = header.point_format.size
                _check_las_length(path, n_declared, (path.stat().st_size - header.offset_to_point_data) // size)
            las = reader.read()
    except InputError:
        raise
    # lazrs.LazrsError (a RuntimeError) reports corrupt or truncated LAZ data.
    except (laspy.LaspyException, ValueError, EOFError, OSError, RuntimeError) as exc:
        raise InputError(
            f"LAS file {path} could not be read ({exc}); check it is a LAS/LAZ file or re-export it"
        ) from None
    _check_las_length(path, n_declared, len(las.points))
    names = set(las.point_format.dimension_names)
    # las.x, las.y, las.z: the int32 records times the header's scale plus its offset, float64.
    columns: _Columns = {axis: (np.asarray(getattr(las, axis), dtype=np.float64), np.dtype("f8")) for axis in "xyz"}
    columns["intensity"] = (np.asarray(las.intensity), np.dtype(np.uint16))
    color_depth = 16
    if {"red", "green", "blue"} <= names:
        colors, color_depth = _las_colors_to_uint8(np.stack([las.red, las.green, las.blue], axis=1))
        for i, name in enumerate(("red", "green", "blue")):
            columns[name] = (colors[:, i], np.dtype(np.uint8))
    source = {
        "las_scale": [float(v) for v in header.scales],
        "las_offset": [float(v) for v in header.offsets],
        "las_point_format": int(header.point_format.id),
        "las_version": str(header.version),
        "las_global_encoding": int(header.global_encoding.value),
        "las_color_depth": color_depth,
        "las_vlrs": _las_records(header.vlrs),
        "las_evlrs": _las_records(header.evlrs),
    }
    return _finish_cloud(path, "las", columns)._replace(source=source)


def _check_las_length(path: Path, n_declared: int, n_present: int) -> None:
    if n_present < n_declared:
        raise InputError(
            f"LAS file {path} is truncated: its header declares {n_declared:,} points but only "
            f"{max(n_present, 0):,} follow; re-export the file"
        )


def _las_colors_to_uint8(rgb: np.ndarray) -> tuple[np.ndarray, int]:
    """LAS colours (N, 3) uint16 → (N, 3) uint8 and the depth the file stored them at.

    The standard stores 16-bit values (0..65535), but many writers store 0..255: when no
    value exceeds 255 they are kept as is (depth 8), otherwise the high byte is taken
    (``v >> 8``, depth 16), exact for both the ``c * 257`` and ``c << 8`` encodings.
    """
    rgb = np.asarray(rgb, dtype=np.uint16)
    if rgb.size == 0 or int(rgb.max()) <= 255:
        return rgb.astype(np.uint8), 8
    return (rgb >> 8).astype(np.uint8), 16


def _las_records(records) -> list[tuple[str, int, str, bytes]]:
    """laspy VLRs/EVLRs → ``(user_id, record_id, description, data)``, less _LAS_SKIPPED_RECORDS."""
    kept = []
    for record in records or ():
        if any(record.user_id == user and record.record_id in ids for user, ids in _LAS_SKIPPED_RECORDS):
            continue
        description = record.description
        if isinstance(description, bytes):
            description = description.rstrip(b"\0").decode("ascii", errors="replace")
        kept.append((str(record.user_id), int(record.record_id), description, bytes(record.record_data_bytes())))
    return kept


class _LasLayout(NamedTuple):
    scale: np.ndarray  # (3,) float64 coordinate step per axis
    offset: np.ndarray  # (3,) float64
    point_format: int
    version: str
    global_encoding: int
    color_depth: int  # 8: colours stored 0..255, 16: stored 0..65535 (the standard)
    vlrs: list[tuple[str, int, str, bytes]]
    evlrs: list[tuple[str, int, str, bytes]]


def _las_layout(path: Path, points: np.ndarray, has_colors: bool, source: dict | None) -> _LasLayout:
    """The grid, version, point format and records of a LAS file to write (see write_points)."""
    if source is not None and not isinstance(source, dict):
        raise TypeError(f"source must be a dict (PointCloud.source) or None, got {type(source).__name__}")
    source = source or {}
    if ("las_scale" in source) != ("las_offset" in source):
        raise ValueError(f"source must give both 'las_scale' and 'las_offset' or neither, got keys {sorted(source)}")
    if "las_scale" in source:
        scale = np.asarray(source["las_scale"], dtype=np.float64)
        offset = np.asarray(source["las_offset"], dtype=np.float64)
        if scale.shape != (3,) or not (np.isfinite(scale).all() and (scale > 0).all()):
            raise ValueError(f"source 'las_scale' must be 3 positive finite numbers, got {source['las_scale']!r}")
        if offset.shape != (3,) or not np.isfinite(offset).all():
            raise ValueError(f"source 'las_offset' must be 3 finite numbers, got {source['las_offset']!r}")
    else:
        scale, offset = _las_default_grid(path, points)
    source_format = source.get("las_point_format")
    if source_format is not None and source_format not in range(11):
        raise ValueError(f"source 'las_point_format' must be an int in 0..10, got {source_format!r}")
    point_format = _las_point_format(source_format, has_colors)
    version = source.get("las_version", LAS_DEFAULT_VERSION)
    if version not in _LAS_VERSIONS:
        raise ValueError(f"source 'las_version' must be one of {', '.join(_LAS_VERSIONS)}, got {version!r}")
    if point_format in (2, 3) and version < "1.2":
        version = "1.2"  # RGB point formats came with LAS 1.2
    color_depth = source.get("las_color_depth", 16)
    if color_depth not in (8, 16):
        raise ValueError(f"source 'las_color_depth' must be 8 or 16, got {color_depth!r}")
    encoding = int(source.get("las_global_encoding", 0)) & ~_LAS_WAVEFORM_ENCODING
    return _LasLayout(
        scale, offset, point_format, version, encoding, color_depth,
        list(source.get("las_vlrs", ())), list(source.get("las_evlrs", ())),
    )  # fmt: skip


def _las_default_grid(path: Path, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale (3,) and offset (3,) for points without a source file (rule at LAS_COARSEST_SCALE)."""
    offset = np.floor(points.min(axis=0))
    span = float((points.max(axis=0) - offset).max())
    finest, coarsest = round(np.log10(LAS_FINEST_SCALE)), round(np.log10(LAS_COARSEST_SCALE))
    for exponent in range(finest, coarsest + 1):
        scale = float(f"1e{exponent}")
        if np.rint(span / scale) <= _INT32.max:
            return np.full(3, scale), offset
    raise InputError(
        f"output {path}: the points span {span:,.0f} units, more than LAS int32 coordinates hold at "
        f"{LAS_COARSEST_SCALE:g} steps ({_INT32.max * LAS_COARSEST_SCALE:,.0f}); write .ply or .pcd instead"
    )


def _las_point_format(source_format: int | None, has_colors: bool) -> int:
    """Point format to write: the source's family (GPS time or not, 1.4 formats or not),
    with RGB when there are colours and without when not; no waveforms, NIR or extra bytes."""
    if source_format is None:
        return 2 if has_colors else 0
    if source_format >= 6:
        return 7 if has_colors else 6
    gps = source_format in (1, 3, 4, 5)
    return (3 if gps else 2) if has_colors else (1 if gps else 0)


def _las_quantise(path: Path, points: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Points (N, 3) float64 → (N, 3) int32 steps of ``scale`` above ``offset`` (nearest)."""
    steps = np.rint((points - offset) / scale)
    for axis, name in enumerate("xyz"):
        low, high = steps[:, axis].min(), steps[:, axis].max()
        if low < _INT32.min or high > _INT32.max:
            raise InputError(
                f"output {path}: {name} coordinates {points[:, axis].min():.17g}..{points[:, axis].max():.17g} do not "
                f"fit LAS int32 steps of {scale[axis]:g} from offset {offset[axis]:.17g}; write .ply or .pcd instead"
            )
    return steps.astype(np.int32)


def _las_writer(
    path: Path, points: np.ndarray, attributes: dict[str, np.ndarray], source: dict | None
) -> Callable[[BinaryIO], None]:
    laspy = _import_laspy("writing", path)
    from puup import __version__

    layout = _las_layout(path, points, "colors" in attributes, source)
    steps = _las_quantise(path, points, layout.scale, layout.offset)
    try:
        header = laspy.LasHeader(version=layout.version, point_format=layout.point_format)
    except laspy.LaspyException as exc:
        raise ValueError(f"source 'las_version' {layout.version} and 'las_point_format' do not fit ({exc})") from None
    header.scales = layout.scale
    header.offsets = layout.offset
    header.global_encoding.value = layout.global_encoding
    header.generating_software = f"puup {__version__}"
    header.vlrs.extend(laspy.VLR(*record) for record in layout.vlrs)
    if layout.evlrs and layout.version >= "1.4":
        from laspy.vlrs.vlrlist import VLRList

        header.evlrs = VLRList(laspy.VLR(*record) for record in layout.evlrs)
    las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(len(points), header=header))
    las.X, las.Y, las.Z = steps[:, 0], steps[:, 1], steps[:, 2]
    las.return_number[:] = 1
    las.number_of_returns[:] = 1
    if "colors" in attributes:
        rgb = attributes["colors"].astype(np.uint16) * (257 if layout.color_depth == 16 else 1)
        las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    if "intensity" in attributes:
        las.intensity = np.clip(np.rint(np.nan_to_num(attributes["intensity"])), 0, 65535).astype(np.uint16)
    compress = path.suffix.lower() == ".laz"

    def write(file: BinaryIO) -> None:
        las.write(file, do_compress=compress)

    return write
