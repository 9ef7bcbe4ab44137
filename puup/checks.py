"""Validation of point and mesh arrays at the boundary of every module: one definition each.

Each check raises TypeError (wrong kind of object or dtype) or ValueError (wrong shape,
too few rows, non-finite values, indices out of range) with a message that names the
parameter and echoes what arrived, and returns the array in the dtype it promises.
File-level checks (a file's header, its declared counts) live with the readers in puup.io.
"""

from __future__ import annotations

import numpy as np


def _spell_shape(shape: tuple[int | str, ...]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def check_shape(array, shape: tuple[int | str, ...], *, name: str) -> None:
    """Raise ValueError unless ``array.shape`` matches ``shape``.

    shape: one entry per axis, an int for a fixed size or a letter for any size, e.g.
    ``("N", 3)`` or ``("B", "M", 3)``. Works on anything with a ``shape`` (numpy arrays,
    torch tensors); the message echoes the shape that arrived, or the type when there is none.
    """
    got = getattr(array, "shape", None)
    if got is None:
        raise ValueError(f"{name} must have shape {_spell_shape(shape)}, got {type(array).__name__}")
    got = tuple(got)
    if len(got) != len(shape) or any(isinstance(s, int) and g != s for g, s in zip(got, shape)):
        raise ValueError(f"{name} must have shape {_spell_shape(shape)}, got {got}")


def check_points(
    points,
    *,
    name: str = "points",
    min_points: int = 0,
    dtype: type | None = None,
    finite: bool = False,
) -> np.ndarray:
    """Return ``points``, a numpy array of shape (N, 3), or raise naming ``name``.

    min_points: fewest rows accepted (0 accepts an empty array). dtype: None keeps the
    array as it is (no dtype check); a float type (np.float64) requires a float or integer
    array and converts it (no copy when it already has that dtype). finite: reject rows
    with NaN or infinite coordinates (needs ``dtype``). Returns the (N, 3) array.
    """
    if not isinstance(points, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(points).__name__}")
    check_shape(points, ("N", 3), name=name)
    n = len(points)
    if n < min_points:
        if n == 0:
            raise ValueError(f"{name} is empty: give at least {min_points} point{'s' if min_points > 1 else ''}")
        raise ValueError(f"{name} needs at least {min_points} points, got {n}")
    if dtype is not None:
        if points.dtype.kind not in "fiu":
            raise TypeError(f"{name} must be a float array, got dtype {points.dtype}")
        points = points.astype(dtype, copy=False)
    if finite:
        bad = int((~np.isfinite(points)).any(axis=1).sum())
        if bad:
            raise ValueError(f"{name} must be finite, got non-finite coordinates in {bad} of {n} points")
    return points


def check_indices(idx: np.ndarray, n: int, name: str) -> None:
    """Raise ValueError unless every entry of the integer array ``idx`` indexes ``n`` points
    (the compiled loops of puup.kernels do not bounds-check: an index outside [0, n) would read
    other memory)."""
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ValueError(f"{name} must index the {n} points, got values in [{idx.min()}, {idx.max()}]")


def check_mesh(
    vertices,
    faces,
    *,
    name: str | None = None,
    allow_empty: bool = False,
    finite: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(vertices (V, 3) float64, faces (F, 3) int64)`` of a triangle mesh, or raise.

    vertices: (V, 3) float or integer coordinates; faces: (F, 3) integer indices into
    vertices (any array-likes; converted without copy when the dtype already matches).
    name: a word put before "vertices" and "faces" in messages (``"mesh"`` where the
    parameter is a whole mesh). allow_empty: accept F = 0. finite: reject non-finite vertices.
    """
    label = f"{name} " if name else ""
    vertices, faces = np.asarray(vertices), np.asarray(faces)
    check_shape(vertices, ("V", 3), name=f"{label}vertices")
    check_shape(faces, ("F", 3), name=f"{label}faces")
    if vertices.dtype.kind not in "fiu":
        raise TypeError(f"{label}vertices must be a float array, got dtype {vertices.dtype}")
    if len(faces) == 0 and not allow_empty:
        raise ValueError(f"{label}faces is empty (shape {faces.shape}): the mesh has no faces")
    if len(faces):
        if not np.issubdtype(faces.dtype, np.integer):
            raise TypeError(f"{label}faces must hold integer vertex indices, got dtype {faces.dtype}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"{label}faces index vertices 0..{len(vertices) - 1}, got {faces.min()}..{faces.max()}")
    vertices = vertices.astype(np.float64, copy=False)
    if finite:
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        if bad:
            raise ValueError(f"{label}vertices must be finite, got non-finite coordinates in {bad} of {len(vertices)} vertices")
    return vertices, faces.astype(np.int64, copy=False)
