"""Builders and checks shared by the tests of puup.io (tests/test_io_*.py): not a test file."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from puup.io import pcd_coordinate_type

DATA = Path(__file__).parent / "data"


def assert_same(actual: np.ndarray, expected: np.ndarray) -> None:
    """Exact equality with the same shape and dtype (NaNs compare equal)."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, f"shape {actual.shape} != {expected.shape}"
    assert actual.dtype == expected.dtype, f"dtype {actual.dtype} != {expected.dtype}"
    np.testing.assert_array_equal(actual, expected)



def assert_pcd_aware_same(actual: np.ndarray, expected: np.ndarray, suffix: str) -> None:
    """Exact, except PCD written as F 4: then within float32 of the coordinates."""
    if suffix == ".pcd" and pcd_coordinate_type(expected) == "<f4":
        assert actual.dtype == np.float64
        np.testing.assert_array_equal(actual, expected.astype(np.float32).astype(np.float64))
    else:
        assert_same(actual, expected)


def import_open3d():
    from puup._open3d import import_open3d as _import

    return _import()


def georeferenced_points(n: int = 50, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 UTM-like coordinates whose millimetres float32 would lose."""
    rng = np.random.default_rng(seed)
    points = np.array([5e5, 4.2e6, 100.0]) + rng.uniform(0, 100, size=(n, 3))
    points[0] = [5e5 + 0.001, 4.2e6 + 0.001, -0.001]
    points[1] = [0.1, 1e-300, -123456789.123456789]
    return points



# ----------------------------------------------------------------------------------------
# Builders for hand-made files
# ----------------------------------------------------------------------------------------

PLY_STRUCT = {
    "char": "b", "uchar": "B", "short": "h", "ushort": "H", "int": "i", "uint": "I", "float": "f", "double": "d"
}  # fmt: skip


PLY_ORDER = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


def ply_bytes(fmt: str, props: list[tuple[str, str]], rows: list[tuple], *, faces=None, faces_first=False) -> bytes:
    """A PLY file: vertex ``props`` [(type, name)] ('list uchar float' for a list), optional faces."""
    head = ["ply", f"format {fmt} 1.0", "comment made by test_io", "obj_info tiny"]
    vert_head = [f"element vertex {len(rows)}"] + [f"property {t} {n}" for t, n in props]
    face_head = [f"element face {len(faces)}", "property list uchar int vertex_indices"] if faces is not None else []
    head += face_head + vert_head if faces_first else vert_head + face_head
    head.append("end_header")
    order = PLY_ORDER[fmt]

    def encode_row(row) -> bytes:
        if not order:
            tokens = []
            for (kind, _), value in zip(props, row):
                if kind.startswith("list"):
                    tokens += [str(len(value))] + [repr(float(v)) for v in value]
                else:
                    tokens.append(repr(float(value)) if kind in ("float", "double") else str(int(value)))
            return (" ".join(tokens) + "\n").encode()
        out = b""
        for (kind, _), value in zip(props, row):
            if kind.startswith("list"):
                _, count_type, item_type = kind.split()
                out += struct.pack(order + PLY_STRUCT[count_type], len(value))
                out += struct.pack(order + PLY_STRUCT[item_type] * len(value), *value)
            else:
                out += struct.pack(order + PLY_STRUCT[kind], value if kind in ("float", "double") else int(value))
        return out

    def encode_face(face) -> bytes:
        if not order:
            return (" ".join(map(str, [len(face), *face])) + "\n").encode()
        return struct.pack(order + "B" + "i" * len(face), len(face), *face)

    vert_body = b"".join(encode_row(r) for r in rows)
    face_body = b"".join(encode_face(f) for f in faces) if faces is not None else b""
    body = face_body + vert_body if faces_first else vert_body + face_body
    return ("\n".join(head) + "\n").encode() + body


# The x, y, z float properties of a PLY vertex element.
PLY_XYZ = "property float x\nproperty float y\nproperty float z\n"


CUBE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)


QUADS = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]


def compress_lzf(data: bytes) -> bytes:
    """Greedy LZF compressor (3-byte hash → last position), for binary_compressed fixtures."""
    out = bytearray()
    literals = bytearray()
    last: dict[bytes, int] = {}

    def flush() -> None:
        for k in range(0, len(literals), 32):
            chunk = literals[k : k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        literals.clear()

    i, n = 0, len(data)
    while i < n:
        if i + 3 <= n:
            key = data[i : i + 3]
            ref = last.get(key)
            last[key] = i
            if ref is not None and i - ref <= 8192:
                length = 3
                while length < min(264, n - i) and data[ref + length] == data[i + length]:
                    length += 1
                flush()
                offset, code = i - ref - 1, length - 2
                if code < 7:
                    out.append((code << 5) | (offset >> 8))
                else:
                    out += bytes([(7 << 5) | (offset >> 8), code - 7])
                out.append(offset & 0xFF)
                i += length
                continue
        literals.append(data[i])
        i += 1
    flush()
    return bytes(out)


# A PCD field: (name, TYPE, SIZE, COUNT).
PcdField = tuple[str, str, int, int]


def pcd_bytes(data_kind: str, fields: list[PcdField], columns: dict[str, np.ndarray]) -> bytes:
    """A PCD v0.7 file with ``columns[name]`` (N,) or (N, COUNT) for each field."""
    n = len(columns["x"])
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in fields)}\nSIZE {' '.join(str(f[2]) for f in fields)}\n"
        f"TYPE {' '.join(f[1] for f in fields)}\nCOUNT {' '.join(str(f[3]) for f in fields)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data_kind}\n"
    ).encode()
    dtypes = [np.dtype(f"<{kind.lower()}{size}") for _, kind, size, _ in fields]
    arrays = [
        np.zeros((n, f[3]), dt) if f[0] == "_" else np.asarray(columns[f[0]], dtype=dt).reshape(n, f[3])
        for f, dt in zip(fields, dtypes)
    ]
    if data_kind == "ascii":
        lines = []
        for i in range(n):
            tokens = []
            for arr in arrays:
                tokens += [repr(float(v)) if arr.dtype.kind == "f" else str(int(v)) for v in arr[i]]
            lines.append(" ".join(tokens))
        return header + ("\n".join(lines) + "\n").encode()
    if data_kind == "binary":
        record = np.empty(n, dtype=[(f"f{i}", dt, (f[3],)) for i, (f, dt) in enumerate(zip(fields, dtypes))])
        for i, arr in enumerate(arrays):
            record[f"f{i}"] = arr
        return header + record.tobytes()
    raw = b"".join(arr.tobytes() for f, arr in zip(fields, arrays) if f[0] != "_")
    packed = compress_lzf(raw)
    return header + struct.pack("<II", len(packed), len(raw)) + packed
