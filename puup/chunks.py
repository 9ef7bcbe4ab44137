"""Out-of-core upsampling: a grid of chunks with halos, each chunk one task (in-process or on Dask).

The flow, for a cloud of any size:

1. `build_index`: one streaming read of the input (LAS/LAZ through laspy's chunk iterator,
   XYZ/TXT/PTS, PCD and PLY through `puup.io.stream`; the rest is read whole once, see
   below) into a staging table, then two passes over it that sort the points by grid
   cell into ``index.npy`` (a structured table: x y z float64 and the attributes) with
   the row offsets of every cell. Peak memory: one block of ``CHUNK_READ_POINTS`` rows.
2. `plan_chunks`: one chunk per non-empty cell. The grid is in the scan's own units
   (metres for a georeferenced scan), aligned to multiples of the chunk size, over XY for
   LiDAR-like clouds (LAS/LAZ input, or a z extent at most CHUNK_FLAT_RATIO of the larger
   xy extent) and over XYZ otherwise. The outermost cells reach to infinity, so every
   point of space lies in exactly one cell.
3. `run_chunk` (the task): a pure function of its `ChunkSpec` (the index, the chunk's
   rows and halo box, the buffer, the model file, the seed and the options). It reads the
   chunk's core and the halo (the neighbouring cells' points within ``buffer`` of the
   core), runs `puup.pipeline.upsample_points` on them, keeps the new points whose
   nearest input point lies in the core, and writes them as an atomic part file in the
   output's format (through `puup.io.write_points`), returning (chunk id, count, sha256).
4. `merge_parts`: one streaming pass that joins the part files, in chunk-id order, into
   the output (PLY: one header and the parts' records; LAS/LAZ: the parts' point records
   through laspy's writer; XYZ/TXT/PTS: the parts' lines; PCD: read whole, see below).

Ownership: a new point belongs to the chunk whose core holds its nearest input point, so
the cores partition space by the input's Voronoi cells and every new point is kept by
exactly one chunk. The output therefore has about ``rate x N`` points (each chunk's own
share), not exactly ``round(rate x N)`` as a whole-cloud run.

Determinism: the index order, every task and the merge order depend only on the input and
the arguments, so the output is bit-identical for any number of workers, in any order,
and after a resume (onnxruntime and OpenVINO each give the same bits for any thread count).

Resume: the work folder ``OUTPUT.parts/`` beside the output holds the index, the part
files and ``manifest.json`` (the arguments, the input's size and mtime, and per finished
chunk its point count and sha256). A rerun with the same arguments skips the finished
chunks; an input changed since, or other arguments, is an error. The folder is removed
once the output is written.

Memory limits that remain: PCD binary_compressed (one LZF stream), binary PLY with list
properties in or before the vertex element (a mesh with its faces first, say) and PLY
with a header longer than PLY_HEADER_LIMIT are read whole once while the index is built.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import math
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from puup import __version__, defaults
from puup.errors import InputError, PuupError
from puup.io import atomic_output, point_format, read_points, write_points
from puup.io.stream import read_blocks, stream_points

# Format of manifest.json and index.json; a work folder of another version is not resumed.
WORK_FORMAT_VERSION = 1
# Arguments the manifest gained after WORK_FORMAT_VERSION 1, each with the value a run that did
# not record it ran with, so a work folder of an earlier puup still resumes.
# (A run from before the tiling was recorded cut every chunk into balls: the cell tiling did not exist.)
LATER_ARGUMENTS = {"noisy_model": None, "tiling": "balls"}
MANIFEST_NAME = "manifest.json"
INDEX_NAME = "index.bin"
INDEX_META_NAME = "index.json"
OFFSETS_NAME = "offsets.npy"
STAGING_NAME = "staging.bin"

# Index table columns per attribute (the names and dtypes puup.io.read_points returns).
_ATTRIBUTE_FIELDS = {
    "normals": (("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")),
    "colors": (("red", "u1"), ("green", "u1"), ("blue", "u1")),
    "intensity": (("intensity", "<f4"),),
}
_XYZ_FIELDS = (("x", "<f8"), ("y", "<f8"), ("z", "<f8"))


# ----------------------------------------------------------------------------------------
# Grid and chunk plan
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grid:
    """A regular grid over the first ``len(shape)`` axes (2: XY, 3: XYZ).

    origin: per gridded axis, a multiple of ``size`` at or below the cloud's minimum;
    size: cell edge in the cloud's units; shape: cells per gridded axis.
    """

    origin: tuple[float, ...]
    size: float
    shape: tuple[int, ...]

    @property
    def axes(self) -> int:
        return len(self.shape)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    def cell_of(self, points: np.ndarray) -> np.ndarray:
        """Linear cell id (C order) of each of ``points (N, 3)``: (N,) int64.

        Points beyond the outermost cells belong to them (the edge cells are unbounded)."""
        k = self.axes
        steps = np.floor((points[:, :k] - np.asarray(self.origin)) / self.size)
        idx = np.clip(steps, 0, np.asarray(self.shape) - 1).astype(np.int64)
        return np.ravel_multi_index(tuple(idx.T), self.shape)

    def core_bounds(self, cell: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of a cell's core per gridded axis, with -inf/+inf on the grid's outer faces."""
        c = np.asarray(cell, dtype=np.float64)
        lo = np.asarray(self.origin) + c * self.size
        hi = lo + self.size
        lo[c == 0] = -np.inf
        hi[c == np.asarray(self.shape) - 1] = np.inf
        return lo, hi


def choose_axes(bounds: np.ndarray, *, is_las: bool) -> int:
    """2 (chunks over XY) for LiDAR-like clouds, 3 (XYZ) otherwise.

    bounds: (2, 3) float64 min and max corners. LAS/LAZ input is taken as airborne or
    terrestrial LiDAR; any other cloud whose z extent is at most CHUNK_FLAT_RATIO of its
    larger xy extent is too.
    """
    if is_las:
        return 2
    with np.errstate(over="ignore"):
        extent = bounds[1] - bounds[0]
    return 2 if extent[2] <= defaults.CHUNK_FLAT_RATIO * max(extent[0], extent[1]) else 3


# Mantissas of the default chunk sizes: round coordinates, at most 1.33x apart.
_NICE_MANTISSAS = (1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)


def _round_nice(value: float) -> float:
    """The nearest (in ratio) of 1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8 x 10^k to ``value`` (> 0):
    chunks on round coordinates, within 1.15x of the size asked for."""
    exponent = math.floor(math.log10(value))
    candidates = [m * 10.0**exponent for m in _NICE_MANTISSAS]
    return float(min(candidates, key=lambda c: abs(math.log(c / value))))


def default_chunk_size(bounds: np.ndarray, n_points: int, axes: int) -> float:
    """Cell edge for about CHUNK_TARGET_POINTS input points per chunk, rounded by `_round_nice`.

    A scan is a surface, so a cell of edge S holds about N S^2 / L^2 points, L the
    geometric mean of the two largest extents (the xy extents for XY chunks). An irregular
    footprint only makes chunks smaller than the target.
    """
    with np.errstate(over="ignore"):
        extent = np.sort((bounds[1] - bounds[0])[:3] if axes == 3 else (bounds[1] - bounds[0])[:2])[::-1]
    _check_extent(extent)
    span = math.sqrt(max(extent[0], 1e-12)) * math.sqrt(max(extent[1], extent[0] * 1e-6, 1e-12))  # no overflow near 1e308
    size = span * math.sqrt(min(1.0, defaults.CHUNK_TARGET_POINTS / max(n_points, 1)))
    return _round_nice(size)


