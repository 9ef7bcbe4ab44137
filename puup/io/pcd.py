"""PCD v0.7 point sets (PCL, open3d): DATA ascii, binary and binary_compressed (LZF).

`decompress_lzf` decodes binary_compressed bodies; `decompress_lzf_naive` beside it is
the byte-at-a-time reference the tests hold it to.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from puup.errors import InputError
from puup.io._columns import (
    PACKED_COLOR_NAMES, Columns, PointCloud, binary_table_writer, finish_cloud, pack_rgb, read_point_bytes,
)  # fmt: skip
from puup.io.text import parse_text_table

# PCD coordinates are written as float32 when that moves no point by more than this
# fraction of the cloud's extent (PCL's point types and open3d's legacy reader only read
# F 4); georeferenced clouds, where float32 would cost millimetres, get F 8.
PCD_FLOAT32_TOLERANCE = 1e-6

# Most bytes one byte of an LZF stream can decode to: a 3-byte back reference copies at
# most 264 bytes (literal runs never expand), so a declared raw size above 88 x the
# compressed size is a lie, refused before the output buffer is allocated.
LZF_MAX_EXPANSION = 88

# Most lines a header may take up to and including its DATA line (10 keys, the rest comments or blank).
PCD_MAX_HEADER_LINES = 65

_PCD_TYPES = {
    ("F", 4): "f4", ("F", 8): "f8",
    ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
    ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
}  # fmt: skip
_PCD_DATA = ("ascii", "binary", "binary_compressed")
# Comment marker of DATA ascii bodies.
PCD_COMMENTS = ("#",)


class _PcdField(NamedTuple):
    name: str
    dtype: np.dtype  # little-endian scalar type
    count: int


class PcdHeader(NamedTuple):
    """A parsed PCD header: its fields, the points it declares, the DATA kind, the byte
    offset of the body and the header's line count."""

    fields: list[_PcdField]
    n_points: int
    data: str  # one of _PCD_DATA
    body_offset: int
    n_lines: int

    @property
    def keys(self) -> list[str]:
        """Field names, each '_' (padding, possibly several) made unique."""
        return [f"_pad{i}" if f.name == "_" else f.name for i, f in enumerate(self.fields)]

    @property
    def width(self) -> int:
        """Values per point of a DATA ascii line."""
        return sum(f.count for f in self.fields)

    @property
    def record_size(self) -> int:
        """Bytes per point of a DATA binary record."""
        return sum(f.dtype.itemsize * f.count for f in self.fields)

    def record_dtype(self) -> np.dtype:
        """The structured dtype of a DATA binary record (build it only once the sizes are checked)."""
        fields = zip(self.keys, self.fields)
        return np.dtype([(k, f.dtype, (f.count,)) if f.count > 1 else (k, f.dtype) for k, f in fields])


def _pcd_header_error(path: Path, detail: str) -> InputError:
    return InputError(f"PCD file {path} has a malformed header ({detail}); re-export it or convert it to .ply")


def parse_pcd_header(path: Path, data: bytes) -> PcdHeader:
    """Parse a PCD v0.7 header up to and including its DATA line (``data``: the file's bytes,
    or its first lines: up to the DATA line or PCD_MAX_HEADER_LINES of them). Raises
    InputError for a malformed header, no x y z fields, or no points."""
    entries: dict[str, list[str]] = {}
    offset = 0
    n_lines = 0
    while "DATA" not in entries:
        end = data.find(b"\n", offset)
        if end < 0:
            end = len(data)
        if offset >= len(data) or n_lines >= PCD_MAX_HEADER_LINES:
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
    names = [f.name for f in fields]
    for axis in "xyz":
        if axis not in names or fields[names.index(axis)].count != 1:
            raise InputError(f"PCD file {path} has no x, y, z fields; give a point file")
    if n_points == 0:
        raise InputError(f"point file {path} has no points; give a file with points")
    return PcdHeader(fields, n_points, data_kind, offset, n_lines)


