"""Import Open3D safely.

``open3d-cpu`` wheels link ``libusb-1.0.so.0``, a system library that fresh Linux machines lack.
The ``libusb-package`` wheel ships that library; we load it globally before Open3D so that the
dynamic linker finds it, with no system package and no LD_LIBRARY_PATH. Always import Open3D as
``from pipeline._o3d import o3d``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys


def _preload_libusb() -> None:
    if not sys.platform.startswith("linux") or ctypes.util.find_library("usb-1.0"):
        return
    try:
        import libusb_package
    except ImportError:  # pragma: no cover - declared dependency on Linux
        return
    path = libusb_package.get_library_path()
    if path is not None:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_preload_libusb()
import open3d as o3d  # noqa: E402

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

__all__ = ["o3d"]
