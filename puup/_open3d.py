"""Import open3d on machines without the system libusb.

open3d's wheel links ``libusb-1.0.so.0``; the ``libusb-package`` dependency ships that
library, and loading it globally first lets the dynamic linker resolve it.
"""

from __future__ import annotations

import ctypes
import functools


@functools.cache
def import_open3d():
    """Return the open3d module, preloading libusb from ``libusb-package`` if present."""
    try:
        import open3d  # noqa: F401

        return open3d
    except ImportError as exc:
        if "libusb" not in str(exc):
            raise
    import libusb_package

    path = libusb_package.get_library_path()
    if path is None:
        raise ImportError("open3d needs libusb-1.0; install the Debian package libusb-1.0-0")
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    import open3d

    return open3d
