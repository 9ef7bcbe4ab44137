"""Point files read one block at a time, for inputs bigger than memory (`puup.chunks`).

`stream_points(path, scratch)` yields the blocks of `read_points(path)`: PointClouds whose
points, attributes and dropped rows, joined in order, are what `read_points` returns, and
it raises the same InputError for a bad file. Peak memory is one block of
CHUNK_READ_POINTS lines or records, whatever the file's size.

- XYZ/TXT/PTS: blocks of whole lines, each parsed by `text.parse_text_table` with the line
  and row numbers, column count and count line carried over from the blocks before. What
  the extra columns hold is decided over the whole file (`text.text_layout`), so a first
  pass writes the parsed numbers (float64) to a file in ``scratch`` while it collects the
  facts the decision needs, and a second pass reads them back as blocks of points.
- PCD DATA ascii: the same two passes (float colour fields are scaled by the whole file's
  peak, as `to_uint8` does); DATA binary: the records, `read_blocks` at a time (with a
  first pass for the peaks only when there are float colour fields).
- PLY ascii: the lines of the elements before the vertex element are skipped (one line
  per item), then the vertex lines are parsed in blocks as `ply.read_ply` parses them
  (`parse_text_table`, or `ply.walk_ply_ascii_rows` when the vertex element has list
  properties), with their file line numbers. PLY binary: the vertex records, `read_blocks`
  at a time. Float red/green/blue are scaled by the whole file's peak: binary records are
  read twice (peaks, then blocks), ascii vertices are parsed once into a file of their
  numbers in ``scratch`` while the peaks are taken, and that file is read back.
- Read whole instead (`stream_points` returns None, `puup.chunks` reads them through
  read_points): PCD DATA binary_compressed (one LZF stream); binary PLY with list
  properties in or before the vertex element (rows of no fixed size, walked one by one by
  `read_points`); PLY whose header runs past PLY_HEADER_LIMIT bytes; other formats (LAS/LAZ
  has its reader in `puup.chunks`).
"""

from __future__ import annotations

import functools
import itertools
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from puup import defaults
from puup.errors import InputError, PuupError
from puup.io import point_format
from puup.io._columns import (
    COLOR_NAMES, Columns, PointCloud, color_peak, empty_file_error, finish_cloud, no_finite_points_error,
    no_points_error,
)  # fmt: skip
from puup.io.pcd import (
    PCD_COMMENTS, PCD_MAX_HEADER_LINES, PcdHeader, check_pcd_ascii_table, check_pcd_binary_size,
    parse_pcd_header, pcd_record_columns, pcd_table_columns,
)  # fmt: skip
from puup.io.ply import (
    PLY_HEADER_LIMIT, PlyElement, PlyHeader, check_ply_ascii_lines, check_ply_ascii_table, check_ply_binary_size,
    find_ply_vertex, has_list_properties, parse_ply_header, ply_binary_vertex_offset, ply_record_columns,
    ply_record_dtype, ply_scalar_properties, ply_table_columns, walk_ply_ascii_rows,
)  # fmt: skip
from puup.io.text import (
    TEXT_COMMENTS, ExtraColumnFacts, TextParseError, check_text_table, count_lines, decode_text,
    extra_column_facts, find_first_line, parse_text_table, scan_text_lines, text_layout,
)  # fmt: skip

# Bytes read at a time when scanning a file for anything but whitespace, or for newlines.
_SCAN_BYTES = 1 << 20
# Colour channel names finish_cloud looks for (lower case).
_COLOR_CHANNELS = frozenset(name for names in COLOR_NAMES for name in names)