def make_grid(bounds: np.ndarray, size: float, axes: int) -> Grid:
    """The grid of cells of edge ``size`` over the first ``axes`` axes of ``bounds (2, 3)``."""
    if not size > 0 or not math.isfinite(size):
        raise InputError(f"--chunk-size must be a number > 0, got {size:g}")
    lo, hi = bounds[0][:axes], bounds[1][:axes]
    with np.errstate(over="ignore", invalid="ignore"):
        _check_extent(hi - lo)
        origin = np.floor(lo / size) * size
        cells = np.floor((hi - origin) / size) + 1  # float: inf for a tiny size, not an int overflow
        total = float(np.prod(cells))
    if not total <= defaults.CHUNK_MAX_CELLS:
        raise InputError(
            f"--chunk-size {size:g} cuts the cloud's extent into {f'{total:,.4g}' if math.isfinite(total) else 'over 1e308'} cells, more than "
            f"{defaults.CHUNK_MAX_CELLS:,}; the size is in the cloud's own units: use a larger --chunk-size"
        )
    return Grid(tuple(float(v) for v in origin), float(size), tuple(int(v) for v in cells))


def _check_extent(extent: np.ndarray) -> None:
    """InputError when the cloud's extent overflows float64 (coordinates near +-1e308)."""
    if not np.isfinite(extent).all():
        raise InputError(
            "the cloud's coordinates span more than float64 can hold (values near 1e308); "
            "check the file's coordinates and their scale"
        )


@dataclass(frozen=True)
class UpsampleOptions:
    """What `upsample_points` is asked for in every chunk (see its docstring), and the
    inference settings: threads and device, which do not change the output, and the engine
    (puup.model.Model), which changes it within defaults.ENGINE_TOLERANCE and so is part of
    the resume manifest's arguments, as is the precision (None: the file's own; "bf16": mixed).
    noisy_model: the file of the noise-trained model a chunk whose own input is noisy runs
    on its first pass (upsample_points' noisy_model; None: never), part of the manifest's
    arguments like the model; each worker loads it at its first noisy chunk. tiling: how each
    pass of each chunk cuts it into patches (upsample_points' tiling: under "auto" a chunk of
    defaults.CELL_MIN_POINTS points or more, halo included, runs cells), part of the manifest's
    arguments."""

    rate: float | None = None
    iters: int | None = None
    seed: int = defaults.SEED
    refine: bool = True
    spread: int = defaults.SPREAD_ITERS
    # each chunk estimates its own input's noise under "auto" (see the note in docs/usage.md)
    denoise: str | int = "auto"
    xyz_only: bool = False
    threads: int | None = None
    device: str = "cpu"
    engine: str = defaults.ENGINES[0]
    precision: str | None = None
    noisy_model: str | None = None
    tiling: str = "auto"


@dataclass(frozen=True)
class ChunkSpec:
    """Everything one task needs; a task is a pure function of it.

    index_path, index_fields: the cell-sorted table built from the input (`build_index`)
    and its record layout ((name, dtype) pairs);
    core_rows: (start, stop) rows of the chunk's own cell in it; halo_rows: the rows of the
    neighbouring cells, of which the task keeps those inside the halo box ``halo_lo <= p <
    halo_hi`` on the gridded axes (the core grown by ``buffer``); part_path: the part file
    to write (its extension picks the format); out_source: `PointCloud.source` for LAS output.
    """

    chunk_id: int
    cell: tuple[int, ...]
    index_path: str
    index_fields: tuple[tuple[str, str], ...]
    core_rows: tuple[int, int]
    halo_rows: tuple[tuple[int, int], ...]
    halo_lo: tuple[float, ...]
    halo_hi: tuple[float, ...]
    buffer: float
    model_path: str
    part_path: str
    options: UpsampleOptions
    out_source: dict | None = None


class ChunkResult(NamedTuple):
    """What a task reports: the part's point count and sha256 (of the file's bytes), the
    input points it saw (core, and core + halo), its seconds (total and writing the part),
    the peak resident memory of the process that ran it, read by that process itself, and
    whether its first pass ran the noisy model (UpsampleOptions.noisy_model)."""

    chunk_id: int
    count: int
    sha256: str
    n_core: int
    n_loaded: int
    seconds: float
    write_s: float
    peak_rss_mib: float
    worker: str
    note: str = ""
    noisy: bool = False


def plan_chunks(
    index: PointIndex, *, buffer: float, model_path: str | Path, options: UpsampleOptions, work_dir: Path,
    part_suffix: str, out_source: dict | None = None,
) -> list[ChunkSpec]:
    """One `ChunkSpec` per non-empty cell of ``index``, in chunk-id (= linear cell) order."""
    grid = index.grid
    if not buffer > 0 or not math.isfinite(buffer):
        raise InputError(f"--buffer must be a number > 0, got {buffer:g}")
    if buffer > grid.size:
        raise InputError(
            f"--buffer {buffer:g} is larger than --chunk-size {grid.size:g}; a halo may reach only into the "
            "neighbouring chunks: use a larger --chunk-size or a smaller --buffer"
        )
    counts = np.diff(index.offsets)
    specs = []
    for chunk_id, cell_id in enumerate(np.flatnonzero(counts)):
        cell = tuple(int(v) for v in np.unravel_index(cell_id, grid.shape))
        lo, hi = grid.core_bounds(cell)
        ranges = []
        for other in _neighbour_cells(cell, grid.shape):
            if other != cell_id and counts[other]:
                ranges.append((int(index.offsets[other]), int(index.offsets[other + 1])))
        specs.append(ChunkSpec(
            chunk_id=chunk_id, cell=cell, index_path=str(index.table_path),
            index_fields=tuple((name, index.dtype[name].str) for name in index.dtype.names),
            core_rows=(int(index.offsets[cell_id]), int(index.offsets[cell_id + 1])), halo_rows=tuple(ranges),
            halo_lo=tuple(float(v) for v in lo - buffer), halo_hi=tuple(float(v) for v in hi + buffer),
            buffer=float(buffer), model_path=str(model_path), part_path=str(work_dir / f"part-{chunk_id:06d}{part_suffix}"),
            options=options, out_source=out_source,
        ))  # fmt: skip
    return specs


def _neighbour_cells(cell: tuple[int, ...], shape: tuple[int, ...]) -> list[int]:
    """Linear ids of the cells at most one step from ``cell`` (itself included), ascending."""
    ranges = [range(max(c - 1, 0), min(c + 2, n)) for c, n in zip(cell, shape)]
    mesh = np.meshgrid(*ranges, indexing="ij")
    return sorted(int(v) for v in np.ravel_multi_index(tuple(m.ravel() for m in mesh), shape))


# ----------------------------------------------------------------------------------------
# The index: one streaming read of the input, sorted by cell
# ----------------------------------------------------------------------------------------


@dataclass
class PointIndex:
    """The input, sorted by grid cell, on disk.

    table_path: ``index.bin``, raw structured (N,) records (x y z float64, then the
    attribute columns of `_ATTRIBUTE_FIELDS`: see `dtype`); offsets: (n_cells + 1,) int64, cell c's rows are
    ``offsets[c]:offsets[c + 1]``; bounds: (2, 3) float64 min and max corners;
    source: `PointCloud.source` of a LAS/LAZ input (scale, offset, point format, VLRs).
    """

    table_path: Path
    grid: Grid
    offsets: np.ndarray
    n_points: int
    n_dropped: int
    bounds: np.ndarray
    attributes: tuple[str, ...]
    source: dict | None
    axes_reason: str
    seconds: float = 0.0

    @property
    def dtype(self) -> np.dtype:
        return _table_dtype(self.attributes)

    def table(self) -> np.ndarray:
        """The whole table, read into memory (for small indexes: tasks read `rows`)."""
        return read_rows(self.table_path, self.dtype, 0, self.n_points)

    def rows(self, cell_id: int) -> np.ndarray:
        """Cell ``cell_id``'s rows, read into memory (`read_rows`)."""
        return read_rows(self.table_path, self.dtype, int(self.offsets[cell_id]), int(self.offsets[cell_id + 1]))


def read_rows(path: str | Path, dtype: np.dtype, start: int, stop: int) -> np.ndarray:
    """Records ``start:stop`` of a raw table of ``dtype``, by one plain read: unlike rows
    copied out of a memory map, the file's pages do not count in this process's resident
    set (its peak memory is what it keeps, not what it read)."""
    count = stop - start
    if count <= 0:
        return np.empty(0, dtype)
    with open(path, "rb") as file:
        file.seek(start * dtype.itemsize)
        rows = np.fromfile(file, dtype=dtype, count=count)
    if len(rows) != count:
        raise PuupError(f"{path} ended after {start + len(rows):,} of {stop:,} records; delete its work folder and run again")
    return rows


