"""PLY point sets, and the one PLY header parser (also what counts the faces of a PLY mesh).

ascii, binary_little_endian and binary_big_endian bodies; any element order; list
properties are walked row by row (the slow path) and skipped. The whole-file reader is
built from pieces (`parse_ply_header`, `find_ply_vertex`, the `check_ply_*` checks, the
`ply_*_columns` converters) that `puup.io.stream` reads a PLY with one block at a time.
"""

from __future__ import annotations

import itertools
import struct
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from puup.errors import InputError
from puup.io._columns import Columns, PointCloud, binary_table_writer, finish_cloud, read_point_bytes
from puup.io.text import count_lines, parse_text_table

# Bytes of a PLY file read for its header, to count its faces or to stream its body in
# chunked mode (headers are a few hundred bytes; a longer one is read with the whole file).
PLY_HEADER_LIMIT = 1 << 16

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


class PlyProperty(NamedTuple):
    """A property of a PLY element: a scalar, or a list (a count, then that many items)."""

    name: str
    dtype: np.dtype  # scalar type, or list item type
    count_dtype: np.dtype | None  # list length type; None for a scalar property


class PlyElement(NamedTuple):
    """An element of a PLY header: its name, the items it declares and their properties."""

    name: str
    count: int
    properties: list[PlyProperty]


class PlyHeader(NamedTuple):
    """A parsed PLY header: the body's encoding, its elements in file order, where the body starts."""

    byte_order: str  # '' for ascii, '<' or '>' for binary
    elements: list[PlyElement]
    body_offset: int  # bytes from the file start to the first data byte
    n_lines: int  # header lines, for line numbers in ascii errors


def _ply_header_error(path: Path, detail: str) -> InputError:
    return InputError(f"PLY file {path} has a malformed header ({detail}); re-export it or convert it to .xyz")