def read_blocks(
    path: Path, dtype: np.dtype, n: int, *, offset: int = 0, block: int | None = None
) -> Iterator[np.ndarray]:
    """The ``n`` records of ``dtype`` at byte ``offset`` of ``path``, CHUNK_READ_POINTS (or
    ``block``) at a time, by plain reads: unlike a memory map, the pages read do not stay in
    this process's resident set, so its peak memory is one block whatever the file's size.
    A subarray dtype ``(float64, (C,))`` gives (rows, C) blocks."""
    block = block or defaults.CHUNK_READ_POINTS
    with open(path, "rb") as file:
        file.seek(offset)
        for start in range(0, n, block):
            count = min(block, n - start)
            rows = np.fromfile(file, dtype=dtype, count=count)
            if len(rows) != count:
                raise PuupError(f"{path} ended after {start + len(rows):,} of {n:,} records")
            yield rows


def stream_points(path: str | Path, scratch: str | Path) -> Iterator[PointCloud] | None:
    """The blocks of `read_points(path)` for XYZ/TXT/PTS, PCD (DATA ascii or binary) and PLY,
    or None for the files read whole (see the module docstring).

    scratch: an existing folder for the parsed numbers of a text file, a PCD ascii body or
    the ascii vertices of a PLY with float colours (8 bytes per value, removed when the
    blocks are done). Each block: ``points`` (n, 3) float64 finite,
    the attributes read_points gives, ``n_dropped``; a block whose rows all have a
    non-finite coordinate comes back with no points and no attributes. Raises read_points'
    InputError for a bad file (a PCD or PLY header's, and a binary PLY's sizes, at once;
    others while iterating).
    """
    path, scratch = Path(path), Path(scratch)
    fmt = point_format(path)
    if fmt == "xyz":
        return _all_finite_or_raise(path, _stream_text(path, scratch))
    if fmt in ("pcd", "ply"):
        blocks = _stream_pcd(path, scratch) if fmt == "pcd" else _stream_ply(path, scratch)
        return None if blocks is None else _all_finite_or_raise(path, blocks)
    return None


@dataclass
class _LinePass:
    """One pass over a file's lines from byte ``start``, a block of lines at a time, each
    block parsed as the whole text would be: the line and row numbers, the column count,
    the row limit and the .pts count line carry from block to block."""

    path: Path
    decode: Callable[[bytes], str]
    comments: tuple[str, ...] | None
    start: int = 0  # byte offset of the first line (a PCD body, a PLY's vertex lines)
    line_offset: int = 0  # lines before it (a PCD header; a PLY header and other elements)
    max_rows: int | None = None  # rows to read (a PCD's POINTS, a PLY's vertices), the rest ignored
    pts: bool = False  # the first line that is not blank or a comment may be a count
    n_rows: int = 0
    n_columns: int | None = None
    count: int | None = None  # the .pts count and its line number
    count_line: int = 0
    blank: bool = True  # nothing but whitespace so far

    def tables(self, block: int) -> Iterator[np.ndarray]:
        """Parsed (R, C) float64 tables of up to ``block`` lines each (empty ones left out)."""
        line, find_count, pending = self.line_offset, self.pts, None
        with open(self.path, "rb") as file:
            file.seek(self.start)
            while self.max_rows is None or self.n_rows < self.max_rows:
                data = b"".join(itertools.islice(file, block))
                if not data:
                    break
                text = self.decode(data)
                self.blank = self.blank and data.isspace()
                skip, before_count = 0, False
                if find_count:
                    first = find_first_line(text)
                    before_count = first is None
                    if first is not None:
                        find_count = False
                        if first[1] is not None:  # read_points skips the lines up to a count line unparsed
                            skip, self.count, self.count_line, pending = first[0], first[1], line + first[0], None
                        elif pending is not None:
                            raise self._first_bad_line(block, pending)
                try:
                    table = parse_text_table(
                        self.path, text, skiprows=skip, comments=self.comments, line_offset=line,
                        n_columns=self.n_columns, row_offset=self.n_rows,
                        max_rows=None if self.max_rows is None else self.max_rows - self.n_rows,
                    )  # fmt: skip
                except TextParseError as exc:
                    if not before_count:
                        raise self._first_bad_line(block, exc) from None
                    pending, table = pending or exc, None  # an error unless a count line follows
                line += count_lines(text)
                if table is not None and table.size:
                    self.n_columns = table.shape[1]
                    self.n_rows += len(table)
                    yield np.ascontiguousarray(table)
        if pending is not None:
            raise self._first_bad_line(block, pending)

    def _first_bad_line(self, block: int, numpy_error: TextParseError) -> InputError:
        """read_points' error once numpy has refused lines the scan takes: it scans the
        whole text, so the first line the scan refuses anywhere (the file is read from
        ``start`` again, raised from here), else "empty" for a blank file, else numpy's."""
        n_columns, rows, line, blank = None, 0, self.line_offset, True
        with open(self.path, "rb") as file:
            file.seek(self.start)
            while (self.max_rows is None or rows < self.max_rows) and (data := b"".join(itertools.islice(file, block))):
                text = self.decode(data)
                n_lines = count_lines(text)
                blank = blank and data.isspace()
                n_columns, k = scan_text_lines(
                    self.path, text, skiprows=min(max(self.count_line - line, 0), n_lines), comments=self.comments,
                    line_offset=line, n_columns=n_columns,
                    max_rows=None if self.max_rows is None else self.max_rows - rows,
                )  # fmt: skip
                rows, line = rows + k, line + n_lines
        return empty_file_error(self.path) if blank and self.start == 0 else numpy_error