def _table_dtype(attributes) -> np.dtype:
    fields = list(_XYZ_FIELDS)
    for name in _ATTRIBUTE_FIELDS:
        if name in attributes:
            fields += _ATTRIBUTE_FIELDS[name]
    return np.dtype(fields)


def _cloud_to_table(points: np.ndarray, attributes: dict[str, np.ndarray], dtype: np.dtype) -> np.ndarray:
    """points (N, 3) float64 and read_points attributes -> a structured (N,) table of ``dtype``."""
    table = np.empty(len(points), dtype)
    for i, (name, _) in enumerate(_XYZ_FIELDS):
        table[name] = points[:, i]
    for key, columns in _ATTRIBUTE_FIELDS.items():
        if columns[0][0] in dtype.names:
            values = attributes[key]
            for i, (name, _) in enumerate(columns):
                table[name] = values if values.ndim == 1 else values[:, i]
    return table


def table_points(table: np.ndarray) -> np.ndarray:
    """x y z of a structured table: (N, 3) float64."""
    return np.stack([np.asarray(table[name], dtype=np.float64) for name, _ in _XYZ_FIELDS], axis=1)


def table_attributes(table: np.ndarray) -> dict[str, np.ndarray]:
    """The read_points attributes of a structured table (colors (N, 3) uint8, ...)."""
    out = {}
    for key, columns in _ATTRIBUTE_FIELDS.items():
        if columns[0][0] in table.dtype.names:
            if len(columns) == 1:
                out[key] = np.asarray(table[columns[0][0]])
            else:
                out[key] = np.stack([np.asarray(table[name]) for name, _ in columns], axis=1)
    return out


class _Staging:
    """Appends blocks of points to a raw table file, tracking count, bounds and the
    largest uint16 colour (for `_las_colour_shift`)."""

    def __init__(self, path: Path):
        self.path = path
        self.file = open(path, "wb")
        self.dtype: np.dtype | None = None
        self.n = 0
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)
        self.colour_peak = 0

    def add(self, table: np.ndarray) -> None:
        if self.dtype is None:
            self.dtype = table.dtype
        elif table.dtype != self.dtype:
            raise PuupError(f"internal: staging block dtype {table.dtype} != {self.dtype}")
        if len(table) == 0:
            return
        points = table_points(table)
        self.lo = np.minimum(self.lo, points.min(axis=0))
        self.hi = np.maximum(self.hi, points.max(axis=0))
        if "red" in table.dtype.names and table.dtype["red"] == np.uint16:
            self.colour_peak = max(self.colour_peak, *(int(table[c].max()) for c in ("red", "green", "blue")))
        self.file.write(table.tobytes())
        self.n += len(table)


def _stage_las(path: Path, staging: _Staging) -> tuple[int, dict]:
    """Stream a LAS/LAZ file into ``staging`` (colours as stored, uint16); returns
    (rows, source). Colours are turned into uint8 later, by the rule of read_points over
    the whole file (see `_las_colour_shift`)."""
    try:
        import laspy
    except ImportError:
        _raise_read_error(path, "laspy is not installed")
    if path.suffix.lower() == ".laz" and not laspy.LazBackend.detect_available():
        _raise_read_error(path, "no LAZ backend")
    from puup.io.las import check_las_sizes

    check_las_sizes(path)  # every size the header declares against the bytes there are, before laspy allocates
    try:
        with laspy.open(path) as reader:
            header = reader.header
            declared = header.point_count
            if declared == 0:
                _raise_read_error(path, "no points")
            names = set(header.point_format.dimension_names)
            has_rgb = {"red", "green", "blue"} <= names
            fields = list(_XYZ_FIELDS) + ([("red", "<u2"), ("green", "<u2"), ("blue", "<u2")] if has_rgb else [])
            fields.append(("intensity", "<f4"))
            dtype = np.dtype(fields)
            source = _las_source(path, reader, laspy)
            read = 0
            for chunk in reader.chunk_iterator(defaults.CHUNK_READ_POINTS):
                table = np.empty(len(chunk), dtype)
                table["x"], table["y"], table["z"] = np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)
                table["intensity"] = np.asarray(chunk.intensity, dtype=np.float32)
                if has_rgb:
                    table["red"], table["green"], table["blue"] = chunk.red, chunk.green, chunk.blue
                staging.add(table)
                read += len(chunk)
                del table, chunk  # not held while laspy reads the next block
    except InputError:
        raise
    except (laspy.LaspyException, ValueError, EOFError, OSError, RuntimeError) as exc:
        _raise_read_error(path, str(exc))
    if read < declared:
        raise InputError(
            f"LAS file {path} is truncated: its header declares {declared:,} points but only {read:,} follow; re-export the file"
        )
    return read, source


def _raise_read_error(path: Path, detail: str) -> None:
    """Raise read_points' one-line InputError for a file the streaming reader could not
    read (read_points names the problem: missing package, no points, corrupt data)."""
    read_points(path)
    raise InputError(f"point file {path} could not be read in chunks ({detail[:160]}); re-export it")


def _las_source(path: Path, reader, laspy) -> dict:
    """`PointCloud.source` of a LAS/LAZ file without reading its points: read_points of a
    one-point copy, so scale, offset, version, point format and VLRs follow puup.io's rules."""
    import copy

    first = reader.read_points(1)
    reader.seek(0)
    las = laspy.LasData(copy.deepcopy(reader.header), points=first)
    with tempfile.TemporaryDirectory() as tmp:
        one = Path(tmp) / "header.las"
        las.write(str(one), do_compress=False)
        return dict(read_points(one).source or {})


def _las_colour_shift(peak: int) -> int:
    """Bits to shift uint16 LAS colours by to get uint8, given the file's largest value:
    puup.io.read_points keeps values 0..255 as they are (8-bit writers) and takes the high
    byte otherwise; the choice is made over the whole file, as read_points makes it."""
    return 8 if peak > 255 else 0


def _stage_blocks(blocks: Iterator, staging: _Staging) -> tuple[int, int]:
    """Stage the blocks of `puup.io.stream.stream_points`; returns (rows, rows dropped)."""
    rows = dropped = 0
    with contextlib.closing(blocks):  # on an error here too, the reader's scratch files go at once
        for cloud in blocks:
            dropped += cloud.n_dropped
            if len(cloud.points):
                staging.add(_cloud_to_table(cloud.points, cloud.attributes, _table_dtype(cloud.attributes)))
                rows += len(cloud.points)
    return rows, dropped


def _stage_whole(path: Path, staging: _Staging) -> tuple[int, int]:
    """Inputs without a streaming reader (PCD binary_compressed; binary PLY with list
    properties in or before the vertex element; PLY whose header is longer than
    PLY_HEADER_LIMIT): read_points once (memory then depends on the input)."""
    cloud = read_points(path)
    staging.add(_cloud_to_table(cloud.points, cloud.attributes, _table_dtype(cloud.attributes)))
    return len(cloud.points), cloud.n_dropped


