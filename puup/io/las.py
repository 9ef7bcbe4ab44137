"""LAS and LAZ point sets through laspy (and lazrs for LAZ), imported only when used.

Coordinates are int32 steps of a scale above an offset; the grid, version, point format
and records (CRS) of a file read come back in ``PointCloud.source`` so that writing the
points back keeps them (``pip install 'puup[las]'``).
"""

from __future__ import annotations

import struct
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
# Points laspy decodes at a time when reading (34 MB of records at most).
LAS_READ_CHUNK = 1_000_000
# The public header up to the legacy point count: version major, minor (byte 24), header
# size (94), offset to point data, number of VLRs, point format id, record length and
# legacy point count (107); LAS 1.4 adds the EVLR start, EVLR count and 64-bit count at 235.
_LAS_HEADER = struct.Struct("<24xBB68xHIIBHI")
# Header bytes each LAS version needs (laspy's LAS_HEADERS_SIZE; 1.0 is laid out as 1.1).
_LAS_HEADER_SIZES = {"1.0": 227, "1.1": 227, "1.2": 227, "1.3": 235, "1.4": 375}
# A VLR header: reserved, user id, record id, uint16 length (at byte 20), description.
_VLR_HEADER_SIZE = 54
# An EVLR header: the same with a uint64 length.
_EVLR_HEADER_SIZE = 60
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
    check_las_sizes(path)
    # lazrs's parallel decompressor reserves a buffer for the chunk size a LAZ file
    # declares and aborts the process when that fails; the sequential one does not.
    backend = laspy.LazBackend.Lazrs if laspy.LazBackend.Lazrs in laspy.LazBackend.detect_available() else None
    try:
        with laspy.open(path, laz_backend=backend) as reader:
            header = reader.header
            n_declared = header.point_count
            if n_declared == 0:
                raise InputError(f"point file {path} has no points; give a file with points")
            names = set(header.point_format.dimension_names)
            color_names = ("red", "green", "blue") if {"red", "green", "blue"} <= names else ()
            # In chunks, so that memory follows the points decoded, not the count declared
            # (a LAZ header's count cannot be checked against its compressed bytes).
            parts: dict[str, list[np.ndarray]] = {key: [] for key in ("x", "y", "z", "intensity", *color_names)}
            n_read = 0
            for chunk in reader.chunk_iterator(LAS_READ_CHUNK):
                n_read += len(chunk)
                # chunk.x, .y, .z: the int32 records times the header's scale plus its offset, float64.
                for key, values in parts.items():
                    values.append(np.asarray(getattr(chunk, key)))
    except InputError:
        raise
    # lazrs.LazrsError (a RuntimeError) reports corrupt or truncated LAZ data; struct.error
    # and UnicodeDecodeError (a ValueError) come from records laspy cannot decode.
    except (laspy.LaspyException, ValueError, EOFError, OSError, RuntimeError, struct.error) as exc:
        raise InputError(
            f"LAS file {path} could not be read ({exc}); check it is a LAS/LAZ file or re-export it"
        ) from None
    except BaseException as exc:
        # lazrs's Rust panics reach Python as pyo3's PanicException, a BaseException
        if type(exc).__name__ != "PanicException":
            raise
        raise InputError(f"LAS file {path} could not be decoded ({exc}); re-export it") from None
    _check_las_length(path, n_declared, n_read)
    joined = {key: np.concatenate(values) for key, values in parts.items()}
    columns: Columns = {axis: (np.asarray(joined[axis], dtype=np.float64), np.dtype("f8")) for axis in "xyz"}
    columns["intensity"] = (joined["intensity"], np.dtype(np.uint16))
    color_depth = 16
    if color_names:
        colors, color_depth = _las_colors_to_uint8(np.stack([joined[name] for name in color_names], axis=1))
        for i, name in enumerate(color_names):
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


def _las_format_error(path: Path, detail: str) -> InputError:
    return InputError(f"LAS file {path} is corrupt ({detail}); check it is a LAS/LAZ file or re-export it")