def _stream_text(path: Path, scratch: Path) -> Iterator[PointCloud]:
    """Blocks of a text point file: pass 1 parses and stages the numbers, pass 2 reads them back."""
    block = defaults.CHUNK_READ_POINTS
    is_pts = path.suffix.lower() == ".pts"
    lines = _LinePass(path, decode_text, TEXT_COMMENTS, pts=is_pts)
    facts = ExtraColumnFacts(True, True, True)  # of no rows
    with tempfile.TemporaryDirectory(dir=scratch, prefix="text-") as tmp:
        rows_path = Path(tmp) / "rows.bin"
        with open(rows_path, "wb") as out:
            for table in lines.tables(block):
                facts = facts.merge(extra_column_facts(table))
                out.write(table.tobytes())
        if lines.blank:
            raise empty_file_error(path)
        n, width = lines.n_rows, lines.n_columns or 0
        check_text_table(path, n, width, count=lines.count, count_line=lines.count_line)
        layout = text_layout(width, is_pts=is_pts, facts=facts)
        for rows in read_blocks(rows_path, np.dtype((np.float64, (width,))), n, block=block):
            yield _finish_block(path, "xyz", {name: (rows[:, i], dtype) for name, (i, dtype) in layout.items()})


def _stream_pcd(path: Path, scratch: Path) -> Iterator[PointCloud] | None:
    """Blocks of a PCD file (None for binary_compressed); its header is checked now."""
    with open(path, "rb") as file:
        head = _read_pcd_head(file)
        if (not head or head.isspace()) and _rest_is_blank(file):
            raise empty_file_error(path)
    header = parse_pcd_header(path, head)
    if header.data == "binary_compressed":
        return None
    if header.data == "binary":
        check_pcd_binary_size(path, header, path.stat().st_size - header.body_offset)
        return _stream_pcd_binary(path, header)
    return _stream_pcd_ascii(path, header, scratch)


def _read_pcd_head(file: BinaryIO) -> bytes:
    """The first lines of a PCD file, up to its DATA line or PCD_MAX_HEADER_LINES of them:
    all `parse_pcd_header` reads of the whole file, so it parses them alike."""
    lines = []
    for line in file:
        lines.append(line)
        if len(lines) >= PCD_MAX_HEADER_LINES or line.split()[:1] == [b"DATA"]:
            break
    return b"".join(lines)