def build_index(
    path: str | Path, work_dir: str | Path, *, chunk_size: float | None = None, axes: int | None = None,
) -> PointIndex:
    """Read ``path`` once and write it, sorted by grid cell, into ``work_dir``.

    chunk_size: cell edge in the cloud's units [default: `default_chunk_size`];
    axes: 2 (XY) or 3 (XYZ) [default: `choose_axes`]. Peak memory is one block of
    CHUNK_READ_POINTS rows (or lines) plus the (n_cells,) offsets, except for the inputs
    `_stage_whole` reads. Writes index.npy, offsets.npy and index.json (last: its presence
    marks a complete index). Raises InputError for bad files and values.
    """
    t0 = time.perf_counter()
    path, work_dir = Path(path), Path(work_dir)
    if chunk_size is not None and not (chunk_size > 0 and math.isfinite(chunk_size)):
        raise InputError(f"--chunk-size must be a number > 0, got {chunk_size:g}")
    if axes not in (None, 2, 3):
        raise ValueError(f"axes must be 2 (XY) or 3 (XYZ), got {axes!r}")
    fmt = point_format(path)
    if not path.is_file():
        read_points(path)  # raises the one-line error for a missing file or a directory
    staging_path = work_dir / STAGING_NAME
    staging = _Staging(staging_path)
    source, dropped = None, 0
    try:
        if fmt == "las":
            _, source = _stage_las(path, staging)
        elif (blocks := stream_points(path, work_dir)) is not None:
            _, dropped = _stage_blocks(blocks, staging)
        else:
            _, dropped = _stage_whole(path, staging)
        staging.file.close()
        if staging.n == 0 or staging.dtype is None:
            raise InputError(f"point file {path} has no points; give a file with points")
        bounds = np.stack([staging.lo, staging.hi])
        if axes is None:
            axes = choose_axes(bounds, is_las=fmt == "las")
            reason = "LAS input" if fmt == "las" else ("z extent small" if axes == 2 else "z extent not small")
        else:
            reason = "asked for"
        size = chunk_size if chunk_size is not None else default_chunk_size(bounds, staging.n, axes)
        grid = make_grid(bounds, size, axes)
        in_dtype = staging.dtype
        shift = _las_colour_shift(staging.colour_peak) if "red" in in_dtype.names and in_dtype["red"] == np.uint16 else None
        attributes = tuple(k for k, cols in _ATTRIBUTE_FIELDS.items() if cols[0][0] in in_dtype.names)
        out_dtype = _table_dtype(attributes)
        if source is not None and shift is not None:
            source["las_color_depth"] = 16 if shift else 8
        offsets = _sort_by_cell(staging_path, in_dtype, staging.n, grid, work_dir / INDEX_NAME, out_dtype, shift)
    finally:
        if not staging.file.closed:
            staging.file.close()
        with contextlib.suppress(FileNotFoundError):
            staging_path.unlink()
    np.save(work_dir / OFFSETS_NAME, offsets)
    index = PointIndex(
        work_dir / INDEX_NAME, grid, offsets, int(offsets[-1]), dropped, bounds, attributes, source, reason,
        time.perf_counter() - t0,
    )
    _write_json(work_dir / INDEX_META_NAME, _index_meta(index))
    return index


def _sort_by_cell(
    staging: Path, in_dtype: np.dtype, n: int, grid: Grid, out: Path, dtype: np.dtype, colour_shift: int | None
) -> np.ndarray:
    """Two passes over the ``n`` staged rows: count per cell, then write each block's rows,
    grouped by cell, at their cells' places in ``out`` (raw records of ``dtype``; input
    order kept within a cell; uint16 colours shifted to uint8). Returns the offsets."""
    counts = np.zeros(grid.n_cells, np.int64)
    for rows in read_blocks(staging, in_dtype, n):
        counts += np.bincount(grid.cell_of(table_points(rows)), minlength=grid.n_cells)
        del rows
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    cursor = offsets[:-1].copy()
    with open(out, "wb") as file:
        file.truncate(n * dtype.itemsize)
        for rows in read_blocks(staging, in_dtype, n):
            cells = grid.cell_of(table_points(rows))
            order = np.argsort(cells, kind="stable")
            uniq, first, count = np.unique(cells[order], return_index=True, return_counts=True)
            converted = np.empty(len(rows), dtype)
            for name in dtype.names:
                values = rows[name][order]
                if colour_shift is not None and name in ("red", "green", "blue"):
                    values = (values >> colour_shift).astype(np.uint8)
                converted[name] = values
            data = converted.tobytes()
            size = dtype.itemsize
            view = memoryview(data)  # slices of a memoryview are not copies
            for cell, lo, k in zip(uniq.tolist(), first.tolist(), count.tolist()):
                os.pwrite(file.fileno(), view[lo * size : (lo + k) * size], int(cursor[cell]) * size)
            cursor[uniq] += count
            # the next block is read while these would still be held: free them first
            del rows, cells, order, converted, data, view, values
    return offsets


def _encode_source(source: dict | None) -> dict | None:
    """PointCloud.source -> JSON (the VLR payloads as base64)."""
    if source is None:
        return None
    out = dict(source)
    for key in ("las_vlrs", "las_evlrs"):
        if key in out:
            out[key] = [[u, r, d, base64.b64encode(b).decode("ascii")] for u, r, d, b in out[key]]
    return out


def _decode_source(data: dict | None) -> dict | None:
    if data is None:
        return None
    out = dict(data)
    for key in ("las_vlrs", "las_evlrs"):
        if key in out:
            out[key] = [(u, int(r), d, base64.b64decode(b)) for u, r, d, b in out[key]]
    return out


def _index_meta(index: PointIndex) -> dict:
    return {
        "puup_chunks_version": WORK_FORMAT_VERSION,
        "grid": {"origin": list(index.grid.origin), "size": index.grid.size, "shape": list(index.grid.shape)},
        "n_points": index.n_points, "n_dropped": index.n_dropped, "bounds": index.bounds.tolist(),
        "attributes": list(index.attributes), "source": _encode_source(index.source), "axes_reason": index.axes_reason,
        "dtype": np.lib.format.dtype_to_descr(index.dtype),
        "seconds": index.seconds,
    }  # fmt: skip


def load_index(work_dir: str | Path) -> PointIndex | None:
    """The complete index in ``work_dir``, or None when there is none (or it is unfinished)."""
    work_dir = Path(work_dir)
    meta_path = work_dir / INDEX_META_NAME
    if not meta_path.is_file() or not (work_dir / INDEX_NAME).is_file():
        return None
    meta = json.loads(meta_path.read_text())
    if meta.get("puup_chunks_version") != WORK_FORMAT_VERSION:
        return None
    grid = Grid(tuple(meta["grid"]["origin"]), float(meta["grid"]["size"]), tuple(meta["grid"]["shape"]))
    return PointIndex(
        work_dir / INDEX_NAME, grid, np.load(work_dir / OFFSETS_NAME), meta["n_points"], meta["n_dropped"],
        np.asarray(meta["bounds"]), tuple(meta["attributes"]), _decode_source(meta["source"]), meta["axes_reason"],
        meta["seconds"],
    )


