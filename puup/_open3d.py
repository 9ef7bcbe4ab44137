"""Import open3d on machines without the system libusb, and keep it quiet.

open3d's wheel links ``libusb-1.0.so.0``; the ``libusb-package`` dependency ships that
library, and loading it globally first lets the dynamic linker resolve it.

open3d prints its warnings to stdout, which carries puup's results; puup reports
failures itself. `import_open3d` sets open3d to print errors only, and `quiet_open3d`
keeps it so around a call whatever the level was set to since. This module is the one
place that sets open3d's verbosity.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools


@functools.cache
def import_open3d():
    """Return the open3d module, preloading libusb from ``libusb-package`` if present;
    open3d is set to print errors only."""
    try:
        import open3d

        return _quiet(open3d)
    except ImportError as exc:
        if "libusb" not in str(exc):
            raise
    import libusb_package

    path = libusb_package.get_library_path()
    if path is None:
        raise ImportError("open3d needs libusb-1.0; install the Debian package libusb-1.0-0")
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    import open3d

    return _quiet(open3d)


def _quiet(o3d):
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


@contextlib.contextmanager
def quiet_open3d(o3d):
    """Within the block open3d prints errors only; the level before it is restored after."""
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        yield