def _stream_pcd_ascii(path: Path, header: PcdHeader, scratch: Path) -> Iterator[PointCloud]:
    """Blocks of a DATA ascii PCD: pass 1 parses and stages the numbers (and the colour
    peaks), pass 2 reads them back."""
    block = defaults.CHUNK_READ_POINTS
    lines = _LinePass(
        path, _decode_ascii, PCD_COMMENTS,
        start=header.body_offset, line_offset=header.n_lines, max_rows=header.n_points,
    )  # fmt: skip
    peaks: dict[str, float] = {}
    with tempfile.TemporaryDirectory(dir=scratch, prefix="pcd-") as tmp:
        rows_path = Path(tmp) / "rows.bin"
        with open(rows_path, "wb") as out:
            for table in lines.tables(block):
                if table.shape[1] == header.width:  # else an error once the rows are counted
                    _merge_color_peaks(peaks, pcd_table_columns(header, table))
                out.write(table.tobytes())
        check_pcd_ascii_table(path, header, lines.n_rows, lines.n_columns or 0)
        for rows in read_blocks(rows_path, np.dtype((np.float64, (header.width,))), header.n_points, block=block):
            yield _finish_block(path, "pcd", pcd_table_columns(header, rows), color_peaks=peaks)


def _decode_ascii(data: bytes) -> str:
    """Text of a PCD or ascii PLY body's bytes, as read_points decodes it (a non-ASCII byte becomes U+FFFD)."""
    return data.decode("ascii", errors="replace")


def _stream_pcd_binary(path: Path, header: PcdHeader) -> Iterator[PointCloud]:
    """Blocks of a DATA binary PCD's records."""
    float_colours = any(f.dtype.kind == "f" and f.name.lower() in _COLOR_CHANNELS for f in header.fields)
    return _stream_records(
        path, "pcd", header.record_dtype(), header.n_points, header.body_offset,
        functools.partial(pcd_record_columns, header), float_colours=float_colours,
    )  # fmt: skip


def _stream_records(
    path: Path, fmt: str, dtype: np.dtype, n: int, offset: int, columns_of: Callable[[np.ndarray], Columns],
    *, float_colours: bool,
) -> Iterator[PointCloud]:
    """Blocks of the ``n`` records of ``dtype`` at byte ``offset`` (sizes checked before),
    turned into columns by ``columns_of``; with ``float_colours``, read once more first for
    the colour peaks."""
    peaks: dict[str, float] = {}
    if float_colours:
        for records in read_blocks(path, dtype, n, offset=offset):
            _merge_color_peaks(peaks, columns_of(records))
    for records in read_blocks(path, dtype, n, offset=offset):
        yield _finish_block(path, fmt, columns_of(records), color_peaks=peaks)


def _stream_ply(path: Path, scratch: Path) -> Iterator[PointCloud] | None:
    """Blocks of a PLY file, or None for one read whole (a header longer than
    PLY_HEADER_LIMIT, list properties in or before a binary vertex element); its header
    is checked now."""
    head = _read_ply_head(path)
    if head is None:
        return None
    header = parse_ply_header(path, head)
    before, vertex = find_ply_vertex(path, header)
    if header.byte_order == "":
        return _stream_ply_ascii(path, header, before, vertex, scratch)
    return _stream_ply_binary(path, header, before, vertex)


def _read_ply_head(path: Path) -> bytes | None:
    """The first PLY_HEADER_LIMIT bytes of a PLY file: when they hold its header, or cannot
    start one, all `parse_ply_header` reads of the whole file, so it parses or refuses
    them alike; None when the header goes on past them."""
    with open(path, "rb") as file:
        head = file.read(PLY_HEADER_LIMIT)
        if not head.strip() and _rest_is_blank(file):
            raise empty_file_error(path)
        end = head.find(b"end_header")
        if head.startswith(b"ply") and (end < 0 or head.find(b"\n", end) < 0) and file.read(1):
            return None
    return head


