"""XYZ, TXT and PTS: whitespace- or comma-separated numbers, one point per line.

`parse_text_table` is also what the ascii bodies of PLY and PCD files are parsed with.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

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
    text = data.decode("utf-8", errors="replace")
    if "," in text:
        text = text.replace(",", " ")
    is_pts = path.suffix.lower() == ".pts"
    skip, count = 0, None
    if is_pts:
        skip, count = _find_pts_count(text)
    table = parse_text_table(path, text, skiprows=skip)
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
    columns: Columns = {axis: (table[:, i], f8) for i, axis in enumerate("xyz")}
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
        # ASCII digits only (str.isdigit takes '²', which int() refuses), and no more than
        # any count can have: a longer run of digits is a number for the table parser.
        if stripped.isascii() and stripped.isdigit() and len(stripped) <= 18:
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


def parse_text_table(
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
    ``max_rows`` is capped at the lines there are (np.loadtxt allocates it up front).
    """
    if max_rows is not None:
        max_rows = min(max_rows, count_lines(text))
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
    """Slow reference scan behind `parse_text_table`: raise InputError at the first bad line."""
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