def read_pcd(path: Path) -> PointCloud:
    """Read a PCD v0.7 file (DATA ascii, binary or binary_compressed; see `read_points`)."""
    return finish_cloud(path, "pcd", _pcd_columns(path, read_point_bytes(path)))


def _pcd_columns(path: Path, data: bytes) -> Columns:
    """Fields of a PCD file as columns; packed rgb/rgba come back as uint32."""
    header = parse_pcd_header(path, data)
    n = header.n_points
    if header.data == "ascii":
        text = data[header.body_offset :].decode("ascii", errors="replace")
        table = parse_text_table(path, text, max_rows=n, comments=PCD_COMMENTS, line_offset=header.n_lines)
        check_pcd_ascii_table(path, header, table.shape[0], table.shape[1])
        return pcd_table_columns(header, table)
    if header.data == "binary":
        check_pcd_binary_size(path, header, len(data) - header.body_offset)
        records = np.frombuffer(data, dtype=header.record_dtype(), count=n, offset=header.body_offset)
        return pcd_record_columns(header, records)
    # binary_compressed: uint32 compressed size, uint32 raw size, LZF data whose raw
    # bytes hold each non-padding field for all points in turn (structure of arrays).
    keys = header.keys
    stored = [(k, f) for k, f in zip(keys, header.fields) if f.name != "_"]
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
    if raw_size > LZF_MAX_EXPANSION * compressed_size:
        raise InputError(
            f"PCD file {path} is corrupt: it declares {raw_size:,} bytes of points but its {compressed_size:,} "
            f"compressed bytes decode to at most {LZF_MAX_EXPANSION * compressed_size:,}; re-export the file"
        )
    try:
        raw = decompress_lzf(data[start + 8 : start + 8 + compressed_size], raw_size)
    except ValueError as exc:
        raise InputError(f"PCD file {path} is corrupt ({exc}); re-export the file") from None
    values: dict[str, np.ndarray] = {}
    at = 0
    for key, field in stored:
        column = np.frombuffer(raw, dtype=field.dtype, count=n * field.count, offset=at)
        values[key] = column if field.count == 1 else column.reshape(n, field.count)
        at += column.nbytes
    return _columns_of(header, values, packed_as_bits=True)


def check_pcd_ascii_table(path: Path, header: PcdHeader, n_rows: int, n_columns: int) -> None:
    """InputError unless a DATA ascii body parsed into ``n_rows`` x ``n_columns`` holds the
    points and the values per point the header declares."""
    if n_rows < header.n_points:
        raise InputError(
            f"PCD file {path} is truncated: its header declares {header.n_points:,} points but only "
            f"{n_rows:,} lines follow; re-export the file"
        )
    if n_columns != header.width:
        raise InputError(
            f"PCD file {path} line {header.n_lines + 1}: {n_columns} values but the header declares "
            f"{header.width}; re-export the file"
        )


def check_pcd_binary_size(path: Path, header: PcdHeader, have: int) -> None:
    """InputError unless the ``have`` bytes after the header hold the DATA binary records
    (checked before numpy is asked for a record type or an array of that size)."""
    need = header.n_points * header.record_size
    if have < need:
        raise _pcd_truncated(path, header.n_points, need, have)


def pcd_table_columns(header: PcdHeader, table: np.ndarray) -> Columns:
    """Columns of DATA ascii rows ``table`` (R, header.width) float64; packed rgb/rgba (the
    uint32 integer or the float holding its bits) as (R,) uint32."""
    values: dict[str, np.ndarray] = {}
    at = 0
    for key, field in zip(header.keys, header.fields):
        values[key] = table[:, at] if field.count == 1 else table[:, at : at + field.count]
        if key in PACKED_COLOR_NAMES and field.count == 1 and field.dtype.itemsize == 4:
            values[key] = _ascii_packed_rgb(values[key])
        at += field.count
    return _columns_of(header, values, packed_as_bits=False)


