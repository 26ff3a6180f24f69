"""The one place that imports open3d: loads its libusb dependency first and caches the module.

open3d 0.20's CPU wheel links ``libusb-1.0.so.0`` (for RealSense support) and fails to import on a
machine without that system library. The pinned ``libusb-package`` wheel ships the library; loading
it with ``RTLD_GLOBAL`` before ``import open3d`` lets the dynamic loader resolve the dependency from
the already loaded copy. Every other module gets open3d through :func:`open3d`, so the import (about a
second) happens only when something actually uses it.
"""

from __future__ import annotations

import ctypes
import functools
import logging
from types import ModuleType

from slam.errors import FieldgraphError

logger = logging.getLogger(__name__)


class Open3dUnavailableError(FieldgraphError):
    """open3d (or the libusb it links) could not be loaded."""


@functools.cache
def open3d() -> ModuleType:
    """The ``open3d`` module, imported once (with libusb preloaded). Raises Open3dUnavailableError."""
    try:
        import libusb_package

        lib = libusb_package.get_library_path()
        if lib is None:
            raise OSError("libusb-package ships no libusb-1.0 library for this platform")
        ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    except (ImportError, OSError) as e:
        raise Open3dUnavailableError(
            f"open3d needs libusb-1.0.so.0, loaded from the libusb-package wheel, which failed ({e}); "
            "install the pinned dependencies with `bash scripts/bootstrap.sh` or the system package libusb-1.0-0"
        ) from None
    try:
        import open3d as o3d
    except (ImportError, OSError) as e:
        raise Open3dUnavailableError(
            f"import open3d failed ({e}); install the pinned open3d-cpu==0.20.0 with `bash scripts/bootstrap.sh`"
        ) from None
    logger.debug("open3d %s loaded (libusb from %s)", o3d.__version__, lib)
    return o3d