def _stream_ply_ascii(
    path: Path, header: PlyHeader, before: list[PlyElement], vertex: PlyElement, scratch: Path
) -> Iterator[PointCloud]:
    """Blocks of an ascii PLY's vertices, with read_points' errors in its order. read_points
    checks the body's line count before it parses a line; here the lines are counted first
    only when there are no vertices or list properties (a carriage return ends a row for the
    walk and not a line for the count, so the rows can all be there while the count fails),
    and otherwise once a later check has failed: a body whose vertex lines all parse has
    the lines."""
    skip = sum(e.count for e in before)  # one line per item
    if vertex.count == 0 or has_list_properties(vertex):
        check_ply_ascii_lines(path, vertex, skip, _count_lines(path, header.body_offset))
    if vertex.count == 0:
        raise no_points_error(path)
    if has_list_properties(vertex):
        tables = _walk_ply_ascii(path, header, vertex, skip)
    else:
        tables = _parse_ply_ascii(path, header, vertex, skip)
    yield from _ply_table_blocks(path, vertex, tables, scratch)


def _parse_ply_ascii(path: Path, header: PlyHeader, vertex: PlyElement, skip: int) -> Iterator[np.ndarray]:
    """(R, S) float64 tables of the vertex lines after the ``skip`` lines of other elements
    (a vertex element without list properties), parsed block by block as the whole body is."""
    first_line = header.n_lines + skip + 1
    start = _skip_lines(path, header.body_offset, skip)
    lines = _LinePass(path, _decode_ascii, None, start=start, line_offset=first_line - 1, max_rows=vertex.count)
    try:
        for table in lines.tables(defaults.CHUNK_READ_POINTS):
            if table.shape[1] == len(vertex.properties):  # else an error once every line is parsed
                yield table
        check_ply_ascii_table(path, vertex, lines.n_rows, lines.n_columns or 0, first_line=first_line)
    except InputError:
        check_ply_ascii_lines(path, vertex, skip, _count_lines(path, header.body_offset))  # read_points' first check
        raise


def _walk_ply_ascii(path: Path, header: PlyHeader, vertex: PlyElement, skip: int) -> Iterator[np.ndarray]:
    """(R, S) float64 tables of the scalar values of the vertex rows after the ``skip`` rows
    of other elements (a vertex element with list properties), walked block by block. The
    line count checked first leaves no row missing (see `ply._read_ply_ascii`)."""
    block = defaults.CHUNK_READ_POINTS
    first_line = header.n_lines + skip + 1
    rows = itertools.islice(_split_lines(path, header.body_offset, block), skip, skip + vertex.count)
    done = 0
    while batch := list(itertools.islice(rows, block)):
        yield walk_ply_ascii_rows(path, batch, vertex, first_line + done)
        done += len(batch)


def _ply_table_blocks(
    path: Path, vertex: PlyElement, tables: Iterator[np.ndarray], scratch: Path
) -> Iterator[PointCloud]:
    """Blocks of a PLY from (R, S) tables of its scalar vertex properties; with float colours,
    pass 1 writes the tables to a file in ``scratch`` while it takes the peaks, pass 2
    reads them back."""
    if not _has_float_colours(vertex):
        for table in tables:
            yield _finish_block(path, "ply", ply_table_columns(vertex, table))
        return
    peaks: dict[str, float] = {}
    n = 0
    with tempfile.TemporaryDirectory(dir=scratch, prefix="ply-") as tmp:
        rows_path = Path(tmp) / "rows.bin"
        with open(rows_path, "wb") as out:
            for table in tables:
                _merge_color_peaks(peaks, ply_table_columns(vertex, table))
                out.write(table.tobytes())
                n += len(table)
        width = len(ply_scalar_properties(vertex))
        for rows in read_blocks(rows_path, np.dtype((np.float64, (width,))), n):
            yield _finish_block(path, "ply", ply_table_columns(vertex, rows), color_peaks=peaks)