def estimate_patch_radius(index: PointIndex, patch_size: int) -> float:
    """Median distance from a point to its ``patch_size``-th nearest neighbour: the radius
    of one network patch at the cloud's density, in the cloud's units.

    Measured on CHUNK_RADIUS_POINTS points of each of up to CHUNK_RADIUS_CELLS cells
    (evenly spread over the non-empty cells), against the points of their cell and its
    neighbours. Exact but frugal: the distances within the cell alone bound the true ones
    from above, so of the neighbour cells only the points that near the cell are kept (read
    one cell at a time): memory is about one cell, not nine. Raises InputError when no such
    neighbourhood holds a patch's worth of points.
    """
    from scipy.spatial import cKDTree

    counts = np.diff(index.offsets)
    cells = np.flatnonzero(counts)
    picks = cells[np.unique(np.linspace(0, len(cells) - 1, min(len(cells), defaults.CHUNK_RADIUS_CELLS)).astype(int))]
    k = index.grid.axes
    radii = []
    for cell_id in picks:
        cell = tuple(int(v) for v in np.unravel_index(cell_id, index.grid.shape))
        around = [c for c in _neighbour_cells(cell, index.grid.shape) if c != cell_id and counts[c]]
        if counts[cell_id] + counts[around].sum() <= patch_size:
            continue
        own = table_points(index.rows(cell_id))
        queries = own[:: max(1, len(own) // defaults.CHUNK_RADIUS_POINTS)]
        reach = np.inf
        if len(own) > patch_size:  # an upper bound on every query's distance
            reach = float(cKDTree(own).query(queries, k=patch_size + 1)[0][:, -1].max())
        lo, hi = index.grid.core_bounds(cell)
        near = [own]
        for other in around:
            points = table_points(index.rows(other))
            near.append(points[np.all((points[:, :k] >= lo - reach) & (points[:, :k] <= hi + reach), axis=1)])
            del points
        dist, _ = cKDTree(np.concatenate(near)).query(queries, k=patch_size + 1)
        radii.append(dist[:, -1])
        del near, own
    if not radii:
        raise InputError(
            f"--chunk-size {index.grid.size:g} is too small for this cloud: no chunk with its neighbours holds "
            f"{patch_size} points (one patch of the model); use a larger --chunk-size"
        )
    return float(np.median(np.concatenate(radii)))


# ----------------------------------------------------------------------------------------
# The task
# ----------------------------------------------------------------------------------------

# Models already loaded by this process (a worker runs many chunks): (path, threads, device, engine, precision) -> Model.
_MODELS: dict[tuple[str, int | None, str, str, str | None], Any] = {}


def _model(path: str, threads: int | None, device: str, engine: str, precision: str | None = None):
    from puup.model import Model

    key = (path, threads, device, engine, precision)
    if key not in _MODELS:
        _MODELS[key] = Model(path, threads=threads, device=device, engine=engine, precision=precision)
    return _MODELS[key]


def peak_rss_mib() -> float:
    """This process's peak resident set in MiB (VmHWM on Linux, ru_maxrss elsewhere)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def load_chunk(spec: ChunkSpec) -> tuple[np.ndarray, np.ndarray]:
    """The chunk's input rows (a structured table: core first, then the halo in cell order)
    and ``is_core (M,) bool``."""
    dtype = np.dtype(list(spec.index_fields))
    core = read_rows(spec.index_path, dtype, *spec.core_rows)
    pieces = [core]
    lo, hi = np.asarray(spec.halo_lo), np.asarray(spec.halo_hi)
    k = len(spec.cell)
    for start, stop in spec.halo_rows:
        rows = read_rows(spec.index_path, dtype, start, stop)
        coords = table_points(rows)[:, :k]
        pieces.append(rows[np.all((coords >= lo) & (coords < hi), axis=1)])
        del rows, coords
    is_core = np.zeros(sum(len(p) for p in pieces), bool)
    is_core[: len(core)] = True
    return np.concatenate(pieces), is_core


def run_chunk(spec: ChunkSpec) -> ChunkResult:
    """Upsample one chunk with its halo and write the new points its core owns (module docstring).

    A chunk whose core + halo cannot be upsampled (fewer than MIN_POINTS points, or all at
    one place) writes an empty part and says why in ``note``. The part file is written to a
    temporary name and renamed, so a killed task leaves no partial part.
    """
    from scipy.spatial import cKDTree

    from puup.pipeline import upsample_points

    t0 = time.perf_counter()
    opts = spec.options
    rows, is_core = load_chunk(spec)
    points = table_points(rows)
    model = _model(spec.model_path, opts.threads, opts.device, opts.engine, opts.precision)
    noisy_model = None
    if opts.noisy_model is not None:  # loaded (once per process) only when a chunk's input is noisy

        def noisy_model():
            return _model(opts.noisy_model, opts.threads, opts.device, opts.engine, opts.precision)

    note, noisy = "", False
    try:
        result = upsample_points(
            points, model, rate=opts.rate, iters=opts.iters, seed=opts.seed, refine=opts.refine, spread=opts.spread,
            denoise=opts.denoise, noisy_model=noisy_model, tiling=opts.tiling,
        )
        new, noisy = result.points, result.noisy
    except InputError as exc:  # the options and the noisy model were checked before: the chunk itself cannot be upsampled
        new, note = np.empty((0, 3)), f"not upsampled: {exc}"
    nearest = cKDTree(points).query(new, k=1, workers=opts.threads or -1)[1] if len(new) else np.empty(0, np.int64)
    keep = is_core[nearest]
    kept, owner = new[keep], nearest[keep]
    t_write = time.perf_counter()
    part = Path(spec.part_path)
    if len(kept):
        attributes = {} if opts.xyz_only else {k: v[owner] for k, v in table_attributes(rows).items()}
        write_points(part, kept, attributes=attributes, source=spec.out_source, force=True)
    else:
        _write_bytes_atomically(part, b"")
    write_s = time.perf_counter() - t_write
    return ChunkResult(
        spec.chunk_id, len(kept), file_sha256(part), int(is_core.sum()), len(points), time.perf_counter() - t0, write_s,
        peak_rss_mib(), f"{socket.gethostname()}:{os.getpid()}", note, noisy,
    )


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ----------------------------------------------------------------------------------------
# Files: atomic writes, manifest, merge
# ----------------------------------------------------------------------------------------


def _write_bytes_atomically(path: Path, data: bytes) -> None:
    with atomic_output(path) as file:
        file.write(data)


def _write_json(path: Path, obj: dict) -> None:
    _write_bytes_atomically(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def part_suffix(output: Path) -> str:
    """Extension of the part files for ``output``: its own, but .las for .laz (compressed once,
    at the merge) and .ply for .pcd (lossless float64 parts: the PCD's coordinate type is
    chosen over the whole output at the merge)."""
    suffix = output.suffix.lower()
    return {".laz": ".las", ".pcd": ".ply"}.get(suffix, suffix)


class MergeStats(NamedTuple):
    path: Path
    n_points: int
    seconds: float


def merge_parts(parts: list[Path], output: Path, *, force: bool = False) -> MergeStats:
    """Join part files (in the given order; empty files are empty parts) into ``output``.

    PLY: the first part's header with the total count, then every part's records; LAS/LAZ:
    every part's point records through laspy's writer, under the first part's header
    (all parts share its grid, point format and VLRs); XYZ/TXT: the lines; PTS: one count
    line, then the lines; PCD (from PLY parts): `_merge_pcd`'s two passes. All of these
    stream (memory: one block) and give the bytes of one write_points of every point.
    Written to a temporary file and renamed. Raises PuupError when no part has points.
    """
    t0 = time.perf_counter()
    output = Path(output)
    if output.exists() and not force:
        raise InputError(f"output {output} exists; pass --force to overwrite")
    full = [Path(p) for p in parts if Path(p).stat().st_size > 0]
    if not full:
        raise PuupError("no chunk produced any points; nothing to write")
    fmt, suffix = point_format(output), output.suffix.lower()
    if fmt == "ply":
        total = _merge_ply(full, output)
    elif fmt == "las":
        total = _merge_las(full, output)
    elif fmt == "xyz":
        total = _merge_text(full, output, pts=suffix == ".pts")
    elif fmt == "pcd":
        total = _merge_pcd(full, output)
    else:
        raise PuupError(f"internal: no merge for {fmt} output")
    return MergeStats(output, total, time.perf_counter() - t0)


def _copy_from(file, source: Path, offset: int) -> None:
    with open(source, "rb") as part:
        part.seek(offset)
        shutil.copyfileobj(part, file, 1 << 20)


def _ply_header(path: Path) -> tuple[bytes, int]:
    """(header bytes, vertex count) of a part written by write_points."""
    with open(path, "rb") as file:
        head = file.read(1 << 16)
    end = head.index(b"end_header\n") + len(b"end_header\n")
    count = next(int(line.split()[2]) for line in head[:end].splitlines() if line.startswith(b"element vertex "))
    return head[:end], count


def _merge_ply(parts: list[Path], output: Path) -> int:
    headers = [_ply_header(p) for p in parts]
    total = sum(count for _, count in headers)
    first, first_count = headers[0]
    header = first.replace(f"element vertex {first_count}\n".encode(), f"element vertex {total}\n".encode(), 1)
    with atomic_output(output) as file:
        file.write(header)
        for part, (head, _) in zip(parts, headers):
            _copy_from(file, part, len(head))
    return total


def _merge_text(parts: list[Path], output: Path, *, pts: bool) -> int:
    total = 0
    offsets = []
    for part in parts:
        with open(part, "rb") as file:
            if pts:
                first = file.readline()
                offsets.append(len(first))
                total += int(first)
            else:
                offsets.append(0)
                total += sum(block.count(b"\n") for block in iter(lambda: file.read(1 << 20), b""))
    with atomic_output(output) as file:
        if pts:
            file.write(f"{total}\n".encode("ascii"))
        for part, offset in zip(parts, offsets):
            _copy_from(file, part, offset)
    return total


def _ply_part_blocks(part: Path) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """(points, attributes) of a PLY part written by write_points, CHUNK_READ_POINTS at a time."""
    blocks = stream_points(part, part.parent)
    if blocks is None:
        raise PuupError(f"internal: part {part} cannot be read in blocks")
    with contextlib.closing(blocks):
        for cloud in blocks:
            yield cloud.points, cloud.attributes


def _merge_pcd(parts: list[Path], output: Path) -> int:
    """PCD from PLY parts in two streaming passes: the coordinates' extent and float32
    error over every part (`pcd_coordinate_type` of the whole output), then the header and
    each block's records: the bytes of one write_points of all the points."""
    from puup.io.pcd import float32_error, pcd_block_writer, pcd_coordinate_type_for

    lo, hi, error, total = np.full(3, np.inf), np.full(3, -np.inf), 0.0, 0
    for part in parts:
        for points, _ in _ply_part_blocks(part):
            lo, hi = np.minimum(lo, points.min(axis=0)), np.maximum(hi, points.max(axis=0))
            error = max(error, float32_error(points))
            total += len(points)
    coord = pcd_coordinate_type_for(float((hi - lo).max()) if total > 1 else 0.0, error)
    with atomic_output(output) as file:
        first = True
        for part in parts:
            for points, attributes in _ply_part_blocks(part):
                pcd_block_writer(points, attributes, coord, header_points=total if first else None)(file)
                first = False
    return total


def _merge_las(parts: list[Path], output: Path) -> int:
    import laspy

    with laspy.open(parts[0]) as first:
        header = first.header
        evlrs = first.header.evlrs
    total = 0
    with atomic_output(output) as file:
        with laspy.LasWriter(file, header, do_compress=output.suffix.lower() == ".laz", closefd=False) as writer:
            for part in parts:
                with laspy.open(part) as reader:
                    for chunk in reader.chunk_iterator(defaults.CHUNK_READ_POINTS):
                        writer.write_points(chunk)
                        total += len(chunk)
            if evlrs and header.version.minor >= 4:
                writer.write_evlrs(evlrs)
    return total


def las_source_for(bounds: np.ndarray, margin: float) -> dict:
    """`PointCloud.source` for LAS output of a non-LAS input: the grid puup.io picks for
    points spanning ``bounds (2, 3)`` grown by ``margin`` (every part then shares it)."""
    corners = np.stack([bounds[0] - margin, bounds[1] + margin])
    with tempfile.TemporaryDirectory() as tmp:
        path = write_points(Path(tmp) / "grid.las", corners)
        source = read_points(path).source or {}
    return {key: source[key] for key in ("las_scale", "las_offset")}


# ----------------------------------------------------------------------------------------
# Engines: in-process, or Dask
# ----------------------------------------------------------------------------------------


@contextlib.contextmanager
def open_client(*, workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """None (run in this process), a LocalCluster of ``workers`` single-threaded worker
    processes, or a client of the Dask scheduler at ``scheduler``; closed on exit.

    Raises InputError when dask is not installed, for both options at once, and when the
    scheduler does not answer within CHUNK_SCHEDULER_TIMEOUT_S or has no workers.
    """
    if workers is None and scheduler is None:
        yield None
        return
    if workers is not None and scheduler is not None:
        raise InputError("give --workers (a cluster on this machine) or --scheduler (an existing one), not both")
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    try:
        import logging

        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--workers and --scheduler need Dask: pip install 'puup[dask]'") from None
    if workers is not None:
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=logging.ERROR,
        )
        try:
            with Client(cluster) as client:
                yield client
        finally:
            cluster.close()
        return
    try:
        client = Client(scheduler, timeout=defaults.CHUNK_SCHEDULER_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(
            f"--scheduler {scheduler}: no Dask scheduler answered within {defaults.CHUNK_SCHEDULER_TIMEOUT_S:g} s "
            f"({first[:120]}); start one with `dask scheduler` or check the address"
        ) from None
    try:
        try:
            client.wait_for_workers(1, timeout=defaults.CHUNK_SCHEDULER_TIMEOUT_S)
        except (TimeoutError, OSError):
            raise InputError(
                f"--scheduler {scheduler} has no workers; start some with `dask worker {scheduler}`"
            ) from None
        yield client
    finally:
        client.close()


def check_workers(client, work_dir: Path) -> None:
    """Every worker can import puup and write ``work_dir``; InputError naming those that cannot."""
    results = client.run(exec, "import puup.chunks", on_error="return")
    missing = sorted(w for w, r in results.items() if isinstance(r, BaseException))
    if missing:
        raise InputError(
            f"Dask workers {', '.join(missing)} cannot import puup; install the same puup on every worker "
            "(pip install 'puup[dask]')"
        )
    writable = client.run(os.access, str(work_dir), os.W_OK)
    blocked = sorted(w for w, ok in writable.items() if not ok)
    if blocked:
        raise InputError(
            f"Dask workers {', '.join(blocked)} cannot write {work_dir}; put the output on a file system every "
            "worker mounts at the same path"
        )


def run_tasks(
    specs: list[ChunkSpec], *, client=None, task: Callable[[ChunkSpec], ChunkResult] = run_chunk,
    on_done: Callable[[ChunkResult], None] | None = None, key_prefix: str = "puup-chunk",
) -> list[ChunkResult]:
    """Run ``task`` on every spec: one after another here (client None), or one Dask task
    each (``retries=CHUNK_RETRIES`` for exceptions; a task whose worker died is rescheduled
    by Dask, up to its ``allowed-failures``). Calls ``on_done`` as each finishes, in
    completion order; returns the results in spec order. When any task fails, the others
    still finish (their parts are kept for a resume), then PuupError (InputError for a
    bad value) names the first failed chunk.
    """
    results: dict[int, ChunkResult] = {}
    failures: list[tuple[int, BaseException]] = []

    def done(result: ChunkResult) -> None:
        results[result.chunk_id] = result
        if on_done is not None:
            on_done(result)

    if client is None:
        for spec in specs:
            try:
                done(task(spec))
            except Exception as exc:  # noqa: BLE001 - any failure of a task is reported with its chunk
                failures.append((spec.chunk_id, exc))
    else:
        from dask.distributed import as_completed

        futures = {
            client.submit(task, spec, key=f"{key_prefix}-{spec.chunk_id:06d}", retries=defaults.CHUNK_RETRIES, pure=False):
            spec.chunk_id for spec in specs
        }  # fmt: skip
        for future in as_completed(futures):
            try:
                done(future.result())
            except Exception as exc:  # noqa: BLE001 - KilledWorker, the task's own exception, ...
                failures.append((futures[future], exc))
            finally:
                future.release()
    if failures:
        chunk_id, exc = min(failures, key=lambda f: f[0])
        message = f"chunk {chunk_id} failed ({type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''})"
        if isinstance(exc, InputError):
            raise InputError(message) from exc
        raise PuupError(f"{message}; {len(failures)} of {len(specs)} chunks failed") from exc
    return [results[s.chunk_id] for s in specs]


# ----------------------------------------------------------------------------------------
# The whole run: index, manifest, tasks, merge
# ----------------------------------------------------------------------------------------


def work_dir_for(output: str | Path) -> Path:
    """The work folder of a chunked run writing ``output``: ``OUTPUT.parts`` beside it."""
    output = Path(output)
    return output.with_name(output.name + ".parts")


def _input_stamp(path: Path) -> dict:
    stat = path.stat()
    return {"path": str(path.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


@dataclass
class ChunkedResult:
    """What a chunked run did (seconds per phase: index = read + sort by cell, chunks = the
    tasks' wall time, merge = joining the parts)."""

    output: Path
    input_points: int
    output_points: int
    dropped_nonfinite: int
    chunks: int
    resumed_chunks: int
    chunk_size: float
    buffer: float
    axes: str
    axes_reason: str
    grid_shape: tuple[int, ...]
    index_s: float
    chunks_s: float
    write_s: float
    merge_s: float
    seconds: float
    engine: str
    worker_peak_rss_mib: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    # the inference engine of every chunk (`engine` above is where the chunks ran: in-process or a Dask cluster)
    inference_engine: str = defaults.ENGINES[0]
    # the noise-trained model given (UpsampleOptions.noisy_model), and how many chunks' first pass ran it
    noisy_model: str | None = None
    noisy_chunks: int = 0
    # the tiling asked of every chunk (UpsampleOptions.tiling)
    tiling: str = "auto"

    def as_dict(self) -> dict:
        out = asdict(self)
        out["output"] = str(self.output)
        return out


def upsample_file_chunked(
    input: str | Path,
    output: str | Path,
    *,
    model_path: str | Path,
    chunk_size: float | None = None,
    buffer: float | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    options: UpsampleOptions = UpsampleOptions(),
    axes: int | None = None,
    force: bool = False,
    on_note: Callable[[str], None] | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
    task: Callable[[ChunkSpec], ChunkResult] | None = None,
) -> ChunkedResult:
    """Upsample the point file ``input`` chunk by chunk into ``output`` (module docstring).

    chunk_size: cell edge in the input's units [default: `default_chunk_size`]; buffer:
    halo width in the same units [default: CHUNK_BUFFER_RADII x `estimate_patch_radius`];
    workers / scheduler: see `open_client` (neither: in this process); axes: 2 or 3
    [default: `choose_axes`]. on_note(message) gets one-line notes (the plan, a resume);
    on_chunk(done, total) progress. task: the function run per chunk [default: `run_chunk`;
    tests wrap it].
    Writes nothing at ``output`` unless every chunk finished. Raises InputError for bad
    values, files and clusters (exit 2) and PuupError when chunks fail (exit 1); the
    finished chunks stay in `work_dir_for(output)` and a rerun resumes them.
    """
    from puup.model import Model
    from puup.pipeline import check_tiling, plan_passes

    t0 = time.perf_counter()
    input, output = Path(input), Path(output)
    note = on_note or (lambda message: None)
    for name, value in (("--chunk-size", chunk_size), ("--buffer", buffer)):
        if value is not None and not (value > 0 and math.isfinite(value)):
            raise InputError(f"{name} must be a number > 0, got {value:g}")
    if chunk_size is not None and buffer is not None and buffer > chunk_size:
        raise InputError(
            f"--buffer {buffer:g} is larger than --chunk-size {chunk_size:g}; a halo may reach only into the "
            "neighbouring chunks: use a larger --chunk-size or a smaller --buffer"
        )
    point_format(input)
    point_format(output)
    if not input.is_file():
        read_points(input)  # its one-line error for a missing file or a folder
    if output.exists() and not force:
        raise InputError(f"{output} exists; pass --force to overwrite or choose another -o")
    if not output.parent.is_dir():
        raise InputError(f"output folder {output.parent} does not exist; create it first")
    model = Model(model_path, device=options.device, engine=options.engine, precision=options.precision)
    plan_passes(defaults.MIN_POINTS, model.rate, rate=options.rate, iters=options.iters)  # validates --rate/--iters
    check_tiling(options.tiling, model)  # validates --tiling (cells: against the model)
    noisy_stamp = {"noisy_model": None}
    if options.noisy_model is not None:
        # loaded here once, so a bad file or rate is an error now, not an empty part in every noisy chunk
        noisy = check_noisy_model(options.noisy_model, model, options)
        try:  # it runs the first pass of the noisy chunks, with the same tiling
            check_tiling(options.tiling, noisy)
        except InputError as exc:
            raise InputError(f"{{noisy_model}} {noisy.path}: {exc.template}", params=[*exc.params, "noisy_model"]) from None
        noisy_stat = Path(noisy.path).stat()
        noisy_stamp = {"noisy_model": str(Path(noisy.path).resolve()), "noisy_model_size": noisy_stat.st_size,
                       "noisy_model_mtime_ns": noisy_stat.st_mtime_ns}
        del noisy
    model_stat = Path(model.path).stat()
    arguments = {
        "chunk_size": chunk_size, "buffer": buffer, "axes": axes, "model": str(Path(model.path).resolve()),
        "model_size": model_stat.st_size, "model_mtime_ns": model_stat.st_mtime_ns, "output_format": part_suffix(output),
        "rate": options.rate, "iters": options.iters, "seed": options.seed, "refine": options.refine,
        "spread": options.spread, "denoise": options.denoise, "xyz_only": options.xyz_only, "engine": options.engine,
        "precision": options.precision, **noisy_stamp, "tiling": options.tiling,
        "puup": __version__,
    }  # fmt: skip
    if workers is not None and scheduler is not None:
        raise InputError("give --workers (a cluster on this machine) or --scheduler (an existing one), not both")
    work = work_dir_for(output)
    fresh = not work.exists()
    with open_client(workers=workers, scheduler=scheduler) as client:
        manifest = _open_manifest(work, input, arguments)
        try:
            if client is not None:
                check_workers(client, work)
            if workers is not None and options.threads is None:  # share this machine's cores among the workers
                options = replace(options, threads=max(1, (os.cpu_count() or 1) // workers))
            specs, index, index_s = _prepare(work, input, output, model, note, chunk_size=chunk_size, buffer=buffer, axes=axes, options=options)
        except InputError:
            if fresh:  # a mistake found before any chunk ran leaves nothing behind
                shutil.rmtree(work, ignore_errors=True)
            raise
        buffer = specs[0].buffer
        axes_name = "XY" if index.grid.axes == 2 else "XYZ"
        finished = _finished_chunks(manifest, specs)
        todo = [s for s in specs if s.chunk_id not in finished]
        if on_chunk is not None:
            on_chunk(len(finished), len(specs))
        peaks: dict[str, float] = {}
        write_s = 0.0
        notes: list[str] = []

        def record(result: ChunkResult) -> None:
            nonlocal write_s
            manifest["chunks"][str(result.chunk_id)] = {
                "count": result.count, "sha256": result.sha256, "part": Path(specs[result.chunk_id].part_path).name,
                "noisy": result.noisy,
            }  # fmt: skip
            _write_json(work / MANIFEST_NAME, manifest)
            peaks[result.worker] = max(peaks.get(result.worker, 0.0), result.peak_rss_mib)
            write_s += result.write_s
            if result.note:
                notes.append(f"chunk {result.chunk_id} ({result.n_core:,} input points) {result.note}")
            if on_chunk is not None:
                on_chunk(len(manifest["chunks"]), len(specs))

        t_chunks = time.perf_counter()
        token = hashlib.sha256(json.dumps(arguments, sort_keys=True).encode()).hexdigest()[:12]
        run_tasks(todo, client=client, task=task or run_chunk, on_done=record, key_prefix=f"puup-chunk-{token}")
        chunks_s = time.perf_counter() - t_chunks
    if _input_stamp(input) != manifest["input"]:
        raise InputError(f"input {input} changed while it was being upsampled; delete {work} and run again")
    parts = [Path(s.part_path) for s in specs]
    for spec, part in zip(specs, parts):
        entry = manifest["chunks"].get(str(spec.chunk_id))
        if entry is None or not part.is_file():
            raise PuupError(f"chunk {spec.chunk_id} has no part file in {work}; rerun the same command to resume")
    merged = merge_parts(parts, output, force=force)
    shutil.rmtree(work, ignore_errors=True)
    return ChunkedResult(
        output=merged.path, input_points=index.n_points, output_points=merged.n_points, dropped_nonfinite=index.n_dropped,
        chunks=len(specs), resumed_chunks=len(finished), chunk_size=index.grid.size, buffer=float(buffer),
        axes=axes_name, axes_reason=index.axes_reason, grid_shape=index.grid.shape, index_s=index_s, chunks_s=chunks_s,
        write_s=write_s, merge_s=merged.seconds, seconds=time.perf_counter() - t0,
        engine="in-process" if workers is None and scheduler is None else (f"LocalCluster({workers})" if workers else scheduler),
        worker_peak_rss_mib=peaks, notes=notes, inference_engine=options.engine, noisy_model=options.noisy_model,
        noisy_chunks=sum(bool(manifest["chunks"][str(s.chunk_id)].get("noisy")) for s in specs), tiling=options.tiling,
    )  # fmt: skip


def check_noisy_model(path: str | Path, model, options: UpsampleOptions):
    """The noisy model ``path`` loaded as the chunks will load it (the options' device, engine
    and precision), checked against ``model`` (`puup.pipeline.load_noisy_model`); its errors
    name ``noisy_model``."""
    from puup.model import load_model_as
    from puup.pipeline import load_noisy_model

    noisy = load_model_as(path, param="noisy_model", device=options.device, engine=options.engine, precision=options.precision)
    return load_noisy_model(noisy, model)


def _prepare(
    work: Path, input: Path, output: Path, model, note: Callable[[str], None], *, chunk_size: float | None,
    buffer: float | None, axes: int | None, options: UpsampleOptions,
) -> tuple[list[ChunkSpec], PointIndex, float]:
    """The index (built, or the one a previous run left), the buffer and the chunk specs;
    returns (specs, index, seconds spent building the index)."""
    index = load_index(work)
    if index is None:
        index = build_index(input, work, chunk_size=chunk_size, axes=axes)
        index_s = index.seconds
    else:
        note(f"resuming the run in {work}")
        index_s = 0.0
    if buffer is None:
        buffer = defaults.CHUNK_BUFFER_RADII * estimate_patch_radius(index, model.patch_size)
        if buffer > index.grid.size:
            raise InputError(
                f"the default buffer ({buffer:.4g}: {defaults.CHUNK_BUFFER_RADII:g} patch radii at this cloud's density) "
                f"is larger than --chunk-size {index.grid.size:g}; use a larger --chunk-size"
            )
    out_source = index.source
    if point_format(output) == "las" and out_source is None:
        out_source = las_source_for(index.bounds, buffer)
    specs = plan_chunks(
        index, buffer=buffer, model_path=model.path, options=options, work_dir=work, part_suffix=part_suffix(output),
        out_source=out_source,
    )  # fmt: skip
    note(
        f"{len(specs)} chunks ({' x '.join(map(str, index.grid.shape))} grid over {'XY' if index.grid.axes == 2 else 'XYZ'}: "
        f"{index.axes_reason}), chunk size {index.grid.size:g}, buffer {buffer:.4g} (input units); work folder {work}"
    )
    return specs, index, index_s


def _open_manifest(work: Path, input: Path, arguments: dict) -> dict:
    """The manifest of ``work`` (created with the folder for a new run). InputError when the
    folder holds a run of an input that changed since, or of other arguments (one without an
    argument of LATER_ARGUMENTS ran with its value there)."""
    stamp = _input_stamp(input)
    path = work / MANIFEST_NAME
    if path.is_file():
        manifest = json.loads(path.read_text())
        if manifest.get("puup_chunks_version") != WORK_FORMAT_VERSION:
            raise InputError(f"{work} was made by another puup version; delete it to start over")
        if manifest["input"] != stamp:
            raise InputError(
                f"input {input} changed since the run in {work} began (size or modification time differ); "
                f"delete {work} to start over"
            )
        manifest["arguments"] = {**LATER_ARGUMENTS, **manifest["arguments"]}
        if manifest["arguments"] != arguments:
            changed = sorted(k for k in arguments if manifest["arguments"].get(k) != arguments[k])
            raise InputError(
                f"{work} holds a run with other arguments ({', '.join(changed)}); rerun with the same arguments to "
                f"resume it, or delete {work} to start over"
            )
        return manifest
    if work.exists() and any(work.iterdir()):
        raise InputError(f"{work} exists but holds no puup manifest; delete it or choose another -o")
    try:
        work.mkdir(exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the work folder {work} ({exc.strerror}); choose another -o") from None
    manifest = {"puup_chunks_version": WORK_FORMAT_VERSION, "input": stamp, "arguments": arguments, "chunks": {}}
    _write_json(path, manifest)
    return manifest


def _finished_chunks(manifest: dict, specs: list[ChunkSpec]) -> set[int]:
    """Chunk ids whose part file is present with the sha256 the manifest recorded (others
    are dropped from the manifest and run again)."""
    done = set()
    for spec in specs:
        entry = manifest["chunks"].get(str(spec.chunk_id))
        if entry is None:
            continue
        part = Path(spec.part_path)
        if part.is_file() and file_sha256(part) == entry["sha256"]:
            done.add(spec.chunk_id)
        else:
            del manifest["chunks"][str(spec.chunk_id)]
    return done


class SeamSpacing(NamedTuple):
    """Mean nearest-neighbour distance between output points within ``width`` of an inner
    chunk border (``near``) and further from every border (``away``), and the fraction near."""

    near: float
    away: float
    fraction_near: float

    @property
    def ratio(self) -> float:
        return self.near / self.away


def seam_spacing(points: np.ndarray, grid: Grid, width: float) -> SeamSpacing:
    """How even ``points (N, 3)`` are across the inner faces of ``grid`` (a seam shows as
    denser or sparser points near the faces). Distances in the points' units, not squared."""
    from scipy.spatial import cKDTree

    spacing = cKDTree(points).query(points, k=2)[0][:, 1]
    rel = (points[:, : grid.axes] - np.asarray(grid.origin)) / grid.size
    cell = np.floor(rel)
    frac = rel - cell
    to_low = np.where(cell > 0, frac * grid.size, np.inf)  # the grid's outer faces are no seam
    to_high = np.where(cell < np.asarray(grid.shape) - 1, (1 - frac) * grid.size, np.inf)
    near = (np.minimum(to_low, to_high) <= width).any(axis=1)
    if near.all() or not near.any():
        raise ValueError(f"width {width:g} leaves no points {'away from' if near.all() else 'near'} the inner borders")
    return SeamSpacing(float(spacing[near].mean()), float(spacing[~near].mean()), float(near.mean()))


def estimate_points(path: str | Path) -> int | None:
    """Points in a point file from its header (LAS/LAZ, PLY, PCD) or, for text, its size
    over the mean length of its first lines; None when it cannot tell. For deciding on
    chunked mode only: reads at most 64 KiB."""
    path = Path(path)
    try:
        fmt = point_format(path)
        if not path.is_file():
            return None
        if fmt == "las":
            import laspy

            from puup.io.las import check_las_sizes

            check_las_sizes(path)  # a header that lies (10^9 records) raises here instead of allocating
            with laspy.open(path) as reader:
                return int(reader.header.point_count)
        with open(path, "rb") as file:
            head = file.read(1 << 16)
        if fmt == "ply":
            for line in head.split(b"end_header")[0].splitlines():
                words = line.split()
                if len(words) == 3 and words[0] == b"element" and words[1] == b"vertex":
                    return int(words[2])
            return None
        if fmt == "pcd":
            for line in head.splitlines():
                if line.startswith(b"POINTS"):
                    return int(line.split()[1])
            return None
        lines = head.count(b"\n")
        size = path.stat().st_size
        return size // max(1, len(head) // max(lines, 1)) if lines else 1
    except Exception:  # noqa: BLE001 - an unreadable header: the normal reader reports it
        return None


def chunked_mode_note(input: str | Path, *, asked: bool) -> str | None:
    """Why a run is chunked: None for a whole-cloud run; '' when the user asked for chunks
    (``asked``: --chunk-size, --buffer, --workers or --scheduler given); a note when the
    input has more than CHUNK_POINT_BUDGET points."""
    if asked:
        return ""
    n = estimate_points(input)
    if n is not None and Path(input).is_file() and n > Path(input).stat().st_size // 3:
        n = None  # more points than the bytes could hold (3 one-byte coordinates each): the reader reports the lie
    if n is not None and n > defaults.CHUNK_POINT_BUDGET:
        return (
            f"{input} has about {n:,} points, more than {defaults.CHUNK_POINT_BUDGET:,} (puup.defaults.CHUNK_POINT_BUDGET); "
            "upsampling it in chunks (see --chunk-size, --buffer, --workers)"
        )
    return None
