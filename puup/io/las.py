"""LAS and LAZ point sets through laspy (and lazrs for LAZ), imported only when used.

Coordinates are int32 steps of a scale above an offset; the grid, version, point format
and records (CRS) of a file read come back in ``PointCloud.source`` so that writing the
points back keeps them (``pip install 'puup[las]'``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from puup.errors import InputError
from puup.io._columns import Columns, PointCloud, finish_cloud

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


def read_las(path: Path) -> PointCloud:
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
    columns: Columns = {axis: (np.asarray(getattr(las, axis), dtype=np.float64), np.dtype("f8")) for axis in "xyz"}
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
    return finish_cloud(path, "las", columns, source)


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


def las_writer(
    path: Path, points: np.ndarray, attributes: dict[str, np.ndarray], source: dict | None = None
) -> Callable[[BinaryIO], None]:
    """Writer of a LAS (or, for .laz, LAZ) file on the grid of ``source`` or the default rule
    (see `write_points`). Raises InputError when the points do not fit LAS int32 steps or
    laspy/lazrs is missing, ValueError/TypeError for a bad ``source``."""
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