def _stream_ply_binary(
    path: Path, header: PlyHeader, before: list[PlyElement], vertex: PlyElement
) -> Iterator[PointCloud] | None:
    """Blocks of a binary PLY's vertex records, or None when list properties in or before
    the vertex element leave rows of no fixed size (read_points walks them one by one)."""
    size = path.stat().st_size
    offset = ply_binary_vertex_offset(path, header, before, size)
    if offset is None or has_list_properties(vertex):
        return None
    if vertex.count == 0:
        raise no_points_error(path)
    record = ply_record_dtype(vertex, header.byte_order)
    check_ply_binary_size(path, vertex, record, size - offset)
    return _stream_records(
        path, "ply", record, vertex.count, offset, functools.partial(ply_record_columns, vertex),
        float_colours=_has_float_colours(vertex),
    )  # fmt: skip


def _has_float_colours(vertex: PlyElement) -> bool:
    """Whether a vertex element has a float colour channel (scaled by the file's peak)."""
    scalars = ply_scalar_properties(vertex)
    return any(p.dtype.kind == "f" and p.name.lower() in _COLOR_CHANNELS for p in scalars)


def _skip_lines(path: Path, offset: int, n: int) -> int:
    """Byte offset just past the first ``n`` lines from byte ``offset`` (split on newlines,
    as np.loadtxt's ``skiprows`` counts them); the file's end when it has fewer."""
    with open(path, "rb") as file:
        file.seek(offset)
        while n > 0 and (lines := list(itertools.islice(file, min(n, defaults.CHUNK_READ_POINTS)))):
            offset += sum(len(line) for line in lines)
            n -= len(lines)
    return offset


def _count_lines(path: Path, offset: int) -> int:
    """`count_lines` of the text from byte ``offset`` to the end (its newlines, and a last
    line without one), by plain reads."""
    n, last = 0, b"\n"
    with open(path, "rb") as file:
        file.seek(offset)
        while chunk := file.read(_SCAN_BYTES):
            n += chunk.count(b"\n")
            last = chunk[-1:]
    return n + (last != b"\n")


def _split_lines(path: Path, offset: int, block: int) -> Iterator[str]:
    """The lines of an ascii body from byte ``offset``, as ``str.splitlines`` splits its
    decoded text (at carriage returns too), ``block`` newline-ended lines at a time: the
    same lines, as a cut after a newline splits no line break."""
    with open(path, "rb") as file:
        file.seek(offset)
        while data := b"".join(itertools.islice(file, block)):
            yield from _decode_ascii(data).splitlines()


def _merge_color_peaks(peaks: dict[str, float], columns: Columns) -> None:
    """Raise ``peaks`` (lower-case name -> `color_peak`) to those of one block's float colour
    columns, each name taken as finish_cloud takes it (the last column of that name)."""
    lower = {name.lower(): value for name, value in columns.items()}
    for name, (values, stored) in lower.items():
        if name in _COLOR_CHANNELS and np.dtype(stored).kind == "f":
            peaks[name] = max(peaks.get(name, 0.0), color_peak(values))


def _finish_block(path: Path, fmt: str, columns: Columns, *, color_peaks: dict[str, float] | None = None) -> PointCloud:
    """`finish_cloud` of one block's columns; a block without a finite point (which
    finish_cloud refuses) comes back with no points, all its rows dropped."""
    lower = {name.lower(): values for name, (values, _) in columns.items()}
    points = np.stack([np.asarray(lower[axis], dtype=np.float64) for axis in "xyz"], axis=1)
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        return PointCloud(np.empty((0, 3)), {}, fmt, len(points))
    return finish_cloud(path, fmt, columns, color_peaks=color_peaks)


def _all_finite_or_raise(path: Path, blocks: Iterator[PointCloud]) -> Iterator[PointCloud]:
    """``blocks``, then read_points' InputError when none of them had a finite point."""
    n = kept = 0
    for cloud in blocks:
        n += len(cloud.points) + cloud.n_dropped
        kept += len(cloud.points)
        yield cloud
    if kept == 0:
        raise no_finite_points_error(path, n)


def _rest_is_blank(file: BinaryIO) -> bool:
    """Whether the rest of ``file`` holds nothing but ASCII whitespace (read_points' "empty")."""
    while chunk := file.read(_SCAN_BYTES):
        if not chunk.isspace():
            return False
    return True