def check_las_sizes(path: Path) -> None:
    """Check the sizes a LAS header declares against the bytes of the file, before laspy
    reads anything: the header size, the VLRs (count and lengths, which must end before the
    point data), the point records of an uncompressed file and the EVLRs of LAS 1.4.
    laspy would otherwise read millions of empty records past the end, or allocate the
    declared point count. Files that do not start like a LAS file are left to laspy's message."""
    size = path.stat().st_size
    with open(path, "rb") as file:
        head = file.read(max(_LAS_HEADER_SIZES.values()))
        if len(head) < min(_LAS_HEADER_SIZES.values()) or not head.startswith(b"LASF"):
            return
        major, minor, header_size, point_offset, n_vlrs, format_id, record_length, n_legacy = _LAS_HEADER.unpack_from(head)
        version = f"{major}.{minor}"
        if version not in _LAS_HEADER_SIZES:
            raise _las_format_error(path, f"version {major}.{minor}; puup reads LAS {', '.join(_LAS_HEADER_SIZES)}")
        least = _LAS_HEADER_SIZES[version]
        if not least <= header_size <= point_offset <= size:
            raise _las_format_error(
                path, f"header of {header_size:,} bytes and point data at byte {point_offset:,} in a file of "
                f"{size:,} bytes; LAS {version} needs a header of at least {least} bytes"
            )
        file.seek(0)
        before_points = file.read(point_offset)
        if n_vlrs * _VLR_HEADER_SIZE > point_offset - header_size:
            raise _las_format_error(
                path, f"{n_vlrs:,} VLRs declared, but the {point_offset - header_size:,} bytes before its point "
                f"data hold at most {(point_offset - header_size) // _VLR_HEADER_SIZE:,}"
            )
        at = header_size
        laszip = None  # the LASzip record's data, which lazrs reads
        for i in range(n_vlrs):
            length = int.from_bytes(before_points[at + 20 : at + 22], "little")
            if at + _VLR_HEADER_SIZE + length > point_offset:
                raise _las_format_error(path, f"VLR {i + 1} of {n_vlrs:,} runs past the point data at byte {point_offset:,}")
            if before_points[at + 2 : at + 18].rstrip(b"\0") == b"laszip encoded":
                laszip = before_points[at + _VLR_HEADER_SIZE : at + _VLR_HEADER_SIZE + length]
            at += _VLR_HEADER_SIZE + length
        n_points, n_evlrs, evlr_start = n_legacy, 0, 0
        if minor >= 4:
            evlr_start, n_evlrs, n_points = struct.unpack_from("<QIQ", head, 235)
        if format_id & 0x3F > 10:
            raise _las_format_error(path, f"point format {format_id & 0x3F}; LAS has formats 0-10")
        compressed = bool(format_id & 0x80) and not format_id & 0x40  # as laspy reads the two bits
        if compressed:
            if laszip is not None:
                _check_laszip_record(path, laszip, record_length)
            _check_laz_chunk_table(path, file, point_offset, size)
        elif record_length and n_points * record_length > size - point_offset:
            raise InputError(
                f"LAS file {path} is truncated: its header declares {n_points:,} points but only "
                f"{(size - point_offset) // record_length:,} follow; re-export the file"
            )
        if n_evlrs:
            if evlr_start > size or n_evlrs * _EVLR_HEADER_SIZE > size - evlr_start:
                raise _las_format_error(
                    path, f"{n_evlrs:,} EVLRs declared at byte {evlr_start:,}, but the file of {size:,} bytes "
                    f"holds at most {max(size - evlr_start, 0) // _EVLR_HEADER_SIZE:,} there"
                )
            at = evlr_start
            for i in range(n_evlrs):
                file.seek(at + 20)
                length = int.from_bytes(file.read(8), "little")
                at += _EVLR_HEADER_SIZE + length
                if at > size:
                    raise _las_format_error(path, f"EVLR {i + 1} of {n_evlrs:,} runs past the end of the file")


def _check_laszip_record(path: Path, data: bytes, record_length: int) -> None:
    """The LASzip VLR's item list (uint16 count at byte 32, then type, size, version per
    item) must describe the point records: lazrs panics on an empty list."""
    n_items = int.from_bytes(data[32:34], "little") if len(data) >= 34 else 0
    if n_items == 0 or len(data) != 34 + 6 * n_items:
        raise _las_format_error(path, f"LASzip record of {len(data)} bytes listing {n_items} items")
    sizes = sum(int.from_bytes(data[36 + 6 * i : 38 + 6 * i], "little") for i in range(n_items))
    if sizes != record_length:
        raise _las_format_error(path, f"LASzip items of {sizes} bytes for point records of {record_length}")


def _check_laz_chunk_table(path: Path, file: BinaryIO, point_offset: int, size: int) -> None:
    """The chunk count of a LAZ file's chunk table against the file's size: lazrs reserves
    room for the count it reads before reading a chunk (and aborts the process when that
    fails). The table's offset is the int64 at the start of the point data (-1: in the
    last 8 bytes); the count is the uint32 after the table's version."""
    file.seek(point_offset)
    table = int.from_bytes(file.read(8), "little", signed=True)
    if table == -1 and size >= 8:
        file.seek(size - 8)
        table = int.from_bytes(file.read(8), "little", signed=True)
    if not point_offset + 8 <= table <= size - 8:
        return  # lazrs reports a chunk table it cannot find
    file.seek(table + 4)
    n_chunks = int.from_bytes(file.read(4), "little")
    if n_chunks > size - point_offset:
        raise _las_format_error(
            path, f"LAZ chunk table of {n_chunks:,} chunks in {size - point_offset:,} bytes of point data"
        )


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


def check_las_output(path: Path, points: np.ndarray | None = None, source: dict | None = None) -> None:
    """InputError unless a LAS/LAZ file can be written at ``path``: laspy (and lazrs for .laz)
    installed and, given ``points`` (N, 3), every coordinate on the grid of ``source`` (or of
    the default rule) within int32 steps; ValueError/TypeError for a bad ``source``."""
    _import_laspy("writing", path)
    if points is not None and len(points):
        layout = _las_layout(path, points, False, source)
        _las_quantise(path, points, layout.scale, layout.offset)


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
