"""XYZ, TXT and PTS: whitespace- or comma-separated numbers, one point per line.

`parse_text_table` is also what the ascii bodies of PLY and PCD files are parsed with.
"""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from puup.errors import InputError
from puup.io._columns import Columns, PointCloud, finish_cloud, read_point_bytes

# A 6-column text file holds normals when every row of columns 4-6 has unit length within
# this tolerance: normals written with 3 decimals are off by ~1e-3, colours never pass.
TEXT_NORMAL_TOLERANCE = 1e-2
# Lines of text files starting with these are comments (CloudCompare writes `//X,Y,Z`).
TEXT_COMMENTS = ("#", "//")
# Rows formatted per chunk when writing text, so memory stays bounded for huge clouds.
TEXT_WRITE_CHUNK = 65536


def read_text(path: Path) -> PointCloud:
    """Read a whitespace- or comma-separated text point file (.xyz, .txt, .pts; see `read_points`)."""
    return finish_cloud(path, "xyz", _text_columns(path, read_point_bytes(path)))


def _text_columns(path: Path, data: bytes) -> Columns:
    """Columns of a text point file: x y z, then the attributes its extra columns hold."""
    text = decode_text(data)
    is_pts = path.suffix.lower() == ".pts"
    skip, count = 0, None
    if is_pts:
        first = find_first_line(text)
        if first is not None and first[1] is not None:
            skip, count = first
    table = parse_text_table(path, text, skiprows=skip)
    check_text_table(path, table.shape[0] if table.size else 0, table.shape[1], count=count, count_line=skip)
    layout = text_layout(table.shape[1], is_pts=is_pts, facts=extra_column_facts(table))
    return {name: (table[:, i], dtype) for name, (i, dtype) in layout.items()}


def decode_text(data: bytes) -> str:
    """Text of a point file's bytes (UTF-8, bad bytes replaced), commas turned into spaces.

    Decoding whole lines one block at a time gives the same text as decoding the file: a
    newline ends any broken UTF-8 sequence."""
    text = data.decode("utf-8", errors="replace")
    return text.replace(",", " ") if "," in text else text


