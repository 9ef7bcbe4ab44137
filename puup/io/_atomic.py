"""Where outputs go: the checks on a target path and the one atomic writer of puup.

Every file puup writes (points, meshes) goes through `write_atomically`: the bytes are
written to a temporary file in the target's folder, which is renamed over the target
only when the write succeeded, so a failed or interrupted write leaves no partial file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from puup.errors import InputError


def current_umask() -> int:
    """The process umask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def check_output_target(path: Path, suffixes: Iterable[str], *, force: bool, exists_message: str) -> None:
    """Raise InputError unless a file can be written at ``path``: not a directory (the
    message lists ``suffixes``), not an existing file unless ``force`` (``exists_message``),
    in an existing folder. The extension is the caller's to check."""
    if path.is_dir():
        raise InputError(f"output {path} is a directory; give a file name ending in {', '.join(suffixes)}")
    if path.exists() and not force:
        raise InputError(exists_message)
    if not path.parent.is_dir():
        raise InputError(f"output folder {path.parent} does not exist; create it first")


def publish_file(tmp: str | Path, path: str | Path) -> None:
    """Rename the finished temporary file ``tmp`` over ``path``, with the permissions a
    plain open() would have given it (mkstemp makes files 0600)."""
    os.chmod(tmp, 0o666 & ~current_umask())
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path`` (ending in ``suffix``) for writers that take a file
    name (torch.save, numpy.savez, onnx): renamed over ``path`` when the ``with`` block
    ends without an exception, removed when it raises."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        publish_file(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_output(path: Path) -> Iterator[BinaryIO]:
    """A binary file on a temporary name beside ``path``, renamed over ``path`` when the
    ``with`` block ends without an exception, removed when it raises.

    Raises InputError when the folder does not let a file be created.
    """
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except PermissionError as exc:
        raise InputError(f"cannot write to folder {path.parent} (permission denied); choose another output") from exc
    try:
        with os.fdopen(fd, "wb") as file:
            yield file
        publish_file(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_atomically(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """Run ``write`` on a temporary file beside ``path``, then rename it over ``path``
    (`atomic_output`); on any exception no file is left and the exception re-raised."""
    with atomic_output(path) as file:
        write(file)
