"""What every point format shares: the PointCloud, attribute columns and their checks.

A reader parses its file into `Columns` (property name -> values and stored dtype) and
hands them to `finish_cloud`, which finds x y z and the attributes puup carries under
any of their usual names, converts them to puup's dtypes and drops non-finite rows. A
writer gets its arrays through `validate_points` and, for binary tables, writes them
with `binary_table_writer`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from puup.errors import InputError

# Per-point attributes read_points returns and write_points accepts, with their dtypes.
ATTRIBUTE_DTYPES = {"colors": np.uint8, "normals": np.float32, "intensity": np.float32}

# Columns parsed from a file: property name → (values (N,) or (N, k), the stored dtype).
Columns = dict[str, tuple[np.ndarray, np.dtype]]

# The names under which files store each attribute (compared in lower case).
NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
COLOR_NAMES = (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
INTENSITY_NAMES = ("intensity", "scalar_intensity")
PACKED_COLOR_NAMES = ("rgb", "rgba")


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


def read_point_bytes(path: Path) -> bytes:
    """The bytes of a point file; InputError when it holds nothing but whitespace."""
    data = path.read_bytes()
    if not data.strip():
        raise empty_file_error(path)
    return data


def empty_file_error(path: Path) -> InputError:
    """The error for a point file that holds nothing but whitespace."""
    return InputError(f"point file {path} is empty; give a file with points")


def no_points_error(path: Path) -> InputError:
    """The error for a point file that declares or holds no points."""
    return InputError(f"point file {path} has no points; give a file with points")


def no_finite_points_error(path: Path, n: int) -> InputError:
    """The error for a point file whose ``n`` rows all have a NaN or infinite coordinate."""
    return InputError(f"point file {path} has no finite points (all {n:,} have a NaN or infinite coordinate)")


def finish_cloud(
    path: Path, fmt: str, columns: Columns, source: dict | None = None, *, color_peaks: dict[str, float] | None = None
) -> PointCloud:
    """Turn parsed columns into a PointCloud: float64 points, typed attributes, finite rows.

    color_peaks: when ``columns`` are one block of a file, `color_peak` of each float colour
    column (lower-case name) over the whole file, so `to_uint8` scales every block alike.
    """
    lower = {name.lower(): value for name, value in columns.items()}
    points = np.stack([np.asarray(lower[axis][0], dtype=np.float64) for axis in "xyz"], axis=1)
    if len(points) == 0:
        raise no_points_error(path)
    attributes: dict[str, np.ndarray] = {}
    for names in NORMAL_NAMES:
        if all(name in lower for name in names):
            attributes["normals"] = np.stack([lower[n][0] for n in names], axis=1).astype(np.float32)
            break
    for names in COLOR_NAMES:
        if all(name in lower for name in names):
            peaks = color_peaks or {}
            attributes["colors"] = np.stack([to_uint8(*lower[n], peak=peaks.get(n)) for n in names], axis=1)
            break
    else:
        for name in PACKED_COLOR_NAMES:
            if name in lower and lower[name][0].dtype == np.uint32:
                attributes["colors"] = unpack_rgb(lower[name][0])
                break
    for name in INTENSITY_NAMES:
        if name in lower:
            attributes["intensity"] = np.asarray(lower[name][0], dtype=np.float32)
            break
    finite = np.isfinite(points).all(axis=1)
    n_dropped = int(len(points) - np.count_nonzero(finite))
    if n_dropped == len(points):
        raise no_finite_points_error(path, len(points))
    if n_dropped:
        points = points[finite]
        attributes = {key: value[finite] for key, value in attributes.items()}
    # Copies, so no array is a read-only view into the file's bytes.
    attributes = {key: np.array(value, order="C") for key, value in attributes.items()}
    return PointCloud(np.ascontiguousarray(points), attributes, fmt, n_dropped, source)


def to_uint8(values: np.ndarray, stored: np.dtype, *, peak: float | None = None) -> np.ndarray:
    """Colour channel (N,) of any stored dtype → (N,) uint8.

    uchar as is; ushort scaled by 255/65535; floats in 0..1 scaled by 255 (floats above 1
    are taken as 0..255); everything clipped to 0..255, NaN → 0.
    peak: `color_peak` of the whole column when ``values`` is one block of it [default: of ``values``].
    """
    stored = np.dtype(stored)
    if np.asarray(values).dtype == np.uint8:
        return np.asarray(values)
    values = np.asarray(values, dtype=np.float64)
    if stored == np.uint16:
        values = values / 257.0
    elif stored.kind == "f" and (color_peak(values) if peak is None else peak) <= 1.0:
        values = values * 255.0
    return np.clip(np.rint(np.nan_to_num(values)), 0, 255).astype(np.uint8)


def color_peak(values: np.ndarray) -> float:
    """Largest value of a float colour column (N,), NaN ignored, 0 when there is none: whether
    `to_uint8` takes the column as 0..1. The peak of a file is the max of its blocks' peaks."""
    return float(np.nanmax(np.asarray(values, dtype=np.float64), initial=0.0))


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Packed colours (N,) uint32 ``0xAARRGGBB`` → (N, 3) uint8 red, green, blue."""
    packed = np.asarray(packed, dtype=np.uint32)
    return np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)


def pack_rgb(colors: np.ndarray) -> np.ndarray:
    """Colours (N, 3) uint8 → (N,) uint32 ``0xAARRGGBB`` with alpha 255 (`unpack_rgb` inverts it)."""
    rgb = colors.astype(np.uint32)
    return (255 << 24) | (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]


def validate_points(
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


def binary_table_writer(header: str, fields: list, n: int) -> Callable[[BinaryIO], None]:
    """A writer of an ASCII ``header`` then ``n`` packed records of ``fields`` [(name, dtype code, values)]."""
    table = np.empty(n, dtype=[(name, code) for name, code, _ in fields])
    for name, _, values in fields:
        table[name] = values

    def write(file: BinaryIO) -> None:
        file.write(header.encode("ascii"))
        file.write(table.tobytes())

    return write
