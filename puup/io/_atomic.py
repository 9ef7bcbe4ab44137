"""Where outputs go: the checks on a target path and the one atomic writer of puup.

Every file puup writes (points, meshes) goes through `write_atomically`: the bytes are
written to a temporary file in the target's folder, which is renamed over the target
only when the write succeeded, so a failed or interrupted write (an exception, Ctrl-C,
SIGTERM) leaves no partial file.
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from puup.errors import InputError, PuupError, WriteError

# Tests only: seconds write_atomically waits once the temporary file is written, before
# renaming it, so that a test can signal the process while the write is in progress.
HOLD_WRITE_ENV = "PUUP_TEST_HOLD_WRITE"


class _Terminated(BaseException):
    """SIGTERM arrived during a write (a BaseException, like KeyboardInterrupt)."""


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
    check_folder_writable(path.parent)


def check_folder_writable(folder: Path) -> None:
    """InputError when files cannot be created in ``folder`` (permissions, a read-only file system)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write to folder {folder} (permission denied or read-only); choose another output")


@contextlib.contextmanager
def _sigterm_raises():
    """Inside the block SIGTERM raises `_Terminated`, so that the write's cleanup runs; after
    the cleanup the signal goes to the handler there was before (by default: the process
    ends, killed by SIGTERM). A no-op outside the main thread or when SIGTERM is ignored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous in (signal.SIG_IGN, None):  # ignored, or a handler installed outside Python
        yield
        return

    def terminated(signum, frame):
        raise _Terminated

    signal.signal(signal.SIGTERM, terminated)
    try:
        yield
    except _Terminated:
        signal.signal(signal.SIGTERM, previous)
        signal.raise_signal(signal.SIGTERM)
        raise PuupError("terminated (SIGTERM) during the write; no file was written") from None
    finally:
        signal.signal(signal.SIGTERM, previous)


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

    On any exception (and on SIGINT or SIGTERM) the temporary file is removed and the
    exception re-raised. Raises InputError when the folder does not let a file be created,
    WriteError (an OSError) naming ``path``, not the temporary file, when writing fails.
    """
    with _sigterm_raises():
        try:
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        except PermissionError as exc:
            raise InputError(f"cannot write to folder {path.parent} (permission denied); choose another output") from exc
        try:
            with os.fdopen(fd, "wb") as file:
                yield file
                if os.environ.get(HOLD_WRITE_ENV):
                    file.flush()
                    time.sleep(float(os.environ[HOLD_WRITE_ENV]))
            publish_file(tmp, path)
        except BaseException as exc:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            if isinstance(exc, OSError):
                reason = exc.strerror or str(exc) or type(exc).__name__  # strerror: without the temporary name
                raise WriteError(f"could not write {path} ({reason}); nothing was written") from exc
            raise


def write_atomically(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """Run ``write`` on a temporary file beside ``path``, then rename it over ``path``
    (`atomic_output`); on any exception no file is left and the exception re-raised."""
    with atomic_output(path) as file:
        write(file)
