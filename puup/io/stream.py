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
- PCD DATA binary_compressed (one LZF stream) and other formats: `stream_points` returns
  None; `puup.chunks` reads those whole (LAS/LAZ and binary PLY have readers there).
"""

from __future__ import annotations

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
)  # fmt: skip
from puup.io.pcd import (
    PCD_COMMENTS, PCD_MAX_HEADER_LINES, PcdHeader, check_pcd_ascii_table, check_pcd_binary_size,
    parse_pcd_header, pcd_record_columns, pcd_table_columns,
)  # fmt: skip
from puup.io.text import (
    TEXT_COMMENTS, ExtraColumnFacts, TextParseError, check_text_table, count_lines, decode_text,
    extra_column_facts, find_first_line, parse_text_table, scan_text_lines, text_layout,
)  # fmt: skip

# Bytes read at a time when looking for anything but whitespace.
_BLANK_SCAN_BYTES = 1 << 20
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
    """The blocks of `read_points(path)` for XYZ/TXT/PTS and PCD (DATA ascii or binary), or
    None for the files read whole (PCD binary_compressed, other formats).

    scratch: an existing folder for the parsed numbers of a text file or PCD ascii body
    (8 bytes per value, removed when the blocks are done). Each block: ``points`` (n, 3) float64 finite,
    the attributes read_points gives, ``n_dropped``; a block whose rows all have a
    non-finite coordinate comes back with no points and no attributes. Raises read_points'
    InputError for a bad file (a PCD header's at once, others while iterating).
    """
    path, scratch = Path(path), Path(scratch)
    fmt = point_format(path)
    if fmt == "xyz":
        return _all_finite_or_raise(path, _stream_text(path, scratch))
    if fmt == "pcd":
        blocks = _stream_pcd(path, scratch)
        return None if blocks is None else _all_finite_or_raise(path, blocks)
    return None


@dataclass
class _LinePass:
    """One pass over a file's lines from byte ``start``, a block of lines at a time, each
    block parsed as the whole text would be: the line and row numbers, the column count,
    the row limit and the .pts count line carry from block to block."""

    path: Path
    decode: Callable[[bytes], str]
    comments: tuple[str, ...]
    start: int = 0  # byte offset of the first line (a PCD body)
    line_offset: int = 0  # lines before it (a PCD header)
    max_rows: int | None = None  # rows to read (a PCD's POINTS), the rest ignored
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
    """Text of a PCD body's bytes, as read_points decodes it (a non-ASCII byte becomes U+FFFD)."""
    return data.decode("ascii", errors="replace")


def _stream_pcd_binary(path: Path, header: PcdHeader) -> Iterator[PointCloud]:
    """Blocks of a DATA binary PCD's records (read once more first when float colours need their peaks)."""
    dtype, n, offset = header.record_dtype(), header.n_points, header.body_offset
    peaks: dict[str, float] = {}
    if any(f.dtype.kind == "f" and f.name.lower() in _COLOR_CHANNELS for f in header.fields):
        for records in read_blocks(path, dtype, n, offset=offset):
            _merge_color_peaks(peaks, pcd_record_columns(header, records))
    for records in read_blocks(path, dtype, n, offset=offset):
        yield _finish_block(path, "pcd", pcd_record_columns(header, records), color_peaks=peaks)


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
    while chunk := file.read(_BLANK_SCAN_BYTES):
        if not chunk.isspace():
            return False
    return True