def find_first_line(text: str) -> tuple[int, int | None] | None:
    """(line number, the count it declares or None) of the first line of ``text`` that is not
    blank or a comment, or None when there is none: a .pts file's count line is that line
    when it is a lone integer."""
    for number, line in enumerate(io.StringIO(text), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith(TEXT_COMMENTS):
            continue
        # ASCII digits only (str.isdigit takes '²', which int() refuses), and no more than
        # any count can have: a longer run of digits is a number for the table parser.
        if stripped.isascii() and stripped.isdigit() and len(stripped) <= 18:
            return number, int(stripped)
        return number, None
    return None


def check_text_table(path: Path, n_rows: int, n_columns: int, *, count: int | None = None, count_line: int = 0) -> None:
    """InputError unless a text file's table of ``n_rows`` x ``n_columns`` has points, x y z,
    and (.pts) as many rows as the count on line ``count_line`` declares."""
    if n_rows == 0:
        raise InputError(f"point file {path} has no points; give a file with points")
    if n_columns < 3:
        raise InputError(f"point file {path} has {n_columns} column(s); give at least x y z on each line")
    if count is not None and count != n_rows:
        raise InputError(
            f"point file {path} declares {count:,} points on line {count_line} but has {n_rows:,} point lines; "
            "the file is truncated or its count line is wrong"
        )


class ExtraColumnFacts(NamedTuple):
    """What `text_layout` decides a text file's extra columns by: facts about its last three
    columns (with 6 columns, or 7 in .pts) over every row. A file's facts are the `merge` of
    its blocks' facts."""

    whole: bool  # every value is a whole number
    unit: bool  # every row has unit length within TEXT_NORMAL_TOLERANCE
    bytes: bool  # every value is in 0..255

    def merge(self, other: ExtraColumnFacts) -> ExtraColumnFacts:
        return ExtraColumnFacts(*(a and b for a, b in zip(self, other)))


def extra_column_facts(table: np.ndarray) -> ExtraColumnFacts:
    """`ExtraColumnFacts` of a parsed text table (R, C) float64 (all true unless C is 6 or 7)."""
    if table.ndim != 2 or table.shape[1] not in (6, 7):
        return ExtraColumnFacts(True, True, True)
    last = table[:, -3:]
    return ExtraColumnFacts(
        whole=bool(np.all(last == np.rint(last))),
        unit=bool(np.all(np.abs(np.linalg.norm(last, axis=1) - 1.0) <= TEXT_NORMAL_TOLERANCE)),
        bytes=bool(np.all((last >= 0) & (last <= 255))),
    )


def text_layout(n_columns: int, *, is_pts: bool, facts: ExtraColumnFacts) -> dict[str, tuple[int, np.dtype]]:
    """Property name -> (column, stored dtype) of a text table with ``n_columns``: x y z, then
    4 columns: intensity; 6: normals when the last three are unit vectors and not all whole
    numbers, colours when all are whole numbers in 0..255; .pts with 7: intensity and colours
    (when the last three are such colours); anything else is ignored."""
    f8, u1 = np.dtype(np.float64), np.dtype(np.uint8)
    layout = {axis: (i, f8) for i, axis in enumerate("xyz")}
    colors = facts.whole and facts.bytes
    if n_columns == 4:
        layout["intensity"] = (3, f8)
    elif n_columns == 6:
        if not facts.whole and facts.unit:
            layout.update({name: (3 + i, f8) for i, name in enumerate(("nx", "ny", "nz"))})
        elif colors:
            layout.update({name: (3 + i, u1) for i, name in enumerate(("red", "green", "blue"))})
    elif n_columns == 7 and is_pts and colors:
        layout["intensity"] = (3, f8)
        layout.update({name: (4 + i, u1) for i, name in enumerate(("red", "green", "blue"))})
    return layout


def text_writer(
    path: Path, points: np.ndarray, attributes: dict[str, np.ndarray], source: dict | None = None
) -> Callable[[BinaryIO], None]:
    """Writer of ``x y z`` lines (shortest exact repr); .pts: a count line first and intensity
    as a fourth column when given. Other attributes, and ``source``, are not written."""
    pts = path.suffix.lower() == ".pts"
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


def count_lines(text: str) -> int:
    """Lines of ``text`` as np.loadtxt splits them (on newlines; a last line without one counts)."""
    return text.count("\n") + (bool(text) and not text.endswith("\n"))


class TextParseError(InputError):
    """numpy refused a text table in which `scan_text_lines` finds no bad line: the message
    is numpy's (a number float() reads and numpy does not, a carriage return inside a line)."""


def parse_text_table(
    path: Path,
    text: str,
    *,
    skiprows: int = 0,
    max_rows: int | None = None,
    comments: tuple[str, ...] | None = TEXT_COMMENTS,
    line_offset: int = 0,
    n_columns: int | None = None,
    row_offset: int = 0,
) -> np.ndarray:
    """Parse whitespace-separated numbers into (R, C) float64, fast (np.loadtxt).

    text: the lines after the first ``line_offset`` lines of the file (for line numbers).
    On a bad row, re-scan line by line (`scan_text_lines`) to raise an InputError naming
    the line number; a TextParseError when the scan finds none.
    ``max_rows`` is capped at the lines there are (np.loadtxt allocates it up front).
    For one block of a file's lines: ``n_columns``, the values per line of the lines before
    it (a block of another width is an error at its first line, as in the whole file), and
    ``row_offset``, the rows before it (for numpy's row numbers in a message).
    """
    if max_rows is not None:
        max_rows = min(max_rows, count_lines(text))
    scan = {"skiprows": skiprows, "max_rows": max_rows, "comments": comments, "line_offset": line_offset}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": caller checks
            table = np.loadtxt(
                io.StringIO(text), dtype=np.float64, comments=comments, skiprows=skiprows, max_rows=max_rows, ndmin=2
            )
    except ValueError as exc:
        scan_text_lines(path, text, **scan, n_columns=n_columns)
        # numpy numbers the rows from 0 (1 for a changed column count) in its own text
        detail = re.sub(r"\bat row (\d+)", lambda m: f"at row {int(m[1]) + row_offset}", str(exc))
        raise TextParseError(f"point file {path} could not be parsed ({detail}); check it is a point file") from exc
    if n_columns is not None and table.size and table.shape[1] != n_columns:
        scan_text_lines(path, text, **scan, n_columns=n_columns)
        # the scan splits lines as numpy does, so it has raised; this is the backstop
        raise InputError(
            f"point file {path} has lines of {table.shape[1]} values after line {line_offset} but earlier lines "
            f"have {n_columns}; give every point the same columns"
        )
    return table


def scan_text_lines(
    path: Path,
    text: str,
    *,
    skiprows: int = 0,
    max_rows: int | None = None,
    comments: tuple[str, ...] | None = TEXT_COMMENTS,
    line_offset: int = 0,
    n_columns: int | None = None,
) -> tuple[int | None, int]:
    """Slow reference scan behind `parse_text_table`: raise InputError at the first bad line
    (a token that is not a number, or another count of values than the lines before);
    returns (values per line or None, rows) when there is none. Arguments as for
    `parse_text_table` (``n_columns``: the values per line of the lines before ``text``)."""
    n_rows = 0
    for number, line in enumerate(text.split("\n"), start=line_offset + 1):
        if number <= line_offset + skiprows:
            continue
        if max_rows is not None and n_rows >= max_rows:
            break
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
    return n_columns, n_rows