def parse_ply_header(path: Path, data: bytes) -> PlyHeader:
    """Parse the PLY header: format, elements and their (list) properties, data offset."""
    if not data.startswith(b"ply"):
        raise _ply_header_error(path, "it does not start with 'ply'")
    end = data.find(b"end_header")
    newline = data.find(b"\n", end)
    if end < 0 or newline < 0:
        raise _ply_header_error(path, "no 'end_header' line")
    lines = data[:newline].decode("ascii", errors="replace").splitlines()
    byte_order = None
    elements: list[PlyElement] = []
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
            elements.append(PlyElement(words[1], int(words[2]), []))
        elif keyword == "property":
            if not elements:
                raise _ply_header_error(path, f"property before any element: {line.strip()!r}")
            if len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES:
                prop = PlyProperty(words[4], np.dtype(_PLY_TYPES[words[3]]), np.dtype(_PLY_TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                prop = PlyProperty(words[2], np.dtype(_PLY_TYPES[words[1]]), None)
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
    return PlyHeader(byte_order, elements, newline + 1, len(lines))


def read_ply(path: Path) -> PointCloud:
    """Read the vertices of a PLY file as a point set (see `read_points`); faces are skipped."""
    return finish_cloud(path, "ply", _ply_columns(path, read_point_bytes(path)))


def count_ply_faces(path: Path) -> int:
    """Faces declared by a PLY header (the first ``element face N`` or ``element tristrips N``
    with N > 0), read from the first PLY_HEADER_LIMIT bytes; 0 when there are none or the
    header is malformed (reading the file as points then reports what is wrong)."""
    with open(path, "rb") as file:
        head = file.read(PLY_HEADER_LIMIT)
    try:
        header = parse_ply_header(path, head)
    except InputError:
        return 0
    return next((e.count for e in header.elements if e.name in ("face", "tristrips") and e.count > 0), 0)


def _ply_columns(path: Path, data: bytes) -> Columns:
    """Vertex properties of a PLY file as columns; other elements are skipped."""
    header = parse_ply_header(path, data)
    before, vertex = find_ply_vertex(path, header)
    if header.byte_order == "":
        return _read_ply_ascii(path, data, header, before, vertex)
    return _read_ply_binary(path, data, header, before, vertex)


def find_ply_vertex(path: Path, header: PlyHeader) -> tuple[list[PlyElement], PlyElement]:
    """(the elements before it, the vertex element) of a parsed header; InputError when there
    is no vertex element with x, y and z, or one of them is a list property."""
    index = next((i for i, e in enumerate(header.elements) if e.name == "vertex"), None)
    vertex = header.elements[index] if index is not None else None
    if vertex is None or not {"x", "y", "z"} <= {p.name.lower() for p in vertex.properties}:
        raise InputError(f"PLY file {path} has no vertex element with x, y, z properties; give a point file")
    lists = [p.name for p in vertex.properties if p.name.lower() in ("x", "y", "z") and p.count_dtype is not None]
    if lists:
        raise InputError(
            f"PLY file {path}: vertex property {lists[0]!r} is a list; x, y and z must be scalar properties "
            "(property float x); re-export the file"
        )
    return header.elements[:index], vertex


def has_list_properties(element: PlyElement) -> bool:
    """Whether an element's rows have list properties (and so no fixed size)."""
    return any(p.count_dtype is not None for p in element.properties)


def _read_ply_ascii(
    path: Path, data: bytes, header: PlyHeader, before: list[PlyElement], vertex: PlyElement
) -> Columns:
    text = data[header.body_offset :].decode("ascii", errors="replace")
    skip = sum(e.count for e in before)  # one line per item in ascii PLY
    first_line = header.n_lines + skip + 1
    check_ply_ascii_lines(path, vertex, skip, count_lines(text))
    if vertex.count == 0:
        table = np.empty((0, len(ply_scalar_properties(vertex))))
    elif has_list_properties(vertex):
        # No row is missing once the line count has passed: splitlines finds every line
        # count_lines counts (at each newline), and more at carriage returns.
        rows = text.splitlines()[skip : skip + vertex.count]
        table = walk_ply_ascii_rows(path, rows, vertex, first_line)
    else:
        table = parse_text_table(
            path, text, skiprows=skip, max_rows=vertex.count, comments=None, line_offset=header.n_lines
        )
        check_ply_ascii_table(path, vertex, table.shape[0], table.shape[1], first_line=first_line)
    return ply_table_columns(vertex, table)


def check_ply_ascii_lines(path: Path, vertex: PlyElement, skip: int, n_lines: int) -> None:
    """InputError unless the ``n_lines`` lines of an ascii body (`count_lines`) can hold the
    ``skip`` items of the elements before the vertex element and then its vertices: each
    item is one line, so this is checked before any parser allocates what the header declares."""
    if skip + vertex.count > n_lines:
        earlier = f" after {skip:,} items of other elements" if skip else ""
        raise InputError(
            f"PLY file {path} is truncated: its header declares {vertex.count:,} vertices{earlier} but only "
            f"{n_lines:,} lines follow; re-export the file"
        )


def check_ply_ascii_table(path: Path, vertex: PlyElement, n_rows: int, n_columns: int, *, first_line: int) -> None:
    """InputError unless the ascii vertex lines (without list properties), from line
    ``first_line`` on, parsed into the vertices and the values per vertex the header declares."""
    if n_rows < vertex.count:
        raise InputError(
            f"PLY file {path} is truncated: its header declares {vertex.count:,} vertices but only "
            f"{n_rows:,} lines follow; re-export the file"
        )
    if n_columns != len(vertex.properties):
        raise InputError(
            f"PLY file {path} line {first_line}: {n_columns} values but the header declares "
            f"{len(vertex.properties)} vertex properties; re-export the file"
        )


def ply_scalar_properties(element: PlyElement) -> list[PlyProperty]:
    """An element's scalar (not list) properties, in order: the columns of its tables."""
    return [p for p in element.properties if p.count_dtype is None]


def ply_table_columns(vertex: PlyElement, table: np.ndarray) -> Columns:
    """Columns of a (R, S) float64 table of the vertex element's S scalar properties, in order."""
    return {p.name: (table[:, i], p.dtype) for i, p in enumerate(ply_scalar_properties(vertex))}


def walk_ply_ascii_rows(path: Path, rows: list[str], vertex: PlyElement, first_line: int) -> np.ndarray:
    """Slow path for ascii vertices with list properties: the rows' scalar values as a (R, S)
    float64 table (`ply_table_columns`); ``first_line``: the file line number of rows[0]."""
    scalars = ply_scalar_properties(vertex)
    table = np.empty((len(rows), len(scalars)))
    for i, (number, row) in enumerate(zip(itertools.count(first_line), rows)):
        tokens = row.split()
        at = column = 0
        try:
            for prop in vertex.properties:
                if prop.count_dtype is None:
                    table[i, column] = float(tokens[at])
                    column += 1
                    at += 1
                else:
                    at += 1 + int(tokens[at])
        except (ValueError, IndexError):
            raise InputError(
                f"PLY file {path} line {number} does not match the header's vertex properties; re-export the file"
            ) from None
    return table


def _read_ply_binary(
    path: Path, data: bytes, header: PlyHeader, before: list[PlyElement], vertex: PlyElement
) -> Columns:
    order = header.byte_order
    offset = header.body_offset
    for element in before:
        offset = _skip_ply_binary_element(path, data, offset, element, order)
    if vertex.count == 0:
        return ply_table_columns(vertex, np.empty((0, len(ply_scalar_properties(vertex)))))
    if has_list_properties(vertex):
        columns, _ = _walk_ply_binary_element(path, data, offset, vertex, order)
        return {p.name: (c, p.dtype) for p, c in zip(vertex.properties, columns) if p.count_dtype is None}
    record = ply_record_dtype(vertex, order)
    check_ply_binary_size(path, vertex, record, len(data) - offset)
    return ply_record_columns(vertex, np.frombuffer(data, dtype=record, count=vertex.count, offset=offset))


def ply_record_dtype(vertex: PlyElement, byte_order: str) -> np.dtype:
    """The structured dtype of a binary vertex record (an element without list properties)."""
    return np.dtype([(p.name, p.dtype.newbyteorder(byte_order)) for p in vertex.properties])


def check_ply_binary_size(path: Path, vertex: PlyElement, record: np.dtype, have: int) -> None:
    """InputError unless the ``have`` bytes from the vertex element's start hold its records."""
    need = vertex.count * record.itemsize
    if have < need:
        raise _ply_truncated(path, vertex, need, have)


def ply_record_columns(vertex: PlyElement, records: np.ndarray) -> Columns:
    """Columns of (R,) binary vertex records of `ply_record_dtype` (as stored, byte order kept)."""
    return {p.name: (records[p.name], p.dtype) for p in vertex.properties}


def ply_binary_vertex_offset(path: Path, header: PlyHeader, before: list[PlyElement], size: int) -> int | None:
    """Byte offset of the vertex records of a binary PLY of ``size`` bytes, past the elements
    ``before`` it; None when one of those has list properties (its rows must be walked, see
    `_walk_ply_binary_element`). InputError, as `read_points` gives it, when the bytes
    cannot hold the elements before the list one."""
    offset = header.body_offset
    for element in before:
        if has_list_properties(element):
            return None
        offset = _ply_scalar_element_end(path, offset, element, size)
    return offset


def _ply_truncated(path: Path, element: PlyElement, need: int | None, have: int, *, at_least: bool = False) -> InputError:
    wanted = f" ({'at least ' if at_least else ''}{need:,} bytes)" if need is not None else ""
    return InputError(
        f"PLY file {path} is truncated: its header declares {element.count:,} {element.name} items{wanted} "
        f"but only {have:,} bytes follow; re-export the file"
    )


def _ply_scalar_element_end(path: Path, offset: int, element: PlyElement, size: int) -> int:
    """Byte offset just past a binary element without list properties that starts at
    ``offset`` of ``size`` bytes; InputError when they cannot hold it."""
    end = offset + element.count * sum(p.dtype.itemsize for p in element.properties)
    if end > size:
        raise _ply_truncated(path, element, end - offset, size - offset)
    return end


def _skip_ply_binary_element(path: Path, data: bytes, offset: int, element: PlyElement, order: str) -> int:
    """Byte offset just past a binary element (walking its rows if it has list properties)."""
    if not has_list_properties(element):
        return _ply_scalar_element_end(path, offset, element, len(data))
    return _walk_ply_binary_element(path, data, offset, element, order)[1]


def _walk_ply_binary_element(
    path: Path, data: bytes, offset: int, element: PlyElement, order: str
) -> tuple[list[np.ndarray | None], int]:
    """Slow path: walk a binary element with list properties row by row.

    Returns the scalar properties' values (float64, None for list properties) and the
    byte offset just past the element.
    """
    start = offset
    # Every row holds at least its scalars and list lengths: a count the bytes cannot hold
    # is refused before walking (or allocating) anything.
    least = element.count * sum((p.count_dtype or p.dtype).itemsize for p in element.properties)
    if least > len(data) - start:
        raise _ply_truncated(path, element, least, len(data) - start, at_least=True)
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


def ply_writer(
    path: Path, points: np.ndarray, attributes: dict[str, np.ndarray], source: dict | None = None
) -> Callable[[BinaryIO], None]:
    """Writer of a binary_little_endian PLY: double x y z, then float nx ny nz, uchar red
    green blue and float intensity for the attributes given (``path``, ``source`` unused)."""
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
    return binary_table_writer(header, fields, len(points))