def pcd_record_columns(header: PcdHeader, records: np.ndarray) -> Columns:
    """Columns of DATA binary records (R,) of ``header.record_dtype()``; packed rgb/rgba as (R,) uint32."""
    return _columns_of(header, {k: records[k] for k in header.keys}, packed_as_bits=True)


def _columns_of(header: PcdHeader, values: dict[str, np.ndarray], *, packed_as_bits: bool) -> Columns:
    """Columns of the fields in ``values`` (by `PcdHeader.keys`), padding left out; packed
    colours of 4 bytes viewed as uint32 when ``packed_as_bits`` (binary data), other
    rgb/rgba fields ignored."""
    columns: Columns = {}
    for key, field in zip(header.keys, header.fields):
        if key not in values or field.name == "_":
            continue
        column = values[key]
        if field.name in PACKED_COLOR_NAMES:
            if field.count != 1 or field.dtype.itemsize != 4:
                continue  # not a packed 0xAARRGGBB colour: ignore it
            if packed_as_bits:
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


def decompress_lzf(data: bytes, size: int) -> bytes:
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


def decompress_lzf_naive(data: bytes, size: int) -> bytes:
    """Byte-at-a-time reference for `decompress_lzf` (tests compare the two)."""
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
    return pcd_coordinate_type_for(extent, float32_error(points))


def float32_error(points: np.ndarray) -> float:
    """The largest change float32 makes to any coordinate of ``points``."""
    return float(np.abs(points.astype(np.float32).astype(np.float64) - points).max())


def pcd_coordinate_type_for(extent: float, error: float) -> str:
    """`pcd_coordinate_type` from the cloud's largest extent and `float32_error` (a cloud
    written in pieces: both are maxima over the pieces)."""
    return "<f4" if error <= PCD_FLOAT32_TOLERANCE * max(extent, np.finfo(np.float64).tiny) else "<f8"


def _pcd_fields(points: np.ndarray, attributes: dict[str, np.ndarray], coord: str) -> list:
    """The [(name, dtype code, values)] records `pcd_writer` writes, coordinates as ``coord``."""
    fields = [("x", coord, points[:, 0]), ("y", coord, points[:, 1]), ("z", coord, points[:, 2])]
    if "normals" in attributes:
        fields += [(n, "<f4", attributes["normals"][:, i]) for i, n in enumerate(("normal_x", "normal_y", "normal_z"))]
    if "colors" in attributes:
        fields.append(("rgb", "<u4", pack_rgb(attributes["colors"])))
    if "intensity" in attributes:
        fields.append(("intensity", "<f4", attributes["intensity"]))
    return fields


def _pcd_header(fields: list, n: int) -> str:
    """The header of a DATA binary PCD of ``n`` points with these `_pcd_fields`."""
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(name for name, _, _ in fields)}\n"
        f"SIZE {' '.join(code[-1] for _, code, _ in fields)}\n"
        f"TYPE {' '.join(code[1].upper() for _, code, _ in fields)}\n"
        f"COUNT {' '.join('1' for _ in fields)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )


def pcd_writer(
    path: Path, points: np.ndarray, attributes: dict[str, np.ndarray], source: dict | None = None
) -> Callable[[BinaryIO], None]:
    """Writer of a DATA binary PCD: x y z as `pcd_coordinate_type`, then normal_x normal_y
    normal_z F 4, rgb U 4 (packed, alpha 255) and intensity F 4 for the attributes given
    (``path``, ``source`` unused)."""
    return pcd_block_writer(points, attributes, pcd_coordinate_type(points), header_points=len(points))


def pcd_block_writer(
    points: np.ndarray, attributes: dict[str, np.ndarray], coord: str, *, header_points: int | None
) -> Callable[[BinaryIO], None]:
    """Writer of one block of a DATA binary PCD's records (`_pcd_fields`, coordinates as
    ``coord``), after the header of a file of ``header_points`` points (None: no header;
    a file written in blocks gives the first block the header)."""
    fields = _pcd_fields(points, attributes, coord)
    header = "" if header_points is None else _pcd_header(fields, header_points)
    return binary_table_writer(header, fields, len(points))
